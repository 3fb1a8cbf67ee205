"""The pair search with fake evaluators whose minima are known."""

import logging

import numpy as np
import pytest

from mjx_shm.model import names
from mjx_shm.search.grid import Axis, PairGrid
from mjx_shm.search.loop import (
    INCUMBENT, EvalResult, NodeCache, SearchSettings, choose, search, search_pair,
)

IDX = names.PARAM_INDEX
MOTION_OF = {"Sp": "vertical", "Ds": "vertical", "Sto": "fore_aft", "Dsb": "fore_aft",
             "Swx": "lateral", "Dwx": "lateral"}
TARGET = {"Sp": 90000.0, "Ds": 500.0, "Sto": 40000.0, "Dsb": 1600.0, "Swx": 500.0, "Dwx": 0.0}


def start():
    theta = np.full(len(names.PARAM_NAMES), 100.0)
    theta[[IDX[n] for n in MOTION_OF]] = [70000, 1500, 80000, 400, 10000, 20]
    return theta


def pairs(sp=(60000, 100000, 10000)):
    return [
        PairGrid("vertical", Axis.from_range("Sp", *sp), Axis.from_range("Ds", 0, 2000, 500)),
        PairGrid("fore_aft", Axis.from_range("Sto", 20000, 100000, 20000),
                 Axis.from_range("Dsb", 0, 2000, 400)),
        PairGrid("lateral", Axis.from_values("Swx", [250, 500, 1000, 5000, 10000]),
                 Axis.from_range("Dwx", 0, 40, 10)),
    ]


class Quad:
    """Separable quadratic in log1p(parameter) per motion, minimum at TARGET; `coupling`
    adds a dependence on the other motions' parameters (so later steps move earlier
    optima and passes matter); `diverge(theta)` marks nodes as diverged; counts calls."""

    def __init__(self, target=TARGET, coupling=0.0, diverge=None, nan=None):
        self.target, self.coupling, self.diverge, self.nan = target, coupling, diverge, nan
        self.calls, self.nodes = 0, 0

    def f(self, motion, theta):
        own = sum((np.log1p(theta[IDX[n]]) - np.log1p(t)) ** 2
                  for n, t in self.target.items() if MOTION_OF[n] == motion)
        other = sum(np.sin(np.log1p(theta[IDX[n]])) for n in self.target if MOTION_OF[n] != motion)
        return 1.0 + own + self.coupling * own * other

    def evaluate(self, motion, thetas):
        self.calls += 1
        self.nodes += len(thetas)
        crit = np.array([self.f(motion, t) for t in thetas])
        div = np.array([bool(self.diverge and self.diverge(t)) for t in thetas])
        if self.nan:
            crit = np.where([self.nan(t) for t in thetas], np.nan, crit)
        return EvalResult(np.where(div, np.inf, crit), div)

    def fingerprint(self):
        return f"quad-{self.coupling}"


class Table:
    """Criterion from a function of theta only; for ties."""

    def __init__(self, f):
        self.f, self.calls = f, 0

    def evaluate(self, motion, thetas):
        self.calls += 1
        return EvalResult(np.array([self.f(t) for t in thetas], float), np.zeros(len(thetas), bool))

    def fingerprint(self):
        return "table"


def test_finds_known_optimum_on_grid_exactly():
    res = search(Quad(), start(), pairs(), SearchSettings(max_passes=2), progress=False)
    for n, t in TARGET.items():
        assert res.theta[IDX[n]] == t, n
    untouched = [i for n, i in IDX.items() if n not in MOTION_OF]
    np.testing.assert_array_equal(res.theta[untouched], start()[untouched])


def test_finds_off_grid_optimum_within_one_resolution():
    target = TARGET | {"Sp": 87300.0, "Ds": 620.0}
    res = search(Quad(target), start(), pairs(), progress=False)
    assert abs(res.theta[IDX["Sp"]] - 87300) <= 10000 and abs(res.theta[IDX["Ds"]] - 620) <= 500


