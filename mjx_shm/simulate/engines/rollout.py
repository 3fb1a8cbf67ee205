"""Batched seat-vibration simulation in MJX: settle under gravity, then shake the platform.

One physics step is MuJoCo's `mj_step1` / contact forces / `mj_step2` split, written with MJX's
stage functions (`fwd_position`, `fwd_velocity`, ..., `euler`), so the penalty contact sees the
kinematics of the state it acts on (no one-step lag) exactly as the MuJoCo C reference does.
Integrator: MuJoCo's semi-implicit Euler, which integrates joint damping implicitly.

Static sizes (steps, sample decimation, batch chunk) are Python ints; the 32 parameters are
traced, so a new parameter grid never recompiles. The platform moves along x, y and z at
once: each signal is a (T, 3) displacement and velocity (`signal.translation`; a one-axis
signal has two zero columns), and the signals of a batch are one traced (S, T, 3) array, so
the three motions, or several rides, share one compiled program.

Layer: engine (`simulate.engines`): imports `mjx_shm.model`, `simulate.physics` and other
engines only.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_shm.model import builder, names, params as params_lib
from mjx_shm.simulate.engines import distributed
from mjx_shm.simulate.engines.mjx_quiet import mjx
from mjx_shm.simulate.physics import contact, signal as signal_lib


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Simulation settings (all static: changing one recompiles).

    Attributes:
      timestep: physics step (s); the thesis's 1 ms (Sec 3.2).
      sample_rate: rate of the recorded responses (Hz); 100 Hz as the thesis's analysis.
      settle_time: cap on the settling phase (s).
      settle_tol: settled when every |qvel| is below this (m/s or rad/s).
      settle_tau: time constant (s) of the extra damping used only while settling
        (c_i = M_ii / tau); the static equilibrium does not depend on damping.
      settle_chunk: steps between rest checks while settling.
      shear_ratio: tangential over normal contact stiffness and damping (`contact.ContactLaw`).
      damping_onset: penetration over which contact damping is phased in (m).
      normal_iterations: fixed-point steps of the contact normal on seat superellipsoids.
      max_excursion: a run whose pelvis leaves its settled position by more than this (m),
        or whose state turns non-finite, is flagged diverged.
      chunk_size: batch chunk (parameter sets per compiled call; padded).
      devices: local devices the batch axis is sharded over (None: all of them; the chunk
        is rounded up to a multiple). One device: no sharding.
      unroll: physics steps unrolled per loop iteration inside a sample (fewer, larger
        kernels per step on a GPU; bench/FINDINGS.md).
    """

    timestep: float = 1e-3
    sample_rate: float = 100.0
    settle_time: float = 3.0
    settle_tol: float = 1e-3
    settle_tau: float = 0.02
    settle_chunk: int = 50
    shear_ratio: float = contact.SHEAR_RATIO
    damping_onset: float = contact.DAMPING_ONSET
    normal_iterations: int = contact.NORMAL_ITERATIONS
    max_excursion: float = 0.5
    chunk_size: int = 64
    unroll: int = 1
    devices: int | None = None

    def __post_init__(self):
        if self.timestep <= 0 or self.sample_rate <= 0:
            raise ValueError("timestep and sample_rate must be positive")
        if abs(self.substeps * self.timestep * self.sample_rate - 1.0) > 1e-9:
            raise ValueError(
                f"sample_rate {self.sample_rate} Hz must divide 1/timestep = {1 / self.timestep} Hz")
        if self.chunk_size < 1:
            raise ValueError("chunk_size must be >= 1")
        self.contact_law  # checks the contact settings

    @property
    def contact_law(self) -> contact.ContactLaw:
        return contact.ContactLaw(shear_ratio=self.shear_ratio, damping_onset=self.damping_onset,
                                  iterations=self.normal_iterations)

    @property
    def substeps(self) -> int:
        return int(round(1.0 / (self.timestep * self.sample_rate)))


