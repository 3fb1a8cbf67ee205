"""The `least_squares` strategy of a sweep: the problem it fits, and its run under the store.

`search.least_squares` is the strategy (pure, no simulation, no files); this module gives it
its problem, built from the sweep's evaluator (`GainsProblem`: the criterion's weighted
residuals and the sweep's own total criterion of the same simulations; the criterion's noise
from excitation draws, `identify.excitation`, requests with their own signal seeds to the
evaluator's simulation), and records its iterations as the sweep's passes (pass i: the best
point after iteration i, every motion's criterion, the end-of-pass rows of nodes.parquet), so
the store, the report and a resume work as for the pair-wise search.

Resume: the strategy's state after every iteration is saved in fit_state.json (atomically);
a resumed run continues from it (the iterations are deterministic, so the path is the same as
an uninterrupted run's).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np

from mjx_shm.criterion import reference as reference_lib
from mjx_shm.criterion import residuals as residuals_lib
from mjx_shm.identify import excitation as excitation_lib
from mjx_shm.model import names
from mjx_shm.search import evaluate, least_squares
from mjx_shm.search.grid import PairGrid
from mjx_shm.response import linear_pool
from mjx_shm.search.linear import LinearEvaluator
from mjx_shm.search.loop import NodeCache, SearchResult, node_key, pass_end
from mjx_shm.search.space import LogSpace
from mjx_shm.simulate.engines.native import NativeUnavailable

log = logging.getLogger(__name__)

FIT_STATE = "fit_state.json"


def grid_space(pairs: Sequence[PairGrid]) -> LogSpace:
    """The free parameters of `pairs` (each once, in order) with bounds the ranges of their
    grids (the smallest and largest node) and steps their grids' smallest spacing."""
    axes = {}
    for g in pairs:
        for axis in (g.stiffness, g.damping):
            values = np.asarray(axis.values, float)
            lo, hi = axes.get(axis.name, (np.inf, -np.inf, ()))[:2]
            step = float(np.min(np.diff(values))) if values.size > 1 else max(abs(values[0]), 1.0)
            axes[axis.name] = (min(lo, values.min()), max(hi, values.max()), (step,))
    free = tuple(dict.fromkeys(n for g in pairs for n in g.names))
    return LogSpace.of(free, {n: axes[n] for n in free})


def motion_blocks(lay: residuals_lib.ResidualLayout, motions: Sequence[str],
                  space: LogSpace) -> least_squares.Blocks:
    """The residuals of each motion and the parameters that can move them: all, except the
    midline joints' roll and yaw in the motions of the body's plane of symmetry
    (`names.ANTISYMMETRIC_PARAMS`, `names.SYMMETRIC_MOTIONS`), whose columns of the Jacobian
    are then exactly 0 instead of round-off, and whose rows are not simulated in those
    motions (12 of the 32 parameters of sweeps/thesis.yaml: a quarter of a Jacobian's
    records)."""
    motion_of = lay.channels["motion"].to_numpy()
    inert = np.isin(np.array(space.names), names.ANTISYMMETRIC_PARAMS)
    rows = np.stack([motion_of == m for m in motions])
    moves = np.stack([~inert if m in names.SYMMETRIC_MOTIONS else np.ones_like(inert)
                      for m in motions])
    return least_squares.Blocks(rows, moves)