def test_no_step_worsens_its_motion_and_incumbent_is_evaluated():
    ev = Quad(coupling=0.5)
    res = search(ev, start(), pairs(), SearchSettings(max_passes=3, rel_tol=None), progress=False)
    assert len(res.steps) == 9
    for s in res.steps:
        assert s.criterion_after <= s.criterion_before
        assert s.criterion_before == pytest.approx(ev.f(s.grid.motion, s.theta_before))
        assert s.records.is_incumbent[-1] and s.records.node[-1] == INCUMBENT
        assert s.records.chosen.sum() == 1


def test_incumbent_kept_when_no_node_is_better():
    # the incumbent sits on the (off-grid) optimum: every node is worse
    theta = start()
    theta[IDX["Sp"]], theta[IDX["Ds"]] = 87300, 620
    step = search_pair(Quad(TARGET | {"Sp": 87300.0, "Ds": 620.0}), theta, pairs()[0])
    assert step.chosen_node == INCUMBENT
    np.testing.assert_array_equal(step.theta_after, theta)


def test_ties():
    grid = pairs()[0]
    # everything ties: keep the incumbent
    step = search_pair(Table(lambda t: 1.0), start(), grid)
    assert step.chosen_node == INCUMBENT and step.records.chosen[-1]
    # incumbent worse, all nodes tie: the lowest node index (stiffness-major)
    inc = start()
    step = search_pair(Table(lambda t: 2.0 if np.array_equal(t, inc) else 1.0), inc, grid)
    assert step.chosen_node == 0
    assert step.theta_after[IDX["Sp"]] == grid.stiffness.lower
    assert step.theta_after[IDX["Ds"]] == grid.damping.lower
    assert choose(np.array([3.0, 1.0, 1.0]), 2.0) == 1 and choose(np.array([3.0]), 3.0) == INCUMBENT


def test_all_diverged_keeps_incumbent(caplog):
    ev = Quad(diverge=lambda t: True)
    with caplog.at_level(logging.WARNING):
        res = search(ev, start(), pairs(), SearchSettings(max_passes=2, rel_tol=0.5),
                     progress=False)
    assert all(s.all_diverged and s.chosen_node == INCUMBENT for s in res.steps)
    np.testing.assert_array_equal(res.theta, start())
    assert res.stop_reason == "max_passes"          # inf totals never count as converged
    assert "every node diverged" in caplog.text


def test_diverged_and_nan_nodes_score_inf():
    ev = Quad(diverge=lambda t: t[IDX["Sp"]] >= 90000, nan=lambda t: t[IDX["Ds"]] == 500)
    step = search_pair(ev, start(), pairs()[0])
    r = step.records
    bad = (r.thetas[:, IDX["Sp"]] >= 90000) | (r.thetas[:, IDX["Ds"]] == 500)
    np.testing.assert_array_equal(r.diverged, bad)
    assert np.all(np.isinf(r.criterion[bad])) and np.all(np.isfinite(r.criterion[~bad]))
    assert step.n_diverged == bad.sum() and not step.all_diverged
    assert step.theta_after[IDX["Sp"]] < 90000 and np.isfinite(step.criterion_after)


def test_boundary_reported(caplog):
    target = TARGET | {"Sp": 150000.0}                     # beyond the grid, as Swt in Fig 4.2
    with caplog.at_level(logging.WARNING):
        step = search_pair(Quad(target), start(), pairs()[0])
    assert step.theta_after[IDX["Sp"]] == 100000
    assert any("Sp=100000 at the grid's upper bound" in n for n in step.boundary)
    assert "upper bound" in caplog.text


