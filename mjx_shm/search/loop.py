"""The iterative two-parameter grid search (Sec 3.4, with the loop proposed in Sec 6.1).

One *pass* walks the pairs in order (Table 3-3: vertical, then fore-aft, then lateral).
One *step* evaluates one pair's grid in its seat motion with every other parameter
held at the incumbent, and moves the incumbent to the best node. After each pass every
motion's criterion is evaluated at the pass's parameters; the loop stops when the
total (sum over motions) changes by less than a tolerance, or at the pass limit.

Choice rule of a step (`choose`): the incumbent itself is evaluated with the grid, so
a step never worsens its own motion's criterion. The incumbent is kept when no node
is strictly better (ties keep it); otherwise the lowest node index among the minima
wins (stiffness-major order, `grid.PairGrid`). Non-finite criteria count as
diverged and score +inf; when every node and the incumbent diverge the incumbent is
kept and the step is flagged.

This module knows nothing about files: a `NodeCache` skips nodes already evaluated
and hooks (`on_grid_done`, `on_pass_done`) let the runner persist results.
"""

from __future__ import annotations

import hashlib
import logging
import math
from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import numpy as np
from tqdm.auto import tqdm

from mjx_shm.model import names, params as params_lib
from mjx_shm.search.grid import PairGrid

log = logging.getLogger(__name__)

INCUMBENT = -1          # node id of the incumbent row of a step
PASS_END = -1           # step id of the end-of-pass evaluations
PASS_END_LABEL = "pass_end"
SCHEDULES = ("sequential", "concurrent")


# --- The evaluator interface (implemented by mjx_shm.search.evaluate.SimEvaluator). ---

@dataclass(frozen=True)
class EvalResult:
    """Criterion values of a batch of parameter vectors.

    Attributes:
      criterion: shape (N,) float; +inf where diverged.
      diverged: shape (N,) bool.
      screened: shape (N,) bool or None: rows a screen chose not to simulate
        (`search.linear.ScreenEvaluator`): criterion +inf without having diverged.
    """

    criterion: np.ndarray
    diverged: np.ndarray
    screened: np.ndarray | None = None


class Evaluator(Protocol):
    """Simulates parameter vectors in one seat motion and scores them against the reference."""

    def evaluate(self, motion: str, thetas: np.ndarray) -> EvalResult:
        """thetas: shape (N, 32) in `names.PARAM_NAMES` order."""
        ...

    def fingerprint(self) -> str:
        """Hash of everything that affects results (model, sim settings, reference, criterion)."""
        ...

    # Optional: evaluate_many(requests: list[(motion, thetas)]) -> list[EvalResult] runs
    # several motions' batches as one simulation (used for end-of-pass checks and concurrent
    # rounds); without it they are evaluated one after another.


# --- Node keys and the cache. -------------------------------------------------------

def node_key(fingerprint: str, motion: str, theta: np.ndarray) -> str:
    """Resume key of one evaluation: hash of fingerprint, motion and the rounded vector.

    Values are rounded to 12 significant digits so that a vector rebuilt from parquet
    or YAML (or by slightly different arithmetic) finds its stored result.
    """
    text = ",".join(f"{float(x) + 0.0:.11e}" for x in np.asarray(theta, float).reshape(-1))
    return hashlib.sha256(f"{fingerprint}|{motion}|{text}".encode()).hexdigest()[:24]


class NodeCache:
    """Finished evaluations by node key: key -> (criterion, diverged).

    The store fills one from nodes.parquet to resume; `search` also uses one to
    avoid evaluating the same vector twice in a run (e.g. the incumbent of a step is
    the previous step's chosen node when both steps are in the same motion).
    """

    def __init__(self, entries: dict[str, tuple[float, bool]] | None = None):
        self._data: dict[str, tuple[float, bool]] = dict(entries or {})

    def __contains__(self, key: str) -> bool:
        return key in self._data

    def __len__(self) -> int:
        return len(self._data)

    def get(self, key: str) -> tuple[float, bool] | None:
        return self._data.get(key)

    def put(self, key: str, criterion: float, diverged: bool) -> None:
        self._data[key] = (float(criterion), bool(diverged))


