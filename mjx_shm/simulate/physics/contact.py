"""Madymo-style penalty contact between a segment's superellipsoid and a seat surface.

One definition serves every backend: `pair_contact` is written on 3-vectors as tuples of
components, and a component is whatever the caller has, a (P,) array over all pairs (the MJX
rollout in JAX, the MuJoCo C backend in NumPy, through `contact_forces`) or one pair's 0-d
value (the fused GPU step, pair by pair, with the pair's constants as Python floats).

The law, for each pair of `names.CONTACT_PAIRS`:

- **Surfaces.** The floor is a plane; the seat pan and the backrest are superellipsoids
  |x/A|^N + |y/B|^N + |z/C|^N = 1 (thesis Sec 2.4: "The floor is a plane and other segments
  are ellipsoids"). Body segments are superellipsoids of Table 2-2 degree n.
- **Penetration** (thesis Sec 2.3.5, Fig 2.4): Madymo takes the distance lambda between the two
  parallel planes tangent to the two surfaces, minimised over directions. For a direction n
  (from the seat into the body) the overlap of two convex bodies is
  lambda(n) = h_seat(n) + h_body(-n) - n . (c_body - c_seat), with h the support distance
  (closed form for superellipsoids, Hoelder's inequality; `superellipsoid_support`). The
  direction is the seat's normal at the body's deepest point, found by a fixed-point
  iteration from the seat face's normal (`ContactLaw.iterations` steps, unrolled): exact for
  a plane and for two spheres, and within round-off of min lambda for a body much smaller
  than the seat's radius of curvature (tests/test_contact.py).
- **Normal force** F_n = k delta + c d(delta)/dt with k, c in N/m and N s/m exactly as the
  thesis's Sp, Ds, Sto, Dsb, Sth, Dss and Table 2-5 values; zero when separated, never
  pulling; the damping term phased in over the first `damping_onset` of penetration, so the
  force is continuous at touch-down.
- **Friction with a static regime** (thesis Sec 4.2.1: relative movement "only when the
  applied force is larger than maximum static friction", then slip). The contact is a
  spring-damper in shear as well as in compression, with a Coulomb slider (the
  Cundall-Strack contact of discrete-element models): a tangential deflection z per pair is
  advanced by the slip velocity v_t of the contact point relative to the seat, and the
  friction force is -(k_t z + c_t v_t), capped at mu F_n. Below the cap the contact sticks
  (no creep at rest); at the cap it slips with Coulomb's mu F_n against the slip, and z is
  shortened to the slider's reach mu F_n / k_t. k_t and c_t are the pair's own k and c (the
  thesis's contact parameters) times `SHEAR_RATIO`, the shear over compression stiffness of
  a foam layer. The law has no regularisation parameter: z is physical state, carried from
  step to step and from the settled body into the excitation.
- The force acts at the body's deepest point; it is returned as MuJoCo `xfrc_applied` rows
  (force, torque about the body's centre of mass) by `to_xfrc`.

Layer: physics (`simulate.physics`): imports `mjx_shm.model` and other physics modules only.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from mjx_shm.model import names
from mjx_shm.simulate.physics import tree

# Smoothing inside the support map: |u|^(q-1) has an infinite slope at u=0 for n>2 (the flat
# face of a high-degree superellipsoid), which would give NaN gradients. (u^2+eps^2) moves the
# support point by ~1e-12 m for unit-scale directions.
_SUPPORT_EPS = 1e-9

# Smoothing of the contact point's location (m of u = semi-axis x direction component). On a
# flat face (degree 4) the deepest point moves as tilt^(1/3): an infinitely stiff rocking moment
# at zero tilt, which explicit 1 ms steps turn into a chatter that amplifies round-off. With
# 1e-4 the point's slope is finite for tilts below ~6e-4 rad (0.03 deg) only; the penetration
# depth stays exact.
POINT_EPS = 1e-4

# Smoothing of the seat's normal (m, seat-local coordinate): the gradient of |x/A|^N has an
# infinite slope at x = 0 for N > 2, the same flat-face effect as above.
_NORMAL_EPS = 1e-6

# Tangential (shear) stiffness and damping of a contact over its normal ones: a foam layer's
# shear over compression stiffness is G/E = 1/(2 (1 + nu)), and flexible polyurethane foam
# has nu ~ 0 (Gibson & Ashby, Cellular Solids, 2nd ed., Sec 5.3).
SHEAR_RATIO = 0.5
# Penetration over which contact damping is phased in (m).
DAMPING_ONSET = 5e-4
# Names this version of the law in result fingerprints and cached synthetic references, so
# results of an earlier law are never resumed or reused as if they were this one's.
LAW_VERSION = "2026-12-15: superellipsoid seat surfaces, shear spring with Coulomb slider"
# Fixed-point steps for the contact normal on a superellipsoid seat surface.
NORMAL_ITERATIONS = 3


@dataclasses.dataclass(frozen=True)
class ContactLaw:
    """Settings of the contact law (static: changing one recompiles).

    Attributes:
      shear_ratio: tangential over normal stiffness and damping of a contact (-).
      damping_onset: penetration (m) over which the damping term ramps from 0 to c; 0 gives
        the bare law F = k delta + c d(delta)/dt.
      iterations: fixed-point steps for the contact normal on superellipsoid surfaces.
    """

    shear_ratio: float = SHEAR_RATIO
    damping_onset: float = DAMPING_ONSET
    iterations: int = NORMAL_ITERATIONS

    def __post_init__(self):
        if not self.shear_ratio > 0:
            raise ValueError(f"shear_ratio must be > 0, got {self.shear_ratio}")
        if not self.damping_onset >= 0:
            raise ValueError(f"damping_onset must be >= 0 m, got {self.damping_onset}")
        if int(self.iterations) != self.iterations or self.iterations < 0:
            raise ValueError(f"iterations must be a non-negative integer, got {self.iterations}")


@dataclasses.dataclass(frozen=True)
class ContactGeometry:
    """Static description of the contact pairs (NumPy fields: compile-time constants).

    Attributes (P = number of pairs):
      names: pair names, `names.CONTACT_PAIRS` order.
      body_id: (P,) MuJoCo body id of the segment.
      semi_axes: (P, 3) body superellipsoid semi-axes (m).
      degree: (P,) body superellipsoid degree (Table 2-2).
      geom_pos: (P, 3) body geom centre in the body frame (m).
      geom_mat: (P, 3, 3) body geom orientation in the body frame.
      surface_plane: (P,) bool, True where the surface is a plane (the floor).
      surface_centre: (P, 3) seat superellipsoid centre, or a point of the plane, world frame
        at zero platform displacement (m).
      surface_mat: (P, 3, 3) seat superellipsoid orientation (world; the platform translates).
      surface_axes: (P, 3) seat superellipsoid semi-axes (m); ones for planes.
      surface_degree: (P,) seat superellipsoid degree; 2 for planes (unused).
      surface_normal: (P, 3) plane normal, or the outward normal of the seat's contact face
        (the start of the normal iteration), world, unit.
      friction: (P,) Coulomb coefficient.
      nbody: number of bodies of the model (rows of xfrc_applied).
    """

    names: tuple[str, ...]
    body_id: np.ndarray
    semi_axes: np.ndarray
    degree: np.ndarray
    geom_pos: np.ndarray
    geom_mat: np.ndarray
    surface_plane: np.ndarray
    surface_centre: np.ndarray
    surface_mat: np.ndarray
    surface_axes: np.ndarray
    surface_degree: np.ndarray
    surface_normal: np.ndarray
    friction: np.ndarray
    nbody: int

    @property
    def n_pairs(self) -> int:
        return len(self.names)

    def pair(self, p: int) -> dict:
        """Pair p's constants as Python floats and tuples (the fused step's form)."""
        const = lambda x: tuple(float(v) for v in np.ravel(x))                # noqa: E731
        mat = lambda x: tuple(const(row) for row in np.asarray(x))            # noqa: E731
        return dict(body_axes=const(self.semi_axes[p]), body_degree=float(self.degree[p]),
                    plane=bool(self.surface_plane[p]), centre=const(self.surface_centre[p]),
                    seat_mat=mat(self.surface_mat[p]), seat_axes=const(self.surface_axes[p]),
                    seat_degree=float(self.surface_degree[p]),
                    normal=const(self.surface_normal[p]), friction=float(self.friction[p]))

    def arrays(self) -> dict:
        """All pairs' constants in the array form: vectors (3, P), matrices (3, 3, P),
        scalars (1, P) (`contact_forces`; every operand of one rank, so JAX's
        rank-promotion check holds)."""
        vec = lambda x: np.ascontiguousarray(np.asarray(x, float).T)          # noqa: E731
        mat = lambda x: np.ascontiguousarray(np.transpose(x, (1, 2, 0)))      # noqa: E731
        row = lambda x: np.asarray(x)[None, :]                                # noqa: E731
        return dict(body_axes=vec(self.semi_axes), body_degree=row(self.degree),
                    plane=row(np.asarray(self.surface_plane, bool)),
                    centre=vec(self.surface_centre), seat_mat=mat(self.surface_mat),
                    seat_axes=vec(self.surface_axes),
                    seat_degree=row(self.surface_degree),
                    normal=vec(self.surface_normal), friction=row(self.friction))

    @classmethod
    def from_model(cls, m: mujoco.MjModel) -> "ContactGeometry":
        """Reads the pairs from a compiled scene (see mjx_shm.model.builder).

        Platform surfaces carry user data [degree, face normal (3)] in their geom frame:
        degree 0 on a box means the plane of the box face with that outward normal; degree
        N > 1 on an ellipsoid geom means the superellipsoid of that degree and the geom's
        size, contacted on the side of that normal.
        """
        d = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d)  # platform geoms' world pose at zero displacement
        rows = {k: [] for k in ("body_id", "semi_axes", "degree", "geom_pos", "geom_mat",
                                "surface_plane", "surface_centre", "surface_mat",
                                "surface_axes", "surface_degree", "surface_normal",
                                "friction")}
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
            seat_degree = float(m.geom_user[sid, 0])
            n_local = np.asarray(m.geom_user[sid, 1:4], dtype=float)
            if not np.isclose(np.linalg.norm(n_local), 1.0):
                raise ValueError(f"surface {surface!r}: geom user data must hold a unit normal")
            normal = smat @ n_local
            plane = seat_degree == 0.0
            if plane:
                if m.geom_type[sid] != mujoco.mjtGeom.mjGEOM_BOX:
                    raise ValueError(f"surface {surface!r}: a plane face (degree 0) needs a box")
                half = float(np.abs(n_local) @ m.geom_size[sid])
                centre, axes, seat_degree = d.geom_xpos[sid] + half * normal, np.ones(3), 2.0
            else:
                if m.geom_type[sid] != mujoco.mjtGeom.mjGEOM_ELLIPSOID or seat_degree <= 1.0:
                    raise ValueError(f"surface {surface!r}: a superellipsoid surface needs an "
                                     f"ellipsoid geom and a degree > 1, got {seat_degree}")
                centre, axes = d.geom_xpos[sid].copy(), m.geom_size[sid].copy()
            rows["body_id"].append(bid)
            rows["semi_axes"].append(m.geom_size[g].copy())
            rows["degree"].append(float(m.geom_user[g, 0]))
            rows["geom_pos"].append(m.geom_pos[g].copy())
            rows["geom_mat"].append(gmat.reshape(3, 3))
            rows["surface_plane"].append(plane)
            rows["surface_centre"].append(centre)
            rows["surface_mat"].append(smat.copy())
            rows["surface_axes"].append(axes)
            rows["surface_degree"].append(seat_degree)
            rows["surface_normal"].append(normal)
            rows["friction"].append(float(m.geom_friction[sid, 0]))
            pair_names.append(pair)
        arrays = {k: np.asarray(v, dtype=float) for k, v in rows.items()}
        arrays["body_id"] = arrays["body_id"].astype(np.int32)
        arrays["surface_plane"] = arrays["surface_plane"].astype(bool)
        return cls(names=tuple(pair_names), nbody=int(m.nbody), **arrays)


# ---- vector algebra on two forms ----------------------------------------------------
# A 3-vector is a tuple of 3 components (the fused step: 0-d values, constants as Python
# floats) or an array of shape (3, P) (all pairs at once: one NumPy or JAX call per vector
# operation, which is what keeps the MuJoCo C backend's per-step Python cost low); a 3x3
# matrix is a tuple of row tuples or a (3, 3, P) array. Per-pair scalars of the array form
# are (1, P) arrays.

def _map(f, *vs):
    """f applied to the components (tuples) or to the whole (3, P) arrays."""
    if isinstance(vs[0], tuple):
        return tuple(f(*xs) for xs in zip(*vs))
    return f(*vs)


def _total(v):
    """Sum of the three components ((1, P) in the array form)."""
    return v[0] + v[1] + v[2] if isinstance(v, tuple) else v.sum(axis=0, keepdims=True)


def _dot(a, b):
    return _total(_map(lambda x, y: x * y, a, b))


def _cross(a, b):
    c = (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
    return c if isinstance(a, tuple) else tree.xp_of(a, b).stack(c)


def _add(a, b):
    return _map(lambda x, y: x + y, a, b)


def _sub(a, b):
    return _map(lambda x, y: x - y, a, b)


def _scale(s, a):
    return _map(lambda x: s * x, a)


def _matvec(m, v):
    if isinstance(m, tuple):
        return tuple(_dot(row, v) for row in m)
    return (m * v[None]).sum(axis=1)


def _tmatvec(m, v):
    """m^T v."""
    if isinstance(m, tuple):
        return tuple(m[0][j] * v[0] + m[1][j] * v[1] + m[2][j] * v[2] for j in range(3))
    return (m * v[:, None]).sum(axis=0)


def _pow(x, e, fast):
    """x**e for x > 0; e a constant (Python float, or a (P,) NumPy array of per-pair
    constants, (1, P) in the array form). fast: exp2(e log2 x), the GPU's short exp2/log2 (see `tree.power`)."""
    if isinstance(e, float) and e == 1.0:
        return x
    if fast:
        xp = tree.xp_of(x)
        return xp.exp2(e * xp.log2(x))
    return x ** e