@pytest.mark.parametrize("settings, passes, reason", [
    (SearchSettings(max_passes=5, rel_tol=0.01), 2, "rel_tol"),
    (SearchSettings(max_passes=5, abs_tol=1e-12, rel_tol=None), 2, "abs_tol"),
    (SearchSettings(max_passes=1, rel_tol=0.01), 1, "max_passes"),
])
def test_stop_by_threshold_or_pass_limit(settings, passes, reason):
    # separable: pass 2 repeats pass 1's choices, so the total does not change
    res = search(Quad(), start(), pairs(), settings, progress=False)
    assert res.stop_reason == reason and len(res.passes) == passes + 1
    assert res.passes[0].change is None and res.passes[-1].pass_index == passes
    if passes == 2:
        assert res.passes[2].change == 0


def test_pass_limit_with_coupling_and_totals():
    ev = Quad(coupling=0.5)
    res = search(ev, start(), pairs(), SearchSettings(max_passes=3, rel_tol=None), progress=False)
    assert res.stop_reason == "max_passes" and len(res.passes) == 4
    for p in res.passes:
        assert set(p.criteria) == {"vertical", "fore_aft", "lateral"}
        assert p.total == pytest.approx(sum(ev.f(m, p.theta) for m in p.criteria))
    assert res.passes[-1].total < res.passes[0].total


def test_cache_skips_finished_nodes_and_repeats():
    cache, ev = NodeCache(), Quad()
    first = search(ev, start(), pairs(), SearchSettings(max_passes=2, rel_tol=None),
                   cache=cache, progress=False)
    rows = 3 * 3 + 2 * sum(g.size + 1 for g in pairs())
    # repeats within a run (e.g. the last pass-end check is the last chosen node) are skipped
    assert ev.nodes == first.n_evaluated and first.n_evaluated + first.n_skipped == rows
    assert first.n_skipped >= 2
    ev2 = Quad()
    again = search(ev2, start(), pairs(), SearchSettings(max_passes=2, rel_tol=None),
                   cache=cache, progress=False)
    assert ev2.calls == 0 and again.n_evaluated == 0 and again.n_skipped > 0
    np.testing.assert_array_equal(again.theta, first.theta)


def test_hooks_and_records():
    steps, passes = [], []
    res = search(Quad(), start(), pairs(), SearchSettings(max_passes=2, rel_tol=None),
                 on_grid_done=steps.append, on_pass_done=passes.append, progress=False)
    assert len(steps) == 6 and [p.pass_index for p in passes] == [0, 1, 2]
    recs = res.records()
    assert len(recs) == 3 + 2 * (3 + 3)
    assert sum(len(r.keys) for r in recs) == 3 * 3 + 2 * sum(g.size + 1 for g in pairs())


def test_refinement_between_passes():
    target = TARGET | {"Sp": 87300.0}
    coarse = search(Quad(target), start(), pairs(), SearchSettings(max_passes=3, rel_tol=None),
                    progress=False)
    fine = search(Quad(target), start(), pairs(),
                  SearchSettings(max_passes=3, rel_tol=None, refine=True), progress=False)
    sizes = [s.grid.size for s in fine.steps if s.step == 0]
    assert sizes[0] < sizes[1] < sizes[2]
    assert fine.passes[-1].total < coarse.passes[-1].total
    assert abs(fine.theta[IDX["Sp"]] - 87300) <= 2500        # two halvings of 10000


def test_bad_evaluator_output_and_inputs():
    class Short(Quad):
        def evaluate(self, motion, thetas):
            r = super().evaluate(motion, thetas)
            return EvalResult(r.criterion[:-1], r.diverged[:-1])

    with pytest.raises(ValueError, match="shapes"):
        search_pair(Short(), start(), pairs()[0])
    with pytest.raises(ValueError, match="shape"):
        search(Quad(), start()[:5], pairs(), progress=False)
    with pytest.raises(ValueError, match="max_passes"):
        SearchSettings(max_passes=0)


