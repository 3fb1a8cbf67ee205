"""What a simulation run is asked to do (`SimSettings`), as plain frozen data.

This module imports no JAX, so the sweep YAML (`sweep.config`) can be parsed into these
settings by a command line that never simulates; `sim_config` and `signal` build the
simulator's objects when a run needs them.
"""

from __future__ import annotations

import dataclasses

from mjx_shm.model import names
from mjx_shm.simulate import signal as signal_lib

# Each motion gets its own random vibration: `signal_seed` + this offset.
MOTION_SEED_OFFSET: dict[str, int] = {"fore_aft": 0, "lateral": 1, "vertical": 2}
FADE_IN_S = 1.0         # s: the vibration fades in, so the platform starts at rest


@dataclasses.dataclass(frozen=True)
class SimSettings:
    """What the evaluator simulates (the sweep YAML's `simulation` block and `batch` sizes).

    Attributes:
      timestep: physics step (s); the thesis's 1 ms (Sec 3.2).
      duration: excitation length (s).
      sample_rate: rate of the recorded responses (Hz); 1/timestep divided by an integer.
      settle_time: cap on the settling phase (s).
      signal_seed: seed of the random vibration (fore-aft; lateral +1, vertical +2).
      backend: `names.BACKENDS` (auto, mjx, fused, mujoco); chosen by
        `simulate.backend.make_backend`.
      chunk_size: parameter sets per compiled batch call (batched backends).
      devices: local devices the batch is sharded over (None: all of them).
    """

    timestep: float = 1e-3
    duration: float = 40.0
    sample_rate: float = 100.0
    settle_time: float = 3.0
    signal_seed: int = 0
    backend: str = "auto"
    chunk_size: int = 64
    devices: int | None = None

    def sim_config(self):
        """The simulator's static settings (`rollout.SimConfig`, which imports JAX)."""
        from mjx_shm.simulate import rollout

        return rollout.SimConfig(timestep=self.timestep, sample_rate=self.sample_rate,
                                 settle_time=self.settle_time, chunk_size=self.chunk_size,
                                 devices=self.devices)

    def signal(self, motion: str) -> signal_lib.PlatformSignal:
        """The platform signal of `motion` (`signal.PlatformSignal`): random vibration along
        the motion's axis, seeded by `signal_seed` + `MOTION_SEED_OFFSET[motion]`, faded in
        over `FADE_IN_S`."""
        return signal_lib.random_vibration(
            duration=self.duration, dt=self.timestep,
            seed=self.signal_seed + MOTION_SEED_OFFSET[motion], fade_in=FADE_IN_S,
            axis=names.motion_axis_letter(motion))

    def physics(self) -> dict:
        """The fields that change the simulated numbers (not where or how they run: backend,
        chunk size and devices), e.g. for a cache key."""
        return {k: v for k, v in dataclasses.asdict(self).items()
                if k not in ("backend", "chunk_size", "devices")}