class GainsProblem:
    """`least_squares.Problem` over a simulator-backed evaluator (`evaluate.SimEvaluator`).

    Args:
      evaluator: has `gains_many`, `settings`, `freqs`.
      space: the free parameters.
      base: (32,) values of the parameters that are not free.
      references: one per fit group; `fit_reference[i]` says which one fit i is scored on.
      motions: the motions whose criteria are summed (the sweep's pairs' motions).
      criterion, g_ref, band: the sweep's criterion.
      noise_draws: excitation draws for `noise` (0: noise 0).
      cache, fingerprint: where every evaluated row's per-motion criterion is put (the sweep's
        `NodeCache`, so the end-of-pass checks of the iterates are served from it); only
        when there is one reference.
    """

    def __init__(self, evaluator, space: LogSpace, base, references, fit_reference,
                 motions, criterion: str, g_ref=None, band=evaluate.BAND, noise_draws: int = 0,
                 cache: NodeCache | None = None, fingerprint: str | None = None):
        self.evaluator, self.space = evaluator, space
        self.base = np.asarray(base, float)
        self.motions = tuple(motions)
        self.fit_reference = np.asarray(fit_reference, int)
        freqs = evaluator.freqs
        self.layouts = [residuals_lib.layout(ref, freqs, self.motions, criterion, band, g_ref)
                        for ref in references]
        self.ref = [{m: np.asarray(reference_lib.reference_arrays(ref, m, freqs, band=band))
                     for m in self.motions} for ref in references]
        self.references = list(references)
        self._criterion = evaluate.criterion_function(criterion, freqs, band, g_ref)
        self.noise_draws = int(noise_draws)
        self.cache, self.fingerprint = cache, fingerprint
        self.n_simulated = 0
        self.blocks = motion_blocks(self.layouts[0], self.motions, space)

    def thetas(self, u) -> np.ndarray:
        return self.space.embed(np.atleast_2d(u), self.base)

    def _score(self, gains: dict, diverged: np.ndarray, group: np.ndarray):
        """(residuals (M, R), per-motion criteria {m: (M,)}) of rows scored on references
        `group` (M,)."""
        m_rows = len(diverged)
        r = np.full((m_rows, self.layouts[0].size), np.nan)
        per = {m: np.full(m_rows, np.inf) for m in self.motions}
        for k in np.unique(group):
            rows = np.flatnonzero(group == k)
            part = {m: g[rows] for m, g in gains.items()}
            r[rows] = self.layouts[k].residuals(part)
            for m in self.motions:
                g = evaluate.bucket_rows(part[m])
                c = np.asarray(self._criterion(g, self.ref[k][m], m), float)[:len(rows)]
                per[m][rows] = np.where(diverged[rows] | ~np.isfinite(c), np.inf, c)
        return r, per

    def evaluate(self, u, fit, need=None) -> least_squares.Evaluation:
        """The rows u (M, P) of fits `fit`; `need` (M, B) bool: the motions (`blocks`) each row
        must give (default all), the others not simulated (their residuals nan, the row's
        criterion +inf)."""
        thetas = self.thetas(u)
        m_rows = len(thetas)
        need = (np.ones((m_rows, len(self.motions)), bool) if need is None
                else np.asarray(need, bool))
        asked = [b for b in range(len(self.motions)) if need[:, b].any()]
        many = dict(zip(asked, self.evaluator.gains_many(
            [(self.motions[b], thetas[need[:, b]]) for b in asked])))
        self.n_simulated += int(need.sum())
        shape = next(iter(many.values()))[0].gain.shape[1:] if many else ()
        gains, by_motion = {}, {}
        for b, m in enumerate(self.motions):
            if b in many and need[:, b].all():     # the usual case: the gains as simulated
                gains[m], by_motion[m] = np.asarray(many[b][0].gain), np.asarray(many[b][1], bool)
                continue
            gains[m] = np.full((m_rows,) + shape, np.nan)
            by_motion[m] = np.zeros(m_rows, bool)
            if b in many:
                g, d = many[b]
                gains[m][need[:, b]] = np.asarray(g.gain)
                by_motion[m][need[:, b]] = np.asarray(d, bool)
        diverged = np.any(list(by_motion.values()), axis=0)
        r, per = self._score(gains, diverged, self.fit_reference[np.asarray(fit, int)])
        if self.cache is not None and len(self.references) == 1:
            for b, m in enumerate(self.motions):
                rows = need[:, b]
                for theta, c, dv in zip(thetas[rows], per[m][rows], by_motion[m][rows]):
                    self.cache.put(node_key(self.fingerprint, m, theta), c, bool(dv))
        total = np.sum([per[m] for m in self.motions], axis=0)
        r = np.where(diverged[:, None], np.nan, r)
        return least_squares.Evaluation(r, np.where(diverged, np.inf, total), diverged)

    def noise(self, u) -> np.ndarray:
        """(N,) standard deviation of each fit's total criterion over `noise_draws` other
        excitation records (signal seeds of `excitation.draw_seeds`), at its point: requests
        with those seeds to the evaluator's own simulation, all in one batch."""
        u = np.atleast_2d(u)
        if self.noise_draws < 2:
            return np.zeros(len(u))
        seeds = excitation_lib.draw_seeds(self.evaluator.settings.signal_seed, self.noise_draws)
        thetas = self.thetas(u)                                                # (N, 32)
        many = self.evaluator.gains_many([(m, thetas, s) for s in seeds for m in self.motions])
        self.n_simulated += len(thetas) * len(seeds) * len(self.motions)
        per = len(self.motions)             # request j per + i: draw j, motion i, N rows

        def fit_major(xs):                  # M arrays (N, ...) -> (N M, ...), row n M + j
            return np.stack([np.asarray(x) for x in xs], axis=1).reshape(
                (-1,) + np.shape(xs[0])[1:])

        gains = {m: fit_major([g.gain for g, _ in many[i::per]])
                 for i, m in enumerate(self.motions)}                          # (N M, S, D, F)
        diverged = np.any([fit_major([d for _, d in many[i::per]]) for i in range(per)],
                          axis=0)                                              # (N M,)
        group = np.repeat(self.fit_reference[:len(u)], self.noise_draws)
        _, per_motion = self._score(gains, diverged, group)
        total = np.sum([per_motion[m] for m in self.motions], axis=0).reshape(len(u), -1)
        ok = np.isfinite(total)
        return np.array([float(np.std(t[k], ddof=1)) if k.sum() > 1 else 0.0
                         for t, k in zip(total, ok)])