class Batched(Quad):
    """Quad with `evaluate_many`: records how many motions each call carried."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.batches = []

    def evaluate_many(self, requests):
        self.batches.append(tuple(m for m, _ in requests))
        return [Quad.evaluate(self, m, th) for m, th in requests]


def test_end_of_pass_checks_go_in_one_batch():
    ev = Batched()
    res = search(ev, start(), pairs(), SearchSettings(max_passes=1), progress=False)
    ref = search(Quad(), start(), pairs(), SearchSettings(max_passes=1), progress=False)
    np.testing.assert_array_equal(res.theta, ref.theta)
    assert ev.batches[0] == ("vertical", "fore_aft", "lateral")      # pass 0: one call
    assert all(len(b) == 1 for b in ev.batches[1:4])                 # the grids, in sequence


def _chains():
    """Two vertical, one fore-aft and two lateral grids: the longest chain has two."""
    g = pairs()
    extra_v = PairGrid("vertical", Axis.from_range("Sth", 10000, 100000, 30000),
                       Axis.from_range("Dss", 0, 1250, 250))
    extra_l = PairGrid("lateral", Axis.from_range("Shx", 1000, 9000, 2000),
                       Axis.from_range("Dhx", 0, 100, 25))
    return [g[0], extra_v, g[1], g[2], extra_l]


def test_concurrent_schedule_equals_sequential_when_motions_are_separable():
    # Quad without coupling: a motion's criterion ignores the other motions' parameters,
    # the case in which Sec 3.1's argument makes the two schedules identical.
    seq = search(Quad(), start(), _chains(), SearchSettings(max_passes=2, rel_tol=None),
                 progress=False)
    ev = Batched()
    con = search(ev, start(), _chains(),
                 SearchSettings(max_passes=2, rel_tol=None, schedule="concurrent"),
                 progress=False)
    np.testing.assert_array_equal(con.theta, seq.theta)
    assert [p.total for p in con.passes] == pytest.approx([p.total for p in seq.passes])
    # rounds: (vertical, fore_aft, lateral) then (vertical, lateral), then the pass-end check
    assert ev.batches[1:4] == [("vertical", "fore_aft", "lateral"), ("vertical", "lateral"),
                               ("vertical", "fore_aft", "lateral")]
    assert sorted(s.step for s in con.steps if s.pass_index == 1) == [0, 1, 2, 3, 4]


def test_concurrent_schedule_differs_when_motions_are_coupled():
    settings = SearchSettings(max_passes=1, rel_tol=None)
    seq = search(Quad(coupling=2.0), start(), _chains(), settings, progress=False)
    con = search(Quad(coupling=2.0), start(), _chains(),
                 SearchSettings(max_passes=1, rel_tol=None, schedule="concurrent"),
                 progress=False)
    # every concurrent step saw the other chains at their start values ...
    for s in con.steps:
        others = [IDX[n] for n, m in MOTION_OF.items() if m != s.grid.motion]
        np.testing.assert_array_equal(s.theta_before[others], start()[others])
    # ... while sequential fore-aft saw the vertical choices, so the paths part
    fa_seq = next(s for s in seq.steps if s.grid.motion == "fore_aft")
    assert fa_seq.theta_before[IDX["Sp"]] != start()[IDX["Sp"]]
    # the merged result holds each chain's last choice
    for motion in MOTION_OF.values():
        chain = [t for t in con.steps if t.grid.motion == motion]
        idx = [i for t in chain for i in t.grid.indices]
        np.testing.assert_array_equal(con.theta[idx], chain[-1].theta_after[idx])
    assert not np.array_equal(con.theta, seq.theta)


def test_concurrent_schedule_rejects_a_parameter_in_two_motions():
    from mjx_shm.search.loop import check_concurrent
    g = pairs()
    clash = [g[0], PairGrid("lateral", g[0].stiffness, Axis.from_range("Dwx", 0, 40, 10),)]
    with pytest.raises(ValueError, match="Sp is searched in both vertical and lateral"):
        check_concurrent(clash)
    with pytest.raises(ValueError, match="Sp is searched"):
        search(Quad(), start(), clash, SearchSettings(schedule="concurrent"), progress=False)
    with pytest.raises(ValueError, match="schedule"):
        SearchSettings(schedule="parallel")
