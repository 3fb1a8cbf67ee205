"""Bounded transform of the free parameters for the gradient refinement (docs/refine.md).

Each free parameter i has bounds [lo_i, hi_i] from `params.GRID_TABLE` (Tables 3-5 / 4-1) and
an unconstrained coordinate z_i:
  * stiffnesses (lo > 0): log-space,  theta = exp(log lo + (log hi - log lo) sigmoid(z));
  * dampings (lo = 0):    linear,     theta = lo + (hi - lo) sigmoid(z).
Log-space makes a step in z a relative change of a stiffness over its two-decade range, so one
learning rate suits all parameters. Start values on or outside a bound are moved inside to
sigmoid(z) in [BOUND_EPS, 1 - BOUND_EPS].
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_shm.model import names, params as params_lib

BOUND_EPS = 1e-3            # start values are kept this far (in sigmoid units) inside a bound


@dataclasses.dataclass(frozen=True)
class Bounds:
    """Bounds and transform of the free parameters (see module docstring).

    Attributes:
      names: free parameter names, P of them.
      lower, upper: (P,) bounds (SI units).
      log: (P,) True where the transform is in log space (stiffnesses, lower > 0).
    """

    names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    log: np.ndarray

    def __post_init__(self):
        lo, hi = (np.asarray(x, dtype=float) for x in (self.lower, self.upper))
        lg = np.asarray(self.log, dtype=bool)
        if not (lo.shape == hi.shape == lg.shape == (len(self.names),)):
            raise ValueError("Bounds: names, lower, upper and log must have the same length")
        if np.any(~(hi > lo)):
            raise ValueError(f"Bounds: upper must exceed lower for {list(self.names)}")
        if np.any(lg & ~(lo > 0)):
            raise ValueError("Bounds: log-space bounds need lower > 0")
        for n in self.names:
            if n not in names.PARAM_INDEX:
                raise ValueError(f"Bounds: unknown parameter {n!r}")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        object.__setattr__(self, "log", lg)

    @classmethod
    def from_table(cls, free: Sequence[str],
                   table: dict = params_lib.GRID_TABLE) -> "Bounds":
        """Bounds of `free` from the grid table; log space for stiffnesses (lower > 0)."""
        missing = [n for n in free if n not in table]
        if missing:
            raise ValueError(f"no bounds for {missing} in the grid table")
        lo = np.array([table[n][0] for n in free], dtype=float)
        hi = np.array([table[n][1] for n in free], dtype=float)
        return cls(tuple(free), lo, hi, (lo > 0) & np.array([n.startswith("S") for n in free]))

    @property
    def index(self) -> np.ndarray:
        """(P,) columns of the free parameters in a (32,) vector."""
        return np.array([names.PARAM_INDEX[n] for n in self.names], dtype=np.int64)

    def _ends(self):
        """Transform ends in the transformed space: log(bound) or bound."""
        safe = lambda b: np.log(np.where(self.log, b, 1.0))  # noqa: E731
        return (np.where(self.log, safe(self.lower), self.lower),
                np.where(self.log, safe(self.upper), self.upper))

    def to_theta(self, z):
        """Free parameter values (..., P) of unconstrained z (..., P); jnp, differentiable."""
        z = jnp.asarray(z)
        lo, hi, lg = (jnp.broadcast_to(x, z.shape) for x in (*self._ends(), self.log))
        s = lo + (hi - lo) * jax.nn.sigmoid(z)
        # exp only of the log-space entries (exp of a damping's value would overflow, and the
        # unselected branch's inf would turn its gradient into nan).
        return jnp.where(lg, jnp.exp(jnp.where(lg, s, 0.0)), s)

    def to_z(self, theta) -> np.ndarray:
        """z of free values (..., P), clipped to BOUND_EPS inside the bounds (NumPy)."""
        theta = np.asarray(theta, dtype=float)
        lo, hi = self._ends()
        s = np.where(self.log, np.log(np.maximum(theta, 1e-300)), theta)
        u = np.clip((s - lo) / (hi - lo), BOUND_EPS, 1.0 - BOUND_EPS)
        return np.log(u) - np.log1p(-u)

    def embed(self, z, base):
        """The (32,) vector `base` with the free entries set from z (P,)."""
        return jnp.asarray(base).at[self.index].set(self.to_theta(z))
