"""The evaluator's start-up: one Simulation for the synthetic reference and the search, and
the background warm-up of the gains and criterion programs, and the start point simulated
with the reference (`Simulation.prefetch`) (bench/FINDINGS.md, "A sweep's start from empty
caches").

Real MuJoCo C backend (one worker) at tiny settings; an unusual duration (1.3 s) gives the
gains and criterion programs shapes no other test compiles, so their jit cache sizes count
exactly the compilations of this file.
"""

import numpy as np
import yaml

from mjx_shm.criterion import criteria, reference as reference_lib
from mjx_shm.model import names, params
from mjx_shm.response import spectra
from mjx_shm.search import evaluate
from mjx_shm.simulate import simulation
from mjx_shm.sweep import runner
from mjx_shm.sweep.config import load_config

SETTINGS = evaluate.SimSettings(duration=1.3, settle_time=0.2, sample_rate=50.0,
                                backend="mujoco")
THETA = params.get_set("thesis_grid").to_array()


def _compiled():
    return (spectra.gains_for_responses._cache_size(), criteria._original._cache_size())


def test_warm_up_compiles_what_the_evaluation_then_uses(tmp_path):
    sim = evaluate.Simulation(SETTINGS, workers=1)
    try:
        before = _compiled()
        warmed = evaluate.warm_up(sim, "original", [1, 21, 70, 5000], largest=1024).result()
        assert warmed == [64, 128]                       # 5000 rows: bucket above `largest`
        after_warm = _compiled()
        # one gains program per bucket (the platform's shape is the same for all motions),
        # one criterion program per bucket and motion (the motion is static)
        assert after_warm[0] - before[0] == 2
        assert after_warm[1] - before[1] == 2 * len(names.MOTIONS)
        df, _ = evaluate.synthesize_table(THETA, SETTINGS, 0, 0.05, "thesis_grid", sim)
        path = tmp_path / "ref.parquet"
        reference_lib.write_reference(df, path, synthetic=True, meta={})
        ev = evaluate.SimEvaluator(SETTINGS, reference_lib.load_reference(path),
                                   criterion="original", simulation=sim)
        thetas = THETA * np.linspace(0.9, 1.1, 65)[:, None]          # bucket 128
        res = ev.evaluate_many([("vertical", THETA[None]), ("lateral", thetas)])
        assert res[1].criterion.shape == (65,) and np.all(np.isfinite(res[1].criterion))
        # the reference's gains, the 1-row and the 65-row evaluation compiled nothing new
        assert _compiled() == after_warm
    finally:
        sim.close()


def test_a_failing_warm_up_only_logs(caplog, monkeypatch):
    sim = evaluate.Simulation(SETTINGS, workers=1)

    def broken(*a, **k):
        raise RuntimeError("no compiler")

    monkeypatch.setattr(evaluate, "responses_to_gains", broken)
    assert evaluate.warm_up(sim, "new", [1]).result() == []
    assert "warm-up of the gains programs failed" in caplog.text


def test_reference_and_search_share_one_simulation(tmp_path, monkeypatch):
    made = []

    class Counting(evaluate.Simulation):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            made.append(self)

    monkeypatch.setattr(evaluate, "Simulation", Counting)
    sweep = {
        "name": "shared",
        "reference": {"synthetic": {"params": "thesis_grid", "seed": 0, "noise": 0.05}},
        "start": {"set": "thesis_grid"},
        "simulation": {"timestep": 0.001, "duration": 1.3, "sample_rate": 50.0,
                       "settle_time": 0.2, "signal_seed": 0, "backend": "mujoco"},
        "criterion": "new",
        "pairs": [{"motion": "vertical", "params": ["Sp", "Ds"],
                   "grid": {"Sp": {"lower": 65000, "upper": 95000, "resolution": 15000},
                            "Ds": {"lower": 0, "upper": 1500, "resolution": 750}}}],
        "output": str(tmp_path / "out"),
    }
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(sweep))
    ev = runner.build_default_evaluator(load_config(path))
    try:
        assert made == [ev.sim]                  # the reference ran on the search's simulation
        assert ev.reference.synthetic
        assert (tmp_path / "out" / "reference_synthetic.parquet").is_file()
        # its worker pool is still open for the search
        assert np.isfinite(ev.evaluate("vertical", THETA[None]).criterion[0])
        # the start point was simulated with the reference: kept, and equal to a fresh run
        start = load_config(path).start_theta()
        kept = ev.sim.run("lateral", start[None])
        fresh = ev.sim._simulate([simulation.Request("lateral", start[None])])[0]
        np.testing.assert_array_equal(kept.segments, fresh.segments)
        assert len(ev.sim._kept) == len(names.MOTIONS)
    finally:
        ev.sim.close()


