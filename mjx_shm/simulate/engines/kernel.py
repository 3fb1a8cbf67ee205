"""The whole simulation of a block of rows as one GPU kernel (Pallas, Triton backend).

`fused.FusedSimulator` on a GPU. Each GPU thread owns one parameter set and loops over all
physics steps with the state in registers: one kernel launch per batch instead of ~490 per
physics step (bench/FINDINGS.md, "MJX on a GPU is launch-bound" and "The fused step"). The
step is `physics.tree`'s scalar code, unchanged; the loops, the decimation, the rest checks
and the divergence rule are those of `rollout.Simulator` (see `_settle_kernel`, `_excite_kernel`).

Layout: one row per parameter set; each kernel reads its inputs as ONE (block, 128) load and
writes ONE packed store per recorded sample. Why: Triton's coalescing pass walks the whole
kernel for every tensor load and store, so its time grows with (loads + stores) x (kernel
size)^2; one load per state entry did not compile in minutes, the packed kernels compile in
seconds (bench/FINDINGS.md, "Why the fused kernels read and write packed rows").
Input columns: theta 0-31, settled qpos 32-58, settled friction deflections 59-79 (7 pairs x
3), and for the excitation the settled pose 80-115 and the index of the row's signal (116).
The signals are a separate input of any count S, (T, S, 8) (`kernel_signals`): at step t,
signal s's displacement x, y, z, velocity x, y, z and two zeros, so that each physics step
reads its row's platform motion with ONE gather load (`platform_value`); rows of a block may
follow different signals. The contact stiffness and damping are read from theta inside the
kernel.
Settle output (width 64): qpos, the friction deflections, then the settling time.
Excitation outputs per recorded sample (width 32): for each response body its position
relative to the settled one (3) and the five entries of R_settled^T R that the Cardan angles
need (r00, r10, r20, r21, r22), then the divergence flag (column 24); the angles are taken
afterwards in plain JAX.

Layer: engine (`simulate.engines`): imports `mjx_shm.model`, `simulate.physics` and other
engines only.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import functools
import logging

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from mjx_shm.model import names
from mjx_shm.simulate.engines import rollout
from mjx_shm.simulate.physics import signal as signal_lib, tree

_log = logging.getLogger(__name__)
N_CHANNELS = 8          # per response body: dx, dy, dz, r00, r10, r20, r21, r22
R_ENTRIES = ((0, 0), (1, 0), (2, 0), (2, 1), (2, 2))   # what `rollout.cardan_xyz` reads


def _compiler_params(num_warps: int):
    from jax.experimental.pallas import triton as pltr

    return pltr.CompilerParams(num_warps=num_warps, num_stages=1)


IN_WIDTH, OUT_WIDTH, SETTLE_WIDTH = 128, 32, 64
TH, Q, Z, POSE, SIG = 0, 32, 59, 80, 116             # first input column of each field
N_Z = 21                                              # friction deflections: 7 pairs x 3
DIV = 24                                              # output column of the divergence flag
# Per step and signal: displacement x, y, z, velocity x, y, z, two zeros (a power of two:
# Pallas-Triton splits a loaded block only in halves).
PLATFORM_WIDTH = 8


def _unpack(ref):
    """A (block, W) ref as W (block,) columns, from one load (`lax.split` halves it
    log2(W) times: Pallas-Triton splits only in powers of two)."""
    x = ref[...]
    return tuple(col.reshape(x.shape[0]) for col in jnp.split(x, x.shape[1], axis=1))


def _pack(cols, width):
    """(block,) columns -> one (block, width) array (zeros after the last column), for one
    store. Pallas-Triton concatenates only pairs of [..., 1] arrays into [..., 2] (`tt.join`),
    so columns are paired level by level, each level interleaving its two halves; feeding
    them in bit-reversed order makes the result's columns come out in their natural order."""
    zero = jnp.zeros_like(cols[0])
    cols = list(cols) + [zero] * (width - len(cols))
    bits = width.bit_length() - 1
    parts = [cols[int(format(j, f"0{bits}b")[::-1], 2)][:, None] for j in range(width)]
    n = parts[0].shape[0]
    while len(parts) > 1:
        w = parts[0].shape[1]
        parts = [jnp.concatenate([a.reshape(n, w, 1), b.reshape(n, w, 1)], axis=2)
                 .reshape(n, 2 * w) for a, b in zip(parts[0::2], parts[1::2])]
    return parts[0]