def _select(flag, a, b):
    """a where flag else b; flag a Python bool (trace-time) or a (1, P) array."""
    if isinstance(flag, (bool, np.bool_)):
        return a if flag else b
    if isinstance(a, tuple):
        xp = tree.xp_of(flag, *a, *b)
        return tuple(xp.where(flag, x, y) for x, y in zip(a, b))
    return tree.xp_of(flag, a, b).where(flag, a, b)


def _support(axes, degree, direction, point_eps, fast=False):
    """Superellipsoid support point and distance along a unit `direction` (local frame):
    u = (a d), q = n/(n-1), h = ||u||_q, p_i = a_i sign(u_i)|u_i|^(q-1) / h^(q-1)."""
    q = degree / (degree - 1.0)
    u = _map(lambda a, x: a * x, axes, direction)
    h = _pow(_total(_map(lambda ui: _pow(ui * ui + _SUPPORT_EPS**2, 0.5 * q, fast), u)),
             1.0 / q, fast)
    hq = _pow(h, q - 1.0, fast)
    # sign(u)|u|^(q-1) written as u (u^2+eps^2)^((q-2)/2): odd and continuous through u = 0,
    # so round-off in a direction component cannot flip the point across a flat face.
    point = _map(lambda a, ui: a * ui * _pow(ui * ui + point_eps**2, 0.5 * (q - 2.0), fast) / hq,
                 axes, u)
    return point, h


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
    semi_axes, direction = xp.asarray(semi_axes), xp.asarray(direction)
    point, h = _support(xp.moveaxis(semi_axes, -1, 0), xp.asarray(degree),
                        xp.moveaxis(direction, -1, 0), point_eps)
    return xp.moveaxis(point, 0, -1), h


