"""The least-squares strategy (`search.least_squares`) on problems with known answers, against
SciPy's `least_squares` and an analytic Jacobian.

Tolerances: SOLUTION_ATOL in u between our Levenberg-Marquardt and SciPy's trust-region
fit of the same smooth problem (both converge to the same minimum, to their stopping rules);
JACOBIAN_RTOL between central differences (h = 1e-4) and the analytic Jacobian (O(h^2)).
"""

import dataclasses

import numpy as np
import pytest
from scipy.optimize import least_squares as scipy_least_squares

from mjx_shm.search import least_squares as ls
from mjx_shm.search import surrogate as surrogate_lib
from mjx_shm.search.space import LogSpace

SOLUTION_ATOL = 1e-4
JACOBIAN_RTOL = 1e-6

# Two "stiffnesses" and one "damping" (lower bound 0: log offset = its step).
TABLE = {"Sp": (1e4, 1e6, (1e4,)), "Sth": (1e3, 1e5, (1e3,)), "Ds": (0.0, 2000.0, (250.0,))}
T = np.linspace(0.0, 3.0, 40)


class Decay:
    """r(theta) = a e^{-t k} + c t - data, theta = (a, k, c) mapped from Sp, Sth, Ds: smooth,
    nonlinear in k, with a known exact answer `truth`. `flat` makes Ds (c) almost invisible."""

    def __init__(self, truth, flat=False, noise=0.0):
        self.space = LogSpace.of(tuple(TABLE), TABLE)
        self.truth = np.asarray(truth, float)
        self.flat = flat
        self.noise_level = noise
        self.data = self.model(self.truth[None])[0]
        self.rows = 0

    def model(self, theta):
        a, k, c = theta[:, 0] / 1e5, theta[:, 1] / 1e4, theta[:, 2] / 1000.0
        c = c * (1e-7 if self.flat else 1.0)
        return a[:, None] * np.exp(-k[:, None] * T) + c[:, None] * T

    def evaluate(self, u, fit):
        theta = self.space.to_theta(np.atleast_2d(u))
        r = self.model(theta) - self.data
        self.rows += len(r)
        return ls.Evaluation(r, np.sqrt(np.sum(r**2, axis=1)), np.zeros(len(r), bool))

    def noise(self, u):
        return np.full(len(np.atleast_2d(u)), self.noise_level)


TRUTH = np.array([2e5, 1.5e4, 750.0])
START = np.array([5e4, 4e3, 250.0])


def test_central_difference_equals_the_analytic_jacobian():
    p = Decay(TRUTH)
    u = p.space.to_u(START)
    centre, jac, bad = ls.central_difference(p.evaluate, u[None], 1e-4)
    th = p.space.to_theta(u)
    a, k = th[0] / 1e5, th[1] / 1e4
    # d/du_i = d/dtheta_i * (theta_i + offset_i)
    dth = np.exp(u)
    want = np.stack([np.exp(-k * T) / 1e5 * dth[0], -a * T * np.exp(-k * T) / 1e4 * dth[1],
                     T / 1000.0 * dth[2]], axis=1)
    np.testing.assert_allclose(jac[0], want, rtol=JACOBIAN_RTOL, atol=1e-12)
    assert not bad[0]
    np.testing.assert_allclose(centre.residuals[0], p.model(START[None])[0] - p.data)


def test_finds_the_exact_answer_as_scipy_does():
    p = Decay(TRUTH)
    settings = ls.LeastSquaresSettings(iterations=40, step=1e-4, noise_draws=0, ftol=0.0,
                                       patience=8)
    res = ls.fit(p, p.space.to_u(START), settings)
    ref = scipy_least_squares(lambda u: p.evaluate(u[None], [0]).residuals[0],
                              p.space.to_u(START), bounds=p.space.u_bounds(), xtol=1e-12,
                              ftol=1e-12, gtol=1e-12)
    np.testing.assert_allclose(res.best_u, ref.x, atol=SOLUTION_ATOL)
    np.testing.assert_allclose(p.space.to_theta(res.best_u), TRUTH, rtol=1e-4)
    assert res.criterion[res.best] < 1e-6


