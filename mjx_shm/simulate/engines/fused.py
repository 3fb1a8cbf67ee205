"""The `fused` backend: the same settle/excite programs as `rollout.Simulator`, with MJX's step
replaced by this model's dynamics unrolled into scalar arithmetic (`simulate.physics.tree`).

Same physics, same contact law, same recording and divergence rules as the MJX backend (tests
compare both with MuJoCo C); what changes is how XLA sees one step: a chain of elementwise
operations on (batch,) arrays instead of ~490 small kernels, so a GPU step at the thesis's
grid sizes costs a few kernel launches (bench/FINDINGS.md). Only the simulation is fused;
the gradient refinement keeps MJX.

State between settle and excite: a dict of qpos (nq,), qvel (nv,) and the settled pose of the
response bodies (xpos (3, 3), xmat (3, 3, 3)), batch axis first.

Layer: engine (`simulate.engines`): imports `mjx_shm.model`, `simulate.physics` and other
engines only.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from mjx_shm.model import names
from mjx_shm.simulate.engines import kernel as kernel_lib, rollout
from mjx_shm.simulate.engines.protocol import Batched
from mjx_shm.simulate.physics import contact, tree


KERNELS = ("auto", "pallas", "interpret", "xla")


FAST_MATH_ENV = "MJX_SHM_FAST_MATH"
# On by default: faster per step on an H100 at float32 round-off, with the same choices in a
# thesis pass (bench/FINDINGS.md, "Why fast_math is the fused kernel's default").
FAST_MATH_DEFAULT = True


def default_fast_math() -> bool:
    """`fast_math` unless given: $MJX_SHM_FAST_MATH (1/on/true or 0/off/false), else
    FAST_MATH_DEFAULT. An environment switch, not a sweep key: it changes the kernel's float32
    round-off only, like the choice of backend, so it is not part of a definition's hash."""
    value = os.environ.get(FAST_MATH_ENV, "").strip().lower()
    if not value:
        return FAST_MATH_DEFAULT
    if value in ("1", "on", "true", "yes"):
        return True
    if value in ("0", "off", "false", "no"):
        return False
    raise ValueError(f"{FAST_MATH_ENV}={value!r}: use 1/on/true or 0/off/false")