# --- Settings and results. ----------------------------------------------------------

@dataclass(frozen=True)
class SearchSettings:
    """Loop settings (YAML `loop:`).

    Attributes:
      max_passes: pass limit (>= 1).
      abs_tol: stop when |total change| < abs_tol (None: not used).
      rel_tol: stop when |total change| / |previous total| < rel_tol (None: not used).
      refine: refine each grid around its chosen node between passes.
      refine_factor: `grid.Axis.refine_around` factor (0.5 halves the step).
      schedule: "sequential" walks the pairs in order, each grid at the parameters the
        previous grids chose (the thesis's procedure). "concurrent" runs the motions' chains
        side by side (Sec 3.1: each parameter mostly affects one motion): round r evaluates
        the r-th grid of every motion in one batch, each chain at its own choices and at the
        other chains' values from the start of the pass; the chains' choices are merged at
        the end of the pass. Fewer evaluation rounds (on a GPU, where a grid is latency-
        bound, ~the longest chain instead of all grids), but NOT the same search path as
        "sequential": a grid does not see the other motions' choices of the same pass.
    """

    max_passes: int = 3
    abs_tol: float | None = None
    rel_tol: float | None = 0.01
    refine: bool = False
    refine_factor: float = 0.5
    schedule: str = "sequential"

    def __post_init__(self):
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if int(self.max_passes) != self.max_passes or self.max_passes < 1:
            raise ValueError(f"max_passes must be an integer >= 1, got {self.max_passes}")
        for key in ("abs_tol", "rel_tol"):
            tol = getattr(self, key)
            if tol is not None and not tol >= 0:
                raise ValueError(f"{key} must be >= 0 or None, got {tol}")
        if not 0 < self.refine_factor < 1:
            raise ValueError(f"refine_factor must be in (0, 1), got {self.refine_factor}")


@dataclass(frozen=True)
class NodeRecords:
    """Rows of one evaluation batch (a step's grid plus incumbent, or one pass-end check).

    Attributes:
      pass_index: 0 for the start evaluation, then 1, 2, ...
      step: pair index in the pass, or `PASS_END`.
      pair: pair label ("Sp/Ds") or `PASS_END_LABEL`.
      motion: seat motion evaluated.
      node: shape (M,) int, grid node id or `INCUMBENT`.
      thetas: shape (M, 32).
      criterion: shape (M,) float, +inf where diverged.
      diverged, chosen, is_incumbent: shape (M,) bool.
      keys: M node keys.
    """

    pass_index: int
    step: int
    pair: str
    motion: str
    node: np.ndarray
    thetas: np.ndarray
    criterion: np.ndarray
    diverged: np.ndarray
    chosen: np.ndarray
    is_incumbent: np.ndarray
    keys: tuple[str, ...]


@dataclass(frozen=True)
class StepResult:
    """Outcome of one pair's grid (`search_pair`).

    Attributes:
      grid: the grid searched.
      theta_before, theta_after: shape (32,).
      criterion_before, criterion_after: the motion's criterion at those vectors.
      chosen_node: grid node id, or `INCUMBENT` when the incumbent was kept.
      n_diverged: diverged grid nodes.
      all_diverged: every node and the incumbent diverged (incumbent kept).
      boundary: notes when the chosen values lie on or outside the grid's edges.
      n_evaluated, n_skipped: nodes sent to the evaluator / found in the cache.
      records: the rows (grid nodes first, incumbent last).
    """

    pass_index: int
    step: int
    grid: PairGrid
    theta_before: np.ndarray
    theta_after: np.ndarray
    criterion_before: float
    criterion_after: float
    chosen_node: int
    n_diverged: int
    all_diverged: bool
    boundary: tuple[str, ...]
    n_evaluated: int
    n_skipped: int
    records: NodeRecords


