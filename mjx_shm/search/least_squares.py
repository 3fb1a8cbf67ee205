"""The least-squares strategy: every free parameter at once, by batched Levenberg-Marquardt in
the log coordinates u of `space.LogSpace`, inside the grids' ranges (docs/search.md).

Why: the thesis's pair-wise search (`loop.search`) moves two parameters at a time, and stops
where no single pair improves its motion's criterion, a pair-wise minimum: on noise-free
references made by the model at hidden grid nodes, it ends with most parameters off their
nodes (bench/RECOVERY.md). The parameters of one motion are coupled across pairs (the trunk's
and the pelvis's stiffnesses both set the vertical resonance), so the minimum is found only by
moving them together.

The problem is one batched function, as in optimistix (`Problem`): rows u (M, P), each
belonging to one of N fits, -> the criterion's weighted residuals (`criterion.residuals`),
the sweep's own criterion and a divergence flag, every row of every fit in one simulation
batch. The strategy never simulates, never writes files, and says why each fit stopped.

One iteration, for every active fit at once:
  1. residuals r and their Jacobian J at u, by central differences (2P + 1 rows per fit);
  2. Levenberg-Marquardt steps du = -(J^T J + lam diag(J^T J))^-1 J^T r for the damping lam
     times each of `LAMBDA_TRIALS`, each coordinate capped at `max_step`, a parameter on a
     bound that its step pushes outward held there, clipped to the bounds;
  3. the candidate of lowest sum of squares is taken where that drops (lam: its trial's / 3),
     else all are refused (lam x 64), and the Jacobian is kept for the next try.
A fit stops ("converged") when a taken step lowered its criterion by less than `ftol` of it
(or, while polishing, by less than its noise, below), "stalled" after `patience` refused steps in a row, "diverged" when its Jacobian's
simulations diverged, or at `iterations` ("iterations"). Its answer is the point of lowest
criterion it visited.

Moves must beat noise. `Problem.noise` gives, per fit, the criterion's estimation noise at
its point (the standard deviation of the criterion over other excitation draws). After the
iterations (`gate`), each parameter that moved is put back at its start value, all of them in
one batch: a parameter whose return raises the criterion by no more than `noise_factor` x
noise is not determined by the data, and stays at its start; the rest are polished with
`polish` more iterations. With noise 0 (a problem without draws) nothing is put back.

Multi-start: the given start and `starts - 1` points drawn uniformly in u (seeded), side by
side in the same batches; the fit with the lowest criterion wins.

Pre-fit on a surrogate (`fit`'s `surrogate`: in a sweep, the linearised model,
`search.linear`). Levenberg-Marquardt from one start ends in the basin it starts in, and the
criterion of these gains has several: on references of the linearised model at hidden grid
nodes of sweeps/thesis.yaml (all 32 parameters, noise-free), 3 of 8 fits from
thesis_initial stalled at 2-25 % of the criterion's gap and 100 iterations ended where 30
did, while of 8 starts per fit one or more reached the truth (docs/search.md). So before the
iterations on the problem, `prefit` runs `prefit_starts` starts on the surrogate (a row of it
costs a few per cent of a simulated row or less): the given start and random points
(seeded) of the parameters the surrogate can tell (`free`), a third of `prefit_iterations`
for all, the rest for the best quarter of each fit's starts; then, where given, the other
parameters on a second surrogate (`rest`) with the first held. Each fit then starts from the
better, on the problem itself, of its start and its pre-fit's answers (with `starts` > 1,
its `starts` best of those). The gate below still puts parameters back at the given start.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Callable, NamedTuple, Protocol

import numpy as np

from mjx_shm.search.space import LogSpace

log = logging.getLogger(__name__)

STOP_REASONS = ("converged", "stalled", "iterations", "diverged")
DIAG_FLOOR = 1e-6           # smallest Marquardt scale, relative to the largest (`lm_step`)
# Damping trials of one iteration, relative to the fit's damping: their candidates share the
# Jacobian's simulation batch cost-free on a GPU and cost 3 rows against the Jacobian's 2P + 1
# on a CPU, and save the iterations a refused step would take.
LAMBDA_TRIALS = (1.0, 4.0, 16.0)


@dataclasses.dataclass(frozen=True)
class LeastSquaresSettings:
    """Settings of the strategy (YAML `loop:` with `strategy: least_squares`).

    Attributes:
      iterations: most Levenberg-Marquardt iterations per fit.
      step: central-difference step in u (0.005: 0.5 % of a stiffness; 0.02 was too coarse for
        the valleys of series springs, 0.001 is as good in float64).
      lambda0: damping at the start, relative to diag(J^T J).
      max_step: largest change of any u in one step (0.5: a factor e^0.5 = 1.65).
      patience: refused steps in a row after which a fit stops.
      ftol: a taken step that lowers the criterion by less than this fraction ends the fit.
      starts: fits from the start point plus `starts - 1` random ones.
      seed: draws of the random starts.
      noise_draws: excitation draws for the criterion's noise per fit (0: no noise rule).
      noise_factor: a move must beat this many times the noise.
      polish: iterations after the gate over the parameters kept.
      prefit_starts: starts of the pre-fit on the surrogate (module docstring): the start
        and prefit_starts - 1 random points; 0: no pre-fit.
      prefit_iterations: the pre-fit's iterations (a third of them for every start, the rest
        for the best quarter).
      surrogate_steps: per iteration, Levenberg-Marquardt iterations on the surrogate
        corrected to the problem's residuals and Jacobian at the fit's point (module
        docstring, "Steps along the surrogate"); each of their points is one more candidate of
        the iteration. 0: none.
    """

    iterations: int = 30
    step: float = 0.005
    lambda0: float = 1e-2
    max_step: float = 0.5
    patience: int = 3
    ftol: float = 1e-3
    starts: int = 1
    seed: int = 0
    noise_draws: int = 4
    noise_factor: float = 1.0
    polish: int = 2
    prefit_starts: int = 16
    prefit_iterations: int = 30
    surrogate_steps: int = 4

    def __post_init__(self):
        checks = {"iterations": self.iterations >= 1, "step": self.step > 0,
                  "lambda0": self.lambda0 > 0, "max_step": self.max_step > 0,
                  "patience": self.patience >= 1, "ftol": self.ftol >= 0,
                  "starts": self.starts >= 1,
                  "noise_draws": self.noise_draws >= 0, "noise_factor": self.noise_factor >= 0,
                  "polish": self.polish >= 0, "prefit_starts": self.prefit_starts >= 0,
                  "prefit_iterations": self.prefit_iterations >= 1,
                  "surrogate_steps": self.surrogate_steps >= 0}
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"least_squares: {', '.join(bad)} out of range "
                             f"(iterations, patience, starts, prefit_iterations >= 1; step, lambda0, "
                             f"max_step > 0; ftol, noise_draws, noise_factor, polish, "
                             f"prefit_starts, surrogate_steps >= 0)")


class Evaluation(NamedTuple):
    """One batch of rows.

    residuals: (M, R) weighted residuals (nan where diverged).
    criterion: (M,) the sweep's total criterion (+inf where diverged).
    diverged: (M,) bool.
    """

    residuals: np.ndarray
    criterion: np.ndarray
    diverged: np.ndarray


class Problem(Protocol):
    """What the strategy fits: N fits of the same free parameters (`space`)."""

    space: LogSpace

    def evaluate(self, u: np.ndarray, fit: np.ndarray) -> Evaluation:
        """Rows u (M, P) of fits `fit` (M,) ints, all in one simulation batch."""
        ...

    def noise(self, u: np.ndarray) -> np.ndarray:
        """(N,) the criterion's estimation noise at each fit's point u (N, P); 0 where unknown."""
        ...


class FitState(NamedTuple):
    """The strategy's state after an iteration (data only: a run is stored and resumed from it).

    u: (N, P) current points; rss, criterion: (N,) at u; lam: (N,) damping;
    refused: (N,) refused steps in a row; stop: N reasons, "" while active;
    best_u: (N, P), best_criterion: (N,): the lowest criterion visited;
    iteration: iterations done.
    """

    u: np.ndarray
    rss: np.ndarray
    criterion: np.ndarray
    lam: np.ndarray
    refused: np.ndarray
    stop: tuple[str, ...]
    best_u: np.ndarray
    best_criterion: np.ndarray
    iteration: int


@dataclasses.dataclass(frozen=True)
class FitResult:
    """Outcome of `fit`.

    u: (N, P) each fit's answer; criterion: (N,) at it; stop: N reasons (`STOP_REASONS`);
    best: index of the winning fit; noise: (N,) the criterion's noise at each answer;
    kept_at_start: per fit, the parameters put back at their start values by the gate;
    history: one `FitState` per iteration (iteration 0: the start);
    n_rows: rows sent to the problem;
    started_from: per fit, "pre-fit" where it started from the pre-fit's answer, else "start";
    prefit_criterion: per fit, the surrogate's criterion at the pre-fit's best answer (nan
      without a pre-fit); prefit_rows: rows sent to the surrogate.
    """

    u: np.ndarray
    criterion: np.ndarray
    stop: tuple[str, ...]
    best: int
    noise: np.ndarray
    kept_at_start: tuple[tuple[str, ...], ...]
    history: tuple[FitState, ...]
    n_rows: int
    started_from: tuple[str, ...] = ()
    prefit_criterion: np.ndarray | None = None
    prefit_rows: int = 0

    @property
    def best_u(self) -> np.ndarray:
        return self.u[self.best]


def starts_for(space: LogSpace, u0: np.ndarray, settings: LeastSquaresSettings) -> np.ndarray:
    """(starts, P): `u0` (P,) and `starts - 1` points uniform in the bounds (seeded)."""
    rng = np.random.default_rng(settings.seed)
    extra = space.draw(rng, settings.starts - 1, margin=0.0)
    return np.concatenate([space.clip_u(np.asarray(u0, float))[None], extra], axis=0)


def central_difference(fn: Callable, u0, step: float, fit=None):
    """Residuals, criterion and central-difference Jacobians of N points in one call of `fn`.

    Args:
      fn: (u rows (M, P), fit (M,)) -> `Evaluation`.
      u0: (N, P) points.
      step: h in u.
      fit: (N,) the fit of each point (default 0..N-1).

    Returns:
      (Evaluation of the N centres, J (N, R, P), diverged (N,): any of a point's 2P + 1 rows
      diverged).
    """
    u0 = np.atleast_2d(np.asarray(u0, dtype=float))                   # (N, P)
    n, p = u0.shape
    fit = np.arange(n) if fit is None else np.asarray(fit)
    eye = np.eye(p) * step
    rows = np.concatenate([u0[:, None], u0[:, None] + eye[None], u0[:, None] - eye[None]],
                          axis=1)                                     # (N, 2P + 1, P)
    ev = fn(rows.reshape(n * (2 * p + 1), p), np.repeat(fit, 2 * p + 1))
    r = np.asarray(ev.residuals, float).reshape(n, 2 * p + 1, -1)     # (N, 2P + 1, R)
    div = np.asarray(ev.diverged, bool).reshape(n, 2 * p + 1)
    crit = np.asarray(ev.criterion, float).reshape(n, 2 * p + 1)
    jac = (r[:, 1:p + 1] - r[:, p + 1:]).transpose(0, 2, 1) / (2 * step)   # (N, R, P)
    centre = Evaluation(r[:, 0], crit[:, 0], div[:, 0])
    return centre, jac, div.any(axis=1)


def _rss(r: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(r).all(axis=1), np.sum(np.nan_to_num(r)**2, axis=1), np.inf)


def lm_step(jac: np.ndarray, r: np.ndarray, lam: float, max_step: float,
            free: np.ndarray | None = None) -> np.ndarray:
    """(P,) the damped Gauss-Newton step of one fit; zero for parameters not `free`."""
    p = jac.shape[1]
    free = np.ones(p, bool) if free is None else free
    j = jac[:, free]
    jtj = j.T @ j
    diag = np.diag(jtj)
    # Marquardt's scaling, floored at DIAG_FLOOR of the largest: a parameter the residuals
    # hardly see would otherwise get a huge step, and the cap below would then shrink the
    # whole step to nothing for the parameters that matter
    a = jtj + lam * np.diag(np.maximum(diag, DIAG_FLOOR * max(float(diag.max(initial=0)), 1e-300)))
    du = np.zeros(p)
    du[free] = -np.linalg.lstsq(a, j.T @ r, rcond=None)[0]
    # capped coordinate by coordinate: scaling the whole step down to the cap would let one
    # poorly seen parameter's large step stop all the others
    return np.clip(du, -max_step, max_step)


def _to_boundary(u: np.ndarray, du: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """The largest t in [0, 1] with lo <= u + t du <= hi (coordinates held at a bound with
    du = 0 do not count)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        room = np.where(du > 0, (hi - u) / du, np.where(du < 0, (lo - u) / du, np.inf))
    return float(np.clip(np.min(room, initial=1.0), 0.0, 1.0))