def _seat_normal(pair, point, seat_centre, fast):
    """Outward unit normal of the seat superellipsoid's level set through `point` (world)."""
    rot, axes, n = pair["seat_mat"], pair["seat_axes"], pair["seat_degree"]
    x = _tmatvec(rot, _sub(point, seat_centre))
    # d/dx |x/A|^N ~ x (x^2 + eps^2)^((N-2)/2) / A^N (the constant N dropped: it is normalised)
    g = _map(lambda xi, a: xi * _pow(xi * xi + _NORMAL_EPS**2, 0.5 * (n - 2.0), fast)
             / _pow(a, n, False), x, axes)
    g = _matvec(rot, g)
    norm = tree.xp_of(*g).sqrt(_dot(g, g) + 1e-30)
    return _scale(1.0 / norm, g)


def pair_contact(pair, centre, rot, omega, v_ref, ref_point, platform_pos, platform_vel,
                 k, c, bristle, law: ContactLaw, dt: float, fast: bool = False):
    """Contact force of body superellipsoid(s) on seat surface(s), component form.

    Args:
      pair: constants of the pair(s): `ContactGeometry.pair(p)` (Python floats) or
        `ContactGeometry.arrays()` ((P,) arrays).
      centre, rot: the body superellipsoid's centre (3-tuple) and orientation (3x3 tuples)
        in the world.
      omega, v_ref: the body's angular velocity and the linear velocity of its point at
        `ref_point` (MuJoCo's cvel is taken at the subtree com of the kinematic root).
      platform_pos, platform_vel: platform displacement and velocity (3-tuples, m, m/s).
      k, c: contact stiffness (N/m) and damping (N s/m).
      bristle: the tangential deflection z (3-tuple, m) carried from the previous step.
      law: the law's settings; dt: the physics step (s), advancing z.
      fast: short exp2/log2 powers (the fused kernel's fast_math).

    Returns:
      dict of 3-tuples `force` (on the body, N), `point` (where it acts), `normal`,
      `bristle` (the next step's z) and components `penetration` (m), `normal_force` (N).
    """
    seat_centre = _add(pair["centre"], platform_pos)
    n0 = pair["normal"]
    n = n0

    def deepest(n):
        d_local = _tmatvec(rot, _scale(-1.0, n))
        p_local, h = _support(pair["body_axes"], pair["body_degree"], d_local, POINT_EPS, fast)
        return _add(centre, _matvec(rot, p_local)), h

    plane = pair["plane"]
    if not (isinstance(plane, (bool, np.bool_)) and plane):
        for _ in range(law.iterations):
            point, _ = deepest(n)
            n = _select(plane, n0, _seat_normal(pair, point, seat_centre, fast))
    point, h_body = deepest(n)
    if isinstance(plane, (bool, np.bool_)) and plane:
        h_seat = 0.0
    else:
        m = _tmatvec(pair["seat_mat"], n)
        _, h_seat = _support(pair["seat_axes"], pair["seat_degree"], m, _SUPPORT_EPS, fast)
        if not isinstance(plane, (bool, np.bool_)):
            h_seat = tree.xp_of(h_seat).where(plane, 0.0, h_seat)
    # Madymo's lambda along n: seat support + body support - centre distance along n.
    delta = h_seat + h_body - _dot(n, _sub(centre, seat_centre))
    xp = tree.xp_of(delta, k, c, *point, *v_ref, *bristle)

    v_point = _add(v_ref, _cross(omega, _sub(point, ref_point)))
    v_rel = _sub(v_point, platform_vel)
    v_n = _dot(v_rel, n)
    onset = xp.clip(delta / law.damping_onset, 0.0, 1.0) if law.damping_onset > 0 else 1.0
    touching = delta > 0
    f_n = xp.where(touching, xp.maximum(k * delta - onset * c * v_n, 0.0), 0.0)

    # Tangential spring-damper with a Coulomb slider (Cundall-Strack): the deflection z
    # advances by this step's slip (the velocity the last step's positions moved with, as
    # the semi-implicit Euler integrator does) and is projected onto the tangent plane; the
    # force -(k_t z + c_t v_t) sticks while it is below mu F_n, and slips at mu F_n (z is
    # then shortened to the slider's reach).
    v_t = _sub(v_rel, _scale(v_n, n))
    k_t, c_t = law.shear_ratio * k, law.shear_ratio * c
    z = _add(bristle, _scale(dt, v_t))
    z = _sub(z, _scale(_dot(z, n), n))
    trial = _scale(-1.0, _add(_scale(k_t, z), _scale(onset * c_t, v_t)))
    cap = pair["friction"] * f_n
    t_norm = xp.sqrt(_dot(trial, trial) + 1e-30)
    f_t = _scale(xp.minimum(1.0, cap / t_norm), trial)
    z_norm = xp.sqrt(_dot(z, z) + 1e-30)
    reach = cap / xp.maximum(k_t, 1e-30)
    keep = xp.where(touching, xp.minimum(1.0, reach / z_norm), 0.0)
    force = _add(_scale(f_n, n), f_t)
    return {"force": force, "point": point, "normal": n, "bristle": _scale(keep, z),
            "penetration": delta, "normal_force": f_n}