@dataclass(frozen=True)
class PassSummary:
    """Criteria after a pass (pass 0: at the start vector).

    Attributes:
      pass_index: 0, 1, 2, ...
      theta: shape (32,), the parameters after the pass.
      criteria: motion -> criterion.
      total: sum of `criteria`.
      change: total minus the previous pass's total (None for pass 0).
      records: one `NodeRecords` per motion.
      n_evaluated: how many of them were sent to the evaluator (the rest were cached).
    """

    pass_index: int
    theta: np.ndarray
    criteria: dict[str, float]
    total: float
    change: float | None
    records: tuple[NodeRecords, ...]
    n_evaluated: int = 0


@dataclass(frozen=True)
class SearchResult:
    """Outcome of `search`.

    Attributes:
      theta: shape (32,), the final parameters in `names.PARAM_NAMES` order.
      passes: pass 0 (start) and every pass run.
      steps: every step of every pass.
      stop_reason: "abs_tol", "rel_tol" or "max_passes".
      n_evaluated, n_skipped: totals over the run.
    """

    theta: np.ndarray
    passes: tuple[PassSummary, ...]
    steps: tuple[StepResult, ...]
    stop_reason: str
    n_evaluated: int
    n_skipped: int

    @property
    def values(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(names.PARAM_NAMES, self.theta)}

    @property
    def criteria(self) -> dict[str, float]:
        return dict(self.passes[-1].criteria)

    def params(self):
        """The final parameters as a `mjx_shm.model.params.Params`."""
        return params_lib.Params.from_array(self.theta)

    def records(self) -> list[NodeRecords]:
        """All rows in run order: each pass's end check after its steps."""
        out = list(self.passes[0].records)
        for p in self.passes[1:]:
            out += [s.records for s in self.steps if s.pass_index == p.pass_index]
            out += list(p.records)
        return out


# --- Evaluation through the cache. --------------------------------------------------

def _evaluate(evaluator: Evaluator, fingerprint: str, motion: str, thetas: np.ndarray,
              cache: NodeCache) -> tuple[np.ndarray, np.ndarray, tuple[str, ...], int]:
    """Criterion and divergence of `thetas` (M, 32), evaluating only keys not in `cache`.

    Returns (criterion (M,), diverged (M,), keys, number evaluated).
    """
    return _evaluate_many(evaluator, fingerprint, [(motion, thetas)], cache)[0]


def _evaluate_many(evaluator: Evaluator, fingerprint: str, requests, cache: NodeCache):
    """`_evaluate` of several (motion, thetas) requests, the uncached rows of all of them
    sent to the evaluator at once (`evaluate_many` where it has one)."""
    keys, todo = [], []          # todo: per request, its uncached keys -> row index
    for motion, thetas in requests:
        ks = tuple(node_key(fingerprint, motion, t) for t in thetas)
        seen: dict[str, int] = {}
        for i, k in enumerate(ks):
            if k not in cache and k not in seen and not any(k in t for t in todo):
                seen[k] = i
        keys.append(ks)
        todo.append(seen)
    pending = [(motion, thetas[np.fromiter(seen.values(), dtype=int)], seen)
               for (motion, thetas), seen in zip(requests, todo) if seen]
    if pending:
        batch = [(m, th) for m, th, _ in pending]
        many = getattr(evaluator, "evaluate_many", None)
        results = (many(batch) if many is not None
                   else [evaluator.evaluate(m, th) for m, th in batch])
        for (m, th, seen), res in zip(pending, results):
            crit = np.asarray(res.criterion, dtype=float).reshape(-1)
            div = np.asarray(res.diverged, dtype=bool).reshape(-1)
            if crit.shape != (th.shape[0],) or div.shape != (th.shape[0],):
                raise ValueError(f"evaluator returned shapes {crit.shape}, {div.shape} "
                                 f"for {th.shape[0]} parameter vectors")
            # NaN or inf also counts as diverged, unless a screen left the row out
            skip = (np.zeros_like(div) if res.screened is None
                    else np.asarray(res.screened, dtype=bool).reshape(-1))
            div = div | (~np.isfinite(crit) & ~skip)
            crit = np.where(div, np.inf, crit)
            for k, c, d in zip(seen, crit, div):
                cache.put(k, c, d)
    out = []
    for ks, seen in zip(keys, todo):
        got = [cache.get(k) for k in ks]
        out.append((np.array([g[0] for g in got], dtype=float),
                    np.array([g[1] for g in got], dtype=bool), ks, len(seen)))
    return out