class LinearSurrogate(NamedTuple):
    """The linearised model's problems for a least-squares fit (`linear_surrogate`).

    surrogate: the served motions' residuals (None: no pre-fit); free: (P,) bool, the
    parameters of the served motions' pairs; rest: every motion's residuals (None where the
    served motions are all); along: every motion's residuals for the steps along the
    linearised model, a growing linear mode not refused (`LinearEvaluator.max_growth`); rows:
    (R,) bool, the problem's residuals of the served motions; close: ends what it started.
    """

    surrogate: GainsProblem | None
    free: np.ndarray | None
    rest: GainsProblem | None
    along: GainsProblem | None
    rows: np.ndarray | None
    close: Callable[[], None]


NO_SURROGATE = LinearSurrogate(None, None, None, None, None, lambda: None)


def linear_surrogate(evaluator, problem: GainsProblem, criterion: str, g_ref,
                     pairs) -> LinearSurrogate:
    """The pre-fit's surrogate of `problem` (`search.surrogate.prefit`): the residuals of the
    motions the linearised model serves (`simulation.linear_motions`, by default fore-aft and
    vertical; docs/linear.md) with their gains from it (`search.linear.LinearEvaluator`),
    sharing the evaluator's settings, reference and simulation, linearised in the process's
    worker pool (`linear_pool.shared`: one per core, shared by fits side by side).

    Lateral motion is left out by default because there the linearised model is not the
    model at 0.3 m/s^2 (the backrest friction slips): on time-domain references of
    sweeps/thesis.yaml a pre-fit of all three motions put fewer of the vertical and fore-aft
    parameters in their truth's basin than one of those two motions alone (docs/search.md).
    The parameters of pairs in other motions stay at the start in the pre-fit (`free`).

    The other parameters are then fitted on every motion's linearised gains (`rest`: lateral
    included, where it is the small-amplitude limit), their basins no longer in question.

    The steps along the linearised model (`along`) take its curvature only, its values being
    corrected to the records at the fit's point: there a slowly growing linear mode (a set
    with several dampings at 0 has one where the records still have a steady state) does not
    make its gains useless, so it is not refused as in the pre-fit.

    Returns `NO_SURROGATE` where no motion is served or the linearised model cannot be built
    (no C compiler for its settling, with a warning): the fit then starts from the start set
    alone.
    """
    served = tuple(m for m in problem.motions if m in evaluator.settings.linear_motions)
    by_motion = {n: g.motion for g in pairs for n in g.names}
    free = np.array([by_motion.get(n) in served for n in problem.space.names])
    if not served or not free.any():
        log.info("least squares: no pre-fit (none of the motions %s is in "
                 "simulation.linear_motions %s)", ", ".join(problem.motions),
                 ", ".join(evaluator.settings.linear_motions))
        return NO_SURROGATE
    rows = problem.layouts[0].channels["motion"].isin(served).to_numpy()
    if isinstance(evaluator, LinearEvaluator) and served == problem.motions:
        # the problem is the linearised model
        return LinearSurrogate(problem, free, None, None, rows, lambda: None)
    settings = dataclasses.replace(evaluator.settings, method="linear",
                                   linear_motions=problem.motions)
    try:
        linear = LinearEvaluator(settings, evaluator.reference, criterion=criterion, g_ref=g_ref,
                                 band=evaluator.band, simulation=evaluator.sim, band_only=True,
                                 pool=linear_pool.shared(settings.sim_config()))
    except NativeUnavailable as err:
        log.warning("least squares: no pre-fit on the linearised model (%s); the fit starts "
                    "from the start set alone", err)
        return NO_SURROGATE
    steady = LinearEvaluator(settings, evaluator.reference, criterion=criterion, g_ref=g_ref,
                             band=evaluator.band, simulation=evaluator.sim, band_only=True,
                             pool=linear.pool, linearizer=linear.linearizer,
                             max_growth=float("inf"))
    surrogate, rest, along = (GainsProblem(ev, problem.space, problem.base, problem.references,
                                           problem.fit_reference, motions, criterion, g_ref,
                                           band=evaluator.band)
                              for ev, motions in ((linear, served), (linear, problem.motions),
                                                  (steady, problem.motions)))
    return LinearSurrogate(surrogate, free, rest, along, rows, linear.linearizer.close)


