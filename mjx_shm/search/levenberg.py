"""Batched Levenberg-Marquardt in the log coordinates u of `space.LogSpace`, inside the
grids' ranges: the iterations of the least-squares strategy (`search.least_squares`, whose
docstring says why) and of its pre-fit (`search.surrogate`).

The problem is one batched function, as in optimistix (`Problem`): rows u (M, P), each
belonging to one of N fits, -> the criterion's weighted residuals (`criterion.residuals`),
the sweep's own criterion and a divergence flag, every row of every fit in one simulation
batch. Nothing here simulates or writes files, and every fit says why it stopped.

One iteration, for every active fit at once:
  1. residuals r and their Jacobian J at u, by central differences (2P + 1 rows per fit,
     fewer where a fit moves only some parameters or a parameter cannot move some of the
     residuals: `Blocks`);
  2. Levenberg-Marquardt steps du = -(J^T J + lam diag(J^T J))^-1 J^T r for the damping lam
     times each of `LAMBDA_TRIALS`, each coordinate capped at `max_step`, a parameter on a
     bound that its step pushes outward held there, clipped to the bounds; with an `Along`,
     its points too (the steps along the linearised model);
  3. the candidate of lowest sum of squares is taken where that drops (lam: its trial's / 3),
     else all are refused (lam x 64), and the Jacobian is kept for the next try.
A fit stops ("converged") when a taken step lowered its criterion by less than `ftol` of it
(or, while polishing, by less than its noise; or by less than `ROUND_OFF`), "stalled" after
`patience` refused steps in a row, "diverged" when its Jacobian's simulations diverged, or
at `iterations` ("iterations").
Its answer is the point of lowest criterion it visited.

Moves must beat noise (`gate`). `Problem.noise` gives, per fit, the criterion's estimation
noise at its point (the standard deviation of the criterion over other excitation draws).
Each parameter that moved is put back at its start value, all of them in one batch: a
parameter whose return raises the criterion by no more than `noise_factor` x noise is not
determined by the data, and stays at its start. With noise 0 nothing is put back.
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
# A taken step that improves the criterion by less than this has reached the round-off of
# the simulated gains (the criteria are relative gain errors: a noise-free fit to the model's
# own records ends near 1e-13), and ends the fit ("converged") whatever `ftol` says.
ROUND_OFF = 1e-12


# the values of `LeastSquaresSettings.prefit_rest_rank`
PREFIT_REST_RANKS = ("surrogate", "records", "both")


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
      prefit_starts: starts of the pre-fit on the surrogate (`search.surrogate`): the start
        and prefit_starts - 1 random points; 0: no pre-fit.
      prefit_iterations: the pre-fit's iterations (a third of them for every start, the rest
        for the best quarter).
      prefit_rest_starts: starts of the other parameters (those the pre-fit's surrogate does
        not tell, e.g. lateral) on every motion's linearised model, around the pre-fit's best
        answer; with > 1, each start also gives a fit from their best answer, side by side
        with the fit from the local one, the better wins (`search.surrogate`). 0 or 1: the
        local fit of them alone.
      prefit_rest_rank: which of those starts are kept after their first iterations (a third
        of `prefit_iterations`), the best quarter by the linearised model's criterion
        ("surrogate"), by the records' ("records", one batch of the starts), or both, each
        then its own fit beside the others ("both"): the linearised lateral gains are not the
        model's at 0.3 m/s^2 and rank the lateral basins wrongly in some hidden sets, the
        records' criterion after a few iterations in others (docs/search.md).
      surrogate_steps: per iteration, Levenberg-Marquardt iterations on the surrogate
        corrected to the problem's residuals and Jacobian at the fit's point
        (`search.surrogate`); each of their points is one more candidate of the iteration.
        0: none.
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
    prefit_rest_starts: int = 16
    prefit_rest_rank: str = "both"
    surrogate_steps: int = 4

    def __post_init__(self):
        checks = {"iterations": self.iterations >= 1, "step": self.step > 0,
                  "lambda0": self.lambda0 > 0, "max_step": self.max_step > 0,
                  "patience": self.patience >= 1, "ftol": self.ftol >= 0,
                  "starts": self.starts >= 1,
                  "noise_draws": self.noise_draws >= 0, "noise_factor": self.noise_factor >= 0,
                  "polish": self.polish >= 0, "prefit_starts": self.prefit_starts >= 0,
                  "prefit_iterations": self.prefit_iterations >= 1,
                  "prefit_rest_starts": self.prefit_rest_starts >= 0,
                  "prefit_rest_rank": self.prefit_rest_rank in PREFIT_REST_RANKS,
                  "surrogate_steps": self.surrogate_steps >= 0}
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"least_squares: {', '.join(bad)} out of range "
                             f"(iterations, patience, starts, prefit_iterations >= 1; step, lambda0, "
                             f"max_step > 0; ftol, noise_draws, noise_factor, polish, "
                             f"prefit_starts, prefit_rest_starts, surrogate_steps >= 0; "
                             f"prefit_rest_rank one of {', '.join(PREFIT_REST_RANKS)})")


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
    """What the strategy fits: N fits of the same free parameters (`space`).

    A problem may also have `blocks` (`Blocks`, or None): then `evaluate` takes a third
    argument, need (M, B) bool, the blocks each row must give (`central_difference`)."""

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


class Along(Protocol):
    """More candidates for each iteration of `iterate` than its damped steps: points a cheaper
    model reaches from each fit's point (`search.surrogate.CorrectedSteps`)."""

    steps: int                   # points per fit and iteration

    def anchor(self, u: np.ndarray, fit: np.ndarray, residuals: np.ndarray,
               jac: np.ndarray) -> None:
        """The problem's residuals (A, R) and Jacobians (A, R, P) at fits `fit`'s points u."""
        ...

    def path(self, u: np.ndarray, fit: np.ndarray, lam: np.ndarray,
             free: np.ndarray) -> np.ndarray:
        """(A, steps, P) candidates of fits `fit` at their anchored points u, from their
        dampings `lam` (A,), moving the parameters `free` (A, P); u itself where it has
        none."""
        ...