def start_state(u: np.ndarray, ev: Evaluation, settings: LeastSquaresSettings) -> FitState:
    """The state before the first iteration of fits at `u` (N, P) evaluated as `ev`."""
    n = u.shape[0]
    crit = np.where(ev.diverged, np.inf, ev.criterion)
    return FitState(u, _rss(ev.residuals), crit, np.full(n, settings.lambda0), np.zeros(n, int),
                    tuple("diverged" if not np.isfinite(c) else "" for c in crit), u.copy(),
                    crit.copy(), 0)


def iterate(problem: Problem, u_start: np.ndarray, settings: LeastSquaresSettings,
            noise: np.ndarray, iterations: int, free: np.ndarray | None = None,
            on_iteration: Callable[[FitState], None] | None = None,
            state: FitState | None = None, level: int = logging.INFO,
            surrogate: Problem | None = None, surrogate_rows: np.ndarray | None = None
            ) -> tuple[FitState, list[FitState], int]:
    """Levenberg-Marquardt iterations of N fits side by side (module docstring, 1-3).

    Args:
      problem: see `Problem`.
      u_start: (N, P) starts (ignored when `state` is given).
      noise: (N,) a fit also stops once a taken step improves its criterion by less than
        this (besides `settings.ftol`).
      iterations: the iteration count at which to stop (a resumed state's count included).
      free: (N, P) bool, the parameters each fit may move (default all).
      on_iteration: called with the state after every iteration (and the start's).
      state: resume from this state (`FitState`).
      level: the logging level of the per-iteration line.
      surrogate: a cheap `Problem` whose residuals are laid out as the problem's: with
        `settings.surrogate_steps` > 0, each iteration's candidates include the points of
        that many iterations on it, corrected to the problem at the fit's point
        (`surrogate_path`).
      surrogate_rows: (R,) bool, the residuals whose curvature the surrogate has (default
        all); the others take the problem's local linear model along the path.

    Returns:
      (last state, history, rows sent).
    """
    space = problem.space
    n_rows = 0
    if state is None:
        u = space.clip_u(np.atleast_2d(np.asarray(u_start, float)))
        state = start_state(u, problem.evaluate(u, np.arange(u.shape[0])), settings)
        n_rows += u.shape[0]
        if on_iteration:
            on_iteration(state)
    n, p = state.u.shape
    free = np.ones((n, p), bool) if free is None else np.asarray(free, bool)
    history = [state]
    last = iterations                      # iterations done in all, a resumed state's included
    lo, hi = space.u_bounds()
    jacobians: dict[int, tuple] = {}       # fit -> (u, residuals, J, bad) while u is unchanged
    anchors: dict[int, tuple] = {}         # fit -> (r, J, r_s, J_s) at its point
    trials = np.asarray(LAMBDA_TRIALS, float)
    steps = settings.surrogate_steps if surrogate is not None else 0
    # the damping factor a taken candidate leaves: its trial's, or the fit's own for a point
    # along the surrogate (whose path was damped with it)
    damping = np.concatenate([np.repeat(trials, 2), np.ones(steps)])
    while state.iteration < last and any(s == "" for s in state.stop):
        along = 0
        idx = np.flatnonzero([s == "" for s in state.stop])
        todo = [i for i in idx if i not in jacobians
                or not np.array_equal(jacobians[i][0], state.u[i])]
        if todo:
            centre, jac, div = central_difference(problem.evaluate, state.u[todo], settings.step,
                                                  np.asarray(todo))
            bad = div | ~np.isfinite(jac).all(axis=(1, 2))
            n_rows += len(todo) * (2 * p + 1)
            for k, i in enumerate(todo):
                jacobians[i] = (state.u[i].copy(), centre.residuals[k], jac[k], bool(bad[k]))
            if steps:
                centre_s, jac_s, _ = central_difference(_in_box(surrogate), state.u[todo],
                                                        settings.step, np.asarray(todo))
                for k, i in enumerate(todo):
                    anchors[i] = (jacobians[i][1], jacobians[i][2], centre_s.residuals[k],
                                  jac_s[k])
        path = np.zeros((len(idx), 0, p))
        if steps:
            # a fit whose records diverged, or whose surrogate fails at its point, has none
            ok = [k for k, i in enumerate(idx) if not jacobians[i][3]
                  and np.isfinite(anchors[i][2]).all()]
            path = np.repeat(state.u[idx][:, None], steps, axis=1)
            if ok:
                good = idx[ok]
                path[ok] = surrogate_path(surrogate, state.u[good], good,
                                          [anchors[i] for i in good], state.lam[good],
                                          free[good], settings, surrogate_rows)
        # per fit and damping trial two candidates, all in one batch: the step clipped to the
        # bounds, and the step shortened to where it meets the first bound (its direction
        # kept: in a valley that runs into a corner of the box, clipping bends the step out
        # of the valley); then the points along the corrected surrogate
        cand = np.repeat(state.u[idx][:, None], 2 * len(trials), axis=1)   # (A, 2L, P)
        for k, i in enumerate(idx):
            _, r_i, j_i, bad_i = jacobians[i]
            if bad_i:
                continue
            for t, factor in enumerate(trials):
                lam_t = state.lam[i] * factor
                du = lm_step(j_i, r_i, lam_t, settings.max_step, free[i])
                # a parameter on a bound that the step pushes outward is held there and the
                # step solved again for the others (clipping alone would leave a step that is
                # no longer the damped Gauss-Newton one, and refuse it again and again)
                held = ((state.u[i] <= lo) & (du < 0)) | ((state.u[i] >= hi) & (du > 0))
                if held.any():
                    du = lm_step(j_i, r_i, lam_t, settings.max_step, free[i] & ~held)
                cand[k, 2 * t] = space.clip_u(state.u[i] + du)
                cand[k, 2 * t + 1] = space.clip_u(state.u[i] + _to_boundary(state.u[i], du,
                                                                            lo, hi) * du)
        cand = np.concatenate([cand, path], axis=1)                       # (A, 2L + K, P)
        width = cand.shape[1]
        ev = problem.evaluate(cand.reshape(-1, p), np.repeat(idx, width))
        n_rows += cand.shape[0] * width
        rss_c = _rss(ev.residuals).reshape(len(idx), width)
        crit_c = np.where(ev.diverged, np.inf, ev.criterion).reshape(len(idx), width)
        u, rss, crit = state.u.copy(), state.rss.copy(), state.criterion.copy()
        lam, refused, stop = state.lam.copy(), state.refused.copy(), list(state.stop)
        best_u, best_c = state.best_u.copy(), state.best_criterion.copy()
        for k, i in enumerate(idx):
            if jacobians[i][3]:
                stop[i] = "diverged"
                continue
            moved = np.any(cand[k] != state.u[i], axis=1)                  # (L,)
            ok = moved & (rss_c[k] < state.rss[i])
            if ok.any():
                t = int(np.argmin(np.where(ok, rss_c[k], np.inf)))
                gain = state.criterion[i] - crit_c[k, t]
                u[i], rss[i], crit[i] = cand[k, t], rss_c[k, t], crit_c[k, t]
                along += t >= 2 * len(trials)
                lam[i], refused[i] = state.lam[i] * damping[t] / 3.0, 0
                if crit_c[k, t] < best_c[i]:
                    best_u[i], best_c[i] = cand[k, t], crit_c[k, t]
                if 0 <= gain < max(noise[i], settings.ftol * state.criterion[i]):
                    stop[i] = "converged"
            else:
                lam[i], refused[i] = state.lam[i] * trials[-1] * 4.0, refused[i] + 1
                if refused[i] >= settings.patience or not moved.any():
                    stop[i] = "converged" if not moved.any() else "stalled"
        state = FitState(u, rss, crit, lam, refused, tuple(stop), best_u, best_c,
                         state.iteration + 1)
        history.append(state)
        log.log(level, "least squares: iteration %d, criterion %s, active %d of %d%s",
                state.iteration, " ".join(f"{c:.5g}" for c in state.best_criterion),
                sum(s == "" for s in state.stop), n,
                f", {along} step(s) along the surrogate" if steps else "")
        if on_iteration:
            on_iteration(state)
    if any(s == "" for s in state.stop):
        state = state._replace(stop=tuple(s or "iterations" for s in state.stop))
        history[-1] = state
    return state, history, n_rows


