"""Native CPU backend: the fused scalar program compiled to C, rows in parallel over cores.

The physics step of the fused GPU kernel (`physics.tree` for the body,
`physics.contact.contact_wrenches` for the seat) is written out as straight-line C by
`physics.codegen` and compiled once per model with the system's C compiler; the settling and
shaking loops (`native_step.c`) run whole trajectories without returning to Python, one row
per thread, with the GIL released.
Same model, parameters, contact law, settling, recording and divergence rules as the MuJoCo C
reference backend (`mujoco_c.CSimulator`), to round-off (tests/test_native.py); docs/
simulation.md says why this route and what it measured.

The compiled library is cached under ~/.cache/mjx_shm/native (MJX_SHM_NATIVE_CACHE
overrides; the compiler is $CC, else cc), keyed by the hash of its source and flags: a new
model or law compiles once, a few seconds. Where no build is possible `NativeSimulator` raises
`NativeUnavailable`, and backend `auto` falls back to MuJoCo C with a warning naming the reason.

Layer: engine (`simulate.engines`): imports `mjx_shm.model`, `simulate.physics` and other
engines only.
"""

from __future__ import annotations

import concurrent.futures as cf
import copy
import ctypes
import hashlib
import importlib.resources
import logging
import os
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import mujoco
import numpy as np

from mjx_shm.model import names, params as params_lib
from mjx_shm.simulate.engines.protocol import Batch, CpuBackend
from mjx_shm.simulate.engines.rollout import (ModelSetup, Responses, SimConfig, cardan_xyz,
                                              signal_record)
from mjx_shm.simulate.physics import codegen, contact, signal as signal_lib, tree

_log = logging.getLogger(__name__)

CACHE_ENV = "MJX_SHM_NATIVE_CACHE"
# -O2 without -ffast-math: the results must equal the float64 reference to round-off.
# -ffp-contract=off: no fused multiply-adds on architectures whose compilers contract by
# default; -fno-math-errno lets sqrt be one instruction (same result).
CFLAGS = ("-O2", "-std=c99", "-fPIC", "-shared", "-ffp-contract=off", "-fno-math-errno")
_DOUBLE_P = np.ctypeslib.ndpointer(dtype=np.float64, flags="C_CONTIGUOUS")


class NativeUnavailable(RuntimeError):
    """The native backend cannot be built here (no C compiler, or the build failed)."""


def compiler() -> str | None:
    """The C compiler: $CC if set, else cc/gcc/clang on PATH, else None."""
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc) or (cc if os.path.isfile(cc) else None)
    return next((p for p in map(shutil.which, ("cc", "gcc", "clang")) if p), None)


def cache_dir() -> Path:
    where = os.environ.get(CACHE_ENV)
    if where:
        return Path(where)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "mjx_shm" / "native"


# ---- the generated source -------------------------------------------------------------------