def test_bounds_hold_and_an_answer_outside_them_ends_on_the_bound():
    truth = np.array([2e6, 1.5e4, 750.0])            # a outside its range (1e4 .. 1e6)
    p = Decay(truth)
    res = ls.fit(p, p.space.to_u(START), ls.LeastSquaresSettings(noise_draws=0, iterations=30))
    lo, hi = p.space.u_bounds()
    assert np.all(res.u >= lo - 1e-12) and np.all(res.u <= hi + 1e-12)
    assert res.best_u[0] == pytest.approx(hi[0])


def test_a_flat_parameter_stays_at_its_start():
    """Ds barely changes the residuals: its move cannot beat a noise of 1e-3, so the gate puts
    it back at its start, and the determined ones are still found."""
    p = Decay(TRUTH, flat=True, noise=1e-3)
    start = np.array([5e4, 4e3, 1750.0])
    res = ls.fit(p, p.space.to_u(start), ls.LeastSquaresSettings(noise_draws=4, iterations=30))
    assert res.kept_at_start[res.best] == ("Ds",)
    theta = p.space.to_theta(res.best_u)
    assert theta[2] == pytest.approx(1750.0)
    np.testing.assert_allclose(theta[:2], TRUTH[:2], rtol=1e-3)


def test_without_noise_every_move_stands():
    p = Decay(TRUTH, flat=True, noise=0.0)
    start = np.array([5e4, 4e3, 1750.0])
    res = ls.fit(p, p.space.to_u(start), ls.LeastSquaresSettings(noise_draws=4, iterations=30))
    assert res.kept_at_start[res.best] == ()


def test_several_starts_run_side_by_side_and_the_best_wins():
    p = Decay(TRUTH)
    settings = ls.LeastSquaresSettings(starts=3, seed=1, noise_draws=0, iterations=30)
    res = ls.fit(p, p.space.to_u(START), settings)
    assert res.u.shape == (3, 3)
    assert res.best == int(np.argmin(res.criterion))
    np.testing.assert_allclose(p.space.to_theta(res.best_u), TRUTH, rtol=1e-3)
    # one start point per fit: the first is the given start
    np.testing.assert_array_equal(ls.starts_for(p.space, p.space.to_u(START), settings)[0],
                                  p.space.to_u(START))


def test_a_resumed_run_takes_the_same_path():
    p = Decay(TRUTH)
    settings = ls.LeastSquaresSettings(noise_draws=0, iterations=8, ftol=0.0)
    states = []
    full = ls.fit(p, p.space.to_u(START), settings, on_iteration=states.append)
    resumed = ls.fit(Decay(TRUTH), p.space.to_u(START), settings, state=states[3])
    np.testing.assert_array_equal(resumed.u, full.u)
    np.testing.assert_array_equal(resumed.criterion, full.criterion)


def test_settings_are_checked():
    with pytest.raises(ValueError, match="starts"):
        ls.LeastSquaresSettings(starts=0)
    with pytest.raises(ValueError, match="step"):
        ls.LeastSquaresSettings(step=0.0)


def test_documented_defaults_are_the_code_s():
    """docs/sweeps.md lists every `loop.least_squares` key with its default as `key` (value:
    each must be the dataclass's default, so the page cannot go stale."""
    import dataclasses
    import re
    from pathlib import Path

    text = (Path(__file__).parents[1] / "docs" / "sweeps.md").read_text()
    block = text.split("`least_squares:` keys", 1)[1].split("**Concurrent schedule.**", 1)[0]
    documented = dict(re.findall(r"`(\w+)`\s+\(([-0-9.e]+|[a-z]+)", block))
    defaults = {f.name: f.default for f in dataclasses.fields(ls.LeastSquaresSettings)}
    assert set(documented) == set(defaults)
    for name, value in documented.items():
        if isinstance(defaults[name], str):
            assert value == defaults[name], name
        else:
            assert float(value) == pytest.approx(defaults[name]), name