def _in_box(surrogate: Problem):
    """`surrogate.evaluate` at rows clipped to the bounds: a central difference of a
    parameter on its bound (a damping at 0) would otherwise ask for a point outside, where a
    linearised model can have a growing mode (negative damping) though the records do not
    notice. At a bound its column is then half the one-sided difference, for the anchor's
    Jacobian and the path's alike, so the correction below stays consistent."""
    return lambda u, fit: surrogate.evaluate(surrogate.space.clip_u(np.asarray(u, float)), fit)


class _Corrected:
    """`Problem` of a surrogate's residuals made first-order consistent with the problem at
    each fit's anchor u_a: s(u) = r_s(u) + (r(u_a) - r_s(u_a)) + (J(u_a) - J_s(u_a)) (u - u_a),
    so s and its Jacobian equal the problem's there, and s keeps the surrogate's curvature
    (Alexandrov et al. 1998, first-order model management). Residuals outside `curved` (R,)
    bool (those the surrogate does not model well) and a row where the surrogate fails take
    the problem's local linear model r(u_a) + J(u_a) (u - u_a) instead. Fit k is fit
    `owner[k]` of the surrogate; its criterion is the sum of squares of s.

    anchors: per fit (r(u_a), J(u_a), r_s(u_a), J_s(u_a)).
    """

    def __init__(self, surrogate: Problem, owner, anchor, anchors, curved=None):
        self.surrogate, self.space = surrogate, surrogate.space
        self.owner, self.anchor = np.asarray(owner, int), np.asarray(anchor, float)
        size = anchors[0][0].shape[0]
        self.curved = np.ones(size, bool) if curved is None else np.asarray(curved, bool)
        self.base = [(r, j) for r, j, _, _ in anchors]
        self.offset, self.slope = [], []
        for r, j, r_s, j_s in anchors:
            if np.shape(r_s) != np.shape(r):
                raise ValueError(f"surrogate residuals of {np.shape(r_s)[0]} values against "
                                 f"the problem's {np.shape(r)[0]}: not the same layout")
            # a column the surrogate could not difference (a growing mode at one side) is
            # the problem's: its slope carries it all
            j_s = np.where(np.isfinite(j_s).all(axis=0), j_s, 0.0)
            self.offset.append(r - np.nan_to_num(r_s))
            self.slope.append(j - j_s)

    def evaluate(self, u: np.ndarray, fit: np.ndarray) -> Evaluation:
        fit = np.asarray(fit, int)
        u = np.asarray(u, float)
        ev = _in_box(self.surrogate)(u, self.owner[fit])
        r_s = np.array(ev.residuals, float)
        if r_s.shape[1] != self.curved.shape[0]:
            raise ValueError(f"surrogate residuals of {r_s.shape[1]} values against the "
                             f"problem's {self.curved.shape[0]}: not the same layout")
        r = np.empty_like(r_s)
        for k in np.unique(fit):
            rows = fit == k
            du = u[rows] - self.anchor[k]
            linear = self.base[k][0] + du @ self.base[k][1].T
            curved = r_s[rows] + self.offset[k] + du @ self.slope[k].T
            ok = self.curved[None] & np.isfinite(curved).all(axis=1, keepdims=True)
            r[rows] = np.where(ok, curved, linear)
        rss = _rss(r)
        return Evaluation(r, rss, ~np.isfinite(rss))

    def noise(self, u: np.ndarray) -> np.ndarray:
        return np.zeros(len(u))


