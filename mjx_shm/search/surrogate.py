"""The linearised model's two parts in a least-squares fit (`search.least_squares`): the
pre-fit that chooses each fit's basin, and the steps along it in every iteration.

Pre-fit (`prefit`). Levenberg-Marquardt from one start ends in the basin it starts in, and
the criterion of these gains has several: on references of the linearised model at hidden
grid nodes of sweeps/thesis.yaml (all 32 parameters, noise-free), 3 of 8 fits from
thesis_initial stalled at 2-25 % of the criterion's gap and 100 iterations ended where 30
did, while of 8 starts per fit one or more reached the truth (docs/search.md). So before the
iterations on the problem, `prefit` runs `prefit_starts` starts on the surrogate (a row of it
costs a few per cent of a simulated row or less): the given start and random points
(seeded) of the parameters the surrogate can tell (`free`), a third of `prefit_iterations`
for all, the rest for the best quarter of each fit's starts; then, where given, the other
parameters on a second surrogate (`rest`) with the first held. Each fit then starts from the
better, on the problem itself, of its start and its pre-fit's answers (`prefit_starts`).

Steps along the surrogate (`CorrectedSteps`). The criterion's minimum lies at the end of
long curved valleys, which the problem's own local linear model descends a short step per
iteration. In each iteration the surrogate is made first-order consistent with the problem
at the fit's point (`Corrected`), `surrogate_steps` Levenberg-Marquardt iterations run on
it, and each of their points is one more candidate of the iteration, judged by the problem
itself in the same batch (docs/search.md, "Why steps along the linearised model").
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from mjx_shm.search.levenberg import (Evaluation, LeastSquaresSettings, Problem,
                                      central_difference, iterate, start_state,
                                      sum_of_squares)

log = logging.getLogger(__name__)


def in_box(surrogate: Problem):
    """`surrogate.evaluate` at rows clipped to the bounds: a central difference of a
    parameter on its bound (a damping at 0) would otherwise ask for a point outside, where a
    linearised model can have a growing mode (negative damping) though the records do not
    notice. At a bound its column is then half the one-sided difference, for the anchor's
    Jacobian and the path's alike, so the correction below stays consistent."""
    return lambda u, fit: surrogate.evaluate(surrogate.space.clip_u(np.asarray(u, float)), fit)


class Corrected:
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
        ev = in_box(self.surrogate)(u, self.owner[fit])
        r_s = np.array(ev.residuals, float)       # its layout checked by __init__
        r = np.empty_like(r_s)
        for k in np.unique(fit):
            rows = fit == k
            du = u[rows] - self.anchor[k]
            linear = self.base[k][0] + du @ self.base[k][1].T
            curved = r_s[rows] + self.offset[k] + du @ self.slope[k].T
            ok = self.curved[None] & np.isfinite(curved).all(axis=1, keepdims=True)
            r[rows] = np.where(ok, curved, linear)
        rss = sum_of_squares(r)
        return Evaluation(r, rss, ~np.isfinite(rss))

    def noise(self, u: np.ndarray) -> np.ndarray:
        return np.zeros(len(u))


def surrogate_path(surrogate: Problem, u: np.ndarray, owner: np.ndarray, anchors: list,
                   lam: np.ndarray, free: np.ndarray, settings: LeastSquaresSettings,
                   curved: np.ndarray | None = None) -> np.ndarray:
    """(A, K, P): for A fits at points `u` (A, P) (fits `owner` of the surrogate), the points
    after each of K = `settings.surrogate_steps` Levenberg-Marquardt iterations on the
    surrogate corrected to the problem there (`Corrected`, with its `anchors` and `curved`),
    from each fit's damping `lam`; a path that stops early repeats its last point. Where the
    surrogate's curvature is the problem's (a curved valley), these points follow the valley
    beyond the one step that the problem's local linear model allows; the problem itself
    then judges them."""
    steps = settings.surrogate_steps
    corrected = Corrected(surrogate, owner, u, anchors, curved)
    a = len(u)
    ev = corrected.evaluate(u, np.arange(a))
    state = start_state(u, ev, settings)._replace(lam=np.asarray(lam, float).copy())
    _, history, _ = iterate(corrected, u, dataclasses.replace(settings, surrogate_steps=0),
                            np.zeros(a), steps, free=free, state=state, level=logging.DEBUG)
    points = [h.u for h in history[1:]]
    points += [points[-1] if points else u] * (steps - len(points))
    return np.stack(points, axis=1)