# --- The pre-fit on a surrogate. ---------------------------------------------------------------
# A damped oscillation fitted by its frequency: the sum of squares has a local minimum near
# every frequency whose oscillation partly lines up with the data's, so Levenberg-Marquardt
# from a start far below the truth stops in one of them (the multimodal surface of a
# transmissibility peak fitted on the wrong side).
OSC_TABLE = {"Sp": (1.0, 40.0, (1.0,)), "Ds": (0.0, 2.0, (0.1,))}
OSC_T = np.linspace(0.0, 6.0, 200)


class Oscillation:
    """r = e^{-c t} sin(w t) - data, theta = (w, c) from (Sp, Ds); `bias` scales the model's
    amplitude (a surrogate that is close to the problem but not it)."""

    def __init__(self, truth, bias=1.0):
        self.space = LogSpace.of(tuple(OSC_TABLE), OSC_TABLE)
        self.bias = bias
        self.data = Oscillation.model(np.asarray(truth, float)[None])[0]
        self.rows = 0

    @staticmethod
    def model(theta):
        w, c = theta[:, :1], theta[:, 1:2]
        return np.exp(-c * OSC_T) * np.sin(w * OSC_T)

    def evaluate(self, u, fit):
        r = self.bias * self.model(self.space.to_theta(np.atleast_2d(u))) - self.data
        self.rows += len(r)
        return ls.Evaluation(r, np.sqrt(np.sum(r**2, axis=1)), np.zeros(len(r), bool))

    def noise(self, u):
        return np.zeros(len(np.atleast_2d(u)))


OSC_TRUTH = np.array([17.0, 0.3])
OSC_START = np.array([3.0, 0.3])
PREFIT = ls.LeastSquaresSettings(noise_draws=0, iterations=20, prefit_starts=16,
                                 prefit_iterations=15, surrogate_steps=0)


def test_from_one_start_the_oscillation_stops_in_a_local_minimum():
    """The premise of the pre-fit: without it, this start does not reach the truth."""
    p = Oscillation(OSC_TRUTH)
    res = ls.fit(p, p.space.to_u(OSC_START), PREFIT)
    assert abs(p.space.to_theta(res.best_u)[0] - OSC_TRUTH[0]) > 1.0
    assert res.started_from == ("start",) and res.prefit_rows == 0


def test_the_prefit_finds_the_basin_and_the_problem_decides_the_answer():
    """A surrogate with a 10 % amplitude error: its starts find the truth's basin, and the
    iterations on the problem itself then reach the problem's exact answer (not the
    surrogate's), from the pre-fit's best point."""
    p, surrogate = Oscillation(OSC_TRUTH), Oscillation(OSC_TRUTH, bias=0.9)
    res = ls.fit(p, p.space.to_u(OSC_START), PREFIT, surrogate=surrogate)
    np.testing.assert_allclose(p.space.to_theta(res.best_u), OSC_TRUTH, rtol=1e-4)
    assert res.started_from == ("pre-fit",)
    assert surrogate.rows == res.prefit_rows > 0
    # the surrogate's own optimum is not the truth: its criterion there is far from 0
    assert res.prefit_criterion[0] > 0.1


def test_the_start_wins_where_it_is_better_on_the_problem():
    """A surrogate whose optimum is elsewhere (a wrong truth) and a start at the problem's
    answer: the problem's criterion picks the given start over every pre-fit answer, and the
    fit is then the one without a pre-fit."""
    p = Oscillation(OSC_TRUTH)
    misleading = Oscillation(np.array([35.0, 0.3]))
    u_pre, _, _ = ls.prefit(misleading, p.space.to_u(OSC_TRUTH)[None], PREFIT)
    assert p.evaluate(u_pre[0], np.zeros(4, int)).criterion.min() > 0.1
    res = ls.fit(p, p.space.to_u(OSC_TRUTH), PREFIT, surrogate=misleading)
    plain = ls.fit(p, p.space.to_u(OSC_TRUTH), PREFIT)
    assert res.started_from == ("start",)
    np.testing.assert_array_equal(res.best_u, plain.best_u)