def _fake_simulate(calls):
    """Stands in for the backends: a row's responses are its theta's sum (and its motion)."""
    def simulate(requests):
        calls.append([(m, t.shape[0]) for m, t, _ in requests])
        out = []
        for m, t, _ in requests:
            val = t.sum(axis=1) + names.MOTIONS.index(m)
            out.append(evaluate.rollout.Responses(
                time=np.arange(3.0), platform=np.zeros(3),
                segments=np.broadcast_to(val[:, None, None, None], (len(t), 3, 3, 6)).copy(),
                diverged=val > 1e9, settle_time=val))
        return out
    return simulate


def test_prefetched_rows_join_the_next_batch_and_are_then_served_from_memory():
    sim = evaluate.Simulation(SETTINGS, workers=1)
    calls = []
    sim._simulate = _fake_simulate(calls)
    a, b, c = THETA, THETA * 1.1, THETA * 0.9
    val = lambda m, x: x.sum() + names.MOTIONS.index(m)                # noqa: E731
    sim.prefetch([("vertical", a[None]), ("lateral", a[None])])
    [rb] = sim.run_many([("fore_aft", b[None])])
    assert calls == [[("fore_aft", 1), ("vertical", 1), ("lateral", 1)]]   # one batch
    assert rb.settle_time[0] == val("fore_aft", b)
    ra, rl = sim.run_many([("vertical", a[None]), ("lateral", a[None])])
    assert len(calls) == 1                                # both from memory
    assert (ra.settle_time[0], rl.settle_time[0]) == (val("vertical", a), val("lateral", a))
    [mixed] = sim.run_many([("vertical", np.stack([c, a, b]))])
    assert calls[-1] == [("vertical", 2)]                 # only the rows not kept
    np.testing.assert_array_equal(mixed.settle_time, [val("vertical", x) for x in (c, a, b)])
    np.testing.assert_array_equal(mixed.segments[:, 0, 0, 0], mixed.settle_time)
    # a pending row that the batch itself asks for is simulated once, and kept
    sim.prefetch([("fore_aft", c[None])])
    sim.run_many([("fore_aft", c[None])])
    assert calls[-1] == [("fore_aft", 1)]
    sim.run_many([("fore_aft", c[None])])
    assert len(calls) == 3                                # and kept


def test_small_requests_are_remembered_as_copies_and_big_ones_are_not(monkeypatch):
    """A pass-end check (one row per motion) asked again by the gains table comes from
    memory; requests above SMALL_REQUEST rows are simulated again; the memory holds the last
    RECENT_ROWS rows, each a copy that does not keep its batch's array alive."""
    sim = evaluate.Simulation(SETTINGS, workers=1)
    calls = []
    sim._simulate = _fake_simulate(calls)
    end = [(m, THETA[None]) for m in names.MOTIONS]
    first = sim.run_many(end)
    again = sim.run_many(end)
    assert len(calls) == 1                                    # the repeat is from memory
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.segments, b.segments)
        assert not np.shares_memory(b.segments, a.segments)
    big = np.stack([THETA * (1.5 + 0.01 * i) for i in range(simulation.SMALL_REQUEST + 1)])
    sim.run_many([("vertical", big)])
    sim.run_many([("vertical", big)])
    assert calls[-2:] == [[("vertical", len(big))]] * 2       # not remembered
    monkeypatch.setattr(simulation, "RECENT_ROWS", 2)
    sim.run_many([("vertical", (THETA * 2)[None])])           # evicts the oldest rows
    sim.run_many(end[-1:])                                    # the newest of `end`: evicted
    assert calls[-1] == [(end[-1][0], 1)]


def test_importing_the_simulation_prints_no_warp_notice():
    """mujoco-mjx prints two lines about its optional Warp backend when warp-lang is missing
    (as on CI); `simulate.engines.mjx_quiet` drops exactly those and lets any other line through."""
    import subprocess
    import sys

    from mjx_shm.simulate.engines import mjx_quiet

    proc = subprocess.run([sys.executable, "-c", "import mjx_shm.search.evaluate, "
                           "mjx_shm.simulate.engines.mujoco_c, mjx_shm.search.refine"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "warp" not in proc.stdout.lower()
    assert mjx_quiet._WARP_NOTICE.match("Failed to import mujoco_warp: No module named 'warp'")
    assert not mjx_quiet._WARP_NOTICE.match("Failed to import warp: CUDA driver too old")


def test_rows_kept_in_memory_own_their_data():
    """A prefetched row simulated inside a bigger request is kept as a copy, not a view that
    would keep the whole batch's array alive for the rest of the sweep."""
    sim = evaluate.Simulation(SETTINGS, workers=1)
    calls = []
    sim._simulate = _fake_simulate(calls)
    grid = np.stack([THETA * (1 + 0.01 * i) for i in range(8)])
    sim.prefetch([("vertical", grid[:1])])
    sim.run_many([("vertical", grid)])
    assert calls == [[("vertical", 8)]]                       # the pending row was asked
    [kept] = sim._kept.values()
    assert kept.segments.shape[0] == 1 and kept.segments.base is None