def _response(sim, kin, ref):
    """(3 bodies x 8) channels of the pre-step pose against the settled reference `ref`
    (per body: position (3), matrix rows (9)); and the pelvis position."""
    out, pelvis = [], None
    for r, b in enumerate(int(x) for x in sim.response_bodies):
        pos, mat = kin.xpos[b], kin.xmat[b]
        rpos = ref[12 * r:12 * r + 3]
        rmat = tuple(ref[12 * r + 3 + 3 * i:12 * r + 6 + 3 * i] for i in range(3))
        rel = lambda i, j: tree.dot(tuple(rmat[k][i] for k in range(3)),   # noqa: E731
                                    tuple(mat[k][j] for k in range(3)))
        out += [pos[0] - rpos[0], pos[1] - rpos[1], pos[2] - rpos[2]]
        out += [rel(i, j) for i, j in R_ENTRIES]
        if b == sim.pelvis:
            pelvis = tuple(p - q for p, q in zip(pos, rpos))
    return tuple(out), pelvis


def _step(sim, q, v, z, stiff, damp, k, c, px, pv):
    """One physics step; z: flat tuple of the pairs' friction deflections (3 per pair)."""
    kin = tree.kinematics(sim.tree, q)
    vel, acc = tree.velocities(sim.tree, kin, v)
    pairs = tuple(tuple(z[3 * p:3 * p + 3]) for p in range(len(z) // 3))
    wrenches, zn = sim.contact_wrenches(kin, vel, k, c, px, pv, pairs)
    qn, vn = tree.euler_step(sim.tree, q, v, stiff, damp, wrenches, kin=kin, vel_acc=(vel, acc))
    return qn, vn, tuple(x for zp in zn for x in zp), kin


def _finite(xs):
    ok = None
    for x in xs:
        f = jnp.abs(x) < jnp.inf          # False for NaN and +-inf
        ok = f if ok is None else ok & f
    return ok


def _settle_kernel(in_ref, out_ref, *, sim, n_chunks):
    cfg, tm = sim.config, sim.tree
    nq, nv = tm.nq, tm.nv
    cols = _unpack(in_ref)
    theta = cols[TH:TH + 32]
    stiff, damp = sim.joint_params(theta, sim.settle_damping)
    k, c = sim.contact_coefficients(theta)
    q = cols[Q:Q + nq]
    v = tuple(jnp.zeros_like(q[0]) for _ in range(nv))
    z = tuple(jnp.zeros_like(q[0]) for _ in range(N_Z))
    zero = (0.0, 0.0, 0.0)

    def inner(_, qvz):
        qn, vn, zn, _ = _step(sim, qvz[:nq], qvz[nq:nq + nv], qvz[nq + nv:], stiff, damp, k, c,
                              zero, zero)
        return tuple(qn) + tuple(vn) + tuple(zn)

    def chunk(_, carry):
        q, v, z = carry[:nq], carry[nq:nq + nv], carry[nq + nv:nq + nv + N_Z]
        done, t = carry[-2], carry[-1]
        out = jax.lax.fori_loop(0, cfg.settle_chunk, inner, q + v + z)
        q = tuple(jnp.where(done, a, b) for a, b in zip(q, out[:nq]))
        v = tuple(jnp.where(done, a, b) for a, b in zip(v, out[nq:nq + nv]))
        z = tuple(jnp.where(done, a, b) for a, b in zip(z, out[nq + nv:]))
        t = jnp.where(done, t, t + cfg.settle_chunk * cfg.timestep)
        vmax = functools.reduce(jnp.maximum, [jnp.abs(x) for x in v])
        done = done | (vmax < cfg.settle_tol)
        return q + v + z + (done, t)

    init = q + v + z + (jnp.zeros(q[0].shape, bool), jnp.zeros_like(q[0]))
    out = jax.lax.fori_loop(0, n_chunks, chunk, init)
    # qpos, friction deflections, then settling time
    out_ref[...] = _pack(out[:nq] + out[nq + nv:nq + nv + N_Z] + (out[-1],), SETTLE_WIDTH)


def kernel_signals(signals, dtype=np.float64) -> np.ndarray:
    """The signals as the excitation kernel reads them: (T, S, PLATFORM_WIDTH) with S =
    `rollout.signal_slots(len(signals))`; [t, s] holds signal s's displacement x, y, z and
    velocity x, y, z at step t (`signal.translation`), then zeros (and zeros for the slots
    after the real signals). Filled signal by signal in `dtype`: 1,024 slots of 40 s at 1 ms
    are 1.3 GB in float32."""
    out = np.zeros((signals[0].n_samples, rollout.signal_slots(len(signals)), PLATFORM_WIDTH),
                   dtype)
    for s, sig in enumerate(signals):
        out[:, s, :3], out[:, s, 3:6] = signal_lib.translation(sig)
    return out


def platform_value(sig, plat_ref, i):
    """The platform's displacement (x, y, z) and velocity (x, y, z) at step i for each row:
    one gather of the rows' signals `sig` (block,) int from `plat_ref` (`kernel_signals`)."""
    x = plat_ref[i, sig, :]                                             # (block, 8)
    cols = tuple(c.reshape(x.shape[0]) for c in jnp.split(x, PLATFORM_WIDTH, axis=1))
    return cols[:3], cols[3:6]


def _excite_kernel(in_ref, plat_ref, out_ref, *, sim, n_samples):
    cfg, tm = sim.config, sim.tree
    nq, nv = tm.nq, tm.nv
    cols = _unpack(in_ref)
    theta = cols[TH:TH + 32]
    stiff, damp = sim.joint_params(theta)
    k, c = sim.contact_coefficients(theta)
    q_set = cols[Q:Q + nq]
    z_set = cols[Z:Z + N_Z]
    v_set = tuple(jnp.zeros_like(q_set[0]) for _ in range(nv))
    ref = cols[POSE:POSE + 36]
    sig = cols[SIG].astype(jnp.int32)                 # the row's signal
    sub = cfg.substeps
    n_state = nq + nv + N_Z

    def inner(j, carry, base):
        q, v, z = carry[:nq], carry[nq:nq + nv], carry[nq + nv:n_state]
        px, pv = platform_value(sig, plat_ref, base + j)
        qn, vn, zn, kin = _step(sim, q, v, z, stiff, damp, k, c, px, pv)
        resp, pelvis = _response(sim, kin, ref)
        return tuple(qn) + tuple(vn) + tuple(zn) + resp + pelvis

    n_resp = N_CHANNELS * len(sim.response_bodies)

    def sample(s, carry):
        state, div = carry[:n_state], carry[-1]
        filler = tuple(jnp.zeros_like(q_set[0]) for _ in range(n_resp + 3))
        out = jax.lax.fori_loop(0, sub, functools.partial(inner, base=s * sub),
                                state + filler)
        qn, vn = out[:nq], out[nq:nq + nv]
        resp, pelvis = out[n_state:-3], out[-3:]
        excursion = jnp.sqrt(tree.dot(pelvis, pelvis))
        bad = ~_finite(qn + vn) | (excursion > cfg.max_excursion)
        div = div | bad
        out_ref[s, :, :] = _pack(tuple(resp) + (div.astype(q_set[0].dtype),), OUT_WIDTH)
        restart = q_set + v_set + z_set
        state = tuple(jnp.where(div, a, b) for a, b in zip(restart, out[:n_state]))
        return state + (div,)

    init = q_set + v_set + z_set + (jnp.zeros(q_set[0].shape, bool),)
    jax.lax.fori_loop(0, n_samples, sample, init)


def _target_gpu():
    """Where no GPU is present, an abstract H100 to lower for: from jax 0.11 the Pallas-Triton
    lowering asks the device for its compute capability and refuses a CPU."""
    if jax.default_backend() == "gpu":
        return contextlib.nullcontext()
    from jax.sharding import AbstractDevice, AbstractMesh, use_abstract_mesh
    h100 = AbstractDevice(device_kind="NVIDIA H100 80GB HBM3", num_cores=132, platform="gpu")
    return use_abstract_mesh(AbstractMesh((1,), ("rows",), abstract_device=h100))


def triton_modules(jitted, *args, **kwargs) -> list[str]:
    """Texts of the Triton modules of the Pallas kernels in `jitted(*args, **kwargs)`, lowered
    for CUDA; works without a GPU. For checks of what Triton will be asked to compile (tests,
    bench/triton_compile_cpu.py). Uses JAX's private Pallas-Triton lowering hook."""
    from jax._src.pallas.triton import pallas_call_registration as registration

    modules, original = [], registration.lowering.lower_jaxpr_to_triton_module

    def capture(*a, **k):
        result = original(*a, **k)
        modules.append(result.module.operation.get_asm(enable_debug_info=False))
        return result

    registration.lowering.lower_jaxpr_to_triton_module = capture
    try:
        with _target_gpu():
            jitted.trace(*args, **kwargs).lower(lowering_platforms=("cuda",))
    finally:
        registration.lowering.lower_jaxpr_to_triton_module = original
    return modules


# XLA releases the GIL while it compiles, so the programs compile side by side.
_COMPILER = cf.ThreadPoolExecutor(3, thread_name_prefix="mjx_shm-compile")


class AheadOfTime:
    """A jitted function whose compilations for announced shapes start early, in the
    background: `start(*shape_structs)` lowers and compiles it on a worker thread, and a later
    call with arrays of exactly those shapes and dtypes runs that executable (waiting for it
    if need be). Any other call goes through the jit as usual.

    Why: the settle and excitation kernels take 16-20 s each to compile on an H100 and were
    compiled one after the other (settle, then the excitation only once settling had run);
    side by side the first batch waits for the longer of the two (bench/FINDINGS.md,
    "Compiling the kernels side by side")."""

    def __init__(self, fn, static_argnames=()):
        self.jitted = jax.jit(fn, static_argnames=static_argnames)
        self._compiled = {}
        self.hits = 0

    @staticmethod
    def _key(args, static):
        return (tuple((tuple(a.shape), jnp.dtype(a.dtype).name) for a in args),
                tuple(sorted(static.items())))

    def start(self, *specs, **static):
        key = self._key(specs, static)
        if key not in self._compiled:
            self._compiled[key] = _COMPILER.submit(
                lambda: self.jitted.lower(*specs, **static).compile())

    def __call__(self, *args, **static):
        future = self._compiled.get(self._key(args, static))
        if future is not None:
            try:
                compiled = future.result()
                out = compiled(*args)
                self.hits += 1
                return out
            except Exception as err:  # noqa: BLE001 - e.g. a type the executable rejects
                _log.warning("ahead-of-time executable not used (%s: %s); compiling on call",
                             type(err).__name__, err)
                self._compiled.pop(self._key(args, static), None)
        return self.jitted(*args, **static)


class KernelRunner:
    """Jitted settle/excite kernels of one `FusedSimulator` (one compilation per shape)."""

    def __init__(self, sim, block: int = 32, num_warps: int = 1, interpret: bool = False):
        if block & (block - 1):
            raise ValueError(f"kernel block {block} must be a power of two")
        self.sim, self.block, self.num_warps, self.interpret = sim, block, num_warps, interpret
        self._settle = AheadOfTime(self._settle_impl)
        self._excite = AheadOfTime(self._excite_impl)

    def _call(self, kernel, packed, signals, out_shape):
        """packed: (n, 128), split into blocks of rows; signals: arrays read whole by every
        block; out_shape: the output's shape with the row axis second to last."""
        n = packed.shape[0]
        lead, width = out_shape[:-2], out_shape[-1]
        return pl.pallas_call(
            kernel, grid=(n // self.block,),
            in_specs=[pl.BlockSpec((self.block, IN_WIDTH), lambda b: (b, 0))]
            + [pl.BlockSpec(x.shape, lambda b: (0,) * x.ndim) for x in signals],
            out_specs=pl.BlockSpec((*lead, self.block, width),
                                   lambda b: (0,) * len(lead) + (b, 0)),
            out_shape=jax.ShapeDtypeStruct(out_shape, packed.dtype),
            compiler_params=None if self.interpret else _compiler_params(self.num_warps),
            interpret=self.interpret)(packed, *signals)

    def _packed(self, thetas, qpos, bristle, extra=()):
        """One (n, 128) input: theta, qpos, the friction deflections, then the excitation's
        pose and signal index, each field at the column the kernels read it from."""
        fields = [thetas, qpos, bristle, *extra]
        starts = (TH, Q, Z, POSE, SIG)[:len(fields)]
        ends = starts[1:] + (IN_WIDTH,)
        x = jnp.zeros((thetas.shape[0], IN_WIDTH), thetas.dtype)
        for f, start, end in zip(fields, starts, ends):
            if start + f.shape[1] > end:    # a model with more state than these columns
                raise ValueError(f"kernel input field of {f.shape[1]} columns at column "
                                 f"{start} overruns column {end} (of {IN_WIDTH})")
            x = x.at[:, start:start + f.shape[1]].set(f.astype(thetas.dtype))
        return x

    def _settle_impl(self, thetas):
        sim, cfg, tm = self.sim, self.sim.config, self.sim.tree
        n = thetas.shape[0]
        q0 = jnp.broadcast_to(jnp.asarray(sim.mj_model.qpos0, thetas.dtype), (n, tm.nq))
        z0 = jnp.zeros((n, N_Z), thetas.dtype)
        n_chunks = max(1, int(round(cfg.settle_time / (cfg.settle_chunk * cfg.timestep))))
        kern = functools.partial(_settle_kernel, sim=sim, n_chunks=n_chunks)
        out = self._call(kern, self._packed(thetas, q0, z0), (), (n, SETTLE_WIDTH))
        z = out[:, tm.nq:tm.nq + N_Z].reshape(n, N_Z // 3, 3)
        return out[:, :tm.nq], z, out[:, tm.nq + N_Z]

    def _excite_impl(self, thetas, qpos, bristle, pose, sig, plat):
        """sig: (n, 1) each row's signal index (as a float); plat: `kernel_signals`."""
        sim, cfg = self.sim, self.sim.config
        n = thetas.shape[0]
        n_samples = plat.shape[0] // cfg.substeps
        n_resp = N_CHANNELS * len(sim.response_bodies)
        kern = functools.partial(_excite_kernel, sim=sim, n_samples=n_samples)
        out = self._call(kern, self._packed(thetas, qpos, bristle, (pose, sig)), (plat,),
                         (n_samples, n, OUT_WIDTH))
        diverged = out[-1, :, DIV] > 0.5
        out = jnp.moveaxis(out[..., :n_resp], 1, 0).reshape(n, n_samples, -1, N_CHANNELS)
        rot = jnp.zeros(out.shape[:-1] + (3, 3), out.dtype)    # the entries the angles need
        for ch, (i, j) in enumerate(R_ENTRIES):
            rot = rot.at[..., i, j].set(out[..., 3 + ch])
        segs = jnp.concatenate([out[..., :3], rollout.cardan_xyz(rot)], axis=-1)
        return jnp.where(diverged[:, None, None, None], 0.0, segs), diverged

    def triton_texts(self, thetas, excite_steps: int = 200,
                     kernels=("settle", "excite")) -> dict[str, str]:
        """{kernel: Triton module text} for `thetas` (rows a multiple of the block) and an
        excitation of `excite_steps` physics steps with three (zero) signals; see
        `triton_modules`."""
        n, zeros = thetas.shape[0], lambda *s: jnp.zeros(s, thetas.dtype)  # noqa: E731
        texts = {}
        if "settle" in kernels:
            [texts["settle"]] = triton_modules(self._settle.jitted, thetas)
        if "excite" in kernels:
            [texts["excite"]] = triton_modules(
                self._excite.jitted, thetas, zeros(n, self.sim.tree.nq), zeros(n, N_Z),
                zeros(n, self.pose_width), zeros(n, 1),
                zeros(excite_steps, rollout.signal_slots(3), PLATFORM_WIDTH))
        return texts

    # ---- host API ------------------------------------------------------------------------
    def padded(self, n: int) -> int:
        return -(-n // self.block) * self.block

    @property
    def pose_width(self) -> int:
        """Columns of the excitation's settled-pose input: xpos 3 + xmat 9 per response body."""
        return 12 * len(self.sim.response_bodies)

    def precompile(self, rows: int, n_steps: int, n_signals: int, dtype) -> None:
        """Starts compiling both kernels for `rows` rows and an excitation of `n_steps`
        physics steps with `n_signals` signals, side by side in the background."""
        n, nq = self.padded(rows), self.sim.tree.nq
        spec = lambda *shape: jax.ShapeDtypeStruct(shape, dtype)             # noqa: E731
        self._settle.start(spec(n, len(names.PARAM_NAMES)))
        self._excite.start(spec(n, len(names.PARAM_NAMES)), spec(n, nq), spec(n, N_Z),
                           spec(n, self.pose_width), spec(n, 1),
                           spec(n_steps, rollout.signal_slots(n_signals), PLATFORM_WIDTH))

    def platform(self, signals, dtype) -> jax.Array:
        """`kernel_signals(signals)` on the device, once per batch (every chunk reads it)."""
        return jnp.asarray(kernel_signals(signals, np.dtype(dtype)))

    def settle(self, thetas: np.ndarray):
        n = thetas.shape[0]
        q, z, t = self._settle(rollout.pad_rows(jnp.asarray(thetas), self.padded(n)))
        return q[:n], z[:n], t[:n]

    def excite(self, thetas, qpos, bristle, pose, which, plat):
        """Shakes settled rows, row r with signal `which[r]` of `plat` (`platform`)."""
        n = thetas.shape[0]
        rows = lambda x: rollout.pad_rows(jnp.asarray(x), self.padded(n))    # noqa: E731
        sig = np.asarray(which, dtype=float).reshape(n, 1)      # exact in float32 below 2^24
        segs, div = self._excite(rows(thetas), rows(qpos), rows(bristle), rows(pose), rows(sig),
                                 plat)
        return segs[:n], div[:n]