def surrogate_path(surrogate: Problem, u: np.ndarray, owner: np.ndarray, anchors: list,
                   lam: np.ndarray, free: np.ndarray, settings: LeastSquaresSettings,
                   curved: np.ndarray | None = None) -> np.ndarray:
    """(A, K, P): for A fits at points `u` (A, P) (fits `owner` of the surrogate), the points
    after each of K = `settings.surrogate_steps` Levenberg-Marquardt iterations on the
    surrogate corrected to the problem there (`_Corrected`, with its `anchors` and `curved`),
    from each fit's damping `lam`; a path that stops early repeats its last point. Where the
    surrogate's curvature is the problem's (a curved valley), these points follow the valley
    beyond the one step that the problem's local linear model allows; the problem itself
    then judges them."""
    steps = settings.surrogate_steps
    corrected = _Corrected(surrogate, owner, u, anchors, curved)
    a = len(u)
    ev = corrected.evaluate(u, np.arange(a))
    state = start_state(u, ev, settings)._replace(lam=np.asarray(lam, float).copy())
    _, history, _ = iterate(corrected, u, dataclasses.replace(settings, surrogate_steps=0),
                            np.zeros(a), steps, free=free, state=state, level=logging.DEBUG)
    points = [h.u for h in history[1:]]
    points += [points[-1] if points else u] * (steps - len(points))
    return np.stack(points, axis=1)


