"""Gradient refinement: Adam (optax) on the bounded parameters (`bounds.Bounds`) of the
differentiable objective (`objective.Objective`), from one or several starts (docs/refine.md).

The objective and its derivatives are `search.objective`, the transform `search.bounds`, the
settings `search.settings.RefineSettings`; a sweep's `refine:` step (history and best-vector
files) is `sweep.refine_step`. The names of those modules that callers used from here are
re-exported.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pandas as pd

from mjx_shm.model import names
from mjx_shm.search.bounds import Bounds
from mjx_shm.search.objective import Objective, make_value_and_grad
from mjx_shm.search.settings import RefineSettings

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class RefineResult:
    """Outcome of `refine`.

    Attributes:
      theta: (32,) best vector found over all starts and iterations.
      criterion: its objective value.
      history: one row per (start, iteration): `history_columns`.
      n_evaluations: objective evaluations (each with its gradient).
      wall_s: seconds, compilation included.
    """

    theta: np.ndarray
    criterion: float
    history: pd.DataFrame
    n_evaluations: int
    wall_s: float


def history_columns(motions: Sequence[str]) -> list[str]:
    return (["iteration", "start", "criterion", *[f"criterion_{m}" for m in motions],
             *names.PARAM_NAMES, "grad_norm", "learning_rate", "accepted", "wall_s"])


def start_points(theta0: np.ndarray, bounds: Bounds, n_starts: int, spread: float,
                 seed: int) -> np.ndarray:
    """(n_starts, P) z of the starts: theta0's z, then uniform within +-spread of it."""
    z0 = bounds.to_z(np.asarray(theta0)[bounds.index])
    rng = np.random.default_rng(seed)
    extra = z0 + rng.uniform(-spread, spread, size=(n_starts - 1, z0.size))
    return np.concatenate([z0[None], extra])


def refine(objective: Objective, theta0, settings: RefineSettings,
           on_history: Callable[[pd.DataFrame], None] | None = None,
           vg: Callable | None = None) -> RefineResult:
    """Minimise `objective.total` over `settings.params` with Adam on the bounded transform.

    Each iteration evaluates the objective and its gradient at the current z, records the row,
    and takes an Adam step. A step that lands on a diverged (or non-finite) point is undone
    and the start's learning rate halved. Starts run one after the other (unbatched jit is
    the fast path on CPU; bench/GRADIENTS.md).

    Args:
      objective: the criterion.
      theta0: (32,) start vector (fixed parameters keep its values).
      settings: see `RefineSettings`.
      on_history: called with the history so far after every iteration (the sweep step
        writes it to refine.parquet, `sweep.refine_step`); None: not called.
      vg: a compiled (value, grad) function of z to reuse (tests); None: built here.

    Returns:
      RefineResult.
    """
    t0 = time.perf_counter()
    bounds = Bounds.from_table(settings.params)
    base = jnp.asarray(np.asarray(theta0, dtype=float))
    if vg is None:
        vg = make_value_and_grad(objective, bounds, base, settings.mode)
    opt = optax.adam(1.0)                       # unit step; scaled per start below
    rows, n_eval = [], 0
    best = (np.inf, np.asarray(base))
    starts = start_points(np.asarray(base), bounds, settings.n_starts, settings.start_spread,
                          settings.seed)
    batched = settings.batch_starts
    if batched is None:
        batched = jax.default_backend() == "gpu" and settings.n_starts > 1
    if batched:
        return _refine_batched(objective, bounds, base, settings, starts, vg, on_history, t0)
    for s, z in enumerate(starts):
        z = jnp.asarray(z)
        state = opt.init(z)
        lr = settings.learning_rate
        prev = None                              # (z, state) before the last step
        for it in range(settings.iterations + 1):
            (value, per_motion), grad = vg(z)
            n_eval += 1
            value, grad, per_motion = float(value), np.asarray(grad), np.asarray(per_motion)
            ok = np.isfinite(value) and np.all(np.isfinite(grad))
            theta = np.asarray(bounds.embed(z, base))
            _record(rows, it, s, value, per_motion, objective.motions, theta, grad, lr, ok,
                    time.perf_counter() - t0)
            if ok and value < best[0]:
                best = (value, theta)
            if on_history is not None:
                on_history(pd.DataFrame(rows, columns=history_columns(objective.motions)))
            if it == settings.iterations:
                break
            if not ok:
                if prev is None:
                    break                        # the start itself diverged: nothing to do
                z, state = prev
                lr *= 0.5
                grad = prev_grad
            updates, new_state = opt.update(jnp.asarray(grad), state, z)
            prev, prev_grad = (z, state), grad
            z, state = z + lr * updates, new_state
    history = pd.DataFrame(rows, columns=history_columns(objective.motions))
    return RefineResult(theta=np.asarray(best[1]), criterion=float(best[0]), history=history,
                        n_evaluations=n_eval, wall_s=time.perf_counter() - t0)