def _snapped(space: LogSpace, theta: np.ndarray) -> np.ndarray:
    """`theta` (32,) with free values within round-off of a bound set to the bound (log and
    exp leave 50000.00000000001 for a stiffness held at its upper bound 50000)."""
    out = np.array(theta, dtype=float)
    free = out[space.index]
    for bound in (space.lower, space.upper):
        near = np.abs(free - bound) <= 1e-9 * np.maximum(np.abs(bound), 1.0)
        free = np.where(near, bound, free)
    out[space.index] = free
    return out


# --- The strategy under the store. -----------------------------------------------------------

def _state_to_json(state: least_squares.FitState) -> dict:
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v)
            for k, v in state._asdict().items()}


def _state_from_json(d: dict) -> least_squares.FitState:
    arr = lambda k, t=float: np.asarray(d[k], dtype=t)          # noqa: E731
    return least_squares.FitState(arr("u"), arr("rss"), arr("criterion"), arr("lam"),
                                  arr("refused", int), tuple(d["stop"]), arr("best_u"),
                                  arr("best_criterion"), int(d["iteration"]))


def load_state(out: Path, key: str) -> least_squares.FitState | None:
    """The saved state of a run with the same `key` (definition and fingerprint), else None."""
    path = Path(out) / FIT_STATE
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return _state_from_json(data["state"]) if data.get("key") == key else None