def test_the_prefit_keeps_the_gate_at_the_given_start_and_resumes_without_it():
    p, surrogate = Oscillation(OSC_TRUTH), Oscillation(OSC_TRUTH, bias=0.9)
    settings = ls.LeastSquaresSettings(noise_draws=0, iterations=8, ftol=0.0, starts=2,
                                       prefit_starts=8, prefit_iterations=9, surrogate_steps=0)
    states = []
    full = ls.fit(p, p.space.to_u(OSC_START), settings, on_iteration=states.append,
                  surrogate=surrogate)
    assert full.u.shape == (2, 2)                     # the `starts` best of the candidates
    rows = surrogate.rows
    resumed = ls.fit(p, p.space.to_u(OSC_START), settings, state=states[3],
                     surrogate=surrogate)
    assert surrogate.rows == rows                     # a resumed fit runs no pre-fit
    np.testing.assert_array_equal(resumed.u, full.u)
    assert resumed.started_from == ("resumed", "resumed")
    # with steps along the surrogate the path is as deterministic
    steps = dataclasses.replace(settings, surrogate_steps=4)
    states = []
    full = ls.fit(p, p.space.to_u(OSC_START), steps, on_iteration=states.append,
                  surrogate=surrogate)
    resumed = ls.fit(p, p.space.to_u(OSC_START), steps, state=states[3], surrogate=surrogate)
    np.testing.assert_array_equal(resumed.u, full.u)


def test_prefit_answers_are_sorted_and_one_row_set_per_fit():
    """Two fits with their own references (a recovery study's N fits): each gets its own
    pre-fit, its answers best first."""

    class Two(Oscillation):
        def __init__(self):
            super().__init__(OSC_TRUTH)
            self.datas = [self.data, Oscillation.model(np.array([[9.0, 0.5]]))[0]]

        def evaluate(self, u, fit):
            theta = self.space.to_theta(np.atleast_2d(u))
            r = self.model(theta) - np.stack([self.datas[f] for f in np.asarray(fit)])
            return ls.Evaluation(r, np.sqrt(np.sum(r**2, axis=1)), np.zeros(len(r), bool))

    two = Two()
    u0 = np.stack([two.space.to_u(OSC_START)] * 2)
    u, crit, rows = ls.prefit(two, u0, PREFIT)
    assert u.shape == (2, 4, 2) and rows > 0
    assert np.all(np.diff(crit, axis=1) >= 0)
    np.testing.assert_allclose(two.space.to_theta(u[0, 0]), OSC_TRUTH, rtol=1e-3)
    np.testing.assert_allclose(two.space.to_theta(u[1, 0]), [9.0, 0.5], rtol=1e-3)


def test_prefit_moves_only_what_the_surrogate_can_tell_then_the_rest():
    """`free`: only the frequency is drawn and moved (the damping keeps the start's value);
    `rest` then fits the damping with the frequency held."""
    p = Oscillation(OSC_TRUTH)
    u0 = p.space.to_u(np.array([3.0, 0.8]))[None]          # the damping off the truth too
    free = np.array([True, False])
    u, _, _ = ls.prefit(p, u0, PREFIT, free=free)
    assert np.all(u[0, :, 1] == u0[0, 1])
    assert np.abs(p.space.to_theta(u[0, 0])[0] - OSC_TRUTH[0]) < 0.5
    u_rest, _, _ = ls.prefit(p, u0, PREFIT, free=free, rest=p, rank=p)
    k0 = u.shape[1]                      # the starts' answers, then the rest starts' (4 + 4)
    assert u_rest.shape == (1, k0 + surrogate_lib.rest_answers(PREFIT, free, p), 2)
    np.testing.assert_array_equal(u_rest[:, :k0, 0], u[:, :, 0])
    assert np.all(u_rest[:, k0:, 0] == u_rest[:, :1, 0])   # the best answer's, held
    np.testing.assert_allclose(p.space.to_theta(u_rest[0, 0]), OSC_TRUTH, rtol=1e-3)


