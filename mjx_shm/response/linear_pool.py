"""The linearised model's gains of many parameter sets in worker processes, one per core.

Why processes: a linearisation is settling (C, releases the GIL) and then dual-number passes
through the step (`linear.Linearizer._linearise`), Python over NumPy arrays of a few dozen
rows, which hold the GIL: on the 2-core developer machine a second thread made 128 sets no
faster (8.7 against 8.9 ms per set, 2026-12-22), so threads do not scale on a many-core
GPU host either. Each worker holds its own `linear.Linearizer` (one thread) and answers
`sets_gains` for a chunk of rows; the pool is shared by every evaluator of the same
simulation settings in a process (`shared`), so side-by-side fits do not start a pool each.

Workers are spawned (forking a process that runs JAX threads can deadlock), ignore Ctrl-C
(the parent ends them), die with their parent (`mujoco_pool.die_with_parent`) and keep JAX
on the CPU.
"""

from __future__ import annotations

import atexit
import concurrent.futures as cf
import multiprocessing
import os
import signal as signal_mod
import threading

import jax
import numpy as np

from mjx_shm.response import linear, spectra
from mjx_shm.simulate.engines.mujoco_pool import die_with_parent
from mjx_shm.simulate.engines.rollout import SimConfig

_WORKER: dict = {}
_SHARED: dict = {}
_SHARED_LOCK = threading.Lock()
START_HINT = ("a script that runs a sweep must start it under `if __name__ == \"__main__\":` "
              "for worker processes to start")


class PoolUnavailable(RuntimeError):
    """The pool's workers could not start, or died twice in a row."""


def sets_gains(linearizer: linear.Linearizer, thetas, freqs, motions, mask, duration: float,
               max_growth: float) -> tuple[dict[str, spectra.GainsArrays], np.ndarray]:
    """Gains of `motions` for the parameter sets `thetas` (N, 32) and (N,) bool `bad`: not at
    rest when settling stopped, not finite, or with a mode growing by more than `max_growth`
    e-folds over `duration` s (no steady state for the gains to describe)."""
    ss = linearizer.state_space(thetas)
    bad = ~ss.finite() | ~(ss.growth_rate() * duration <= max_growth) | ~ss.at_rest
    return linearizer.gains(ss, freqs, motions, mask), bad


class LinearPool:
    """`sets_gains` over `workers` processes (None: one per core), started on first use."""

    def __init__(self, config: SimConfig, workers: int | None = None):
        self.config = config
        self.workers = int(workers or os.cpu_count() or 1)
        self._pool: cf.ProcessPoolExecutor | None = None
        self._lock = threading.Lock()
        self._unavailable: str | None = None     # why the workers cannot run here

    def gains(self, thetas, freqs, motions, mask, duration: float, max_growth: float
              ) -> tuple[dict[str, spectra.GainsArrays], np.ndarray]:
        """`sets_gains` of `thetas`, their rows in chunks over the workers."""
        if self._unavailable:
            raise PoolUnavailable(self._unavailable)
        thetas = np.atleast_2d(np.asarray(thetas, dtype=np.float64))
        motions = list(motions)
        size = max(1, min(linear.ROWS_PER_PASS, -(-len(thetas) // self.workers)))
        jobs = [(thetas[i:i + size], freqs, motions, mask, duration, max_growth)
                for i in range(0, len(thetas), size)]
        try:
            parts = list(self._executor().map(_worker_run, jobs))
        except cf.process.BrokenProcessPool:
            # a worker was killed (an interrupted run ends its process group's children):
            # a shared pool outlives the run, so it starts again once
            self.close()
            try:
                parts = list(self._executor().map(_worker_run, jobs))
            except cf.process.BrokenProcessPool as err:
                self.close()
                self._unavailable = (f"the linearised model's worker processes stopped twice "
                                     f"({START_HINT})")
                raise PoolUnavailable(self._unavailable) from err
        gains = {m: spectra.GainsArrays(parts[0][0][m].freqs, *(
            np.concatenate([getattr(p[0][m], f) for p in parts])
            for f in ("gain", "phase_deg", "coherence"))) for m in motions}
        return gains, np.concatenate([p[1] for p in parts])

    def _executor(self) -> cf.ProcessPoolExecutor:
        with self._lock:
            if self._pool is None:
                self._pool = cf.ProcessPoolExecutor(
                    self.workers, mp_context=multiprocessing.get_context("spawn"),
                    initializer=_worker_init, initargs=(self.config, os.getpid()))
            return self._pool

    def close(self) -> None:
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


def shared(config: SimConfig) -> LinearPool:
    """The process's pool for `config` (one per distinct settings; closed at exit)."""
    with _SHARED_LOCK:
        if config not in _SHARED:
            _SHARED[config] = LinearPool(config)
        return _SHARED[config]


@atexit.register
def _close_shared() -> None:
    with _SHARED_LOCK:
        pools = list(_SHARED.values())
        _SHARED.clear()
    for pool in pools:
        pool.close()


def _worker_init(config: SimConfig, parent: int | None = None) -> None:
    signal_mod.signal(signal_mod.SIGINT, signal_mod.SIG_IGN)
    if parent is not None:
        die_with_parent(parent)
    jax.config.update("jax_platforms", "cpu")
    _WORKER["linearizer"] = linear.Linearizer(config, threads=1)


def _worker_run(args):
    thetas, freqs, motions, mask, duration, max_growth = args
    return sets_gains(_WORKER["linearizer"], thetas, freqs, motions, mask, duration, max_growth)
