"""MuJoCo C backend: the same model, parameters, contact function and signal, stepped by
the C engine (`mj_step1`, contact forces in NumPy via `contact.contact_forces`, `mj_step2`).

It is the reference the MJX rollout is tested against, and a fallback for CPU-only machines.

Layer: engine (`simulate.engines`): imports `mjx_shm.model`, `simulate.physics` and other
engines only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_shm.model import params as params_lib
from mjx_shm.simulate.physics import contact, divergence, signal as signal_lib
from mjx_shm.simulate.engines.rollout import (ModelSetup, Responses, SimConfig, cardan_xyz,
                                      signal_record)


class CSimulator(ModelSetup):
    """Single-trajectory MuJoCo C simulator sharing `rollout.Simulator`'s settings.

    The contact law runs as one jitted float64 XLA call per step: the same
    `contact.contact_forces` the MJX backend traces, without NumPy's per-operation overhead
    (each of its ~150 vector operations on 7 pairs would cost a NumPy call).
    """

    def __init__(self, config: SimConfig = SimConfig(), model: mujoco.MjModel | None = None,
                 fixed: params_lib.FixedParams | None = None):
        self.base = self._setup(config, model, fixed)
        geom, law, dt = self.geom, config.contact_law, config.timestep

        def contact_step(xpos, xmat, cvel, com_root, xipos, px, pv, k, c, z):
            out = contact.contact_forces(geom, xpos, xmat, cvel, com_root, px, pv, k, c, z,
                                         law, dt, xp=jnp)
            out["xfrc"] = contact.to_xfrc(geom, out["force"], out["point"], xipos, xp=jnp)
            return out

        self.last_warnings: dict[str, int] = {}    # engine warnings of the last `simulate`
        self.last_reason: str | None = None         # why it diverged (`divergence.judge`)
        self._contact_step = jax.jit(contact_step)
        self._contact_fast = jax.jit(lambda *a: (lambda o: (o["xfrc"], o["bristle"]))(
            contact_step(*a)))

    def _model_for(self, theta) -> mujoco.MjModel:
        m = _copy_model(self.base)
        params_lib.apply_params_mj(m, np.asarray(theta, dtype=float), self.param_map)
        return m

    def step(self, m, d, z, k, c, px, pv) -> np.ndarray:
        """One step: kinematics, contact forces on the current state (friction deflections
        `z` (P, 3)), then integration. Returns the next z."""
        mujoco.mj_step1(m, d)
        with jax.enable_x64(True):
            xfrc, z = self._contact_fast(d.xpos, d.xmat.reshape(-1, 3, 3), d.cvel,
                                         d.subtree_com[self._root], d.xipos, px, pv, k, c, z)
            d.xfrc_applied[:] = np.asarray(xfrc)
            z = np.asarray(z)
        mujoco.mj_step2(m, d)
        return z

    def contact_state(self, m, d, z, k, c, px=np.zeros(3), pv=np.zeros(3)) -> dict:
        """The contact law's full output (per pair: force, point, normal, penetration,
        normal_force, next bristle) at the state of `d` (after kinematics)."""
        with jax.enable_x64(True):
            out = self._contact_step(d.xpos, d.xmat.reshape(-1, 3, 3), d.cvel,
                                     d.subtree_com[self._root], d.xipos, px, pv, k, c, z)
            return {key: np.asarray(v) for key, v in out.items()}

    def settle(self, theta):
        """Returns (model, settled MjData, settled bristles (P, 3), settle time) for one
        parameter vector."""
        cfg = self.config
        m = self._model_for(theta)
        k, c = (np.asarray(x, dtype=float) for x in params_lib.contact_coefficients(
            np.asarray(theta, dtype=float), self.fixed))
        d = mujoco.MjData(m)
        damping = m.dof_damping.copy()
        m.dof_damping[:] = damping + self._settle_damping
        zero = np.zeros(3)
        n_chunks = max(1, int(round(cfg.settle_time / (cfg.settle_chunk * cfg.timestep))))
        t = 0.0
        z = np.zeros((self.geom.n_pairs, 3))
        for _ in range(n_chunks):
            for _ in range(cfg.settle_chunk):
                z = self.step(m, d, z, k, c, zero, zero)
            t += cfg.settle_chunk * cfg.timestep
            if np.max(np.abs(d.qvel)) < cfg.settle_tol:
                break
        m.dof_damping[:] = damping
        d.qvel[:] = 0.0
        d.xfrc_applied[:] = 0.0
        mujoco.mj_kinematics(m, d)
        return m, d, z, t

    def simulate(self, theta, signal, contact_log: list | None = None) -> Responses:
        """Settles and shakes one parameter set; returns a batch-of-one `Responses`.

        signal: a one-axis `signal.PlatformSignal`, or a combined (T, 3) one (a
        `comfort.ride.RideSignal` too): anything `signal.translation` reads. `platform` is
        (n,) for a one-axis signal, (n, 3) for a combined one (`rollout.Responses`).

        Divergence is judged here by the rule every backend's runs are judged by
        (`divergence.judge`), whoever calls (the process pool, tests, the reproduction): a
        non-finite state, a pelvis excursion beyond `max_excursion`, any of MuJoCo's reset
        warnings (`divergence.RESET_WARNINGS`, counted on this run's MjData, kept in
        `last_warnings`), or responses no seated body makes (`divergence.check_responses`);
        `last_reason` says which. The engine resets an unstable state to the default pose and
        carries on, and from MuJoCo 4.2 on an unstable run can stay finite and within the
        excursion bound, so the flag cannot rest on the state alone. A diverged run's
        segments are zeros.

        contact_log: if a list, each recorded sample appends the contact normal forces (P,)
        (N, `names.CONTACT_PAIRS` order) at the sample's last step; the first entry is the
        settled state's. How the seat carries the body, e.g. whether the torso stays on the
        backrest.
        """
        cfg = self.config
        m, d, z, t_settle = self.settle(theta)
        k, c = (np.asarray(x, dtype=float) for x in params_lib.contact_coefficients(
            np.asarray(theta, dtype=float), self.fixed))
        disp, vel = signal_lib.translation(signal)
        bodies = self._resp_bodies
        pos0 = d.xpos[bodies].copy()
        rot0 = d.xmat[bodies].reshape(-1, 3, 3).copy()
        pelvis0 = d.xpos[self._pelvis].copy()
        n_samples = disp.shape[0] // cfg.substeps
        if contact_log is not None:
            contact_log.append(self.contact_state(m, d, z, k, c)["normal_force"])
        segs = np.zeros((n_samples, 3, 6))
        diverged = False
        for i in range(n_samples):
            for j in range(cfg.substeps):
                s = i * cfg.substeps + j
                z = self.step(m, d, z, k, c, disp[s], vel[s])
            if contact_log is not None:
                mujoco.mj_fwdPosition(m, d)
                mujoco.mj_fwdVelocity(m, d)
                s_last = i * cfg.substeps + cfg.substeps - 1
                contact_log.append(self.contact_state(
                    m, d, z, k, c, disp[s_last], vel[s_last])["normal_force"])
            if (not np.all(np.isfinite(d.qpos)) or divergence.engine_warnings(d) or
                    np.linalg.norm(d.xpos[self._pelvis] - pelvis0) > cfg.max_excursion):
                diverged = True
                segs[:] = 0.0
                break
            rel = np.einsum("bji,bjk->bik", rot0, d.xmat[bodies].reshape(-1, 3, 3))
            segs[i, :, :3] = d.xpos[bodies] - pos0
            segs[i, :, 3:] = cardan_xyz(rel, xp=np)
        self.last_warnings = divergence.engine_warnings(d)
        time, plat = signal_record(signal, cfg.substeps)
        dt = float(time[1] - time[0]) if len(time) > 1 else 1.0
        flags, reasons = divergence.judge([diverged], segs[None], plat, dt, [self.last_warnings])
        diverged, self.last_reason = bool(flags[0]), reasons[0]
        if diverged:
            segs[:] = 0.0
        return Responses(time=time, platform=plat, segments=segs[None],
                         diverged=np.array([diverged]), settle_time=np.array([t_settle]))


def _copy_model(m: mujoco.MjModel) -> mujoco.MjModel:
    import copy

    return copy.copy(m)
