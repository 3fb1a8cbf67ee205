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

from mjx_shm.model import names
from mjx_shm.search.grid import PairGrid

log = logging.getLogger(__name__)

INCUMBENT = -1          # node id of the incumbent row of a step
PASS_END = -1           # step id of the end-of-pass evaluations
PASS_END_LABEL = "pass_end"


# --- The evaluator interface (implemented by mjx_shm.search.evaluate.SimEvaluator). ---

@dataclass(frozen=True)
class EvalResult:
    """Criterion values of a batch of parameter vectors.

    Attributes:
      criterion: shape (N,) float; +inf where diverged.
      diverged: shape (N,) bool.
    """

    criterion: np.ndarray
    diverged: np.ndarray


class Evaluator(Protocol):
    """Simulates parameter vectors in one seat motion and scores them against the reference."""

    def evaluate(self, motion: str, thetas: np.ndarray) -> EvalResult:
        """thetas: shape (N, 32) in `names.PARAM_NAMES` order."""
        ...

    def fingerprint(self) -> str:
        """Hash of everything that affects results (model, sim settings, reference, criterion)."""
        ...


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
    """

    max_passes: int = 3
    abs_tol: float | None = None
    rel_tol: float | None = 0.01
    refine: bool = False
    refine_factor: float = 0.5

    def __post_init__(self):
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
        from mjx_shm.model.params import Params   # lazy: keeps the loop free of the model

        return Params.from_array(self.theta)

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
    keys = tuple(node_key(fingerprint, motion, t) for t in thetas)
    todo: dict[str, int] = {}
    for i, k in enumerate(keys):
        if k not in cache and k not in todo:
            todo[k] = i
    if todo:
        idx = np.fromiter(todo.values(), dtype=int)
        res = evaluator.evaluate(motion, thetas[idx])
        crit = np.asarray(res.criterion, dtype=float).reshape(-1)
        div = np.asarray(res.diverged, dtype=bool).reshape(-1)
        if crit.shape != (idx.size,) or div.shape != (idx.size,):
            raise ValueError(f"evaluator returned shapes {crit.shape}, {div.shape} "
                             f"for {idx.size} parameter vectors")
        div = div | ~np.isfinite(crit)     # NaN or inf also counts as diverged
        crit = np.where(div, np.inf, crit)
        for k, c, d in zip(todo, crit, div):
            cache.put(k, c, d)
    got = [cache.get(k) for k in keys]
    return (np.array([g[0] for g in got], dtype=float), np.array([g[1] for g in got], dtype=bool),
            keys, len(todo))


def choose(node_criteria: np.ndarray, incumbent_criterion: float) -> int:
    """Index of the best grid node, or `INCUMBENT` (rule in the module docstring)."""
    if node_criteria.size == 0:
        return INCUMBENT
    best = int(np.argmin(node_criteria))     # argmin: first (lowest index) of the minima
    if not node_criteria[best] < incumbent_criterion:
        return INCUMBENT
    return best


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
    theta = np.asarray(theta, dtype=float)
    nodes = grid.nodes()
    thetas = np.repeat(theta[None, :], grid.size + 1, axis=0)
    i_s, i_d = grid.indices
    thetas[:-1, i_s], thetas[:-1, i_d] = nodes[:, 0], nodes[:, 1]   # last row: the incumbent

    with tqdm(total=grid.size + 1, unit="node", leave=False, disable=not progress,
              desc=f"  {grid.motion} {grid.label}") as bar:
        crit, div, keys, n_eval = _evaluate(evaluator, fingerprint, grid.motion, thetas, cache)
        bar.update(grid.size + 1)
        bar.set_postfix(skipped=grid.size + 1 - n_eval)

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


def _pass_end(evaluator, fingerprint, theta, motions, cache, pass_index, previous_total):
    records, criteria, n_eval = [], {}, 0
    for m in motions:
        crit, div, keys, n = _evaluate(evaluator, fingerprint, m, theta[None, :], cache)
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

    summary, n_eval = _pass_end(evaluator, fp, theta, motions, cache, 0, None)
    passes, steps = [summary], []
    n_evaluated, n_skipped = n_eval, len(motions) - n_eval
    if on_pass_done:
        on_pass_done(summary)
    stop = "max_passes"
    for p in range(1, settings.max_passes + 1):
        with tqdm(total=sum(g.size + 1 for g in grids), unit="node", disable=not progress,
                  desc=f"pass {p}/{settings.max_passes}") as bar:
            for i, grid in enumerate(grids):
                res = search_pair(evaluator, theta, grid, cache=cache, fingerprint=fp,
                                  pass_index=p, step=i, progress=progress)
                theta = res.theta_after
                steps.append(res)
                n_evaluated += res.n_evaluated
                n_skipped += res.n_skipped
                bar.update(grid.size + 1)
                bar.set_postfix(pair=grid.label, crit=f"{res.criterion_after:.4g}",
                                skipped=n_skipped)
                if on_grid_done:
                    on_grid_done(res)
        previous = passes[-1].total
        summary, n_eval = _pass_end(evaluator, fp, theta, motions, cache, p, previous)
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
            last = steps[-len(grids):]
            grids = [_refined(g, s, settings.refine_factor) for g, s in zip(grids, last)]
    return SearchResult(theta=theta, passes=tuple(passes), steps=tuple(steps), stop_reason=stop,
                        n_evaluated=n_evaluated, n_skipped=n_skipped)


def _refined(grid: PairGrid, step: StepResult, factor: float) -> PairGrid:
    i_s, i_d = grid.indices
    return grid.refine_around((step.theta_after[i_s], step.theta_after[i_d]), factor)

