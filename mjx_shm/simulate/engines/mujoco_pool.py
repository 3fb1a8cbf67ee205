"""The `mujoco` backend: `mujoco_c.CSimulator` in a pool of worker processes, one row per job
(the fastest backend on CPU-only machines, bench/RESULTS.md).

Layer: engine (`simulate.engines`): imports `mjx_shm.model`, `simulate.physics` and other
engines only."""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing
import os
import signal as signal_mod
import threading
import time

import jax
import numpy as np

from mjx_shm import xla
from mjx_shm.simulate.engines import mujoco_c, rollout
from mjx_shm.simulate.engines.protocol import Batch, CpuBackend

_log = logging.getLogger(__name__)
_WORKER = {}
_PR_SET_PDEATHSIG = 1          # linux/prctl.h
_WATCH_PARENT_S = 1.0          # how often a worker checks that its parent is alive


class MujocoC(CpuBackend):
    """MuJoCo C in `workers` processes (None: one per core), started on the first batch."""

    name = "mujoco"

    def __init__(self, config: rollout.SimConfig, workers: int | None = None):
        self.config = config
        self.workers = workers or os.cpu_count() or 1
        self._pool: cf.ProcessPoolExecutor | None = None

    def describe(self) -> str:
        return f"{self.workers} CPU worker process(es), MuJoCo C"

    def simulate(self, thetas, signals, which) -> Batch:
        if self._pool is None:
            # "spawn": forking a process that runs JAX threads can deadlock.
            self._pool = cf.ProcessPoolExecutor(
                self.workers, mp_context=multiprocessing.get_context("spawn"),
                initializer=_worker_init, initargs=(self.config, os.getpid()))
        jobs = [(th, signals[w]) for th, w in zip(np.asarray(thetas), np.asarray(which))]
        rows = list(self._pool.map(_worker_run, jobs))
        return Batch(segments=np.stack([r[0] for r in rows]),
                     diverged=np.array([r[1] for r in rows], dtype=bool),
                     settle_time=np.array([r[2] for r in rows]),
                     warnings=[r[3] for r in rows])

    def worker_pids(self) -> list[int]:
        """Process ids of the running workers (none before the first batch)."""
        return [] if self._pool is None else [p.pid for p in _pool_processes(self._pool)]

    def close(self, kill: bool = False) -> None:
        """Ends the workers after their current job, or at once (kill=True: Ctrl-C, SIGTERM,
        an error; a 40 s job would otherwise run to its end)."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        if not kill:
            pool.shutdown()
            return
        procs = _pool_processes(pool)
        for p in procs:
            p.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            p.join(timeout=5.0)


def _pool_processes(pool: cf.ProcessPoolExecutor) -> list:
    """The pool's worker processes, to terminate on a kill: the executor keeps them in a
    private attribute and has no public way to end a running job."""
    return list((getattr(pool, "_processes", None) or {}).values())


def die_with_parent(parent: int) -> None:
    """A worker must not outlive the sweep: after a SIGKILL of the sweep its workers used to
    compute on for 20-30 s and then block forever, ~450 MB each (issue 25). Linux: the kernel
    sends SIGKILL when the parent dies (PR_SET_PDEATHSIG); everywhere: a thread polls the
    parent pid and exits when it changed (reparented to init or a subreaper)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal_mod.SIGKILL))
    except (OSError, AttributeError):
        pass                                  # not Linux: the watcher thread alone

    def watch():
        while os.getppid() == parent:
            time.sleep(_WATCH_PARENT_S)
        os._exit(1)

    if os.getppid() != parent:                # the parent died before prctl took effect
        os._exit(1)
    threading.Thread(target=watch, name="mjx_shm-watch-parent", daemon=True).start()


def _mujoco_message(message: str) -> None:
    """MuJoCo's warning handler: by default it appends to MUJOCO_LOG.TXT in the working
    directory and prints; here the warning counters flag the run (`divergence`) and the
    parent logs one line per diverged run, so the text goes to the debug log only."""
    _log.debug("MuJoCo: %s", message.strip())


def _worker_init(config: rollout.SimConfig, parent: int | None = None):
    # Ctrl-C reaches the whole process group: only the parent handles it (and ends us), so
    # no worker prints its own KeyboardInterrupt traceback.
    signal_mod.signal(signal_mod.SIGINT, signal_mod.SIG_IGN)
    if parent is not None:
        die_with_parent(parent)
    # MuJoCo C workers use JAX only for small host-side programs (the contact law, one call
    # per step): keep them off the GPU (each would otherwise preallocate most of its memory)
    # and on one thread each, since the pool already has one worker per core.
    xla.add_flags("--xla_cpu_multi_thread_eigen=false", "intra_op_parallelism_threads=1")
    jax.config.update("jax_platforms", "cpu")
    import mujoco

    mujoco.set_mju_user_warning(_mujoco_message)

    _WORKER["sim"] = mujoco_c.CSimulator(config)


def _worker_run(args):
    """One row: (segments (T, 3, 6), diverged, settle time, warning counters)."""
    theta, sig = args
    sim = _WORKER["sim"]
    r = sim.simulate(theta, sig)
    return r.segments[0], bool(r.diverged[0]), float(r.settle_time[0]), sim.last_warnings