def test_the_other_parameters_starts_find_the_basin_the_local_fit_misses():
    """The frequency is the parameter the pre-fit's surrogate does not tell (as lateral's
    are): fitted locally from the start's 3 rad/s it stops in a local minimum; started from
    random points on `rest` as well, the fit of that answer runs beside the local one and
    wins. Without those starts (0) the answer stays in the local minimum (the control)."""
    p = Oscillation(OSC_TRUTH)
    u0 = p.space.to_u(np.array([3.0, 0.8]))
    free = np.array([False, True])                        # the damping alone is "told"
    off = dataclasses.replace(PREFIT, prefit_rest_starts=0)
    control = ls.fit(p, u0, off, surrogate=p, surrogate_free=free, surrogate_rest=p)
    assert len(control.u) == 1
    assert abs(p.space.to_theta(control.best_u)[0] - OSC_TRUTH[0]) > 1.0
    result = ls.fit(p, u0, PREFIT, surrogate=p, surrogate_free=free, surrogate_rest=p)
    assert len(result.u) == 3       # the local answer's fit and the starts' by each ranking
    assert "pre-fit, other parameters' starts" in result.started_from
    assert "pre-fit, other parameters' starts ranked on the records" in result.started_from
    np.testing.assert_allclose(p.space.to_theta(result.best_u), OSC_TRUTH, rtol=1e-4)
    assert result.criterion[result.best] < control.criterion[control.best]


class TwoBasins:
    """Sp is what the pre-fit's surrogate tells (its minimum at z = 0.2); Ds, the other
    parameter, has two basins, at z = -0.5 and +0.5 (z: the position in the box, -1 to 1),
    the deeper at `deep` (0 there, EPS^2 at the other): the problem's at -0.5 and a surrogate's
    (deep=+0.5) at the other, as the linearised lateral gains can rank lateral basins."""

    EPS = 0.1

    def __init__(self, deep: float):
        self.space = LogSpace.of(tuple(OSC_TABLE), OSC_TABLE)
        self.deep, self.rows = deep, 0
        lo, hi = self.space.u_bounds()
        self.mid, self.half = (hi + lo) / 2, (hi - lo) / 2

    def evaluate(self, u, fit):
        z = (np.atleast_2d(u) - self.mid) / self.half
        r = np.stack([z[:, 0] - 0.2, z[:, 1] ** 2 - 0.25, self.EPS * (z[:, 1] - self.deep)], 1)
        self.rows += len(r)
        return ls.Evaluation(r, np.sum(r**2, axis=1), np.zeros(len(r), bool))

    def noise(self, u):
        return np.zeros(len(np.atleast_2d(u)))