def step_source(tm: tree.TreeModel, geom, law, dt: float, bodies, pelvis: int) -> str:
    """C source of `shm_step` (one physics step, as the fused kernel's) and `shm_pose` (the
    kinematics of the response bodies), followed by the loops of native_step.c.

    shm_step(q, v, z, stiff, damp, k, c, px, pv) -> (qn, vn, zn, pose, pelvis): state after
    the step; pose (xpos, xmat of each of `bodies`) and the pelvis position of the state the
    step started from (what the MuJoCo C backend records after mj_step); shm_pose(q) -> (pose,
    pelvis) of a state."""
    pairs = [geom.pair(p) for p in range(geom.n_pairs)]
    bodies = [int(b) for b in bodies]

    def pose_of(kin):
        return tuple((kin.xpos[b], kin.xmat[b]) for b in bodies)

    def step(q, v, z, stiff, damp, k, c, px, pv):
        kin = tree.kinematics(tm, q)
        vel, acc = tree.velocities(tm, kin, v)
        wrenches, zn = contact.contact_wrenches(geom, pairs, law, dt, kin, vel, k, c, px, pv, z)
        qn, vn = tree.euler_step(tm, q, v, stiff, damp, wrenches, kin=kin, vel_acc=(vel, acc))
        return dict(qn=qn, vn=vn, zn=zn, pose=pose_of(kin), pelvis=kin.xpos[pelvis])

    def pose(q):
        kin = tree.kinematics(tm, q)
        return dict(pose=pose_of(kin), pelvis=kin.xpos[pelvis])

    n_pose = 12 * len(bodies)
    step_c = codegen.c_function(
        "shm_step", dict(q=(tm.nq,), v=(tm.nv,), z=(geom.n_pairs, 3), stiff=(len(tm.stiffness),),
                         damp=(tm.nv,), k=(geom.n_pairs,), c=(geom.n_pairs,), px=(3,), pv=(3,)),
        step, ("qn", "vn", "zn", "pose", "pelvis"))
    pose_c = codegen.c_function("shm_pose", dict(q=(tm.nq,)), pose, ("pose", "pelvis"))
    loops = importlib.resources.files(__package__).joinpath("native_step.c").read_text()
    header = (f"#define SHM_NQ {tm.nq}\n#define SHM_NV {tm.nv}\n#define SHM_NP {geom.n_pairs}\n"
              f"#define SHM_NPOSE {n_pose}\n#define SHM_DT {codegen.literal(dt)}\n")
    return "\n".join([codegen.PRELUDE, header, step_c, pose_c, loops])


_BUILD_LOCK = threading.Lock()