@dataclasses.dataclass(frozen=True)
class Responses:
    """Recorded responses (see docs/DESIGN.md).

    Attributes:
      time: (T,) s.
      platform: the platform displacement (m) at the recorded samples: (T,) along the
        excited axis for a one-axis signal (`signal.PlatformSignal` with `axis`), (T, 3)
        along x, y, z for a combined one.
      segments: (B, T, 3, 6) head/trunk/pelvis x (x, y, z, roll, pitch, yaw): m and rad,
        relative to the settled state (rotations: Cardan x-y-z angles of R_settled^T R(t)).
      diverged: (B,) bool.
      settle_time: (B,) s taken to settle (= cap if it never came to rest).
      reasons: B one-line reasons, None where a run is valid (`divergence.judge`, set by
        `simulation.Simulation`); None where the runs were not judged.

    An ensemble (`SimSettings.ensemble` K > 1, `simulation.Simulation`) adds a record axis
    after the batch axis: `segments (B, K, T_k, 3, 6)`, `platform (K, T_k)` (or
    `(K, T_k, 3)`), `time (T_k,)`, s from each record's start, every record after its
    discarded transient (T_k = `duration / K` of samples); `diverged (B,)` is True where
    any of a row's records diverged, `settle_time (B,)` the row's (one settle per set).
    """

    time: np.ndarray
    platform: np.ndarray
    segments: np.ndarray
    diverged: np.ndarray
    settle_time: np.ndarray
    reasons: tuple | None = None


class Settled(NamedTuple):
    """A settled body: MJX Data (kinematics of the settled pose) and the friction bristles
    (P, 3) that hold it; batch axis first when batched."""

    data: object
    bristle: jax.Array


def cardan_xyz(rot, xp=jnp):
    """Roll, pitch, yaw (rad) of R = Rz(yaw) Ry(pitch) Rx(roll); rot (..., 3, 3)."""
    roll = xp.arctan2(rot[..., 2, 1], rot[..., 2, 2])
    pitch = -xp.arcsin(xp.clip(rot[..., 2, 0], -1.0, 1.0))
    yaw = xp.arctan2(rot[..., 1, 0], rot[..., 0, 0])
    return xp.stack([roll, pitch, yaw], axis=-1)


def enable_compilation_cache() -> str | None:
    """Turns on JAX's persistent compilation cache (on by default: a sweep re-run or a new
    grid of the same shape skips XLA compilation). MJX_SHM_JAX_CACHE=off disables it; any
    other value is the cache folder (default ~/.cache/mjx_shm/jax)."""
    import os

    where = os.environ.get("MJX_SHM_JAX_CACHE", "")
    if where.lower() == "off":
        return None
    if not where:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        where = os.path.join(base, "mjx_shm", "jax")
    if jax.config.jax_compilation_cache_dir != where:
        jax.config.update("jax_compilation_cache_dir", where)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return where


class ModelSetup:
    """What both backends derive from the compiled scene: contact geometry, parameter map,
    response bodies and the settling damping."""

    def _setup(self, config: SimConfig, model: mujoco.MjModel | None,
               fixed: params_lib.FixedParams | None) -> mujoco.MjModel:
        self.config = config
        self.fixed = fixed or params_lib.FixedParams()
        m = model if model is not None else builder.load_model()
        m.opt.timestep = config.timestep
        self.geom = contact.ContactGeometry.from_model(m)
        self.param_map = params_lib.ParamMap.from_model(m)
        self._root = np.asarray(m.body_rootid)
        self._resp_bodies = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, names.RESPONSE_BODY[s])
             for s in names.RESPONSE_SEGMENTS])
        self._pelvis = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "pelvis")
        # Extra damping while settling: c_i = M_ii(qpos0) / tau (critically damps each dof
        # on its own inertia, whatever the parameter values).
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        self._settle_damping = np.diag(full) / config.settle_tau
        return m

    # Public names for code that builds its own loops on a simulator (search.objective, the
    # fused kernel's runner).
    @property
    def response_bodies(self) -> np.ndarray:
        """MuJoCo body ids of the response segments, `names.RESPONSE_SEGMENTS` order."""
        return self._resp_bodies

    @property
    def pelvis(self) -> int:
        """MuJoCo body id of the pelvis (the divergence rule's excursion is measured there)."""
        return self._pelvis

    @property
    def settle_damping(self) -> np.ndarray:
        """(nv,) extra joint damping used only while settling, M_ii(qpos0) / settle_tau."""
        return self._settle_damping

    def model_for(self, theta):
        """The model (MJX `Model` or `MjModel`, as the backend holds it) with the parameter
        vector `theta` (32,) applied."""
        return self._model_for(theta)

    def contact_params(self, theta):
        """Per-pair contact stiffness and damping (P,) of `theta`
        (`params.contact_coefficients` with this simulator's fixed feet values)."""
        return params_lib.contact_coefficients(theta, self.fixed)