def _refine_batched(objective, bounds, base, settings, starts, vg, on_history,
                    t0) -> RefineResult:
    """`refine` with all starts in one `jax.vmap`ped evaluation per iteration. Per start the
    same rules as the sequential loop: Adam state, learning rate, undo of a rejected step,
    and a start that diverges at its first point stops (its rows end there)."""
    opt = optax.adam(1.0)
    vg_all = jax.vmap(vg)
    n = len(starts)
    z = jnp.asarray(starts)
    state = jax.vmap(opt.init)(z)
    lr = np.full(n, settings.learning_rate)
    active = np.ones(n, dtype=bool)
    have_prev = np.zeros(n, dtype=bool)
    prev_z, prev_state, prev_grad = z, state, jnp.zeros_like(z)
    rows, n_eval, best = [], 0, (np.inf, np.asarray(base))
    pick = lambda mask, a, b: jax.tree_util.tree_map(     # noqa: E731 - per start: a or b
        lambda x, y: jnp.where(mask.reshape((-1,) + (1,) * (x.ndim - 1)), x, y), a, b)
    for it in range(settings.iterations + 1):
        (value, per_motion), grad = vg_all(z)
        n_eval += int(active.sum())
        value, grad, per_motion = np.asarray(value), np.asarray(grad), np.asarray(per_motion)
        ok = np.isfinite(value) & np.all(np.isfinite(grad), axis=1)
        theta = np.asarray(jax.vmap(lambda zz: bounds.embed(zz, base))(z))
        wall = time.perf_counter() - t0
        for s in np.flatnonzero(active):
            _record(rows, it, int(s), float(value[s]), per_motion[s], objective.motions,
                    theta[s], grad[s], float(lr[s]), bool(ok[s]), wall)
            if ok[s] and value[s] < best[0]:
                best = (float(value[s]), theta[s])
        if on_history is not None:
            on_history(pd.DataFrame(rows, columns=history_columns(objective.motions)))
        if it == settings.iterations:
            break
        active &= ok | have_prev             # a start whose own point diverged stops
        if not active.any():
            break
        undo = jnp.asarray(~ok & active)
        z, state = pick(undo, prev_z, z), pick(undo, prev_state, state)
        grad = jnp.where(undo[:, None], prev_grad, jnp.asarray(grad))
        lr = np.where(~ok & active, lr * 0.5, lr)
        updates, new_state = jax.vmap(opt.update)(grad, state, z)
        prev_z, prev_state, prev_grad = z, state, grad
        have_prev[:] = True
        z, state = z + jnp.asarray(lr)[:, None] * updates, new_state
    history = pd.DataFrame(rows, columns=history_columns(objective.motions))
    history = history.sort_values(["start", "iteration"], kind="stable", ignore_index=True)
    return RefineResult(theta=np.asarray(best[1]), criterion=float(best[0]), history=history,
                        n_evaluations=n_eval, wall_s=time.perf_counter() - t0)


def _record(rows, it, start, value, per_motion, motions, theta, grad, lr, ok, wall) -> None:
    """Appends one history row (`history_columns`) and logs it."""
    rows.append(_row(it, start, value, per_motion, motions, theta,
                     float(np.linalg.norm(grad)) if ok else np.nan, lr, ok, wall))
    log.info("refine start %d it %d: criterion %.6g |grad| %.3g%s", start, it, value,
             rows[-1]["grad_norm"], "" if ok else " (rejected: step undone)")


def _row(it, start, value, per_motion, motions, theta, grad_norm, lr, ok, wall) -> dict:
    row = {"iteration": it, "start": start, "criterion": value}
    row.update({f"criterion_{m}": float(c) for m, c in zip(motions, per_motion)})
    row.update({n: float(v) for n, v in zip(names.PARAM_NAMES, theta)})
    row.update({"grad_norm": grad_norm, "learning_rate": lr, "accepted": bool(ok),
                "wall_s": wall})
    return row
