"""Settings of the search stage that the sweep YAML is parsed into, as plain frozen data
(this module imports no JAX, so `sweep.config` and the command line stay light): the
criterion band and the gradient refinement's `RefineSettings`."""

from __future__ import annotations

import dataclasses

from mjx_shm.model import names

# Criterion band (Hz, (lo, hi]). The thesis's criteria use (0, 8] Hz but its sums start at
# 0.3 Hz (Eqs 6.2-6.4) and measured references start there: (0.25, 8] keeps the 0.3 ... 8.0 Hz
# bins of a 0.1 Hz grid.
BAND = (0.25, 8.0)

# Gradient refinement (docs/refine.md).
LEARNING_RATE = 0.05        # Adam step in z units: ~5 % of a damping's range, ~e^(0.05*4.6*0.25)
ITERATIONS = 30
MODES = ("reverse", "forward")


@dataclasses.dataclass(frozen=True)
class RefineSettings:
    """Refinement settings (the sweep YAML's optional `refine:` block).

    Attributes:
      params: free parameter names (the others stay at the start vector's values).
      motions: motions whose criteria are summed.
      iterations: Adam steps per start.
      learning_rate: Adam step size in z units (module docstring).
      mode: "reverse" or "forward" derivatives.
      n_starts: starts: the given start, then n_starts - 1 random ones (uniform in z within
        +-start_spread of it).
      start_spread: spread of the extra starts in z units.
      seed: seed of the extra starts.
      batch_starts: evaluate all starts as one batch (`jax.vmap` over the staged
        derivatives; one launch sequence for all starts, the fast path on a GPU) instead of
        one after another (the fast path on CPU, where vmap costs more per trajectory,
        bench/FINDINGS.md). None: batched when JAX's default backend is a GPU. Both give the
        same iterates (tests/test_refine.py).
    """

    params: tuple[str, ...]
    motions: tuple[str, ...] = names.MOTIONS
    iterations: int = ITERATIONS
    learning_rate: float = LEARNING_RATE
    mode: str = "reverse"
    n_starts: int = 1
    start_spread: float = 1.0
    seed: int = 0
    batch_starts: bool | None = None

    def __post_init__(self):
        if not self.params:
            raise ValueError("refine: no free parameters")
        if self.mode not in MODES:
            raise ValueError(f"refine: mode must be one of {MODES}, got {self.mode!r}")
        if self.iterations < 0 or self.n_starts < 1 or not self.learning_rate > 0:
            raise ValueError("refine: iterations >= 0, n_starts >= 1, learning_rate > 0")