def choose(node_criteria: np.ndarray, incumbent_criterion: float) -> int:
    """Index of the best grid node, or `INCUMBENT` (rule in the module docstring)."""
    if node_criteria.size == 0:
        return INCUMBENT
    best = int(np.argmin(node_criteria))     # argmin: first (lowest index) of the minima
    if not node_criteria[best] < incumbent_criterion:
        return INCUMBENT
    return best


def grid_thetas(theta: np.ndarray, grid: PairGrid) -> np.ndarray:
    """Rows of one step: every grid node with the other parameters at `theta`, then the
    incumbent `theta` itself (last row). Shape (grid.size + 1, 32)."""
    theta = np.asarray(theta, dtype=float)
    thetas = np.repeat(theta[None, :], grid.size + 1, axis=0)
    i_s, i_d = grid.indices
    nodes = grid.nodes()
    thetas[:-1, i_s], thetas[:-1, i_d] = nodes[:, 0], nodes[:, 1]
    return thetas


def search_pair(evaluator: Evaluator, theta: np.ndarray, grid: PairGrid, *,
                cache: NodeCache | None = None, fingerprint: str | None = None,
                pass_index: int = 1, step: int = 0, progress: bool = False) -> StepResult:
    """One step: evaluate `grid` (plus the incumbent `theta`) and move to the best node.

    Args:
      evaluator: see `Evaluator`.
      theta: shape (32,), the incumbent.
      grid: the pair's grid; its motion's criterion is minimised.
      cache: finished evaluations (updated in place); None for a fresh one.
      fingerprint: `evaluator.fingerprint()`, passed in to avoid recomputing it.
      pass_index, step: recorded with the rows.
      progress: show a tqdm bar for the grid.

    Returns:
      The `StepResult`.
    """
    cache = NodeCache() if cache is None else cache
    fingerprint = evaluator.fingerprint() if fingerprint is None else fingerprint
    thetas = grid_thetas(theta, grid)
    with tqdm(total=grid.size + 1, unit="node", leave=False, disable=not progress,
              desc=f"  {grid.motion} {grid.label}") as bar:
        evaluated = _evaluate(evaluator, fingerprint, grid.motion, thetas, cache)
        bar.update(grid.size + 1)
        bar.set_postfix(skipped=grid.size + 1 - evaluated[3])
    return _step_result(grid, thetas, *evaluated, pass_index=pass_index, step=step)


def _step_result(grid: PairGrid, thetas: np.ndarray, crit: np.ndarray, div: np.ndarray,
                 keys: tuple[str, ...], n_eval: int, *, pass_index: int,
                 step: int) -> StepResult:
    """The step's choice (`choose`) and records, from its evaluated rows (`grid_thetas`)."""
    theta = thetas[-1].copy()
    i_s, i_d = grid.indices
    chosen = choose(crit[:-1], crit[-1])
    row = grid.size if chosen == INCUMBENT else chosen
    all_div = bool(div.all())
    after = thetas[row].copy()
    boundary = grid.boundary(after[i_s], after[i_d])
    where = f"pass {pass_index} step {step} {grid.motion} {grid.label}"
    if all_div:
        log.warning("%s: every node diverged; incumbent kept", where)
    elif div[:-1].any():
        log.info("%s: %d of %d nodes diverged", where, int(div[:-1].sum()), grid.size)
    if boundary:
        log.warning("%s: chosen %s", where, "; ".join(boundary))

    flags = np.zeros(grid.size + 1, dtype=bool)
    chosen_flags = flags.copy()
    chosen_flags[row] = True
    is_inc = flags.copy()
    is_inc[-1] = True
    records = NodeRecords(
        pass_index=pass_index, step=step, pair=grid.label, motion=grid.motion,
        node=np.append(np.arange(grid.size), INCUMBENT), thetas=thetas, criterion=crit,
        diverged=div, chosen=chosen_flags, is_incumbent=is_inc, keys=keys)
    return StepResult(
        pass_index=pass_index, step=step, grid=grid, theta_before=theta, theta_after=after,
        criterion_before=float(crit[-1]), criterion_after=float(crit[row]), chosen_node=chosen,
        n_diverged=int(div[:-1].sum()), all_diverged=all_div, boundary=boundary,
        n_evaluated=n_eval, n_skipped=len(keys) - n_eval, records=records)