def starts_for(space: LogSpace, u0: np.ndarray, settings: LeastSquaresSettings) -> np.ndarray:
    """(starts, P): `u0` (P,) and `starts - 1` points uniform in the bounds (seeded)."""
    rng = np.random.default_rng(settings.seed)
    extra = space.draw(rng, settings.starts - 1, margin=0.0)
    return np.concatenate([space.clip_u(np.asarray(u0, float))[None], extra], axis=0)


class Blocks(NamedTuple):
    """Residual blocks of a problem (in a sweep: one per seat motion) and the parameters that
    can move each. A central difference of parameter j then evaluates its rows only in the
    blocks that j moves, and the Jacobian's other entries are exactly 0 (`central_difference`;
    in a sweep, the midline joints' roll and yaw in fore-aft and vertical motion,
    `names.ANTISYMMETRIC_PARAMS`).

    rows: (B, R) bool, each block's residuals (each residual in one block).
    moves: (B, P) bool, the parameters that can change each block's residuals.
    """

    rows: np.ndarray
    moves: np.ndarray


def central_difference(fn: Callable, u0, step: float, fit=None, free=None,
                       blocks: Blocks | None = None):
    """Residuals, criterion and central-difference Jacobians of N points in one call of `fn`.

    Args:
      fn: (u rows (M, P), fit (M,)) -> `Evaluation`; with `blocks`, (u rows, fit, need (M, B)
        bool: the blocks each row must give; the others' residuals are not read).
      u0: (N, P) points.
      step: h in u.
      fit: (N,) the fit of each point (default 0..N-1).
      free: (N, P) or (P,) bool, the columns wanted (default all): the rows of the others are
        not evaluated and their columns are 0 (an iteration moves only its free parameters).
      blocks: see `Blocks`.

    Returns:
      (Evaluation of the N centres, J (N, R, P), diverged (N,): any of a point's rows
      diverged).
    """
    u0 = np.atleast_2d(np.asarray(u0, dtype=float))                   # (N, P)
    n, p = u0.shape
    fit = np.arange(n) if fit is None else np.asarray(fit)
    free = np.broadcast_to(np.ones(p, bool) if free is None else np.asarray(free, bool), (n, p))
    eye = np.eye(p) * step
    rows = np.concatenate([u0[:, None], u0[:, None] + eye[None], u0[:, None] - eye[None]],
                          axis=1)                                     # (N, 2P + 1, P)
    wanted = np.concatenate([np.ones((n, 1), bool), free, free], axis=1)     # (N, 2P + 1)
    owner = np.repeat(fit, 2 * p + 1).reshape(n, 2 * p + 1)
    if blocks is None:
        send, need = wanted, None
        ev = fn(rows[send], owner[send])
    else:
        moves = np.asarray(blocks.moves, bool).T                      # (P, B)
        need = np.concatenate([np.ones((1, moves.shape[1]), bool), moves, moves])[None] \
            & wanted[..., None]                                       # (N, 2P + 1, B)
        send = need.any(axis=2)
        ev = fn(rows[send], owner[send], need[send])
    residuals = np.asarray(ev.residuals, float)
    if send.all():
        # every row: the residuals' own memory layout kept (what the problem's linear
        # algebra then sees, to the last bit)
        r = residuals.reshape(n, 2 * p + 1, -1)                       # (N, 2P + 1, R)
    else:
        r = np.empty((n, 2 * p + 1, residuals.shape[1]))
        r[send] = residuals
    given = send[..., None] if need is None else np.einsum(
        "nkb,br->nkr", need.astype(np.int8), np.asarray(blocks.rows, np.int8)) > 0
    if not given.all():
        # what a row did not evaluate is the centre's: its difference is exactly 0
        r = np.where(given, r, r[:, :1])
    div = np.zeros((n, 2 * p + 1), bool)
    div[send] = np.asarray(ev.diverged, bool)
    crit = np.full((n, 2 * p + 1), np.nan)
    crit[send] = np.asarray(ev.criterion, float)
    jac = (r[:, 1:p + 1] - r[:, p + 1:]).transpose(0, 2, 1) / (2 * step)   # (N, R, P)
    centre = Evaluation(r[:, 0], crit[:, 0], div[:, 0])
    return centre, jac, div.any(axis=1)