class Simulator(ModelSetup):
    """Holds the compiled model and the jitted, vmapped settle/excite programs."""

    def __init__(self, config: SimConfig = SimConfig(), model: mujoco.MjModel | None = None,
                 fixed: params_lib.FixedParams | None = None):
        enable_compilation_cache()
        m = self._setup(config, model, fixed)
        self.mj_model = m
        # On this process's device: put_model's default, jax.devices()[0], belongs to process 0
        # under jax.distributed, and a jit may not close over another process's arrays.
        self.mx = mjx.put_model(m, device=jax.local_devices()[0])
        self._sharding = _batch_sharding(config.devices)
        self._settle_jit = jax.jit(jax.vmap(self._settle_one))
        # Each row picks one of several signals: the three motions' grids or end-of-pass
        # checks run as one program instead of one after another.
        self._excite_rows_jit = jax.jit(jax.vmap(self._excite_one,
                                                 in_axes=(0, 0, None, None, 0)))

    # ---- one trajectory --------------------------------------------------------------
    def _model_for(self, theta):
        return params_lib.apply_params_mjx(self.mx, theta, self.param_map)

    def physics_step(self, mx, d, z, k, c, px, pv):
        """One physics step from Data `d` and bristles `z` (P, 3); returns both advanced."""
        d = mjx.fwd_position(mx, d)
        d = mjx.fwd_velocity(mx, d)
        out = contact.contact_forces(
            self.geom, d.xpos, d.xmat, d.cvel, d.subtree_com[self._root], px, pv, k, c, z,
            self.config.contact_law, self.config.timestep, xp=jnp)
        xfrc = contact.to_xfrc(self.geom, out["force"], out["point"], d.xipos, xp=jnp)
        d = d.replace(xfrc_applied=xfrc)
        d = mjx.fwd_actuation(mx, d)
        d = mjx.fwd_acceleration(mx, d)
        d = d.replace(qacc=d.qacc_smooth)
        return mjx.euler(mx, d), out["bristle"]

    def _contact_coeffs(self, theta):
        return params_lib.contact_coefficients(theta, self.fixed)

    def _settle_one(self, theta):
        cfg = self.config
        mx = self._model_for(theta)
        mx_settle = mx.replace(dof_damping=mx.dof_damping + jnp.asarray(self._settle_damping))
        k, c = self._contact_coeffs(theta)
        zero = jnp.zeros(3)
        d0 = mjx.make_data(mx)
        n_chunks = max(1, int(round(cfg.settle_time / (cfg.settle_chunk * cfg.timestep))))

        # One flat scan over steps (a loop nested in a scan ran slower on XLA:CPU, bench/FINDINGS.md,
        # "One flat scan over physics steps"). Rest is checked every `settle_chunk` steps, as the C backend does;
        # a settled body is frozen (qpos, qvel: the rest of Data is recomputed from them).
        def step(carry, i):
            d, z, done, t = carry
            d_new, z_new = self.physics_step(mx_settle, d, z, k, c, zero, zero)
            d = d_new.replace(qpos=jnp.where(done, d.qpos, d_new.qpos),
                              qvel=jnp.where(done, d.qvel, d_new.qvel))
            z = jnp.where(done, z, z_new)
            t = jnp.where(done, t, t + cfg.timestep)
            check = (i % cfg.settle_chunk) == cfg.settle_chunk - 1
            done = done | (check & (jnp.max(jnp.abs(d.qvel)) < cfg.settle_tol))
            return (d, z, done, t), None

        z0 = jnp.zeros((self.geom.n_pairs, 3), d0.qpos.dtype)
        (d, z, done, t), _ = jax.lax.scan(step, (d0, z0, jnp.array(False), jnp.array(0.0)),
                                          jnp.arange(n_chunks * cfg.settle_chunk))
        # Kinematics of the settled state: the reference for relative responses.
        d = mjx.fwd_position(mx, d.replace(qvel=jnp.zeros_like(d.qvel)))
        return Settled(d, z), t

    def shake_step(self, mx, k, c, settled: Settled, state, diverged, px, pv, end_of_sample):
        """One physics step of the excitation from `settled`'s reference pose.

        `state` is (Data, bristles). Returns (next state, diverged flag, (3, 6) response row:
        translations relative to the settled positions and Cardan angles relative to the
        settled orientations). The flag is raised at a sample's last step once the state is
        non-finite or the pelvis has moved more than `max_excursion`; a diverged run restarts
        from its settled state each step, so its output stays finite.
        """
        bodies, pelvis = self._resp_bodies, self._pelvis
        ref = settled.data
        d, z = state
        d_new, z_new = self.physics_step(mx, d, z, k, c, px, pv)
        bad = (~jnp.all(jnp.isfinite(d_new.qpos)) | ~jnp.all(jnp.isfinite(d_new.qvel))
               | (jnp.linalg.norm(d_new.xpos[pelvis] - ref.xpos[pelvis])
                  > self.config.max_excursion))
        diverged = diverged | (end_of_sample & bad)
        d = d_new.replace(qpos=jnp.where(diverged, ref.qpos, d_new.qpos),
                          qvel=jnp.where(diverged, ref.qvel, d_new.qvel))
        z = jnp.where(diverged, settled.bristle, z_new)
        rel_rot = jnp.einsum("bji,bjk->bik", ref.xmat[bodies], d_new.xmat[bodies])
        seg = jnp.concatenate([d_new.xpos[bodies] - ref.xpos[bodies], cardan_xyz(rel_rot)],
                              axis=-1)
        return (d, z), diverged, seg

    def _excite_one(self, theta, settled, disp, vel, which=None):
        """disp, vel (T, 3); or (S, T, 3) with `which` picking the signal."""
        cfg = self.config
        mx = self._model_for(theta)
        k, c = self._contact_coeffs(theta)
        sub = cfg.substeps
        n_samples = disp.shape[-2] // sub
        platform = platform_reader(which)

        # Flat scan over physics steps; the response buffer (n_samples, 3, 6) lives in the
        # carry and each step overwrites its sample's row in place, so the last step of a
        # sample interval is what is kept (decimation without storing every step).
        def step(carry, i):
            state, diverged, buf = carry
            state, diverged, seg = self.shake_step(mx, k, c, settled, state, diverged,
                                                   platform(disp, i), platform(vel, i),
                                                   (i % sub) == sub - 1)
            buf = jax.lax.dynamic_update_index_in_dim(buf, seg, i // sub, axis=0)
            return (state, diverged, buf), None

        buf0 = jnp.zeros((n_samples, len(self._resp_bodies), 6))
        (_, diverged, segs), _ = jax.lax.scan(
            step, ((settled.data, settled.bristle), jnp.array(False), buf0),
            jnp.arange(n_samples * sub), unroll=cfg.unroll)
        segs = jnp.where(diverged, jnp.zeros_like(segs), segs)
        if which is not None:
            return segs, diverged
        plat = disp[sub - 1:n_samples * sub:sub]
        return segs, plat, diverged

    # ---- batched API -----------------------------------------------------------------
    def _put(self, x):
        """Batch-major array onto the devices: sharded along the batch axis if several."""
        return distributed.put(x, self._sharding)

    def _chunks(self, thetas: np.ndarray):
        thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
        n, size = thetas.shape[0], self.config.chunk_size
        if self._sharding is not None:           # equal shards on every device
            n_dev = self._sharding.mesh.size
            size = -(-size // n_dev) * n_dev
        for start in range(0, n, size):
            block = thetas[start:start + size]
            pad = size - block.shape[0]
            if pad:  # fixed chunk shape: one compilation for any batch size
                block = np.concatenate([block, np.repeat(block[-1:], pad, axis=0)])
            yield start, block, size - pad

    def settle(self, thetas):
        """Settles every parameter set. Returns (states, settle_time) with a batch axis."""
        states, times = [], []
        distributed.check_same_batch(thetas)
        for _, block, keep in self._chunks(thetas):
            with _mjx_promotion():
                d, t = self._settle_jit(self._put(block))
            states.append(jax.tree_util.tree_map(lambda x: x[:keep], d))
            times.append(distributed.to_host(t)[:keep])
        return (jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *states),
                np.concatenate(times))

    def excite(self, thetas, settled, settle_time, signal) -> Responses:
        """Shakes settled bodies with `signal` (a `physics.signal.PlatformSignal`, one-axis
        or (T, 3), or a `comfort.ride.RideSignal`)."""
        n = np.atleast_2d(np.asarray(thetas)).shape[0]
        segs, div = self.excite_rows(thetas, settled, [signal], np.zeros(n, dtype=int))
        time, plat = self.signal_record(signal)
        return Responses(time=time, platform=plat, segments=segs, diverged=div,
                         settle_time=np.asarray(settle_time))

    def excite_rows(self, thetas, settled, signals, which) -> tuple[np.ndarray, np.ndarray]:
        """Shakes settled bodies, row i with `signals[which[i]]`, all rows in one program.

        Args:
          thetas: (B, 32); settled: their settled states (`settle`).
          signals: signals of one length (e.g. the three motions', or rides): anything
            `signal.translation` reads, any number (compiled per `signal_slots` bucket).
          which: (B,) int, the signal of each row.

        Returns:
          segments (B, n_samples, 3, 6) and diverged (B,), as in `Responses`; the platform
          record and time axis of signal s are `signal_record(signals[s])`.
        """
        which = check_rows(signals, which)
        disp, vel = (distributed.replicate(x, self._sharding)
                     for x in stacked_translation(signals, signal_slots(len(signals))))
        segs, div = [], []
        for start, block, keep in self._chunks(thetas):
            sub = jax.tree_util.tree_map(
                lambda x: pad_rows(x[start:start + keep], block.shape[0]), settled)
            idx = np.pad(which[start:start + keep], (0, block.shape[0] - keep), mode="edge")
            with _mjx_promotion():
                sub = jax.tree_util.tree_map(self._put, sub)
                s, dv = self._excite_rows_jit(self._put(block), sub, disp, vel,
                                              self._put(idx))
            segs.append(distributed.to_host(s)[:keep])
            div.append(distributed.to_host(dv)[:keep])
        return np.concatenate(segs), np.concatenate(div)

    def excitation_program_text(self, thetas, settled, signals, which) -> str:
        """The compiled excitation program of one chunk of `thetas` (the same arguments as
        `excite_rows`, at most one chunk of rows), as the backend's HLO text: what a
        benchmark reads to count the kernels launched per physics step."""
        which = check_rows(signals, which)
        disp, vel = (distributed.replicate(x, self._sharding)
                     for x in stacked_translation(signals, signal_slots(len(signals))))
        _, block, keep = next(self._chunks(thetas))
        sub = jax.tree_util.tree_map(lambda x: pad_rows(x[:keep], block.shape[0]), settled)
        idx = np.pad(which[:keep], (0, block.shape[0] - keep), mode="edge")
        with _mjx_promotion():
            sub = jax.tree_util.tree_map(self._put, sub)
            return self._excite_rows_jit.lower(self._put(block), sub, disp, vel,
                                               self._put(idx)).compile().as_text()

    def signal_record(self, signal) -> tuple[np.ndarray, np.ndarray]:
        """(time, platform displacement) at the recorded samples, as `excite` returns them."""
        return signal_record(signal, self.config.substeps)

    def simulate(self, thetas, signals: dict) -> dict[str, Responses]:
        """Settles once per parameter set, then runs each motion's signal from that state."""
        settled, t = self.settle(thetas)
        return {motion: self.excite(thetas, settled, t, sig) for motion, sig in signals.items()}


def signal_record(signal, substeps: int) -> tuple[np.ndarray, np.ndarray]:
    """(time, platform displacement) of `signal` at the samples recorded every `substeps`
    physics steps (the last step of each): the displacement (n,) for a one-axis signal,
    (n, 3) for a combined one (`Responses.platform`)."""
    n = signal.n_samples // substeps
    return (np.asarray(signal.time)[substeps - 1:n * substeps:substeps],
            np.asarray(signal.displacement)[substeps - 1:n * substeps:substeps])


def check_rows(signals, which) -> np.ndarray:
    """`which` as an int32 row vector, after checking that the signals have one length and
    that every row names one of them (`excite_rows`' arguments)."""
    if len({s.n_samples for s in signals}) != 1:
        raise ValueError("excite_rows: the signals must have the same length")
    which = np.asarray(which, dtype=np.int32).reshape(-1)
    if which.size and (which.min() < 0 or which.max() >= len(signals)):
        raise ValueError(f"excite_rows: signal index out of range 0..{len(signals) - 1}")
    return which


MIN_SEEDED_SLOTS = 64    # signal slots of a batch with more than three signals (`signal_slots`)


def signal_slots(n: int) -> int:
    """Signals a batched program is compiled for when a batch has `n`: 3 for up to three (the
    three motions' own), else the next power of two, at least MIN_SEEDED_SLOTS. Why: the count
    is a static shape, and requests with their own signal seeds (`simulation.Request`) bring
    any count; in buckets an identify analysis, its recovery study and a strategy's noise
    draws share a few compiled programs (the fused kernel takes ~20 s to compile on an H100)
    instead of one per count. The slots after the n real signals hold zeros, and no row
    reads them."""
    return 3 if n <= 3 else max(MIN_SEEDED_SLOTS, 1 << (n - 1).bit_length())


def stacked_translation(signals, slots: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The signals' displacements and velocities as (S, T, 3) arrays (`signal.translation`);
    with `slots`, zeros after the real signals up to S = slots."""
    pairs = [signal_lib.translation(s) for s in signals]
    pad = ((0, 0 if slots is None else slots - len(pairs)), (0, 0), (0, 0))
    return (np.pad(np.stack([d for d, _ in pairs]), pad),
            np.pad(np.stack([v for _, v in pairs]), pad))


def platform_reader(which=None):
    """(signal array, step) -> platform vector (3,): step i of a signal (T, 3), or of signal
    `which` of stacked signals (S, T, 3)."""
    if which is None:
        return lambda x, i: x[i]
    return lambda x, i: x[which, i]


def _batch_sharding(devices: int | None):
    """NamedSharding of the batch axis over a 1-D mesh, or None for one device.

    The mesh holds this process's devices, or every process's under `jax.distributed`
    (`distributed.mesh_devices`); `devices` takes the first n of them.
    """
    avail = distributed.mesh_devices()
    n = len(avail) if devices is None else int(devices)
    if n < 1 or n > len(avail):
        raise ValueError(f"devices={devices}: {len(avail)} devices are available "
                         f"({jax.process_count()} process(es))")
    if distributed.is_multiprocess() and n != len(avail):
        raise ValueError(f"devices={devices}: a multi-process run uses every device "
                         f"({len(avail)}); leave batch.devices unset")
    if n == 1:
        return None
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(avail[:n]), ("batch",))
    return NamedSharding(mesh, PartitionSpec("batch"))


def pad_rows(x, rows):
    """`x` with its last row repeated up to `rows` rows; NumPy in, NumPy out (host-side
    padding compiles no device op per row count)."""
    pad = rows - x.shape[0]
    if pad == 0:
        return x
    xp = np if isinstance(x, np.ndarray) else jnp
    return xp.concatenate([x, xp.repeat(x[-1:], pad, axis=0)])


def _mjx_promotion():
    """MJX's own code relies on implicit rank promotion; allow it while tracing MJX even when
    the caller (e.g. our tests) makes it raise."""
    return jax.numpy_rank_promotion("allow")