def contact_forces(geom: ContactGeometry, xpos, xmat, cvel, subtree_com_root,
                   platform_pos, platform_vel, stiffness, damping, bristle,
                   law: ContactLaw = ContactLaw(), dt: float = 1e-3, xp=np):
    """Penalty contact forces of all pairs (MJX and MuJoCo C backends).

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
      bristle: (P, 3) tangential deflections carried from the previous step (zeros at start).
      law: the law's settings; dt: the physics step (s).
      xp: array module.

    Returns:
      dict with per-pair `force` (P, 3), `point` (P, 3), `normal` (P, 3), `bristle` (P, 3,
      the next step's state), `penetration` (P,), `normal_force` (P,).
    """
    bid = geom.body_id
    rot = xmat[bid] @ xp.asarray(geom.geom_mat)                 # (P,3,3) geom -> world
    centre = xpos[bid] + xp.einsum("pij,pj->pi", xmat[bid], xp.asarray(geom.geom_pos))
    col = lambda x: xp.asarray(x)[:, None]                                 # noqa: E731
    out = pair_contact(geom.arrays(), centre.T, xp.transpose(rot, (1, 2, 0)),
                       cvel[bid, :3].T, cvel[bid, 3:].T, subtree_com_root[bid].T,
                       col(platform_pos), col(platform_vel), xp.asarray(stiffness)[None],
                       xp.asarray(damping)[None], xp.asarray(bristle).T, law, dt)
    return {"force": out["force"].T, "point": out["point"].T, "normal": out["normal"].T,
            "bristle": out["bristle"].T, "penetration": out["penetration"][0],
            "normal_force": out["normal_force"][0]}