def gate(problem: Problem, u: np.ndarray, u_start: np.ndarray, criterion: np.ndarray,
         noise: np.ndarray, factor: float) -> tuple[np.ndarray, int]:
    """(N, P) bool: the parameters each fit keeps moved (module docstring); rows sent.

    Each moved parameter of each fit is put back at its start value alone (one row per
    parameter, all fits in one batch); it stays moved only where that raises the criterion
    by more than factor x noise."""
    n, p = u.shape
    moved = u != u_start                                               # (N, P)
    keep = moved.copy()
    rows, owner, which = [], [], []
    for i in range(n):
        if not noise[i] > 0:
            continue                    # no noise estimate: every move stands
        for j in np.flatnonzero(moved[i]):
            row = u[i].copy()
            row[j] = u_start[i, j]
            rows.append(row)
            owner.append(i)
            which.append(j)
    if not rows:
        return keep, 0
    ev = problem.evaluate(np.array(rows), np.array(owner))
    back = np.where(ev.diverged, np.inf, ev.criterion)
    for i, j, c in zip(owner, which, back):
        if not c - criterion[i] > factor * noise[i]:
            keep[i, j] = False
    return keep, len(rows)


class _StartsOf:
    """`Problem` whose fit j is start j % S of fit j // S of `problem` (a pre-fit's rows)."""

    def __init__(self, problem: Problem, starts: int):
        self.problem, self.starts, self.space = problem, int(starts), problem.space

    def evaluate(self, u: np.ndarray, fit: np.ndarray) -> Evaluation:
        return self.problem.evaluate(u, np.asarray(fit, int) // self.starts)

    def noise(self, u: np.ndarray) -> np.ndarray:
        return np.zeros(len(u))


def prefit(surrogate: Problem, u_start: np.ndarray, settings: LeastSquaresSettings,
           free: np.ndarray | None = None, rest: Problem | None = None
           ) -> tuple[np.ndarray, np.ndarray, int]:
    """The pre-fit of N fits on `surrogate` (module docstring).

    Args:
      surrogate: a cheap `Problem` of the same space and fits.
      u_start: (N, P) each fit's start.
      settings: `prefit_starts` S >= 1, `prefit_iterations`, `seed`, and the iterations' own.
      free: (P,) bool, the parameters the surrogate can tell (default all): only they are
        drawn at random and moved; the others keep each fit's start values.
      rest: a surrogate that also sees the other parameters (e.g. every motion's gains, where
        `surrogate` has only those the linearised model serves well): after the starts, the
        answers' other parameters are fitted on it, a third of `prefit_iterations`, the free
        ones held (local: their basins are chosen already).

    Returns:
      (u (N, K, P), criterion (N, K), rows sent): each fit's K = ceil(S / 4) best answers,
      best first, and their surrogate criteria.
    """
    space = surrogate.space
    u_start = space.clip_u(np.atleast_2d(np.asarray(u_start, float)))
    n, p = u_start.shape
    s = settings.prefit_starts
    # the random starts are the same for every fit (seed + 1: not `starts_for`'s draws)
    free = np.ones(p, bool) if free is None else np.asarray(free, bool)
    extra = space.draw(np.random.default_rng(settings.seed + 1), s - 1, margin=0.0)
    extra = np.where(free, extra[None], u_start[:, None])                  # (N, S - 1, P)
    u = np.concatenate([u_start[:, None], extra], axis=1)
    first = max(1, settings.prefit_iterations // 3)
    keep = -(-s // 4)
    rows = 0
    for iterations in (first, settings.prefit_iterations - first):    # all starts, the best
        if iterations < 1:
            continue
        rows_now = n * u.shape[1]
        last, _, sent = iterate(_StartsOf(surrogate, u.shape[1]), u.reshape(-1, p), settings,
                                np.zeros(rows_now), iterations,
                                free=np.broadcast_to(free, (rows_now, p)), level=logging.DEBUG)
        rows += sent
        crit = np.where(np.isfinite(last.best_criterion), last.best_criterion,
                        np.inf).reshape(n, -1)
        order = np.argsort(crit, axis=1, kind="stable")[:, :keep]
        u = last.best_u.reshape(n, -1, p)[np.arange(n)[:, None], order]
        crit = np.take_along_axis(crit, order, axis=1)
        log.info("least squares: pre-fit, %d iteration(s) of %d start(s) per fit, the best %d "
                 "kept; best surrogate criterion %s", iterations, last.u.shape[0] // n, keep,
                 " ".join(f"{c:.4g}" for c in crit[:, 0]))
    if rest is not None and not free.all():
        last, _, sent = iterate(_StartsOf(rest, keep), u.reshape(-1, p), settings,
                                np.zeros(n * keep), first,
                                free=np.broadcast_to(~free, (n * keep, p)), level=logging.DEBUG)
        rows += sent
        u = last.best_u.reshape(n, keep, p)
        log.info("least squares: pre-fit, %d iteration(s) of the other %d parameter(s) on all "
                 "the motions", first, int((~free).sum()))
    return u, crit, rows


def _prefit_starts(problem: Problem, surrogate: Problem, origin: np.ndarray, count: int,
                   settings: LeastSquaresSettings, free: np.ndarray | None,
                   rest: Problem | None):
    """Each fit's `count` starts for the iterations on `problem`: of its start and its
    pre-fit's answers, the lowest criteria on `problem` itself (one batch).

    Returns: (FitState of the N * count starts, their labels, pre-fit criteria (N,), rows
    sent to the problem, rows sent to the surrogate)."""
    n, p = origin.shape
    u_pre, c_pre, pre_rows = prefit(surrogate, origin, settings, free, rest)
    cand = np.concatenate([u_pre, origin[:, None]], axis=1)                 # (N, K + 1, P)
    width = cand.shape[1]
    ev = problem.evaluate(cand.reshape(-1, p), np.repeat(np.arange(n), width))
    crit = np.where(ev.diverged, np.inf, ev.criterion).reshape(n, width)
    pick = np.argsort(crit, axis=1, kind="stable")[:, :count]              # (N, count)
    flat = (np.arange(n)[:, None] * width + pick).reshape(-1)
    chosen = Evaluation(np.asarray(ev.residuals)[flat], np.asarray(ev.criterion)[flat],
                        np.asarray(ev.diverged)[flat])
    labels = tuple("start" if j == width - 1 else "pre-fit" for j in pick.reshape(-1))
    state = start_state(cand.reshape(-1, p)[flat], chosen, settings)
    return state, labels, c_pre[:, 0], n * width, pre_rows


def fit(problem: Problem, u0: np.ndarray, settings: LeastSquaresSettings = LeastSquaresSettings(),
        on_iteration: Callable[[FitState], None] | None = None,
        state: FitState | None = None, surrogate: Problem | None = None,
        surrogate_free: np.ndarray | None = None,
        surrogate_rest: Problem | None = None,
        surrogate_rows: np.ndarray | None = None) -> FitResult:
    """The whole strategy (module docstring) from `u0`: (P,) one start (and the settings'
    random ones) or (N, P) one start per fit (a recovery study: fit i against reference i).

    `on_iteration` sees every state of the main iterations; `state` resumes them (the pre-fit
    is not run again). With a `surrogate` and `prefit_starts` >= 1 the iterations start from
    the pre-fit's answers (`prefit`); a (P,) `u0` then gives `starts` fits, the best of the
    pre-fit's answers and the start. `surrogate_free` (P,) bool, `surrogate_rest`: `prefit`'s
    `free` and `rest`. With `surrogate_steps` > 0 the iterations also step along
    `surrogate_rest` (else `surrogate`), whose residuals must be laid out as the problem's,
    its curvature used for the residuals `surrogate_rows` (`iterate`).
    """
    space = problem.space
    u0 = np.asarray(u0, dtype=float)
    started_from, c_pre, pre_rows, n_rows = (), None, 0, 0
    if surrogate is not None and settings.prefit_starts >= 1:
        origin = space.clip_u(np.atleast_2d(u0))                         # (N0, P)
        count = settings.starts if u0.ndim == 1 else 1
        count = min(count, -(-settings.prefit_starts // 4) + 1)
        u_start = np.repeat(origin, count, axis=0)        # the gate's start: the given one
        if state is None:                                 # (a resumed run's pre-fit is done)
            state, started_from, c_pre, n_rows, pre_rows = _prefit_starts(
                problem, surrogate, origin, count, settings, surrogate_free, surrogate_rest)
            if on_iteration:
                on_iteration(state)
        else:
            started_from = ("resumed",) * len(u_start)
    else:
        u_start = starts_for(space, u0, settings) if u0.ndim == 1 else space.clip_u(u0)
    n = u_start.shape[0]
    zero = np.zeros(n)
    # the steps along the surrogate need its residuals laid out as the problem's: every
    # motion's (`surrogate_rest` where given), and not the problem itself
    along = surrogate_rest if surrogate_rest is not None else surrogate
    last, history, rows = iterate(problem, u_start, settings, zero, settings.iterations,
                                  on_iteration=on_iteration, state=state,
                                  surrogate=along if along is not problem else None,
                                  surrogate_rows=surrogate_rows)
    n_rows += rows
    u, crit = last.best_u.copy(), last.best_criterion.copy()
    stop = list(last.stop)
    noise = np.asarray(problem.noise(u), float) if settings.noise_draws > 0 else np.zeros(n)
    kept: list[tuple[str, ...]] = [() for _ in range(n)]
    if np.any(noise > 0):
        keep, rows = gate(problem, u, u_start, crit, noise, settings.noise_factor)
        n_rows += rows
        reverted = (u != u_start) & ~keep
        if reverted.any():
            u_g = np.where(reverted, u_start, u)
            polished, more, rows = iterate(problem, u_g, settings, settings.noise_factor * noise,
                                           settings.polish, free=keep)
            n_rows += rows
            history += more[1:]
            for i in range(n):
                names = tuple(space.names[j] for j in np.flatnonzero(reverted[i]))
                # the gated answer stands unless it is worse than the ungated by more than
                # the noise (then the data did determine the set of them jointly)
                if polished.best_criterion[i] <= crit[i] + settings.noise_factor * noise[i]:
                    u[i], crit[i], kept[i] = polished.best_u[i], polished.best_criterion[i], names
    best = int(np.argmin(np.where(np.isfinite(crit), crit, np.inf)))
    return FitResult(u=u, criterion=crit, stop=tuple(stop), best=best, noise=noise,
                     kept_at_start=tuple(kept), history=tuple(history), n_rows=n_rows,
                     started_from=started_from or ("start",) * n,
                     prefit_criterion=(np.repeat(c_pre, n // len(c_pre)) if c_pre is not None
                                       else np.full(n, np.nan)),
                     prefit_rows=pre_rows)