def fit_sweep(config, evaluator, store, start: np.ndarray, cache: NodeCache,
              settings: least_squares.LeastSquaresSettings) -> SearchResult:
    """Runs the least-squares strategy for `config` and records it in `store`."""
    fp = evaluator.fingerprint()
    space = grid_space(config.pairs)
    motions = tuple(dict.fromkeys(g.motion for g in config.pairs))
    u0 = space.to_u(space.clip_theta(space.free_of(start)))
    n_fits = settings.starts
    # The criterion's noise over excitation draws is the question only where the reference's
    # excitation is not the model's own (`excitation.reference_relation`, as the identify
    # analysis decides its excitation term): a reference simulated with the model's own
    # records differs from it by its added noise alone, and every move stands (the labels of
    # the identifiability analysis then say which values that noise leaves undetermined).
    relation = excitation_lib.reference_relation(evaluator.reference, evaluator.settings)
    draws = settings.noise_draws if relation != "same" else 0
    # every fit fits the one reference (the pre-fit's other parameters' starts may add a fit
    # per ranking of them, `least_squares.rest_fits`)
    problem = GainsProblem(evaluator, space, start, [evaluator.reference],
                           np.zeros(n_fits + len(least_squares.rest_ranks(settings)), int),
                           motions, config.criterion.name, config.criterion.g_ref,
                           noise_draws=draws, cache=cache, fingerprint=fp)
    key = f"{config.definition_hash()}|{fp}"
    passes = []

    def record(theta, index):
        previous = passes[-1].total if passes else None
        summary, _ = pass_end(evaluator, fp, theta, motions, cache, index, previous)
        passes.append(summary)
        store.add_pass(summary)

    def on_iteration(state: least_squares.FitState):
        if state.iteration == 0:
            record(np.asarray(start, float), 0)                  # pass 0: the start set
        else:                                                    # pass i: best after iteration i
            best = int(np.argmin(state.best_criterion))
            record(_snapped(space, space.embed(state.best_u[best], start)), state.iteration)
        store.save_text(FIT_STATE, json.dumps({"key": key, "state": _state_to_json(state)}))

    done = store.manifest.get("fit") if store.previous_status == "finished" else None
    stored = store.stored_pass_thetas()
    if done and done.get("strategy") == "least_squares" and len(stored):
        # a finished fit of this definition: replayed from its stored rows, nothing simulated
        log.info("least squares: the fit in %s is finished; replaying it", store.out)
        for it, theta in enumerate(stored):
            record(theta, it)
        return SearchResult(theta=passes[-1].theta, passes=tuple(passes), steps=(),
                            stop_reason=done["stop_reason"], n_evaluated=0,
                            n_skipped=len(passes) * len(motions))
    resumed = load_state(store.out, key)
    if resumed is not None:
        log.info("least squares: resuming after iteration %d", resumed.iteration)
        # the stored passes of the iterations done are replayed from the cache
        for it, theta in enumerate(stored[:resumed.iteration + 1]):
            record(theta, it)
    log.info("least squares: %d free parameters (%s), %d start(s), %s", space.size,
             ", ".join(space.names), n_fits,
             f"{draws} excitation draws for the criterion's noise" if draws else
             "no noise draws (the reference shares the model's excitation)" if relation == "same"
             else "no noise draws")
    linear = (linear_surrogate(evaluator, problem, config.criterion.name,
                               config.criterion.g_ref, config.pairs)
              if settings.prefit_starts or settings.surrogate_steps else NO_SURROGATE)
    surrogate = linear.surrogate
    if surrogate is not None and resumed is None and settings.prefit_starts:
        log.info("least squares: pre-fit of %d start(s) on the linearised model's %s gains "
                 "(%d of %d parameters)", settings.prefit_starts,
                 " and ".join(surrogate.motions), int(linear.free.sum()), space.size)
    try:
        result = least_squares.fit(problem, u0, dataclasses.replace(settings, noise_draws=draws),
                                   on_iteration=on_iteration, state=resumed,
                                   surrogate=surrogate, surrogate_free=linear.free,
                                   surrogate_rest=linear.rest, surrogate_rows=linear.rows,
                                   surrogate_along=linear.along)
    finally:
        linear.close()
    theta = _snapped(space, space.embed(result.best_u, start))
    if not np.array_equal(theta, passes[-1].theta):              # the gate's answer
        record(theta, len(passes))
    kept = result.kept_at_start[result.best]
    if kept:
        log.info("least squares: kept at their start values (their moves did not beat the "
                 "criterion's noise %.3g): %s", result.noise[result.best], ", ".join(kept))
    store.note_fit({"strategy": "least_squares", "stop_reason": result.stop[result.best],
                    "noise": float(result.noise[result.best]), "kept_at_start": list(kept),
                    "free": list(space.names), "starts": n_fits,
                    "criterion_per_start": [float(c) for c in result.criterion],
                    "prefit_starts": settings.prefit_starts if surrogate is not None else 0,
                    "started_from": result.started_from[result.best]})
    (Path(store.out) / FIT_STATE).unlink(missing_ok=True)
    return SearchResult(theta=theta, passes=tuple(passes), steps=(),
                        stop_reason=result.stop[result.best], n_evaluated=problem.n_simulated,
                        n_skipped=0)