def build(source: str) -> Path:
    """Compiles `source` into a shared library in the cache (once per source and flags;
    concurrent builds of one source are safe: each writes its own file, then renames)."""
    cc = compiler()
    if cc is None:
        raise NativeUnavailable("no C compiler found (set CC, or install cc/gcc/clang)")
    key = hashlib.sha256("\0".join([source, cc, *CFLAGS]).encode()).hexdigest()[:20]
    target = cache_dir() / f"shm_{key}.so"
    if target.exists():
        return target
    with _BUILD_LOCK:
        if target.exists():
            return target
        target.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
            src = Path(tmp) / "shm.c"
            src.write_text(source)
            out = Path(tmp) / target.name
            proc = subprocess.run([cc, *CFLAGS, str(src), "-o", str(out), "-lm"],
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                raise NativeUnavailable(f"{cc} failed ({proc.returncode}): "
                                        f"{proc.stderr.strip()[-2000:]}")
            os.replace(out, target)
    return target


def _load(path: Path):
    lib = ctypes.CDLL(str(path))
    i, d = ctypes.c_int, ctypes.c_double
    lib.shm_settle.argtypes = [_DOUBLE_P] * 7 + [i, i, d]
    lib.shm_settle.restype = d
    lib.shm_excite.argtypes = [_DOUBLE_P] * 7 + [i, i, _DOUBLE_P, _DOUBLE_P, _DOUBLE_P, d,
                                                 _DOUBLE_P]
    lib.shm_excite.restype = i
    lib.shm_pose.argtypes = [_DOUBLE_P] * 3
    lib.shm_pose.restype = None
    return lib


# ---- the simulator ---------------------------------------------------------------------------

class NativeSimulator(ModelSetup):
    """Settles and shakes parameter sets with the compiled step, `threads` rows at a time.

    Raises NativeUnavailable if the library cannot be built.
    """

    def __init__(self, config: SimConfig = SimConfig(), model: mujoco.MjModel | None = None,
                 fixed: params_lib.FixedParams | None = None, threads: int | None = None):
        self.base = self._setup(config, model, fixed)
        self.tree = tree.TreeModel.from_model(self.base)
        self.threads = max(1, int(threads or os.cpu_count() or 1))
        source = step_source(self.tree, self.geom, config.contact_law, config.timestep,
                             self._resp_bodies, self._pelvis)
        self.library_path = build(source)
        self._lib = _load(self.library_path)
        self._pool = None

    def describe(self) -> str:
        return f"{self.threads} thread(s), native C step ({self.library_path.name})"

    # ---- one row ---------------------------------------------------------------------------
    def row_model(self, theta) -> mujoco.MjModel:
        """The scene with this row's joint stiffness and damping (as the reference backend)."""
        m = copy.copy(self.base)
        params_lib.apply_params_mj(m, np.asarray(theta, dtype=float), self.param_map)
        return m

    def coefficients(self, thetas) -> tuple[np.ndarray, np.ndarray]:
        """Contact stiffness and damping (N, P) of each row (`params.contact_coefficients`)
        in NumPy float64: a parameter's value or the fixed feet value per pair (no JAX
        program compiled per batch size)."""
        thetas = np.atleast_2d(np.asarray(thetas, dtype=np.float64))

        def col(name, value):
            return (thetas[:, names.PARAM_INDEX[name]] if name else
                    np.full(len(thetas), float(value)))
        k = [col(p[3], self.fixed.feet_stiffness) for p in names.CONTACT_PAIRS]
        c = [col(p[4], self.fixed.feet_damping) for p in names.CONTACT_PAIRS]
        return np.stack(k, axis=1), np.stack(c, axis=1)

    def _settle_row(self, stiff, damp, k, c):
        """Settled (qpos, friction deflections, settle time, at rest) from the model's qpos0;
        at rest: every |qvel| below `settle_tol` when settling stopped."""
        cfg = self.config
        q = np.array(self.base.qpos0, dtype=np.float64)
        v = np.zeros(self.base.nv)
        z = np.zeros((self.geom.n_pairs, 3))
        n_chunks = max(1, int(round(cfg.settle_time / (cfg.settle_chunk * cfg.timestep))))
        t = self._lib.shm_settle(q, v, z, stiff, damp + self._settle_damping, k, c, n_chunks,
                                 cfg.settle_chunk, cfg.settle_tol)
        return q, z, float(t), bool(np.all(np.abs(v) < cfg.settle_tol))

    def settle(self, theta) -> tuple[np.ndarray, np.ndarray, float]:
        """One parameter set (32,) settled on the seat, as each row of `simulate_rows` is
        before its shaking: (qpos (nq,), friction deflections (P, 3), settle time in s)."""
        q, z, t, _ = (x[0] for x in self.settle_rows(np.asarray(theta)[None]))
        return q, z, float(t)

    def pose(self, q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(xpos (B, 3), xmat (B, 3, 3)) of the response bodies and the pelvis position (3,)
        at qpos `q`."""
        out, pelvis = np.zeros(12 * len(self._resp_bodies)), np.zeros(3)
        self._lib.shm_pose(np.ascontiguousarray(q, dtype=np.float64), out, pelvis)
        out = out.reshape(-1, 12)
        return out[:, :3], out[:, 3:].reshape(-1, 3, 3), pelvis

    def joint_arrays(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """This row's joint stiffness (njnt,) and dof damping (nv,), as the step reads them:
        `row_model`'s values without copying the model (2 ms per copy)."""
        theta, pm = np.asarray(theta, dtype=np.float64), self.param_map
        stiff = np.array(self.base.jnt_stiffness, dtype=np.float64)
        damp = np.array(self.base.dof_damping, dtype=np.float64)
        stiff[list(pm.stiff_jnt)] = theta[list(pm.stiff_param)]
        damp[list(pm.damp_dof)] = theta[list(pm.damp_param)]
        return stiff, damp

    def settle_rows(self, thetas) -> tuple[np.ndarray, ...]:
        """Each row settled as `simulate_rows` settles it, rows over the threads: (qpos
        (N, nq), friction deflections (N, P, 3), settle time (N,), at rest (N,) bool: every
        |qvel| below `settle_tol` when settling stopped); what a linearisation about the
        settled state starts from (`response.linear`)."""
        thetas = np.atleast_2d(np.asarray(thetas, dtype=np.float64))
        k, c = self.coefficients(thetas)

        def one(i):
            return self._settle_row(*self.joint_arrays(thetas[i]), np.ascontiguousarray(k[i]),
                                    np.ascontiguousarray(c[i]))

        rows = self._map(one, range(len(thetas)))
        return (np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows]),
                np.array([r[2] for r in rows]), np.array([r[3] for r in rows]))

    def _row(self, theta, k, c, disp, vel):
        """Segments (T, 3, 6), diverged, settle time of one row; disp, vel (T_steps, 3)."""
        cfg = self.config
        stiff, damp = self.joint_arrays(theta)
        q, z, t_settle, _ = self._settle_row(stiff, damp, k, c)
        pos0, rot0, pelvis0 = self.pose(q)
        n_samples = len(disp) // cfg.substeps
        pose = np.zeros((n_samples, 12 * len(self._resp_bodies)))
        status = self._lib.shm_excite(q, np.zeros(self.base.nv), z, stiff, damp, k, c, n_samples,
                                      cfg.substeps, disp, vel, pelvis0, cfg.max_excursion, pose)
        if status < 0:
            return np.zeros((n_samples, 3, 6)), True, t_settle
        pose = pose.reshape(n_samples, -1, 12)
        rel = np.einsum("bji,tbjk->tbik", rot0, pose[..., 3:].reshape(n_samples, -1, 3, 3))
        segs = np.concatenate([pose[..., :3] - pos0, cardan_xyz(rel, xp=np)], axis=-1)
        return segs, False, t_settle

    # ---- batches ---------------------------------------------------------------------------
    def simulate_rows(self, thetas, signals, which) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Row i settled and shaken by signals[which[i]]: (segments (N, T, 3, 6), diverged (N,),
        settle time (N,)), rows in parallel over `threads` threads."""
        thetas = np.atleast_2d(np.asarray(thetas, dtype=np.float64))
        which = np.asarray(which, dtype=int).reshape(-1)
        if which.shape[0] != thetas.shape[0]:
            raise ValueError(f"simulate_rows: {thetas.shape[0]} rows but {which.shape[0]} "
                             "signal indices")
        motion = [tuple(np.ascontiguousarray(x, dtype=np.float64)
                        for x in signal_lib.translation(s)) for s in signals]
        k, c = self.coefficients(thetas)
        jobs = [(thetas[i], np.ascontiguousarray(k[i]), np.ascontiguousarray(c[i]),
                 *motion[which[i]]) for i in range(len(thetas))]
        rows = self._map(lambda job: self._row(*job), jobs)
        return (np.stack([r[0] for r in rows]), np.array([r[1] for r in rows]),
                np.array([r[2] for r in rows]))

    def _map(self, fn, jobs) -> list:
        """fn over jobs on the pool of `threads` threads (in this thread for one job)."""
        jobs = list(jobs)
        if self.threads == 1 or len(jobs) == 1:
            return [fn(job) for job in jobs]
        if self._pool is None:
            self._pool = cf.ThreadPoolExecutor(self.threads, thread_name_prefix="mjx_shm-native")
        return list(self._pool.map(fn, jobs))

    def simulate(self, theta, signal) -> Responses:
        """Settles and shakes one parameter set (as `mujoco_c.CSimulator.simulate`)."""
        segs, div, t = self.simulate_rows(np.atleast_2d(theta), [signal], [0])
        time, plat = signal_record(signal, self.config.substeps)
        return Responses(time=time, platform=plat, segments=segs, diverged=div, settle_time=t)

    def close(self, wait: bool = True) -> None:
        """Ends the threads: after the queued rows (wait), or after the running ones."""
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=wait, cancel_futures=not wait)


class Native(CpuBackend):
    """The `native` backend: `NativeSimulator` with `workers` threads (None: one per core).
    The library is built (or loaded from the cache) here, so an impossible build raises
    NativeUnavailable before any work is queued."""

    name = "native"

    def __init__(self, config: SimConfig, workers: int | None = None):
        self.simulator = NativeSimulator(config, threads=workers)

    def describe(self) -> str:
        return self.simulator.describe()

    def simulate(self, thetas, signals, which) -> Batch:
        segs, div, t_settle = self.simulator.simulate_rows(thetas, signals, which)
        return Batch(segments=segs, diverged=div, settle_time=t_settle)

    def close(self, kill: bool = False) -> None:
        # A row takes well under a second of native time: rows already running finish
        # (threads cannot be stopped), queued ones are cancelled.
        self.simulator.close(wait=not kill)
