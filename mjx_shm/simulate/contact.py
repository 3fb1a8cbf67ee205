"""Madymo-style penalty contact between a segment's superellipsoid and a platform plane.

Madymo (thesis Sec 2.3.5) applies a force that is a function of penetration, normal to the
contact surface, pointing into each body. We do the same for each pair of `names.CONTACT_PAIRS`:

- penetration delta: depth of the segment's deepest surface point below the platform plane.
  A superellipsoid |x/a|^n + |y/b|^n + |z/c|^n = 1 (Table 2-2 degree n) has a closed-form
  support point: for a unit direction d, u = (a dx, b dy, c dz), q = n/(n-1),
  p_i = a_i sign(u_i) |u_i|^(q-1) / ||u||_q^(q-1)  (Hoelder's inequality; n=2 gives the ellipsoid).
- normal force F_n = k delta + c d(delta)/dt, k in N/m and c in N s/m exactly as the thesis's
  Sp, Ds, Sto, Dsb, Sth, Dss and Table 2-5 values, zero when separated, never pulling. The
  damping term is phased in over the first 0.5 mm of penetration (`damping_onset`) so that the
  force is continuous at touch-down.
- Coulomb friction mu F_n against the slip velocity v_t of the contact point relative to the
  platform, regularised as F_t = -mu F_n v_t / sqrt(|v_t|^2 + v_eps^2): viscous below v_eps
  (keeps the explicit 1 ms step stable), Coulomb above. v_eps is `friction_velocity`.
- The force acts at the deepest point; it is returned as MuJoCo `xfrc_applied` rows
  (force, torque about the body's centre of mass), so MJX and MuJoCo C apply it identically.

All functions take an array module `xp` (jax.numpy or numpy): the same code serves the MJX
rollout (traced, vmapped, differentiable) and the MuJoCo C reference (plain NumPy).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from mjx_shm.model import names

# Smoothing inside the support map: |u|^(q-1) has an infinite slope at u=0 for n>2 (the flat
# face of a high-degree superellipsoid), which would give NaN gradients. (u^2+eps^2) moves the
# support point by ~1e-12 m for unit-scale directions.
_SUPPORT_EPS = 1e-9

# Smoothing of the contact point's location (m of u = semi-axis x direction component). On a
# flat face (degree 4) the deepest point moves as tilt^(1/3): an infinitely stiff rocking moment
# at zero tilt, which explicit 1 ms steps turn into a chatter that amplifies round-off 25-fold
# per step. With 1e-4 the point's slope is finite for tilts below ~6e-4 rad (0.03 deg) only;
# the penetration depth stays exact.
POINT_EPS = 1e-4

# Default regularisation velocity of Coulomb friction (m/s). Below it friction is a viscous
# coupling c = mu F_n / v_eps, integrated explicitly: at 1 ms it must stay under ~2 m/dt for the
# lightest segment in contact (a foot, 1.1 kg, 64 N). 0.02 m/s was measured unstable (a growing
# lateral mode), 0.05 m/s is stable; see docs/simulation.md.
FRICTION_VELOCITY = 0.05

# Penetration over which contact damping is phased in (m); see `contact_forces`.
DAMPING_ONSET = 5e-4


@dataclasses.dataclass(frozen=True)
class ContactGeometry:
    """Static description of the contact pairs (NumPy fields: compile-time constants).

    Attributes (P = number of pairs):
      names: pair names, `names.CONTACT_PAIRS` order.
      body_id: (P,) MuJoCo body id of the segment.
      semi_axes: (P, 3) superellipsoid semi-axes (m).
      degree: (P,) superellipsoid degree (Table 2-2).
      geom_pos: (P, 3) geom centre in the body frame (m).
      geom_mat: (P, 3, 3) geom orientation in the body frame.
      plane_point: (P, 3) a point of the platform surface, world frame at zero displacement (m).
      plane_normal: (P, 3) unit outward normal of the surface (towards the body).
      friction: (P,) Coulomb coefficient.
      nbody: number of bodies of the model (rows of xfrc_applied).
    """

    names: tuple[str, ...]
    body_id: np.ndarray
    semi_axes: np.ndarray
    degree: np.ndarray
    geom_pos: np.ndarray
    geom_mat: np.ndarray
    plane_point: np.ndarray
    plane_normal: np.ndarray
    friction: np.ndarray
    nbody: int

    @classmethod
    def from_model(cls, m: mujoco.MjModel) -> "ContactGeometry":
        """Reads the pairs from a compiled scene (see mjx_shm.model.builder)."""
        d = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d)  # platform geoms' world pose at zero displacement
        rows = {k: [] for k in ("body_id", "semi_axes", "degree", "geom_pos", "geom_mat",
                                "plane_point", "plane_normal", "friction")}
        pair_names = []
        for pair, segment, surface, _, _ in names.CONTACT_PAIRS:
            bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, segment)
            if bid < 0:
                raise ValueError(f"contact pair {pair}: model has no body {segment!r}")
            gids = [g for g in range(m.ngeom) if m.geom_bodyid[g] == bid]
            if len(gids) != 1:
                raise ValueError(f"contact pair {pair}: body {segment!r} needs exactly one geom")
            g = gids[0]
            sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, surface)
            if sid < 0:
                raise ValueError(f"contact pair {pair}: model has no surface geom {surface!r}")
            gmat = np.zeros(9)
            mujoco.mju_quat2Mat(gmat, m.geom_quat[g])
            smat = d.geom_xmat[sid].reshape(3, 3)
            n_local = np.asarray(m.geom_user[sid, 1:4], dtype=float)
            if not np.isclose(np.linalg.norm(n_local), 1.0):
                raise ValueError(f"surface {surface!r}: geom user data must hold a unit normal")
            normal = smat @ n_local
            # The contact face is the box face whose outward normal is n_local.
            half = float(np.abs(n_local) @ m.geom_size[sid])
            rows["body_id"].append(bid)
            rows["semi_axes"].append(m.geom_size[g].copy())
            rows["degree"].append(float(m.geom_user[g, 0]))
            rows["geom_pos"].append(m.geom_pos[g].copy())
            rows["geom_mat"].append(gmat.reshape(3, 3))
            rows["plane_point"].append(d.geom_xpos[sid] + half * normal)
            rows["plane_normal"].append(normal)
            rows["friction"].append(float(m.geom_friction[sid, 0]))
            pair_names.append(pair)
        arrays = {k: np.asarray(v, dtype=float) for k, v in rows.items()}
        arrays["body_id"] = arrays["body_id"].astype(np.int32)
        return cls(names=tuple(pair_names), nbody=int(m.nbody), **arrays)


def _cross(a, b, xp):
    """a x b over the last axis (3). Written out: np.cross spends ~40 us per call on axis
    handling for these (P, 3) arrays, a third of a MuJoCo C step (bench/NOTES.md entry 11);
    under jit both forms compile to the same products."""
    return xp.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def superellipsoid_support(semi_axes, degree, direction, xp=np, point_eps=_SUPPORT_EPS):
    """Surface point of a superellipsoid farthest along `direction` (body-local frame).

    Args:
      semi_axes: (..., 3) semi-axes a, b, c.
      degree: (...,) degree n > 1.
      direction: (..., 3) unit direction.
      xp: array module (numpy or jax.numpy).
      point_eps: smoothing of the point's location near a flat face (m); the support
        distance h always uses the tiny `_SUPPORT_EPS`.

    Returns:
      (point (..., 3), support distance h (...,) = max over the surface of direction . p).
    """
    q = degree / (degree - 1.0)
    u = semi_axes * direction
    u2 = u * u + _SUPPORT_EPS**2
    h = (u2 ** (0.5 * q[..., None])).sum(axis=-1) ** (1.0 / q)
    # sign(u)|u|^(q-1) written as u (u^2+eps^2)^((q-2)/2): odd, continuous through u = 0, so
    # round-off in a direction component cannot flip the point across a flat face.
    u2p = u * u + point_eps**2
    point = semi_axes * u * u2p ** (0.5 * (q[..., None] - 2.0)) / h[..., None] ** (q[..., None] - 1.0)
    return point, h


def contact_forces(geom: ContactGeometry, xpos, xmat, cvel, subtree_com_root,
                   platform_pos, platform_vel, stiffness, damping,
                   friction_velocity: float = FRICTION_VELOCITY,
                   damping_onset: float = DAMPING_ONSET, xp=np):
    """Penalty contact forces of all pairs.

    Args:
      geom: static pair description.
      xpos: (nbody, 3) body frame origins (world).
      xmat: (nbody, 3, 3) body orientations.
      cvel: (nbody, 6) MuJoCo com-based velocities [angular, linear], linear part at
        `subtree_com_root` of each body's kinematic root, world orientation.
      subtree_com_root: (nbody, 3) subtree_com of each body's root (d.subtree_com[m.body_rootid]).
      platform_pos: (3,) platform displacement (m).
      platform_vel: (3,) platform velocity (m/s).
      stiffness: (P,) contact stiffness k (N/m), `names.CONTACT_PAIRS` order.
      damping: (P,) contact damping c (N s/m).
      friction_velocity: regularisation velocity v_eps (m/s).
      damping_onset: penetration (m) over which the damping term ramps from 0 to c; 0 gives
        the bare law F = k delta + c d(delta)/dt.
      xp: array module.

    Returns:
      dict with `xfrc` (nbody, 6) force/torque at each body's com for MuJoCo `xfrc_applied`
      (needs `xipos`: pass through `apply_at_com`), plus per-pair `force` (P, 3), `point` (P, 3),
      `penetration` (P,), `normal_force` (P,).
    """
    bid = geom.body_id
    n = xp.asarray(geom.plane_normal)
    rot = xmat[bid] @ xp.asarray(geom.geom_mat)               # (P,3,3) geom -> world
    centre = xpos[bid] + xp.einsum("pij,pj->pi", xmat[bid], xp.asarray(geom.geom_pos))
    d_local = xp.einsum("pji,pj->pi", rot, -n)                 # deepest point: along -normal
    p_local, h = superellipsoid_support(xp.asarray(geom.semi_axes), xp.asarray(geom.degree),
                                        d_local, xp=xp, point_eps=POINT_EPS)
    point = centre + xp.einsum("pij,pj->pi", rot, p_local)
    surface = xp.asarray(geom.plane_point) + platform_pos[None, :]
    # Depth from the exact support distance h, not from the (smoothed) point.
    delta = (n * (surface - centre)).sum(axis=-1) + h           # > 0: penetrating

    omega, v_lin = cvel[bid, :3], cvel[bid, 3:]
    v_point = v_lin + _cross(omega, point - subtree_com_root[bid], xp)
    v_rel = v_point - platform_vel[None, :]
    v_n = (v_rel * n).sum(axis=-1)   # .sum: np.sum's wrapper costs ~3 us a call here
    # Damping phased in over the first `damping_onset` of penetration: the force is then
    # continuous at touch-down (a bare c*v jumps by c*v when a barely touching segment, like
    # the torso on the backrest, crosses delta = 0, and round-off decides the step it happens).
    onset = xp.clip(delta / damping_onset, 0.0, 1.0) if damping_onset > 0 else 1.0
    f_n = xp.where(delta > 0, xp.maximum(stiffness * delta - onset * damping * v_n, 0.0), 0.0)
    v_t = v_rel - v_n[:, None] * n
    slip = xp.sqrt((v_t * v_t).sum(axis=-1) + friction_velocity**2)
    f_t = -(xp.asarray(geom.friction) * f_n / slip)[:, None] * v_t
    force = f_n[:, None] * n + f_t
    return {"force": force, "point": point, "penetration": delta, "normal_force": f_n}


def to_xfrc(geom: ContactGeometry, force, point, xipos, xp=np):
    """Sums per-pair forces into MuJoCo `xfrc_applied` rows (force, torque about xipos)."""
    bid = geom.body_id
    torque = _cross(point - xipos[bid], force, xp)
    rows = xp.concatenate([force, torque], axis=-1)             # (P, 6)
    onehot = (np.arange(geom.nbody)[:, None] == bid[None, :]).astype(float)  # (nbody, P)
    return xp.asarray(onehot) @ rows
