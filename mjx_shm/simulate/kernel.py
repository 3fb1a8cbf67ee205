"""The whole simulation of a block of rows as one GPU kernel (Pallas, Triton backend).

`fused.FusedSimulator` on a GPU. Each GPU thread owns one parameter set and loops over all
physics steps with the state in registers: one kernel launch per batch instead of ~490 per
physics step (bench/NOTES.md entries 5 and 7). The step is `simulate.tree`'s scalar code,
unchanged; the loops, the decimation, the rest checks and the divergence rule are those of
`rollout.Simulator` (see `_settle_kernel`, `_excite_kernel`).

Layout: batch is the last (contiguous) axis of every array, so a block's loads and stores
are coalesced; leading axes are padded to powers of two (Triton tensor shapes).
Outputs per recorded sample: for each response body its position relative to the settled one
(3) and the five entries of R_settled^T R that the Cardan angles need (r00, r10, r20, r21,
r22); the angles are taken afterwards in plain JAX.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from mjx_shm.simulate import tree

N_CHANNELS = 8          # per response body: dx, dy, dz, r00, r10, r20, r21, r22


def _pow2(n: int) -> int:
    return 1 << max(0, int(n - 1).bit_length())


def _compiler_params(num_warps: int):
    from jax.experimental.pallas import triton as pltr

    return pltr.CompilerParams(num_warps=num_warps, num_stages=1)


def _rows(ref, n):
    return tuple(ref[i, :] for i in range(n))


def _response(sim, kin, ref):
    """(3 bodies x 8) channels of the pre-step pose against the settled reference `ref`
    (per body: position (3), matrix rows (9)); and the pelvis position."""
    out, pelvis = [], None
    for r, b in enumerate(int(x) for x in sim._resp_bodies):
        pos, mat = kin.xpos[b], kin.xmat[b]
        rpos = ref[12 * r:12 * r + 3]
        rmat = tuple(ref[12 * r + 3 + 3 * i:12 * r + 6 + 3 * i] for i in range(3))
        rel = lambda i, j: tree.dot(tuple(rmat[k][i] for k in range(3)),   # noqa: E731
                                    tuple(mat[k][j] for k in range(3)))
        out += [pos[0] - rpos[0], pos[1] - rpos[1], pos[2] - rpos[2],
                rel(0, 0), rel(1, 0), rel(2, 0), rel(2, 1), rel(2, 2)]
        if b == sim._pelvis:
            pelvis = tuple(p - q for p, q in zip(pos, rpos))
    return tuple(out), pelvis


def _step(sim, q, v, stiff, damp, k, c, px, pv):
    kin = tree.kinematics(sim.tree, q)
    vel, acc = tree.velocities(sim.tree, kin, v)
    wrenches = sim._contact_wrenches(kin, vel, k, c, px, pv)
    qn, vn = tree.euler_step(sim.tree, q, v, stiff, damp, wrenches, kin=kin, vel_acc=(vel, acc))
    return qn, vn, kin


def _finite(xs):
    ok = None
    for x in xs:
        f = jnp.abs(x) < jnp.inf          # False for NaN and +-inf
        ok = f if ok is None else ok & f
    return ok


def _settle_kernel(theta_ref, kc_ref, q0_ref, qo_ref, vo_ref, t_ref, *, sim, n_chunks):
    cfg, tm = sim.config, sim.tree
    theta = _rows(theta_ref, 32)
    stiff, damp = sim._joint_params(theta, sim._settle_damping)
    k, c = _rows(kc_ref, 7), tuple(kc_ref[8 + i, :] for i in range(7))
    q = _rows(q0_ref, tm.nq)
    v = tuple(jnp.zeros_like(q[0]) for _ in range(tm.nv))
    zero = (0.0, 0.0, 0.0)

    def inner(_, qv):
        qn, vn, _ = _step(sim, qv[:tm.nq], qv[tm.nq:], stiff, damp, k, c, zero, zero)
        return tuple(qn) + tuple(vn)

    def chunk(_, carry):
        q, v, done, t = carry[:tm.nq], carry[tm.nq:-2], carry[-2], carry[-1]
        qv = jax.lax.fori_loop(0, cfg.settle_chunk, inner, q + v)
        q = tuple(jnp.where(done, a, b) for a, b in zip(q, qv[:tm.nq]))
        v = tuple(jnp.where(done, a, b) for a, b in zip(v, qv[tm.nq:]))
        t = jnp.where(done, t, t + cfg.settle_chunk * cfg.timestep)
        vmax = functools.reduce(jnp.maximum, [jnp.abs(x) for x in v])
        done = done | (vmax < cfg.settle_tol)
        return q + v + (done, t)

    init = q + v + (jnp.zeros(q[0].shape, bool), jnp.zeros_like(q[0]))
    out = jax.lax.fori_loop(0, n_chunks, chunk, init)
    for i in range(tm.nq):
        qo_ref[i, :] = out[i]
    for i in range(tm.nv):
        vo_ref[i, :] = out[tm.nq + i]
    t_ref[0, :] = out[-1]


def _excite_kernel(theta_ref, kc_ref, q0_ref, pose_ref, amp_ref, disp_ref, vel_ref,
                   out_ref, div_ref, *, sim, n_samples, n_signals):
    cfg, tm = sim.config, sim.tree
    theta = _rows(theta_ref, 32)
    stiff, damp = sim._joint_params(theta)
    k, c = _rows(kc_ref, 7), tuple(kc_ref[8 + i, :] for i in range(7))
    q_set = _rows(q0_ref, tm.nq)
    v_set = tuple(jnp.zeros_like(q_set[0]) for _ in range(tm.nv))
    ref = _rows(pose_ref, 36)
    amp = [[amp_ref[3 * s + d, :] for d in range(3)] for s in range(n_signals)]
    sub = cfg.substeps

    def platform(x_ref, i):
        vals = [x_ref[s, i] for s in range(n_signals)]           # one scalar per signal
        return tuple(functools.reduce(jnp.add, [amp[s][d] * vals[s] for s in range(n_signals)])
                     for d in range(3))

    def inner(j, carry, base):
        q, v = carry[:tm.nq], carry[tm.nq:tm.nq + tm.nv]
        i = base + j
        qn, vn, kin = _step(sim, q, v, stiff, damp, k, c, platform(disp_ref, i),
                            platform(vel_ref, i))
        resp, pelvis = _response(sim, kin, ref)
        return tuple(qn) + tuple(vn) + resp + pelvis

    n_resp = N_CHANNELS * len(sim._resp_bodies)

    def sample(s, carry):
        q, v, div = carry[:tm.nq], carry[tm.nq:tm.nq + tm.nv], carry[-1]
        filler = tuple(jnp.zeros_like(q[0]) for _ in range(n_resp + 3))
        out = jax.lax.fori_loop(0, sub, functools.partial(inner, base=s * sub),
                                q + v + filler)
        qn, vn = out[:tm.nq], out[tm.nq:tm.nq + tm.nv]
        resp, pelvis = out[tm.nq + tm.nv:-3], out[-3:]
        excursion = jnp.sqrt(tree.dot(pelvis, pelvis))
        bad = ~_finite(qn + vn) | (excursion > cfg.max_excursion)
        div = div | bad
        for ch in range(n_resp):
            out_ref[s, ch, :] = resp[ch]
        q = tuple(jnp.where(div, a, b) for a, b in zip(q_set, qn))
        v = tuple(jnp.where(div, a, b) for a, b in zip(v_set, vn))
        return q + v + (div,)

    init = q_set + v_set + (jnp.zeros(q_set[0].shape, bool),)
    out = jax.lax.fori_loop(0, n_samples, sample, init)
    div_ref[0, :] = out[-1].astype(div_ref.dtype)


def _pad(x, rows, cols):
    x = jnp.asarray(x)
    return jnp.pad(x, ((0, rows - x.shape[0]), (0, cols - x.shape[1])))


class KernelRunner:
    """Jitted settle/excite kernels of one `FusedSimulator` (one compilation per shape)."""

    def __init__(self, sim, block: int = 32, num_warps: int = 1, interpret: bool = False):
        if block & (block - 1):
            raise ValueError(f"kernel block {block} must be a power of two")
        self.sim, self.block, self.num_warps, self.interpret = sim, block, num_warps, interpret
        self._settle = jax.jit(self._settle_impl)
        self._excite = jax.jit(self._excite_impl, static_argnames=("n_signals",))

    def _call(self, kernel, inputs, outputs):
        """inputs: (array, batched) pairs; batched arrays are split into blocks of rows along
        their last axis, the others (the signals) are read whole by every block."""
        n = outputs[0].shape[-1]
        spec = lambda shape: pl.BlockSpec((*shape[:-1], self.block),        # noqa: E731
                                          lambda b: (0,) * (len(shape) - 1) + (b,))
        full = lambda shape: pl.BlockSpec(shape, lambda b: (0,) * len(shape))  # noqa: E731
        in_specs = [spec(x.shape) if batched else full(x.shape) for x, batched in inputs]
        return pl.pallas_call(
            kernel, grid=(n // self.block,), in_specs=in_specs,
            out_specs=[spec(o.shape) for o in outputs], out_shape=outputs,
            compiler_params=None if self.interpret else _compiler_params(self.num_warps),
            interpret=self.interpret)(*[x for x, _ in inputs])

    def _inputs(self, thetas):
        """theta (32, B) and the contact coefficients (16, B; k rows 0-6, c rows 8-14)."""
        k, c = self.sim._contact_coeffs(thetas)
        kc = jnp.concatenate([_pad(k.T, 8, k.shape[0]), _pad(c.T, 8, c.shape[0])])
        return thetas.T, kc

    def _settle_impl(self, thetas):
        sim, cfg, tm = self.sim, self.sim.config, self.sim.tree
        th, kc = self._inputs(thetas)
        n = th.shape[1]
        q0 = jnp.broadcast_to(jnp.asarray(sim.mj_model.qpos0, th.dtype)[:, None], (tm.nq, n))
        n_chunks = max(1, int(round(cfg.settle_time / (cfg.settle_chunk * cfg.timestep))))
        kern = functools.partial(_settle_kernel, sim=sim, n_chunks=n_chunks)
        outs = [jax.ShapeDtypeStruct((_pow2(tm.nq), n), th.dtype),
                jax.ShapeDtypeStruct((_pow2(tm.nv), n), th.dtype),
                jax.ShapeDtypeStruct((1, n), th.dtype)]
        rows = lambda x: _pad(x, _pow2(x.shape[0]), n)                     # noqa: E731
        qo, _, t = self._call(kern, [(rows(th), True), (rows(kc), True), (rows(q0), True)],
                              outs)
        return qo[:tm.nq].T, t[0]

    def _excite_impl(self, thetas, qpos, pose, amp, disp, vel, n_signals):
        sim, cfg, tm = self.sim, self.sim.config, self.sim.tree
        th, kc = self._inputs(thetas)
        n = th.shape[1]
        n_samples = disp.shape[-1] // cfg.substeps
        rows = lambda x: _pad(x, _pow2(x.shape[0]), n)                     # noqa: E731
        n_resp = N_CHANNELS * len(sim._resp_bodies)
        kern = functools.partial(_excite_kernel, sim=sim, n_samples=n_samples,
                                 n_signals=n_signals)
        outs = [jax.ShapeDtypeStruct((n_samples, _pow2(n_resp), n), th.dtype),
                jax.ShapeDtypeStruct((1, n), th.dtype)]
        inputs = [(rows(th), True), (rows(kc), True), (rows(qpos.T), True), (rows(pose.T), True),
                  (rows(amp.T), True), (disp, False), (vel, False)]
        out, div = self._call(kern, inputs, outs)
        out = jnp.moveaxis(out[:, :n_resp], -1, 0).reshape(n, n_samples, -1, N_CHANNELS)
        r00, r10, r20, r21, r22 = (out[..., 3 + i] for i in range(5))
        angles = jnp.stack([jnp.arctan2(r21, r22), -jnp.arcsin(jnp.clip(r20, -1.0, 1.0)),
                            jnp.arctan2(r10, r00)], axis=-1)
        segs = jnp.concatenate([out[..., :3], angles], axis=-1)
        diverged = div[0] > 0.5
        return jnp.where(diverged[:, None, None, None], 0.0, segs), diverged

    # ---- host API ------------------------------------------------------------------------
    def padded(self, n: int) -> int:
        return -(-n // self.block) * self.block

    def settle(self, thetas: np.ndarray):
        n = thetas.shape[0]
        th = np.concatenate([thetas, np.repeat(thetas[-1:], self.padded(n) - n, axis=0)])
        q, t = self._settle(jnp.asarray(th))
        return q[:n], t[:n]

    def excite(self, thetas, qpos, pose, amp, disp, vel):
        n = thetas.shape[0]
        pad = self.padded(n) - n
        rep = lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)])  # noqa: E731
        segs, div = self._excite(rep(jnp.asarray(thetas)), rep(qpos), rep(pose), rep(amp),
                                 jnp.asarray(disp), jnp.asarray(vel), n_signals=disp.shape[0])
        return segs[:n], div[:n]