class FusedSimulator(rollout.Simulator):
    """`rollout.Simulator` with the fused step (backend `fused`).

    kernel: "pallas" runs each batch chunk as one GPU kernel (`engines.kernel`); "xla" keeps
    the vmapped scans of the base class with the fused step inside (any platform; on XLA:CPU
    its compilation takes minutes); "interpret" is the Pallas kernel run by Pallas's
    interpreter (CPU tests of the kernel's loops); "auto" is pallas on one GPU, else xla.
    fast_math: sines, cosines and powers by `tree.sincos`/`tree.power`'s short forms (error
    < 1e-8, below float32's round-off) instead of the GPU's large library routines; None:
    `default_fast_math()`.
    """

    def __init__(self, config: rollout.SimConfig = rollout.SimConfig(), model=None, fixed=None,
                 kernel: str = "auto", block: int = 32, num_warps: int = 1,
                 fast_math: bool | None = None):
        if fast_math is None:
            fast_math = default_fast_math()
        if kernel not in KERNELS:
            raise ValueError(f"kernel {kernel!r}: use one of {', '.join(KERNELS)}")
        super().__init__(config, model, fixed)
        self.tree = tree.TreeModel.from_model(self.mj_model, fast_math=fast_math)
        if kernel == "auto":
            kernel = ("pallas" if jax.default_backend() == "gpu" and self._sharding is None
                      else "xla")
        if kernel != "xla" and self._sharding is not None:
            raise ValueError("the fused kernel runs on one device: set batch.devices: 1 or "
                             "use kernel xla")
        self.kernel = kernel
        self._runner = None
        if kernel in ("pallas", "interpret"):
            self._runner = kernel_lib.KernelRunner(self, block=block, num_warps=num_warps,
                                                   interpret=kernel == "interpret")
            self._settled_jit = kernel_lib.AheadOfTime(jax.vmap(self._settled_state))
        pm = self.param_map
        self._stiff_of_joint = {int(j): int(p) for j, p in zip(pm.stiff_jnt, pm.stiff_param)}
        self._damp_of_dof = {int(k): int(p) for k, p in zip(pm.damp_dof, pm.damp_param)}
        self._pairs = [self.geom.pair(p) for p in range(self.geom.n_pairs)]
        self._coeff_of_pair = [(p[3], p[4]) for p in names.CONTACT_PAIRS]

    # ---- batched API on the kernel (the base class's scans otherwise) ------------------
    def _settled_state(self, qpos, bristle):
        xpos, xmat = self._pose(tree.kinematics(self.tree, tuple(qpos[i]
                                                                for i in range(self.tree.nq))))
        return dict(qpos=qpos, qvel=jnp.zeros(self.tree.nv, qpos.dtype), xpos=xpos, xmat=xmat,
                    bristle=bristle)

    def settle(self, thetas):
        if self._runner is None:
            return super().settle(thetas)
        states, times = [], []
        for _, block, keep in self._chunks(thetas):
            q, z, t = self._runner.settle(block)
            # The whole chunk, then the real rows, on the host: one compiled shape per chunk
            # size (slicing first would recompile for every grid size).
            states.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[:keep],
                                                 self._settled_jit(q, z)))
            times.append(np.asarray(t)[:keep])
        return (jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *states),
                np.concatenate(times))

    def precompile(self, signals) -> None:
        """Starts compiling the settle and excitation kernels for this simulator's chunk and
        `signals` (the excitations `excite_rows` will get) side by side, in the background;
        without the kernel (kernel="xla") nothing to do."""
        if self._runner is None:
            return
        n_steps, dtype = signals[0].n_samples, jnp.result_type(float)
        self._runner.precompile(self.config.chunk_size, n_steps, len(signals), dtype)
        self._settled_jit.start(
            jax.ShapeDtypeStruct((self.config.chunk_size, self.tree.nq), dtype),
            jax.ShapeDtypeStruct((self.config.chunk_size, self.geom.n_pairs, 3), dtype))

    def excite_rows(self, thetas, settled, signals, which):
        if self._runner is None:
            return super().excite_rows(thetas, settled, signals, which)
        which = rollout.check_rows(signals, which)
        # every signal of the batch in one input (`kernel.kernel_signals`, any count), each
        # row reading its own by index: one kernel call per chunk, whatever the signals
        plat = self._runner.platform(signals, jnp.result_type(float))
        segs, div = [], []
        for start, block, keep in self._chunks(thetas):
            rows = block.shape[0]
            part = jax.tree_util.tree_map(
                lambda x: rollout.pad_rows(np.asarray(x)[start:start + keep], rows), settled)
            idx = np.pad(which[start:start + keep], (0, rows - keep), mode="edge")
            pose = np.concatenate([part["xpos"], part["xmat"].reshape(rows, -1, 9)], axis=-1)
            s, dv = self._runner.excite(block, part["qpos"], part["bristle"].reshape(rows, -1),
                                        pose.reshape(rows, -1), idx, plat)
            segs.append(np.asarray(s)[:keep])
            div.append(np.asarray(dv)[:keep])
        return np.concatenate(segs), np.concatenate(div)

    # ---- parameters -------------------------------------------------------------------
    def joint_params(self, theta, extra_damping=None):
        """Per-joint stiffness and per-dof damping (tuples of scalars) from theta (32,)."""
        stiff = tuple(theta[self._stiff_of_joint[j]] if j in self._stiff_of_joint else s
                      for j, s in enumerate(self.tree.stiffness))
        damp = [theta[self._damp_of_dof[k]] if k in self._damp_of_dof else b
                for k, b in enumerate(self.tree.damping)]
        if extra_damping is not None:
            damp = [b + float(e) for b, e in zip(damp, extra_damping)]
        return stiff, tuple(damp)

    def contact_coefficients(self, theta):
        """Contact stiffness and damping per pair as tuples of scalars from theta (32,)
        (`params.contact_coefficients` in scalar form: a parameter or a fixed value)."""
        fixed = {"k": self.fixed.feet_stiffness, "c": self.fixed.feet_damping}
        k = tuple(theta[names.PARAM_INDEX[kp]] if kp else fixed["k"]
                  for kp, _ in self._coeff_of_pair)
        c = tuple(theta[names.PARAM_INDEX[cp]] if cp else fixed["c"]
                  for _, cp in self._coeff_of_pair)
        return k, c

    # ---- one step ---------------------------------------------------------------------
    def contact_wrenches(self, kin, vel, k, c, px, pv, bristle):
        """`contact.contact_wrenches` with this simulator's pairs and law."""
        cfg = self.config
        return contact.contact_wrenches(self.geom, self._pairs, cfg.contact_law, cfg.timestep,
                                        kin, vel, k, c, px, pv, bristle,
                                        fast=self.tree.fast_math)

    def _fused_step(self, qpos, qvel, bristle, stiff, damp, k, c, px, pv):
        """One physics step from arrays qpos (nq,), qvel (nv,), bristle (P, 3). Returns the
        new (qpos, qvel, bristle) arrays and the kinematics of the state the step started
        from (what the MJX backend records)."""
        q = tuple(qpos[i] for i in range(self.tree.nq))
        v = tuple(qvel[i] for i in range(self.tree.nv))
        z = tuple(tuple(bristle[p, i] for i in range(3)) for p in range(self.geom.n_pairs))
        kin = tree.kinematics(self.tree, q)
        vel, acc = tree.velocities(self.tree, kin, v)
        px, pv = tuple(px[i] for i in range(3)), tuple(pv[i] for i in range(3))
        wrenches, zn = self.contact_wrenches(kin, vel, k, c, px, pv, z)
        qn, vn = tree.euler_step(self.tree, q, v, stiff, damp, wrenches, kin=kin,
                                 vel_acc=(vel, acc))
        xp = tree.xp_of(*qn, *vn)
        return xp.stack(qn), xp.stack(vn), xp.stack([xp.stack(zp) for zp in zn]), kin

    def _pose(self, kin):
        bodies = [int(b) for b in self._resp_bodies]
        return (jnp.stack([jnp.stack(kin.xpos[b]) for b in bodies]),
                jnp.stack([jnp.stack([jnp.stack(r) for r in kin.xmat[b]]) for b in bodies]))

    # ---- one trajectory (vmapped by the base class) ------------------------------------
    def _settle_one(self, theta):
        cfg, tm = self.config, self.tree
        stiff, damp = self.joint_params(theta, self._settle_damping)
        k, c = self.contact_coefficients(theta)
        zero = jnp.zeros(3)
        n_chunks = max(1, int(round(cfg.settle_time / (cfg.settle_chunk * cfg.timestep))))
        qpos0 = jnp.asarray(self.mj_model.qpos0) + 0.0 * theta[0]

        def step(carry, i):
            qpos, qvel, z, done, t = carry
            qn, vn, zn, _ = self._fused_step(qpos, qvel, z, stiff, damp, k, c, zero, zero)
            qpos, qvel = jnp.where(done, qpos, qn), jnp.where(done, qvel, vn)
            z = jnp.where(done, z, zn)
            t = jnp.where(done, t, t + cfg.timestep)
            check = (i % cfg.settle_chunk) == cfg.settle_chunk - 1
            done = done | (check & (jnp.max(jnp.abs(qvel)) < cfg.settle_tol))
            return (qpos, qvel, z, done, t), None

        carry0 = (qpos0, jnp.zeros(tm.nv, qpos0.dtype),
                  jnp.zeros((self.geom.n_pairs, 3), qpos0.dtype), jnp.array(False),
                  jnp.array(0.0))
        (qpos, _, z, _, t), _ = jax.lax.scan(step, carry0,
                                             jnp.arange(n_chunks * cfg.settle_chunk))
        return self._settled_state(qpos, z), t

    def _excite_one(self, theta, settled, disp, vel, which=None):
        cfg = self.config
        stiff, damp = self.joint_params(theta)
        k, c = self.contact_coefficients(theta)
        sub = cfg.substeps
        n_samples = disp.shape[-2] // sub
        platform = rollout.platform_reader(which)
        pelvis = list(int(b) for b in self._resp_bodies).index(self._pelvis)
        ref_pos, ref_mat = settled["xpos"], settled["xmat"]

        def step(carry, i):
            qpos, qvel, z, diverged, buf = carry
            qn, vn, zn, kin = self._fused_step(qpos, qvel, z, stiff, damp, k, c,
                                               platform(disp, i), platform(vel, i))
            xpos, xmat = self._pose(kin)
            bad = (~jnp.all(jnp.isfinite(qn)) | ~jnp.all(jnp.isfinite(vn))
                   | (jnp.linalg.norm(xpos[pelvis] - ref_pos[pelvis]) > cfg.max_excursion))
            diverged = diverged | (((i % sub) == sub - 1) & bad)
            qpos = jnp.where(diverged, settled["qpos"], qn)
            qvel = jnp.where(diverged, settled["qvel"], vn)
            z = jnp.where(diverged, settled["bristle"], zn)
            rel = jnp.einsum("bji,bjk->bik", ref_mat, xmat)
            seg = jnp.concatenate([xpos - ref_pos, rollout.cardan_xyz(rel)], axis=-1)
            buf = jax.lax.dynamic_update_index_in_dim(buf, seg, i // sub, axis=0)
            return (qpos, qvel, z, diverged, buf), None

        buf0 = jnp.zeros((n_samples, len(self._resp_bodies), 6), settled["qpos"].dtype)
        (_, _, _, diverged, segs), _ = jax.lax.scan(
            step, (settled["qpos"], settled["qvel"], settled["bristle"], jnp.array(False), buf0),
            jnp.arange(n_samples * sub), unroll=cfg.unroll)
        segs = jnp.where(diverged, jnp.zeros_like(segs), segs)
        if which is not None:
            return segs, diverged
        plat = disp[sub - 1:n_samples * sub:sub]
        return segs, plat, diverged


class Fused(Batched):
    """The `fused` backend (`FusedSimulator`): both kernels compile side by side while the
    first batch waits for settling (`FusedSimulator.precompile`)."""

    def __init__(self, config: rollout.SimConfig):
        super().__init__("fused", lambda: FusedSimulator(config))

    def start(self, signals) -> None:
        super().start(signals)
        self.simulator.precompile(signals)

    def describe(self) -> str:
        return (f"{super().describe()}, fast_math "
                f"{'on' if default_fast_math() else 'off'}")
