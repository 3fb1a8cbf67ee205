"""Log coordinates of the parameters, with the Table 3-5 bounds (`params.GRID_TABLE`).

Every parameter is analysed in the coordinate

    u = log(theta + offset)

with offset 0 for stiffnesses (all bounds > 0) and, for dampings (lower bound 0, and often 0
in the bundled sets: a plain log would put them at -inf), offset = the parameter's Table 3-5
grid step (e.g. Ds: 250 N s/m). A unit step of u is then a relative change of a stiffness, and
of a damping well above its grid step; near 0 a damping moves in steps of about its grid step.
Standard errors and intervals are computed in u and mapped back (asymmetric in theta).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from mjx_shm.model import names, params as params_lib


@dataclasses.dataclass(frozen=True)
class LogSpace:
    """Coordinates u = log(theta + offset) of the free parameters.

    Attributes:
      names: free parameter names, P of them (thesis names).
      offset: (P,) log offsets (0 for stiffnesses, the grid step for dampings).
      lower, upper: (P,) Table 3-5 bounds (SI units).
      step: (P,) the first Table 3-5 grid resolution (for errors in grid steps).
    """

    names: tuple[str, ...]
    offset: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    step: np.ndarray

    @classmethod
    def of(cls, free: Sequence[str], table: dict = params_lib.GRID_TABLE) -> "LogSpace":
        """The space of `free` (names) with bounds and steps from `table`."""
        unknown = [n for n in free if n not in names.PARAM_INDEX]
        if unknown:
            raise ValueError(f"unknown parameter(s) {unknown}; valid: {', '.join(names.PARAM_NAMES)}")
        missing = [n for n in free if n not in table]
        if missing:
            raise ValueError(f"no Table 3-5 bounds for {missing}")
        if len(set(free)) != len(free):
            raise ValueError(f"a parameter is listed twice in {list(free)}")
        lo = np.array([table[n][0] for n in free], dtype=float)               # (P,)
        hi = np.array([table[n][1] for n in free], dtype=float)               # (P,)
        step = np.array([table[n][2][0] for n in free], dtype=float)          # (P,)
        offset = np.where(lo > 0, 0.0, step)                                  # (P,)
        return cls(tuple(free), offset, lo, hi, step)

    @property
    def index(self) -> np.ndarray:
        """(P,) columns of the free parameters in a (32,) vector."""
        return np.array([names.PARAM_INDEX[n] for n in self.names], dtype=np.int64)

    @property
    def size(self) -> int:
        return len(self.names)

    def to_u(self, theta) -> np.ndarray:
        """u (..., P) of free values theta (..., P)."""
        return np.log(np.asarray(theta, dtype=float) + self.offset)

    def to_theta(self, u) -> np.ndarray:
        """Free values (..., P) of u (..., P); clipped at 0 (a damping's u below log offset)."""
        return np.maximum(np.exp(np.asarray(u, dtype=float)) - self.offset, 0.0)

    def u_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(P,) bounds in u."""
        return self.to_u(self.lower), self.to_u(self.upper)

    def embed(self, u, base) -> np.ndarray:
        """Vectors (..., 32): `base` (32,) with the free entries set from u (..., P)."""
        u = np.asarray(u, dtype=float)
        out = np.array(np.broadcast_to(np.asarray(base, dtype=float),
                                       u.shape[:-1] + (len(names.PARAM_NAMES),)))
        out[..., self.index] = self.to_theta(u)
        return out

    def free_of(self, theta) -> np.ndarray:
        """Free entries (..., P) of full vectors (..., 32)."""
        return np.asarray(theta, dtype=float)[..., self.index]

    def clip_u(self, u) -> np.ndarray:
        """u clipped to the bounds."""
        lo, hi = self.u_bounds()
        return np.clip(u, lo, hi)

    def draw(self, rng: np.random.Generator, n: int, margin: float = 0.1) -> np.ndarray:
        """(n, P) u drawn uniformly in the bounds, `margin` (a fraction of each range in u)
        inside both ends."""
        lo, hi = self.u_bounds()
        span = hi - lo
        return rng.uniform(lo + margin * span, hi - margin * span, size=(n, self.size))

    def clip_theta(self, theta) -> np.ndarray:
        """Free values clipped to the bounds."""
        return np.clip(np.asarray(theta, dtype=float), self.lower, self.upper)
