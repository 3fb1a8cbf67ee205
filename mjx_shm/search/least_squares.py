"""The least-squares strategy: every free parameter at once, by batched Levenberg-Marquardt in
the log coordinates u of `space.LogSpace`, inside the grids' ranges (docs/search.md).

Why: the thesis's pair-wise search (`loop.search`) moves two parameters at a time, and stops
where no single pair improves its motion's criterion, a pair-wise minimum: on noise-free
references made by the model at hidden grid nodes, it ends with most parameters off their
nodes (bench/RECOVERY.md). The parameters of one motion are coupled across pairs (the trunk's
and the pelvis's stiffnesses both set the vertical resonance), so the minimum is found only by
moving them together.

`fit` is the strategy: the pre-fit on the surrogate where one is given
(`search.surrogate.prefit`), the iterations (`search.levenberg.iterate`, with the steps along
the surrogate), the noise gate (`levenberg.gate`) and the polish of the parameters kept.
Multi-start: the given start and `starts - 1` points drawn uniformly in u (seeded), side by
side in the same batches; the fit with the lowest criterion wins.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Callable

import numpy as np

from mjx_shm.search.levenberg import (DIAG_FLOOR, LAMBDA_TRIALS, PREFIT_REST_RANKS, ROUND_OFF,
                                      STOP_REASONS, Blocks, Evaluation, FitState,
                                      LeastSquaresSettings, Problem,
                                      central_difference, gate, iterate, lm_step, start_state,
                                      starts_for, sum_of_squares)
from mjx_shm.search.surrogate import (CorrectedSteps, prefit, prefit_starts, rest_answers,
                                      rest_ranks)

log = logging.getLogger(__name__)

# the strategy's whole interface in one place: its settings, problem and state types and its
# iterations come from `levenberg`, the pre-fit from `surrogate`
__all__ = ["DIAG_FLOOR", "LAMBDA_TRIALS", "PREFIT_REST_RANKS", "ROUND_OFF", "STOP_REASONS",
           "Blocks", "Evaluation", "FitResult", "FitState", "LeastSquaresSettings", "Problem",
           "central_difference", "fit", "gate", "iterate", "lm_step", "prefit", "rest_fits",
           "rest_ranks", "start_state", "starts_for", "sum_of_squares"]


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


def rest_fits(settings: LeastSquaresSettings, free, rest) -> int:
    """Fits per start that the other parameters' starts of the pre-fit add (0, 1 or 2): one
    per ranking of them (`prefit_rest_rank`) where there are such parameters, a surrogate of
    them (`rest`) and `prefit_rest_starts` > 1."""
    return len(rest_ranks(settings)) if rest_answers(settings, free, rest) else 0


def fit(problem: Problem, u0: np.ndarray, settings: LeastSquaresSettings = LeastSquaresSettings(),
        on_iteration: Callable[[FitState], None] | None = None,
        state: FitState | None = None, surrogate: Problem | None = None,
        surrogate_free: np.ndarray | None = None,
        surrogate_rest: Problem | None = None,
        surrogate_rows: np.ndarray | None = None,
        surrogate_along: Problem | None = None) -> FitResult:
    """The whole strategy (module docstring) from `u0`: (P,) one start (and the settings'
    random ones) or (N, P) one start per fit (a recovery study: fit i against reference i).

    `on_iteration` sees every state of the main iterations; `state` resumes them (the pre-fit
    is not run again). With a `surrogate` and `prefit_starts` >= 1 the iterations start from
    the pre-fit's answers (`prefit`); a (P,) `u0` then gives `starts` fits, the best of the
    pre-fit's answers and the start. `surrogate_free` (P,) bool, `surrogate_rest`: `prefit`'s
    `free` and `rest`. With `surrogate_steps` > 0 the iterations also step along
    `surrogate_rest` (else `surrogate`), whose residuals must be laid out as the problem's,
    its curvature used for the residuals `surrogate_rows` (`iterate`); `surrogate_along`,
    where given, is the model of those steps instead (the same residuals, e.g. with a
    growing linear mode not refused).
    """
    space = problem.space
    u0 = np.asarray(u0, dtype=float)
    started_from, c_pre, pre_rows, n_rows = (), None, 0, 0
    if surrogate is not None and settings.prefit_starts >= 1:
        origin = space.clip_u(np.atleast_2d(u0))                         # (N0, P)
        count = settings.starts if u0.ndim == 1 else 1
        count = min(count, -(-settings.prefit_starts // 4) + 1) + rest_fits(
            settings, surrogate_free, surrogate_rest)
        u_start = np.repeat(origin, count, axis=0)        # the gate's start: the given one
        if state is None:                                 # (a resumed run's pre-fit is done)
            state, started_from, c_pre, n_rows, pre_rows = prefit_starts(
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
    model = next((m for m in (surrogate_along, surrogate_rest, surrogate) if m is not None),
                 None)
    along = (CorrectedSteps(model, settings, surrogate_rows)
             if settings.surrogate_steps and model is not None and model is not problem
             else None)
    last, history, rows = iterate(problem, u_start, settings, zero, settings.iterations,
                                  on_iteration=on_iteration, state=state, along=along)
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