def pass_end(evaluator: Evaluator, fingerprint: str, theta: np.ndarray, motions, cache: NodeCache,
             pass_index: int, previous_total: float | None) -> tuple[PassSummary, int]:
    """Every motion's criterion at `theta` (one simulation batch, cached rows skipped): the
    `PassSummary` of pass `pass_index` and how many rows were evaluated. Used by every
    strategy to record its passes."""
    records, criteria, n_eval = [], {}, 0
    # All motions in one simulation batch.
    many = _evaluate_many(evaluator, fingerprint, [(m, theta[None, :]) for m in motions], cache)
    for m, (crit, div, keys, n) in zip(motions, many):
        n_eval += n
        criteria[m] = float(crit[0])
        records.append(NodeRecords(
            pass_index=pass_index, step=PASS_END, pair=PASS_END_LABEL, motion=m,
            node=np.array([INCUMBENT]), thetas=theta[None, :].copy(), criterion=crit,
            diverged=div, chosen=np.zeros(1, bool), is_incumbent=np.ones(1, bool), keys=keys))
    total = float(sum(criteria.values()))
    change = None if previous_total is None else total - previous_total
    summary = PassSummary(pass_index, theta.copy(), criteria, total, change, tuple(records), n_eval)
    return summary, n_eval


def _converged(summary: PassSummary, previous_total: float,
               settings: SearchSettings) -> str | None:
    change = summary.change
    if change is None or not math.isfinite(change):   # inf totals never count as converged
        return None
    if settings.abs_tol is not None and abs(change) < settings.abs_tol:
        return "abs_tol"
    if settings.rel_tol is not None and previous_total != 0 \
            and abs(change) / abs(previous_total) < settings.rel_tol:
        return "rel_tol"
    return None


