"""Jacobians of the weighted residuals with respect to the log coordinates u (space.py).

Two independent routes:
  * `central_difference`: all 2P perturbed rows (+ the centre) of one or several base points
    in ONE batch of the simulation (`Simulation.run_many`), J_i = (r(u + h e_i) - r(u - h e_i)) / 2h;
  * `autodiff_jacobian`: forward mode (`jax.jvp`, one tangent per parameter) through the MJX
    rollout of the gradient refinement (`search.objective.settle`, `search.objective.excite`).
Both simulate with the fixed-length settle of the refinement (`fixed_settle_simulation`): the
grid search's rollout freezes a settled body at a step that jumps with theta, which would make
small differences meaningless.

`compare` reports, per parameter, the relative difference of the two columns; where it exceeds
`AGREE_RTOL` the disagreement is reported (penalty contacts can make derivatives of a stiff
system unreliable), never replaced by either value.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from mjx_shm.criterion import residuals as residuals_lib
from mjx_shm.search.space import LogSpace
from mjx_shm.model import names
from mjx_shm.response import spectra
from mjx_shm.search import evaluate, least_squares, objective
from mjx_shm.simulate.engines import rollout
from mjx_shm.simulate.settings import SimSettings
from mjx_shm.simulate.simulation import Simulation

STEP = 1e-3          # central-difference step in u (a 0.1 % change of a stiffness)
AGREE_RTOL = 1e-3    # autodiff and central differences agree when |dJ_i| <= this * |J_i|


@dataclasses.dataclass(frozen=True)
class FixedSettleSettings(SimSettings):
    """`SimSettings` whose settle always runs its full length (settle_tol 0), as the
    refinement's objective does (docs/refine.md): residuals are then smooth in theta."""

    def sim_config(self):
        return dataclasses.replace(super().sim_config(), settle_tol=0.0)


def fixed_settle_simulation(settings: SimSettings) -> Simulation:
    """A `Simulation` of `settings` with the fixed-length settle (`FixedSettleSettings`)."""
    return Simulation(FixedSettleSettings(**dataclasses.asdict(settings)))


def simulated_residuals(sim: Simulation, lay: residuals_lib.ResidualLayout, space: LogSpace,
                        base) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """u (M, P) -> (residuals (M, R), diverged (M,)): every row in all of `lay.motions`,
    simulated as one batch; `base` (32,) gives the parameters that are not free."""
    welch = evaluate.welch_for(sim.settings)

    def fn(u):
        thetas = space.embed(np.atleast_2d(u), base)                    # (M, 32)
        resp = sim.run_many([(m, thetas) for m in lay.motions])
        gains = {m: evaluate.responses_to_gains(r, welch).gain for m, r in zip(lay.motions, resp)}
        diverged = np.any([np.asarray(r.diverged) for r in resp], axis=0)          # (M,)
        return lay.residuals(gains), diverged

    return fn


def central_difference(fn: Callable, u0, step: float = STEP):
    """Residuals and central-difference Jacobians of N base points in one call of `fn`
    (`search.least_squares.central_difference`, the fit's own, on a residual-only function).

    Args:
      fn: u (M, P) -> (residuals (M, R), diverged (M,)).
      u0: (N, P) or (P,) base points.
      step: h in u.

    Returns:
      (r0 (N, R), J (N, R, P), diverged (N,): any of a point's 2P + 1 rows diverged);
      for (P,) input the leading N axis is dropped.
    """
    u0 = np.asarray(u0, dtype=float)

    def rows(u, _fit):
        r, div = fn(u)
        div = np.asarray(div, dtype=bool)
        return least_squares.Evaluation(np.asarray(r), np.zeros(len(div)), div)

    centre, jac, div = least_squares.central_difference(rows, np.atleast_2d(u0), step)
    if u0.ndim == 1:
        return centre.residuals[0], jac[0], bool(div[0])
    return centre.residuals, jac, div


def autodiff_jacobian(settings: SimSettings, lay: residuals_lib.ResidualLayout,
                      space: LogSpace, base, u0) -> tuple[np.ndarray, np.ndarray]:
    """(residuals (R,), Jacobian (R, P)) at u0 (P,) by forward-mode autodiff through MJX.

    One jitted `jax.jvp` of the whole chain (settle, every motion's excitation, Welch gains,
    weighted residuals), called once per parameter; the rollout is the refinement's
    (`objective.settle`, `objective.excite`, fixed-length settle), a flat scan (forward mode keeps
    no residuals, so no checkpointing)."""
    config = dataclasses.replace(settings.sim_config(), settle_tol=0.0)
    sim = rollout.Simulator(config)
    welch = evaluate.welch_for(settings)
    base = jnp.asarray(base, dtype=float)
    idx = jnp.asarray(space.index)
    offset = jnp.asarray(space.offset)
    inputs = []
    for m in lay.motions:
        sig = settings.signal(m)
        axis = np.zeros(3)
        axis[names.MOTION_AXIS[m]] = 1.0
        inputs.append((m, jnp.asarray(sig.displacement), jnp.asarray(sig.velocity),
                       jnp.asarray(axis), np.asarray(lay.mask[m]),
                       jnp.asarray(lay.ref[m]), jnp.asarray(lay.weight[m])))

    def res(u):
        theta = base.at[idx].set(jnp.maximum(jnp.exp(u) - offset, 0.0))
        with jax.numpy_rank_promotion("allow"):         # MJX relies on rank promotion
            settled = objective.settle(sim, theta, None)
            parts = []
            for _, disp, vel, axis, mask, ref, w in inputs:
                segs, plat, _ = objective.excite(sim, theta, settled, disp, vel, axis, None)
                g = spectra.gains_for_responses(plat, segs[None], welch).gain[0]   # (S, D, F)
                parts.append(((g - ref) * w)[mask])     # (R_m,): a static selection
        return jnp.concatenate(parts)

    jvp = jax.jit(lambda u, t: jax.jvp(res, (u,), (t,)))
    u0 = jnp.asarray(u0, dtype=float)
    cols, r0 = [], None
    for t in jnp.eye(space.size, dtype=u0.dtype):
        r0, col = jvp(u0, t)
        cols.append(np.asarray(col))
    return np.asarray(r0), np.stack(cols, axis=1)


def compare(j_autodiff: np.ndarray, j_central: np.ndarray, space: LogSpace,
            rtol: float = AGREE_RTOL) -> pd.DataFrame:
    """Per parameter: column norms, relative difference |J_ad - J_cd| / |J_cd| (Frobenius over
    the channels) and whether it is within `rtol`. A column of zeros in both agrees."""
    diff = np.linalg.norm(j_autodiff - j_central, axis=0)               # (P,)
    scale = np.linalg.norm(j_central, axis=0)                           # (P,)
    rel = np.where(scale > 0, diff / np.where(scale > 0, scale, 1.0),
                   np.where(diff > 0, np.inf, 0.0))
    return pd.DataFrame({"param": list(space.names), "norm_autodiff":
                         np.linalg.norm(j_autodiff, axis=0), "norm_central": scale,
                         "rel_diff": rel, "agree": rel <= rtol})
