"""What every simulation backend is: the protocol (`Backend`) and what it returns (`Batch`).

A backend settles and shakes a batch of parameter vectors, row i with its own platform signal,
and returns the recorded responses (`Batch`). `Simulation` (simulate/simulation.py) batches
requests, caches rows and judges divergence on top of any backend; it never asks which one it
has. Each engine module implements the protocol once: `Batched` around `rollout.Simulator`
(mjx) and `fused.Fused` (the fused kernel), `native.Native`, `mujoco_pool.MujocoC`;
`Fallback` puts one backend in front of another. `simulate.backend` chooses among them.

Layer: engine (`simulate.engines`): imports JAX and NumPy only; the engines import it.
"""

from __future__ import annotations

import abc
import logging
import time
from typing import Callable, NamedTuple

import jax
import numpy as np

_log = logging.getLogger(__name__)


class Batch(NamedTuple):
    """What a backend returns for N rows of T recorded samples.

    segments: (N, T, 3, 6) responses (`rollout.Responses.segments`).
    diverged: (N,) bool, the backend's own flags (non-finite state, pelvis excursion).
    settle_time: (N,) s taken to settle.
    warnings: per row, the engine's warning counters ({name: count}, `divergence.
      engine_warnings`), or None where the backend has none.
    """

    segments: np.ndarray
    diverged: np.ndarray
    settle_time: np.ndarray
    warnings: list[dict] | None = None


class Backend(abc.ABC):
    """A simulation backend. Subclasses set `name` and implement `simulate`."""

    name: str = ""

    @property
    def segments_dtype(self) -> np.dtype:
        """dtype of `Batch.segments` (what the gains programs compile for): JAX's float."""
        return np.dtype(jax.numpy.result_type(float))

    @property
    def accelerated(self) -> bool:
        """Whether it runs compiled programs on a GPU, where compilation rather than
        simulation decides a short sweep's start (so warming other programs up pays)."""
        return jax.default_backend() == "gpu"

    def describe(self) -> str:
        """Where it runs, for the log (e.g. "1 x NVIDIA H100 80GB HBM3, jax 0.11.2")."""
        devices = jax.local_devices()
        kinds = sorted({getattr(d, "device_kind", d.platform) for d in devices})
        return f"{len(devices)} x {', '.join(kinds)}, jax {jax.__version__}"

    @abc.abstractmethod
    def simulate(self, thetas: np.ndarray, signals: list, which: np.ndarray) -> Batch:
        """Settles each row of `thetas` (N, 32) and shakes it with `signals[which[i]]`
        (`signal.PlatformSignal`s of one length, any number: batched backends compile one
        program per `rollout.signal_slots` bucket of the count)."""

    def close(self, kill: bool = False) -> None:
        """Releases workers or devices: after their current job, or at once (kill)."""


class CpuBackend(Backend):
    """A backend of float64 CPU code (MuJoCo C, native): no compiled GPU programs."""

    @property
    def segments_dtype(self) -> np.dtype:
        return np.dtype(np.float64)

    @property
    def accelerated(self) -> bool:
        return False


class Batched(Backend):
    """A backend around a batched simulator (`rollout.Simulator`'s `settle` and
    `excite_rows`), made on the first batch (model load and compilation happen there)."""

    def __init__(self, name: str, make: Callable[[], object]):
        self.name, self._make, self.simulator = name, make, None

    def start(self, signals) -> None:
        """Makes the simulator; called before the first batch (with its signals)."""
        self.simulator = self._make()

    def simulate(self, thetas, signals, which) -> Batch:
        first = self.simulator is None
        t0 = time.perf_counter()
        if first:
            self.start(signals)
        settled, t_settle = self.simulator.settle(thetas)
        segs, div = self.simulator.excite_rows(thetas, settled, signals, which)
        if first:   # from empty caches this is mostly compilation: worth a line in the log
            _log.info("%s simulator ready: first batch of %d rows in %.1f s", self.name,
                      len(thetas), time.perf_counter() - t0)
        return Batch(segs, div, t_settle)


class Fallback(Backend):
    """`primary` until its first batch fails, then `fallback()` for good; after a first
    success errors are the caller's. Why: `auto` picks the fused kernel on one GPU, and an
    unknown GPU or a Triton that cannot build the kernel should cost a warning, not the run
    (MJX gives the same responses); a backend named explicitly reports its error."""

    def __init__(self, primary: Backend, fallback: Callable[[], Backend]):
        self.current, self._fallback = primary, fallback

    @property
    def name(self) -> str:
        return self.current.name

    @property
    def segments_dtype(self) -> np.dtype:
        return self.current.segments_dtype

    @property
    def accelerated(self) -> bool:
        return self.current.accelerated

    def describe(self) -> str:
        return self.current.describe()

    def simulate(self, thetas, signals, which) -> Batch:
        if self._fallback is None:
            return self.current.simulate(thetas, signals, which)
        try:
            out = self.current.simulate(thetas, signals, which)
        except Exception as err:  # noqa: BLE001 - any compiler failure of the primary
            failed, self.current = self.current, self._fallback()
            self._fallback = None
            _log.warning("%s backend failed on its first batch (%s: %s); backend auto falls "
                         "back to %s", failed.name, type(err).__name__, err, self.current.name)
            failed.close(kill=True)
            return self.current.simulate(thetas, signals, which)
        self._fallback = None
        return out

    def close(self, kill: bool = False) -> None:
        self.current.close(kill=kill)