class CorrectedSteps:
    """`levenberg.Along`: the steps along `surrogate` (module docstring) of `iterate`'s fits,
    `settings.surrogate_steps` per fit and iteration; `rows` (R,) bool the residuals whose
    curvature the surrogate has (default all; the others take the problem's local linear
    model along the path)."""

    def __init__(self, surrogate: Problem, settings: LeastSquaresSettings,
                 rows: np.ndarray | None = None):
        self.surrogate, self.settings, self.rows = surrogate, settings, rows
        self.steps = int(settings.surrogate_steps)
        self.anchors: dict[int, tuple] = {}     # fit -> (u, r, J, r_s, J_s) at its point

    def anchor(self, u, fit, residuals, jac) -> None:
        if len(fit) == 0:
            return
        centre_s, jac_s, _ = central_difference(in_box(self.surrogate), u, self.settings.step,
                                                np.asarray(fit))
        for k, i in enumerate(fit):
            self.anchors[int(i)] = (np.array(u[k]), residuals[k], jac[k],
                                    centre_s.residuals[k], jac_s[k])

    def path(self, u, fit, lam, free) -> np.ndarray:
        out = np.repeat(np.asarray(u, float)[:, None], self.steps, axis=1)
        # a fit whose surrogate fails at its point (or that was never anchored there) has none
        ok = [k for k, i in enumerate(fit) if int(i) in self.anchors
              and np.array_equal(self.anchors[int(i)][0], u[k])
              and np.isfinite(self.anchors[int(i)][3]).all()]
        if ok:
            out[ok] = surrogate_path(self.surrogate, u[ok], np.asarray(fit)[ok],
                                     [self.anchors[int(fit[k])][1:] for k in ok], lam[ok],
                                     free[ok], self.settings, self.rows)
        return out