def test_the_other_parameters_starts_are_ranked_on_the_records_and_the_surrogate():
    """`prefit_rest_rank`: after their first iterations on the surrogate, the other
    parameters' starts kept are the best on the surrogate ("surrogate": the control, every
    answer then in the surrogate's deeper basin), on the problem itself ("records", one batch
    of the starts: the problem's basin first), or both, each ranking's answers a group of
    its own (the default); a ranking on the records without the problem is refused."""
    problem, surrogate = TwoBasins(deep=-0.5), TwoBasins(deep=0.5)
    u0 = problem.space.to_u(np.array([3.0, 1.0]))[None]      # Ds at the box's middle
    free = np.array([True, False])
    k0, per = -(-PREFIT.prefit_starts // 4), -(-PREFIT.prefit_rest_starts // 4)

    def rest_z(how, rank=problem):
        settings = dataclasses.replace(PREFIT, prefit_rest_rank=how)
        u, _, _ = ls.prefit(surrogate, u0, settings, free=free, rest=surrogate, rank=rank)
        assert u.shape[1] == k0 + surrogate_lib.rest_answers(settings, free, surrogate)
        return (u[0, k0:, 1] - problem.mid[1]) / problem.half[1]

    before = problem.rows
    by_surrogate = rest_z("surrogate")
    assert problem.rows == before                 # the surrogate's ranking never asks it
    np.testing.assert_allclose(by_surrogate, 0.5, atol=0.02)   # (the EPS term moves it)
    assert len(by_surrogate) == per
    by_records = rest_z("records")
    assert problem.rows == before + PREFIT.prefit_rest_starts       # one batch of the starts
    np.testing.assert_allclose(by_records[0], -0.5, atol=0.02)
    both = rest_z("both")
    assert PREFIT.prefit_rest_rank == "both" and len(both) == 2 * per
    np.testing.assert_array_equal(both[:per], by_surrogate)
    np.testing.assert_array_equal(both[per:], by_records)
    with pytest.raises(ValueError, match="needs the problem"):
        rest_z("both", rank=None)
    with pytest.raises(ValueError, match="prefit_rest_rank"):
        dataclasses.replace(PREFIT, prefit_rest_rank="linear")


def test_both_rankings_give_each_fit_its_own_path():
    """`prefit_rest_rank: both` runs the fits of the two rankings beside the local one; each
    ends exactly where it ends in a fit with that ranking alone, so the answer's criterion
    is never above either's (the reason both are kept, docs/search.md)."""
    problem, surrogate = TwoBasins(deep=-0.5), TwoBasins(deep=0.5)
    u0 = problem.space.to_u(np.array([3.0, 1.0]))
    free = np.array([True, False])

    def run(how):
        return ls.fit(problem, u0, dataclasses.replace(PREFIT, prefit_rest_rank=how),
                      surrogate=surrogate, surrogate_free=free, surrogate_rest=surrogate)

    def by_label(result):            # the fits in the order of the problem's criterion
        return {label: (result.u[i], result.criterion[i])
                for i, label in enumerate(result.started_from)}

    alone = {how: run(how) for how in ("surrogate", "records")}
    both = run("both")
    fits = by_label(both)
    assert len(fits) == 3 and sorted(fits) == sorted(
        set(alone["surrogate"].started_from) | set(alone["records"].started_from))
    for how in alone:
        for label, (u, c) in by_label(alone[how]).items():
            np.testing.assert_array_equal(fits[label][0], u)
            assert fits[label][1] == c
    assert both.criterion[both.best] == min(alone[h].criterion.min() for h in alone)
    # the records' ranking finds the problem's basin here, the surrogate's does not
    assert alone["records"].criterion.min() < 1e-12 < alone["surrogate"].criterion.min()


def test_rankings_that_agree_still_start_their_fits_from_other_points():
    """Where the two rankings keep the same starts (surrogate and problem alike), the records'
    ranking's best is the point the surrogate's fit already starts from; its fit then starts
    from that ranking's next best, so no two fits run the same path."""
    problem = TwoBasins(deep=-0.5)
    u0 = problem.space.to_u(np.array([3.0, 1.0]))
    result = ls.fit(problem, u0, PREFIT, surrogate=problem,
                    surrogate_free=np.array([True, False]), surrogate_rest=problem)
    starts = result.history[0].u
    assert len(starts) == 3
    assert len({tuple(row) for row in starts}) == 3, starts


# --- Steps along the corrected surrogate. ------------------------------------------------------
# Four decay rates fitted from a sum of exponentials: the classic sloppy model, whose sum of
# squares is a long curved valley that Levenberg-Marquardt descends a short step at a time.
# The surrogate is the same model with 5 % amplitude and 3 % rate errors (the linearised
# model's kind of error where it is valid); the answer must be the problem's, not the
# surrogate's.
SLOPPY_TABLE = {n: (0.05, 50.0, (0.05,)) for n in ("Sp", "Sth", "Sto", "Swt")}
SLOPPY_T = np.linspace(0.0, 10.0, 120)
SLOPPY_TRUTH = np.array([0.5, 0.8, 1.3, 2.0])
SLOPPY_START = np.array([0.1, 0.2, 5.0, 20.0])
SLOPPY_RTOL = 1e-6            # rates at the answer against the truth (an exact zero)
SLOPPY = ls.LeastSquaresSettings(iterations=40, step=1e-4, ftol=0.0, patience=6,
                                 noise_draws=0, prefit_starts=0, surrogate_steps=0)


class Exponentials:
    """r(u) = sum_k amp e^{-rate theta_k t} - data (data: the truth's with amp = rate = 1)."""

    def __init__(self, amp=1.0, rate=1.0):
        self.space = LogSpace.of(tuple(SLOPPY_TABLE), SLOPPY_TABLE)
        self.amp, self.rate = amp, rate
        self.data = np.exp(-SLOPPY_TRUTH[:, None] * SLOPPY_T).sum(0)
        self.rows = 0

    def evaluate(self, u, fit):
        th = self.space.to_theta(np.atleast_2d(u))
        r = (self.amp * np.exp(-(self.rate * th)[:, :, None] * SLOPPY_T)).sum(1) - self.data
        self.rows += len(r)
        return ls.Evaluation(r, np.sum(r**2, axis=1), np.zeros(len(r), bool))

    def noise(self, u):
        return np.zeros(len(np.atleast_2d(u)))


def _first_below(history, level=1e-12):
    return next(i for i, h in enumerate(history) if h.best_criterion[0] < level)


def test_steps_along_the_surrogate_descend_the_valley_faster_to_the_problem_s_answer():
    p, sur = Exponentials(), Exponentials(amp=1.05, rate=1.03)
    u0 = p.space.to_u(SLOPPY_START)[None]
    last0, hist0, _ = ls.iterate(p, u0, SLOPPY, np.zeros(1), 40)
    steps = dataclasses.replace(SLOPPY, surrogate_steps=8)
    last8, hist8, _ = ls.iterate(p, u0, steps, np.zeros(1), 40,
                                 along=surrogate_lib.CorrectedSteps(sur, steps))
    # the surrogate's own optimum is elsewhere (its rates are 3 % off): the answer is the
    # problem's, to round-off
    for last in (last0, last8):
        np.testing.assert_allclose(np.sort(p.space.to_theta(last.best_u[0])), SLOPPY_TRUTH,
                                   rtol=SLOPPY_RTOL)
    assert _first_below(hist8) * 2 <= _first_below(hist0)          # 4 against 13 iterations


def test_without_steps_the_surrogate_changes_nothing():
    p, sur = Exponentials(), Exponentials(amp=1.05, rate=1.03)
    u0 = p.space.to_u(SLOPPY_START)[None]
    a, ha, rows_a = ls.iterate(p, u0, SLOPPY, np.zeros(1), 10)
    b, hb, rows_b = ls.iterate(p, u0, SLOPPY, np.zeros(1), 10,
                              along=surrogate_lib.CorrectedSteps(sur, SLOPPY))
    assert rows_a == rows_b
    for x, y in zip(ha, hb):
        np.testing.assert_array_equal(x.u, y.u)


def _anchor(p, sur, u, step=1e-5):
    centre, jac, _ = ls.central_difference(p.evaluate, u, step)
    centre_s, jac_s, _ = ls.central_difference(sur.evaluate, u, step)
    return centre, jac, (centre.residuals[0], jac[0], centre_s.residuals[0], jac_s[0])


def test_the_corrected_surrogate_equals_the_problem_to_first_order_at_its_anchor():
    p, sur = Exponentials(), Exponentials(amp=1.2, rate=0.9)
    u = p.space.to_u(SLOPPY_START)[None]
    centre, jac, anchor = _anchor(p, sur, u)
    corrected = surrogate_lib.Corrected(sur, [0], u, [anchor])
    c_centre, c_jac, _ = ls.central_difference(corrected.evaluate, u, 1e-5)
    np.testing.assert_allclose(c_centre.residuals, centre.residuals, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(c_jac, jac, rtol=1e-6, atol=1e-9)
    # away from the anchor it is the surrogate shifted, not the problem's linear model
    away = u + 0.3
    r_far = corrected.evaluate(away, [0]).residuals[0]
    want = (sur.evaluate(away, [0]).residuals[0] + anchor[0] - anchor[2]
            + (anchor[1] - anchor[3]) @ (away - u)[0])
    np.testing.assert_allclose(r_far, want, rtol=1e-12, atol=1e-14)
    with pytest.raises(ValueError, match="layout"):
        surrogate_lib.Corrected(sur, [0], u, [(np.zeros(7), np.zeros((7, 4)), np.zeros(5),
                                     np.zeros((5, 4)))])


def test_residuals_the_surrogate_does_not_model_take_the_problem_s_linear_model():
    """`curved` False rows (a motion where the linearised model is not the model), and rows
    where the surrogate fails, are r(u_a) + J(u_a) (u - u_a) along the path."""
    p, sur = Exponentials(), Exponentials(amp=1.2, rate=0.9)
    u = p.space.to_u(SLOPPY_START)[None]
    _, _, anchor = _anchor(p, sur, u)
    curved = np.arange(len(SLOPPY_T)) < 60
    corrected = surrogate_lib.Corrected(sur, [0], u, [anchor], curved)
    away = u + 0.3
    r = corrected.evaluate(away, [0]).residuals[0]
    linear = anchor[0] + anchor[1] @ (away - u)[0]
    np.testing.assert_allclose(r[~curved], linear[~curved], rtol=1e-12, atol=1e-14)
    assert not np.allclose(r[curved], linear[curved])


class _Failing(Exponentials):
    """The surrogate of a linearised model with a growing mode below a rate's lower bound
    (a damping pushed negative): nan there, as `LinearEvaluator` scores such sets."""

    def evaluate(self, u, fit):
        ev = super().evaluate(u, fit)
        out = np.atleast_2d(u)[:, 0] < self.space.u_bounds()[0][0]
        return ls.Evaluation(np.where(out[:, None], np.nan, ev.residuals),
                             np.where(out, np.inf, ev.criterion), out)


def test_a_parameter_on_its_bound_keeps_the_steps_along_the_surrogate():
    """Central differences of a parameter on its bound ask for a point outside; the
    surrogate is evaluated in the box, so its path still runs and reaches the truth."""
    truth_at_bound = SLOPPY_TRUTH.copy()
    truth_at_bound[0] = SLOPPY_TABLE["Sp"][0]
    p = Exponentials()
    p.data = np.exp(-truth_at_bound[:, None] * SLOPPY_T).sum(0)
    sur = _Failing(amp=1.05, rate=1.03)
    sur.data = p.data
    start = SLOPPY_START.copy()
    start[0] = truth_at_bound[0]
    steps = dataclasses.replace(SLOPPY, surrogate_steps=8)
    last, hist, _ = ls.iterate(p, p.space.to_u(start)[None], steps, np.zeros(1), 40,
                               along=surrogate_lib.CorrectedSteps(sur, steps))
    np.testing.assert_allclose(p.space.to_theta(last.best_u[0]), truth_at_bound,
                               rtol=SLOPPY_RTOL)
    path = surrogate_lib.surrogate_path(sur, p.space.to_u(start)[None], np.zeros(1, int),
                             [_anchor(p, sur, p.space.to_u(start)[None])[2]], np.array([1e-2]),
                             np.ones((1, 4), bool), steps)
    assert np.abs(path[0, -1] - p.space.to_u(start)).max() > 0.1       # it moved


def test_a_fit_at_round_off_stops_there():
    """With ftol 0 a fit of an exact answer would chase round-off to its iteration limit; a
    gain below `ROUND_OFF` ends it as converged."""
    p = Decay(TRUTH)
    settings = ls.LeastSquaresSettings(iterations=40, step=1e-4, noise_draws=0, ftol=0.0,
                                       patience=40, prefit_starts=0, surrogate_steps=0)
    last, history, _ = ls.iterate(p, p.space.to_u(START)[None], settings, np.zeros(1), 40)
    assert last.stop == ("converged",)
    assert last.iteration < 40
    assert last.best_criterion[0] < 1e-9
    gains = [a.criterion[0] - b.criterion[0] for a, b in zip(history, history[1:])]
    assert 0 <= gains[-1] < ls.ROUND_OFF and all(g >= ls.ROUND_OFF for g in gains[:-1] if g > 0)
