"""MuJoCo C backend: the same model, parameters, contact function and signal, stepped by
the C engine (`mj_step1`, contact forces in NumPy via `contact.contact_forces`, `mj_step2`).

It is the reference the MJX rollout is tested against, and a fallback for CPU-only machines.
"""

from __future__ import annotations

import mujoco
import numpy as np

from mjx_shm.model import params as params_lib
from mjx_shm.simulate import contact
from mjx_shm.simulate.rollout import (ModelSetup, Responses, SimConfig, cardan_xyz,
                                      signal_record)


class CSimulator(ModelSetup):
    """Single-trajectory MuJoCo C simulator sharing `rollout.Simulator`'s settings."""

    def __init__(self, config: SimConfig = SimConfig(), model: mujoco.MjModel | None = None,
                 fixed: params_lib.FixedParams | None = None):
        self.base = self._setup(config, model, fixed)

    def _model_for(self, theta) -> mujoco.MjModel:
        m = _copy_model(self.base)
        params_lib.apply_params_mj(m, np.asarray(theta, dtype=float), self.param_map)
        return m

    def step(self, m, d, k, c, px, pv):
        """One step: kinematics, contact forces on the current state, then integration."""
        mujoco.mj_step1(m, d)
        out = contact.contact_forces(self.geom, d.xpos, d.xmat.reshape(-1, 3, 3), d.cvel,
                                     d.subtree_com[self._root], px, pv, k, c,
                                     self.config.friction_velocity,
                                     self.config.damping_onset)
        d.xfrc_applied[:] = contact.to_xfrc(self.geom, out["force"], out["point"], d.xipos)
        mujoco.mj_step2(m, d)
        return out

    def settle(self, theta):
        """Returns (model, settled MjData, settle time) for one parameter vector."""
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
        for _ in range(n_chunks):
            for _ in range(cfg.settle_chunk):
                self.step(m, d, k, c, zero, zero)
            t += cfg.settle_chunk * cfg.timestep
            if np.max(np.abs(d.qvel)) < cfg.settle_tol:
                break
        m.dof_damping[:] = damping
        d.qvel[:] = 0.0
        d.xfrc_applied[:] = 0.0
        mujoco.mj_kinematics(m, d)
        return m, d, t

    def simulate(self, theta, signal) -> Responses:
        """Settles and shakes one parameter set; returns a batch-of-one `Responses`."""
        cfg = self.config
        m, d, t_settle = self.settle(theta)
        k, c = (np.asarray(x, dtype=float) for x in params_lib.contact_coefficients(
            np.asarray(theta, dtype=float), self.fixed))
        axis = np.zeros(3)
        axis["xyz".index(signal.axis)] = 1.0
        bodies = self._resp_bodies
        pos0 = d.xpos[bodies].copy()
        rot0 = d.xmat[bodies].reshape(-1, 3, 3).copy()
        pelvis0 = d.xpos[self._pelvis].copy()
        n_samples = len(signal.displacement) // cfg.substeps
        segs = np.zeros((n_samples, 3, 6))
        plat = np.zeros(n_samples)
        diverged = False
        for i in range(n_samples):
            for j in range(cfg.substeps):
                s = i * cfg.substeps + j
                self.step(m, d, k, c, signal.displacement[s] * axis, signal.velocity[s] * axis)
            plat[i] = signal.displacement[i * cfg.substeps + cfg.substeps - 1]
            if (not np.all(np.isfinite(d.qpos)) or
                    np.linalg.norm(d.xpos[self._pelvis] - pelvis0) > cfg.max_excursion):
                diverged = True
                segs[:] = 0.0
                break
            rel = np.einsum("bji,bjk->bik", rot0, d.xmat[bodies].reshape(-1, 3, 3))
            segs[i, :, :3] = d.xpos[bodies] - pos0
            segs[i, :, 3:] = cardan_xyz(rel, xp=np)
        time, _ = signal_record(signal, cfg.substeps)
        return Responses(time=time, platform=plat, segments=segs[None],
                         diverged=np.array([diverged]), settle_time=np.array([t_settle]))


def _copy_model(m: mujoco.MjModel) -> mujoco.MjModel:
    import copy

    return copy.copy(m)