class StartsOf:
    """`Problem` whose fit j is start j % S of fit j // S of `problem` (a pre-fit's rows)."""

    def __init__(self, problem: Problem, starts: int):
        self.problem, self.starts, self.space = problem, int(starts), problem.space

    def evaluate(self, u: np.ndarray, fit: np.ndarray) -> Evaluation:
        return self.problem.evaluate(u, np.asarray(fit, int) // self.starts)

    def noise(self, u: np.ndarray) -> np.ndarray:
        return np.zeros(len(u))


def _halving(surrogate: Problem, u: np.ndarray, settings: LeastSquaresSettings,
             free: np.ndarray, keep: int, records: Problem | None = None,
             ranks: tuple[str, ...] = ("surrogate",)) -> tuple[np.ndarray, np.ndarray, int]:
    """Starts u (N, S, P) of N fits on `surrogate`, the parameters `free` (P,) moved: a third
    of `prefit_iterations` for all, the rest for each fit's best `keep` by each ranking of
    `ranks` ("surrogate": its criterion; "records": `records`' criterion, one batch of the
    N * S points). Returns (u (N, G * keep, P): the G = len(ranks) groups of `keep`, each
    best first on the surrogate; criterion (N, G * keep) on the surrogate; rows sent to it)."""
    n, _, p = u.shape
    first = max(1, settings.prefit_iterations // 3)

    def run(u, iterations):
        rows_now = n * u.shape[1]
        last, _, sent = iterate(StartsOf(surrogate, u.shape[1]), u.reshape(-1, p), settings,
                                np.zeros(rows_now), iterations,
                                free=np.broadcast_to(free, (rows_now, p)), level=logging.DEBUG)
        crit = np.where(np.isfinite(last.best_criterion), last.best_criterion,
                        np.inf).reshape(n, -1)
        return last.best_u.reshape(n, -1, p), crit, sent

    def take(a, order):
        return np.take_along_axis(a, order[..., None] if a.ndim == 3 else order, axis=1)

    starts = u.shape[1]
    u, crit, rows = run(u, first)
    picks = []
    for how in ranks:
        if how == "records":
            ev = records.evaluate(u.reshape(-1, p), np.repeat(np.arange(n), starts))
            by = np.where(np.asarray(ev.diverged) | ~np.isfinite(ev.criterion), np.inf,
                          ev.criterion).reshape(n, -1)
        else:
            by = crit
        picks.append(np.argsort(by, axis=1, kind="stable")[:, :keep])
        log.info("least squares: pre-fit, %d iteration(s) of %d start(s) per fit, the best %d "
                 "on the %s kept; their best criterion there %s", first, starts, keep,
                 "records" if how == "records" else "surrogate",
                 " ".join(f"{c:.4g}" for c in take(by, picks[-1])[:, 0]))
    pick = np.concatenate(picks, axis=1)
    u, crit = take(u, pick), take(crit, pick)
    if settings.prefit_iterations - first >= 1:
        u, crit, sent = run(u, settings.prefit_iterations - first)
        rows += sent
        log.info("least squares: pre-fit, %d iteration(s) of %d start(s) per fit; best "
                 "surrogate criterion %s", settings.prefit_iterations - first, u.shape[1],
                 " ".join(f"{c:.4g}" for c in crit.min(axis=1)))
    # each group best first on the surrogate
    order = np.concatenate([g * keep + np.argsort(crit[:, g * keep:(g + 1) * keep], axis=1,
                                                  kind="stable") for g in range(len(ranks))],
                           axis=1)
    return take(u, order), take(crit, order), rows


def prefit(surrogate: Problem, u_start: np.ndarray, settings: LeastSquaresSettings,
           free: np.ndarray | None = None, rest: Problem | None = None,
           rank: Problem | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """The pre-fit of N fits on `surrogate` (module docstring).

    Args:
      surrogate: a cheap `Problem` of the same space and fits.
      u_start: (N, P) each fit's start.
      settings: `prefit_starts` S >= 1, `prefit_iterations`, `prefit_rest_starts`, `seed`,
        and the iterations' own.
      free: (P,) bool, the parameters the surrogate can tell (default all): only they are
        drawn at random and moved; the others keep each fit's start values.
      rest: a surrogate that also sees the other parameters (e.g. every motion's gains, where
        `surrogate` has only those the linearised model serves well): after the starts, the
        answers' other parameters are fitted on it, a third of `prefit_iterations`, the free
        ones held, from the start's values (local). With `prefit_rest_starts` R > 1, the best
        answer's other parameters are also fitted from R - 1 random points and that local
        answer, the best quarter kept (`_halving`) by each ranking of `prefit_rest_rank`
        (`rest_ranks`): the basin of the other parameters is then chosen on `rest` too,
        where the local fit may stay in the start's.
      rank: the problem itself, for the ranking on the records (`prefit_rest_rank` records
        or both; needed there).

    Returns:
      (u (N, K, P), criterion (N, K), rows sent): each fit's answers, best first: the
      K0 = ceil(S / 4) answers of the starts, then, with R > 1, per ranking the ceil(R / 4)
      answers of the other parameters' starts (`rest_answers` tells how many); and the
      surrogate criteria of the K0 (the others repeat the best's).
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
    keep = -(-s // 4)
    u, crit, rows = _halving(surrogate, u, settings, free, keep)
    if rest is None or free.all():
        return u, crit, rows
    first = max(1, settings.prefit_iterations // 3)
    last, _, sent = iterate(StartsOf(rest, keep), u.reshape(-1, p), settings,
                            np.zeros(n * keep), first,
                            free=np.broadcast_to(~free, (n * keep, p)), level=logging.DEBUG)
    rows += sent
    u = last.best_u.reshape(n, keep, p)
    log.info("least squares: pre-fit, %d iteration(s) of the other %d parameter(s) on all "
             "the motions", first, int((~free).sum()))
    ranks = rest_ranks(settings)
    if rest_answers(settings, free, rest):
        if "records" in ranks and rank is None:
            raise ValueError(f"prefit_rest_rank {settings.prefit_rest_rank}: ranking the "
                             f"other parameters' starts on the records needs the problem")
        # the other parameters' starts around the best answer (seed + 2: not the draws above)
        draws = space.draw(np.random.default_rng(settings.seed + 2),
                           settings.prefit_rest_starts - 1, margin=0.0)
        around = np.where(~free, draws[None], u[:, :1])                    # (N, R - 1, P)
        u_rest, _, sent = _halving(rest, np.concatenate([u[:, :1], around], axis=1),
                                   settings, ~free, -(-settings.prefit_rest_starts // 4),
                                   rank, ranks)
        rows += sent
        u = np.concatenate([u, u_rest], axis=1)
        crit = np.concatenate([crit, np.repeat(crit[:, :1], u_rest.shape[1], axis=1)], axis=1)
    return u, crit, rows


# how `prefit_starts` labels a fit started from the other parameters' starts, by ranking
RANK_LABELS = {"surrogate": "pre-fit, other parameters' starts",
               "records": "pre-fit, other parameters' starts ranked on the records"}


def rest_ranks(settings: LeastSquaresSettings) -> tuple[str, ...]:
    """The rankings by which the other parameters' starts are kept (`prefit_rest_rank`):
    each gives `prefit` its own answers and the iterations their own fit."""
    how = settings.prefit_rest_rank
    return ("surrogate", "records") if how == "both" else (how,)


def rest_answers(settings: LeastSquaresSettings, free: np.ndarray | None,
                 rest: Problem | None) -> int:
    """How many answers of the other parameters' starts `prefit` adds: ceil(R / 4) per
    ranking (`rest_ranks`) for `prefit_rest_starts` R > 1 where there are other parameters
    (`free` (P,) not all True) and a surrogate of them (`rest`), else 0."""
    r = settings.prefit_rest_starts
    if rest is None or free is None or np.all(free) or r <= 1:
        return 0
    return -(-r // 4) * len(rest_ranks(settings))


def prefit_starts(problem: Problem, surrogate: Problem, origin: np.ndarray, count: int,
                  settings: LeastSquaresSettings, free: np.ndarray | None,
                  rest: Problem | None):
    """Each fit's `count` starts for the iterations on `problem`: of its start and its
    pre-fit's answers, the lowest criteria on `problem` itself (one batch). Where the pre-fit
    also started the other parameters from random points (`prefit_rest_starts`), the best of
    the other answers and the best of each ranking's answers of those starts (`rest_ranks`)
    are all among them, as far as `count` allows, each a point the others are not (where a
    ranking's best is one already chosen, its next best): a criterion at a start does not
    tell which basin leads lower (on the linearised lateral gains each choice alone misled
    in some hidden sets, docs/search.md), the iterations on the problem do, and the best fit
    wins.

    Returns: (FitState of the N * count starts, their labels, pre-fit criteria (N,), rows
    sent to the problem, rows sent to the surrogate)."""
    n, p = origin.shape
    u_pre, c_pre, pre_rows = prefit(surrogate, origin, settings, free, rest, problem)
    others = rest_answers(settings, free, rest)
    cand = np.concatenate([u_pre, origin[:, None]], axis=1)                 # (N, K + 1, P)
    width = cand.shape[1]
    ranks = rest_ranks(settings) if others else ()
    group = np.zeros(width, int)               # 0: the starts' answers and the start itself
    if others:                                 # 1, 2: the other parameters' starts by ranking
        group[width - 1 - others:width - 1] = 1 + np.arange(others) // (others // len(ranks))
    ev = problem.evaluate(cand.reshape(-1, p), np.repeat(np.arange(n), width))
    crit = np.where(ev.diverged, np.inf, ev.criterion).reshape(n, width)
    pick = np.empty((n, count), int)
    for i in range(n):
        order = list(np.argsort(crit[i], kind="stable"))
        first = []
        if others and count >= 2:
            # each group's best that is not a point already chosen: the two rankings often
            # keep the same start, and a fit from the same point follows the same path
            for g in range(1 + len(ranks)):
                j = next((j for j in order if group[j] == g and not any(
                    np.array_equal(cand[i, j], cand[i, k]) for k in first)), None)
                if j is not None:
                    first.append(j)
            first = first[:count]
        first = sorted(first, key=order.index)
        pick[i] = (first + [j for j in order if j not in first])[:count]
    flat = (np.arange(n)[:, None] * width + pick).reshape(-1)
    chosen = Evaluation(np.asarray(ev.residuals)[flat], np.asarray(ev.criterion)[flat],
                        np.asarray(ev.diverged)[flat])
    names = {0: "pre-fit"} | {1 + k: RANK_LABELS[how] for k, how in enumerate(ranks)}
    labels = tuple("start" if j == width - 1 else names[group[j]] for j in pick.reshape(-1))
    state = start_state(cand.reshape(-1, p)[flat], chosen, settings)
    # the problem's rows: this batch, and the pre-fit's of the starts ranked on the records
    ranked = n * settings.prefit_rest_starts if "records" in ranks else 0
    return state, labels, c_pre[:, 0], n * width + ranked, pre_rows