def sum_of_squares(r: np.ndarray) -> np.ndarray:
    """(M,) the sum of squares of residual rows (M, R); inf where a row is not finite."""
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
    return FitState(u, sum_of_squares(ev.residuals), crit, np.full(n, settings.lambda0),
                    np.zeros(n, int),
                    tuple("diverged" if not np.isfinite(c) else "" for c in crit), u.copy(),
                    crit.copy(), 0)


def iterate(problem: Problem, u_start: np.ndarray, settings: LeastSquaresSettings,
            noise: np.ndarray, iterations: int, free: np.ndarray | None = None,
            on_iteration: Callable[[FitState], None] | None = None,
            state: FitState | None = None, level: int = logging.INFO,
            along: Along | None = None) -> tuple[FitState, list[FitState], int]:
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
      along: more candidates per iteration (`Along`; in a sweep, the steps along the
        linearised model, `search.surrogate.CorrectedSteps`).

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
    blocks = getattr(problem, "blocks", None)   # optional (`Problem`)
    trials = np.asarray(LAMBDA_TRIALS, float)
    steps = along.steps if along is not None else 0
    # the damping factor a taken candidate leaves: its trial's, or the fit's own for a point
    # along the surrogate (whose path was damped with it)
    damping = np.concatenate([np.repeat(trials, 2), np.ones(steps)])
    while state.iteration < last and any(s == "" for s in state.stop):
        taken_along = 0
        idx = np.flatnonzero([s == "" for s in state.stop])
        todo = [i for i in idx if i not in jacobians
                or not np.array_equal(jacobians[i][0], state.u[i])]
        if todo:
            centre, jac, div = central_difference(problem.evaluate, state.u[todo], settings.step,
                                                  np.asarray(todo), free[todo], blocks)
            bad = div | ~np.isfinite(jac).all(axis=(1, 2))
            n_rows += len(todo) + 2 * int(free[todo].sum())
            for k, i in enumerate(todo):
                jacobians[i] = (state.u[i].copy(), centre.residuals[k], jac[k], bool(bad[k]))
            if steps:
                fresh = [k for k, i in enumerate(todo) if not bad[k]]
                along.anchor(state.u[todo][fresh], np.asarray(todo)[fresh],
                             centre.residuals[fresh], jac[fresh])
        path = np.zeros((len(idx), 0, p))
        if steps:
            path = np.repeat(state.u[idx][:, None], steps, axis=1)
            ok = [k for k, i in enumerate(idx) if not jacobians[i][3]]
            if ok:
                path[ok] = along.path(state.u[idx[ok]], idx[ok], state.lam[idx[ok]],
                                      free[idx[ok]])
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
        rss_c = sum_of_squares(ev.residuals).reshape(len(idx), width)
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
                taken_along += t >= 2 * len(trials)
                lam[i], refused[i] = state.lam[i] * damping[t] / 3.0, 0
                if crit_c[k, t] < best_c[i]:
                    best_u[i], best_c[i] = cand[k, t], crit_c[k, t]
                if 0 <= gain < max(noise[i], settings.ftol * state.criterion[i], ROUND_OFF):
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
                f", {taken_along} step(s) along the surrogate" if steps else "")
        if on_iteration:
            on_iteration(state)
    if any(s == "" for s in state.stop):
        state = state._replace(stop=tuple(s or "iterations" for s in state.stop))
        history[-1] = state
    return state, history, n_rows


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
