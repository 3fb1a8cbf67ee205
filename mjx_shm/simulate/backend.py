"""The one place that chooses among the simulation backends (`make_backend`,
`resolve_backend`), above the engines that implement them.

The backends (`names.BACKENDS`), each implementing `engines.protocol.Backend`:

- "mjx": `rollout.Simulator`, one jitted, vmapped MJX program per batch chunk (GPU, or
  vectorised CPU);
- "fused": `fused.FusedSimulator`, this model's dynamics as one Pallas (Triton) kernel per
  batch chunk on one GPU;
- "mujoco": the MuJoCo C engine, one worker process per core (`mujoco_pool`), the float64
  reference the others are tested against;
- "native": the fused scalar step compiled to C (`native`), rows over threads (CPU);
- "auto": `resolve_backend`'s choice for this machine.

Adding a backend: one `Backend` subclass in its engine module (or a `Batched` around a
simulator with `settle(thetas)` and `excite_rows(thetas, settled, signals, which)`), one entry
in `_ADAPTERS` and its name in `names.BACKENDS` (docs/simulation.md, "Backends").
"""

from __future__ import annotations

import logging
from typing import Callable

import jax

from mjx_shm.model import names
from mjx_shm.simulate.engines import fused, mujoco_pool, native, rollout
# The protocol's names, importable with the choice (`engines.protocol` defines them).
from mjx_shm.simulate.engines.protocol import Backend, Batch, Batched, CpuBackend, Fallback

_log = logging.getLogger(__name__)

__all__ = ["Backend", "Batch", "CpuBackend", "make_backend", "resolve_backend"]

def resolve_backend(name: str, devices: int | None = None) -> str:
    """The backend `name` stands for on this machine. auto: the fused kernel on one GPU
    (bench/RESULTS.md), MJX over several GPUs (`devices`: None = all local ones) or under
    `jax.distributed` (only MJX spans devices and processes), else the native CPU backend
    where a C compiler is found (`make_backend` falls back to MuJoCo C if its build fails),
    else MuJoCo C."""
    multi = jax.process_count() > 1
    if name == "auto":
        if multi:
            return "mjx"
        if jax.default_backend() != "gpu":
            return "native" if native.compiler() is not None else "mujoco"
        n = jax.local_device_count() if devices is None else int(devices)
        return "fused" if n == 1 else "mjx"
    if name not in _ADAPTERS:
        raise ValueError(f"unknown backend {name!r}: use {', '.join(names.BACKENDS)}")
    if multi and name in ("mujoco", "native"):
        raise ValueError(f"backend {name} runs on one host; a multi-process (jax.distributed) "
                         "sweep needs backend mjx or auto")
    return name


# name -> (SimConfig, workers) -> Backend. A new backend is one entry here.
_ADAPTERS: dict[str, Callable[[rollout.SimConfig, int | None], Backend]] = {
    "mjx": lambda config, workers: Batched("mjx", lambda: rollout.Simulator(config)),
    "fused": lambda config, workers: fused.Fused(config),
    "mujoco": mujoco_pool.MujocoC,
    "native": native.Native,
}


def make_backend(name: str, config: rollout.SimConfig, workers: int | None = None) -> Backend:
    """The backend `name` (`names.BACKENDS`) for `config`; `workers`: processes or threads of
    a CPU backend (None: one per core). An automatic choice of the fused kernel falls back to
    MJX if its first batch fails (`Fallback`); an automatic choice of the native backend falls
    back to MuJoCo C, with a warning naming the reason, if it cannot be built here."""
    chosen = resolve_backend(name, config.devices)
    if name == "auto" and chosen == "native":
        try:
            return _ADAPTERS["native"](config, workers)
        except native.NativeUnavailable as err:
            _log.warning("native CPU backend unavailable (%s); backend auto uses mujoco", err)
            return _ADAPTERS["mujoco"](config, workers)
    backend = _ADAPTERS[chosen](config, workers)
    if name == "auto" and chosen == "fused":
        return Fallback(backend, lambda: _ADAPTERS["mjx"](config, workers))
    return backend