def search(evaluator: Evaluator, start_theta: np.ndarray, pairs: Sequence[PairGrid],
           settings: SearchSettings = SearchSettings(), *, cache: NodeCache | None = None,
           on_grid_done: Callable[[StepResult], None] | None = None,
           on_pass_done: Callable[[PassSummary], None] | None = None,
           progress: bool = True) -> SearchResult:
    """The iterative pair search (module docstring).

    Args:
      evaluator: see `Evaluator`.
      start_theta: shape (32,), the start parameters.
      pairs: grids in tuning order.
      settings: loop settings.
      cache: finished evaluations to skip (updated in place); None for a fresh one.
      on_grid_done: called after every step (also for steps served from the cache).
      on_pass_done: called after every pass's end check, pass 0 (the start) included.
      progress: tqdm bars per pass and per grid.

    Returns:
      The `SearchResult`. The criteria summed are those of the motions that appear in
      `pairs` (in order of first appearance).
    """
    if not pairs:
        raise ValueError("no pairs to search")
    theta = np.asarray(start_theta, dtype=float).reshape(-1).copy()
    if theta.shape != (len(names.PARAM_NAMES),):
        raise ValueError(f"start parameters have shape {theta.shape}, expected (32,)")
    cache = NodeCache() if cache is None else cache
    fp = evaluator.fingerprint()
    motions = tuple(dict.fromkeys(g.motion for g in pairs))
    grids = list(pairs)

    summary, n_eval = pass_end(evaluator, fp, theta, motions, cache, 0, None)
    passes, steps = [summary], []
    n_evaluated, n_skipped = n_eval, len(motions) - n_eval
    if on_pass_done:
        on_pass_done(summary)
    stop = "max_passes"
    if settings.schedule == "concurrent":
        check_concurrent(grids)
    for p in range(1, settings.max_passes + 1):
        with tqdm(total=sum(g.size + 1 for g in grids), unit="node", disable=not progress,
                  desc=f"pass {p}/{settings.max_passes}") as bar:
            def done(res):
                nonlocal n_evaluated, n_skipped
                steps.append(res)
                n_evaluated += res.n_evaluated
                n_skipped += res.n_skipped
                bar.update(res.grid.size + 1)
                bar.set_postfix(pair=res.grid.label, crit=f"{res.criterion_after:.4g}",
                                skipped=n_skipped)
                if on_grid_done:
                    on_grid_done(res)

            if settings.schedule == "concurrent":
                theta = _concurrent_pass(evaluator, fp, theta, grids, cache, p, done)
            else:
                for i, grid in enumerate(grids):
                    res = search_pair(evaluator, theta, grid, cache=cache, fingerprint=fp,
                                      pass_index=p, step=i, progress=progress)
                    theta = res.theta_after
                    done(res)
        previous = passes[-1].total
        summary, n_eval = pass_end(evaluator, fp, theta, motions, cache, p, previous)
        n_evaluated += n_eval
        n_skipped += len(motions) - n_eval
        passes.append(summary)
        log.info("pass %d: total %.6g (change %+.3g) %s", p, summary.total, summary.change,
                 {m: round(c, 6) for m, c in summary.criteria.items()})
        if on_pass_done:
            on_pass_done(summary)
        reason = _converged(summary, previous, settings)
        if reason:
            stop = reason
            break
        if settings.refine and p < settings.max_passes:
            last = sorted(steps[-len(grids):], key=lambda r: r.step)   # grid order
            grids = [_refined(g, s, settings.refine_factor) for g, s in zip(grids, last)]
    return SearchResult(theta=theta, passes=tuple(passes), steps=tuple(steps), stop_reason=stop,
                        n_evaluated=n_evaluated, n_skipped=n_skipped)


def _refined(grid: PairGrid, step: StepResult, factor: float) -> PairGrid:
    i_s, i_d = grid.indices
    return grid.refine_around((step.theta_after[i_s], step.theta_after[i_d]), factor)


def check_concurrent(pairs: Sequence[PairGrid]) -> None:
    """The "concurrent" schedule needs each parameter searched in one motion only.

    Raises:
      ValueError: naming the parameter and its motions.
    """
    owner: dict[str, str] = {}
    for g in pairs:
        for name in g.names:
            if owner.setdefault(name, g.motion) != g.motion:
                raise ValueError(f"schedule concurrent: {name} is searched in both "
                                 f"{owner[name]} and {g.motion} motion; give each parameter "
                                 f"to one motion or use schedule: sequential")


def _concurrent_pass(evaluator, fingerprint, theta, grids, cache, pass_index, done):
    """One pass of the "concurrent" schedule (`SearchSettings`); returns the merged theta."""
    chains: dict[str, list[tuple[int, PairGrid]]] = {}
    for i, g in enumerate(grids):
        chains.setdefault(g.motion, []).append((i, g))
    current = {m: theta.copy() for m in chains}
    for r in range(max(len(c) for c in chains.values())):
        rnd = [(m, c[r]) for m, c in chains.items() if r < len(c)]
        rows = [grid_thetas(current[m], g) for m, (_, g) in rnd]
        evaluated = _evaluate_many(evaluator, fingerprint,
                                   [(g.motion, th) for (_, (_, g)), th in zip(rnd, rows)], cache)
        for (m, (i, g)), th, ev in zip(rnd, rows, evaluated):
            res = _step_result(g, th, *ev, pass_index=pass_index, step=i)
            current[m] = res.theta_after
            done(res)
    merged = theta.copy()
    for m, chain in chains.items():
        idx = [k for _, g in chain for k in g.indices]
        merged[idx] = current[m][idx]
    return merged