def to_xfrc(geom: ContactGeometry, force, point, xipos, xp=np):
    """Sums per-pair forces into MuJoCo `xfrc_applied` rows (force, torque about xipos)."""
    bid = geom.body_id
    torque = _cross((point - xipos[bid]).T, force.T).T
    rows = xp.concatenate([force, torque], axis=-1)             # (P, 6)
    onehot = (np.arange(geom.nbody)[:, None] == bid[None, :]).astype(float)  # (nbody, P)
    return xp.asarray(onehot) @ rows


def contact_wrenches(geom: ContactGeometry, pairs, law: ContactLaw, dt: float,
                     kin, vel, k, c, px, pv, bristle, fast: bool = False):
    """`pair_contact` for every pair, in scalar form (the fused step's and the native C
    step's): spatial forces (torque about the world origin, force) per body, and the next
    step's friction deflections (a tuple of 3-tuples per pair). pairs: `geom.pair(p)` for
    every pair; kin, vel: `tree.kinematics` and `tree.velocities` of the state."""
    wrenches, new_bristle = {}, []
    origin = (0.0, 0.0, 0.0)
    for p, pair in enumerate(pairs):
        b = int(geom.body_id[p])
        rmat = kin.xmat[b]
        rot = tree.matmul(rmat, tree.const(geom.geom_mat[p]))
        centre = tree.vadd(kin.xpos[b], tree.matvec(rmat, tree.const(geom.geom_pos[p])))
        w, v0 = vel[b]   # spatial velocity: a point x moves at v0 + w x x
        out = pair_contact(pair, centre, rot, w, v0, origin, px, pv, k[p], c[p], bristle[p],
                           law, dt, fast=fast)
        force, point = out["force"], out["point"]
        wrench = (tree.cross(point, force), force)
        wrenches[b] = wrench if b not in wrenches else tree.sum_spatial(wrenches[b], wrench)
        new_bristle.append(out["bristle"])
    return wrenches, tuple(new_bristle)
