"""This model's rigid-body-tree dynamics, unrolled into scalar arithmetic (the fused step).

Why: one MJX step of the seated body is ~490 small dependent kernels (bench/FINDINGS.md),
so at the thesis's grid sizes (50-250 runs) a GPU step costs ~0.3 ms whatever the batch. Here
every quantity of one trajectory is a 0-d array and every vector or matrix a Python tuple of
them, so the step is one long chain of elementwise operations: under `jax.vmap` each becomes
an elementwise op on a (batch,) array, which XLA fuses into a handful of kernels. The tree
structure (which dof moves which body, which entries of the mass matrix are non-zero) is
unrolled at trace time from the `mujoco.MjModel`, and constant zeros (axis-aligned joint axes)
are dropped while tracing (`_mul`, `_add`).

The physics is MuJoCo's, term by term, in world-origin spatial coordinates (MuJoCo uses the
subtree centre of mass; the generalised forces are the same up to round-off):
- kinematics as `mj_kinematics` (joints of a body applied in order about their anchors; free
  joint: world position, quaternion normalised);
- mass matrix by the composite-rigid-body algorithm (`mj_crb`), armature on the diagonal;
- bias forces by recursive Newton-Euler with zero joint acceleration and the base accelerated
  by -gravity (`mj_rne`), with the free joint's rotational dof rates taken from the velocity
  before that joint (`mj_comVel`);
- passive joint springs -k (q - qpos_spring) and dampers -b qdot (`mj_passive`);
- external forces as spatial forces at the world origin (equivalent to `xfrc_applied`);
- MuJoCo's Euler step: (M + h diag(b)) qacc = qfrc, tree-sparse L^T D L factorisation
  (`mj_factorI`, `mj_solveLD`), qvel += h qacc, then positions from the new qvel
  (`mj_integratePos`; free-joint quaternion by `mju_quatIntegrate`).

Supported: free, slide and hinge joints; no limits, friction loss, tendons, actuators or
gravity compensation (`TreeModel.from_model` refuses a model that has them). Checked against
MuJoCo C `mj_step` in tests/test_fused.py.

Layer: physics (`simulate.physics`): imports `mjx_shm.model` and other physics modules only.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import mujoco
import numpy as np

# ---- scalar algebra on tuples; Python floats are trace-time constants -------------------


class Traced:
    """Base of stand-ins for scalars that translate these programs into another language
    (`simulate.physics.codegen` writes them as C): `xp_of` returns their `namespace`, the few array
    functions the programs call (where, sqrt, sin, ...)."""

    namespace = None


def xp_of(*xs):
    """NumPy for NumPy/Python numbers (the float64 tests run this code eagerly), a tracer's
    namespace for `Traced` values, else jnp."""
    for x in xs:
        if isinstance(x, Traced):
            return x.namespace
    return np if all(isinstance(x, (float, int, np.floating, np.ndarray)) for x in xs) else jnp


def _is_zero(a) -> bool:
    return isinstance(a, float) and a == 0.0


def _mul(a, b):
    if _is_zero(a) or _is_zero(b):
        return 0.0
    if isinstance(a, float) and a == 1.0:
        return b
    if isinstance(b, float) and b == 1.0:
        return a
    return a * b


def _add(a, b):
    if _is_zero(a):
        return b
    if _is_zero(b):
        return a
    return a + b


def _sub(a, b):
    if _is_zero(b):
        return a
    if _is_zero(a):
        return -b
    return a - b


def _sum(terms):
    out = 0.0
    for t in terms:
        out = _add(out, t)
    return out


def dot(a, b):
    return _sum(_mul(x, y) for x, y in zip(a, b))


def cross(a, b):
    return (_sub(_mul(a[1], b[2]), _mul(a[2], b[1])),
            _sub(_mul(a[2], b[0]), _mul(a[0], b[2])),
            _sub(_mul(a[0], b[1]), _mul(a[1], b[0])))


def vadd(a, b):
    return tuple(_add(x, y) for x, y in zip(a, b))


def vsub(a, b):
    return tuple(_sub(x, y) for x, y in zip(a, b))


def scale(s, a):
    return tuple(_mul(s, x) for x in a)


def matvec(m, v):
    return tuple(dot(row, v) for row in m)


def tmatvec(m, v):
    """m^T v."""
    return tuple(_sum(_mul(m[i][j], v[i]) for i in range(3)) for j in range(3))


def matmul(a, b):
    return tuple(tuple(_sum(_mul(a[i][k], b[k][j]) for k in range(3)) for j in range(3))
                 for i in range(3))


def const(x) -> tuple:
    """NumPy array -> nested tuples of Python floats (trace-time constants)."""
    x = np.asarray(x, dtype=float)
    if x.ndim == 0:
        return float(x)
    return tuple(const(row) for row in x)


def quat_to_mat(q):
    """Rotation matrix of a unit quaternion (w, x, y, z), as `mju_quat2Mat`."""
    w, x, y, z = q
    return ((w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z))


_TWO_PI = 2.0 * np.pi


def sincos(x, fast: bool = False):
    """(sin x, cos x). fast: range reduction to [-pi, pi], Taylor series of the half angle to
    degree 14 (absolute error < 1e-8), plain multiply-adds; the GPU's accurate sinf/cosf are
    large library routines with a slow path, inlined at every call (40 per step here)."""
    xp = xp_of(x)
    if not fast:
        return xp.sin(x), xp.cos(x)
    h = 0.5 * (x - _TWO_PI * xp.floor(x * (1.0 / _TWO_PI) + 0.5))
    h2 = h * h
    s = h * (1.0 + h2 * (-1 / 6 + h2 * (1 / 120 + h2 * (-1 / 5040 + h2 * (
        1 / 362880 + h2 * (-1 / 39916800 + h2 * (1 / 6227020800)))))))
    c = 1.0 + h2 * (-1 / 2 + h2 * (1 / 24 + h2 * (-1 / 720 + h2 * (1 / 40320 + h2 * (
        -1 / 3628800 + h2 * (1 / 479001600 + h2 * (-1 / 87178291200)))))))
    return 2.0 * s * c, 1.0 - 2.0 * s * s


def power(x, e: float, fast: bool = False):
    """x**e for x > 0 and a constant e; fast: exp2(e log2 x) (the GPU's exp2/log2 units)."""
    if e == 1.0:
        return x
    if fast:
        xp = xp_of(x)
        return xp.exp2(e * xp.log2(x))
    return x**e


def _axis_rotation(axis, angle, fast=False):
    """Rotation matrix about a constant unit axis (Rodrigues), zeros of the axis dropped; a
    coordinate axis gives the exact planar rotation (its 1 and 0 entries are constants)."""
    s, c = sincos(angle, fast)
    nonzero = [k for k in range(3) if axis[k] != 0.0]
    if len(nonzero) == 1 and abs(axis[nonzero[0]]) == 1.0:
        k = nonzero[0]
        s = s if axis[k] > 0 else -s
        a, b = (k + 1) % 3, (k + 2) % 3
        rot = [[0.0] * 3 for _ in range(3)]
        rot[k][k], rot[a][a], rot[b][b], rot[a][b], rot[b][a] = 1.0, c, c, -s, s
        return tuple(tuple(row) for row in rot)
    t = 1.0 - c
    x, y, z = axis
    return ((_add(c, _mul(t, x * x)), _sub(_mul(t, x * y), _mul(s, z)),
             _add(_mul(t, x * z), _mul(s, y))),
            (_add(_mul(t, x * y), _mul(s, z)), _add(c, _mul(t, y * y)),
             _sub(_mul(t, y * z), _mul(s, x))),
            (_sub(_mul(t, x * z), _mul(s, y)), _add(_mul(t, y * z), _mul(s, x)),
             _add(c, _mul(t, z * z))))


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)


def _normalize4(q):
    n = xp_of(*q).sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return tuple(x / n for x in q)


# ---- the tree ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Joint:
    kind: int            # mjtJoint
    qadr: int
    dadr: int
    pos: tuple           # anchor in the body frame
    axis: tuple          # unit axis in the body frame (hinge, slide)
    qpos0: float
    qpos_spring: float
    stiffness: float


@dataclasses.dataclass(frozen=True)
class TreeModel:
    """Trace-time constants of a kinematic tree, read from a compiled `mujoco.MjModel`.

    Bodies without joints that hang from the world (mocap platform geoms) are skipped: they
    do not move with the state. Per-row stiffness and damping come in as arguments of
    `step`, so a parameter grid never recompiles.
    """

    nq: int
    nv: int
    timestep: float
    gravity: tuple
    bodies: tuple          # dynamic body ids in tree order (parents first)
    parent: dict
    body_pos: dict
    body_mat: dict         # R(body_quat)
    com_local: dict        # body_ipos
    inertia_frame: dict    # R(body_iquat)
    mass: dict
    inertia: dict          # principal moments (body_inertia)
    joints: dict           # body -> tuple[Joint]
    dof_parent: tuple
    dof_body: tuple
    armature: tuple
    damping: tuple         # model's dof_damping (replaced per row in `step`)
    fast_math: bool = False  # `sincos`/`power` without the accurate library routines

    @classmethod
    def from_model(cls, m: mujoco.MjModel, fast_math: bool = False) -> "TreeModel":
        unsupported = {
            "joint limits": bool(np.any(m.jnt_limited)),
            "friction loss": bool(np.any(m.dof_frictionloss > 0)),
            "tendons": m.ntendon > 0,
            "actuators": m.nu > 0,
            "gravity compensation": bool(np.any(m.body_gravcomp > 0)),
            "ball joints": bool(np.any(m.jnt_type == mujoco.mjtJoint.mjJNT_BALL)),
            "free-joint stiffness": bool(np.any(
                m.jnt_stiffness[m.jnt_type == mujoco.mjtJoint.mjJNT_FREE] != 0)),
        }
        if m.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER:
            unsupported["integrator other than Euler"] = True
        if m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP:
            unsupported["eulerdamp disabled"] = True
        bad = [k for k, v in unsupported.items() if v]
        if bad:
            raise ValueError(f"fused step: model uses {', '.join(bad)} (not implemented)")
        dynamic = [b for b in range(1, m.nbody)
                   if m.body_jntnum[b] > 0 or m.body_parentid[b] != 0]
        joints = {}
        for b in dynamic:
            js = []
            for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
                qa = int(m.jnt_qposadr[j])
                js.append(Joint(kind=int(m.jnt_type[j]), qadr=qa,
                                dadr=int(m.jnt_dofadr[j]), pos=const(m.jnt_pos[j]),
                                axis=const(m.jnt_axis[j]), qpos0=float(m.qpos0[qa]),
                                qpos_spring=float(m.qpos_spring[qa]),
                                stiffness=float(m.jnt_stiffness[j])))
            joints[b] = tuple(js)

        def rot(q):
            out = np.zeros(9)
            mujoco.mju_quat2Mat(out, np.asarray(q, dtype=float))
            return const(out.reshape(3, 3))

        return cls(
            nq=int(m.nq), nv=int(m.nv), timestep=float(m.opt.timestep),
            gravity=const(m.opt.gravity), bodies=tuple(dynamic),
            parent={b: int(m.body_parentid[b]) for b in dynamic},
            body_pos={b: const(m.body_pos[b]) for b in dynamic},
            body_mat={b: rot(m.body_quat[b]) for b in dynamic},
            com_local={b: const(m.body_ipos[b]) for b in dynamic},
            inertia_frame={b: rot(m.body_iquat[b]) for b in dynamic},
            mass={b: float(m.body_mass[b]) for b in dynamic},
            inertia={b: const(m.body_inertia[b]) for b in dynamic},
            joints=joints, dof_parent=tuple(int(p) for p in m.dof_parentid),
            dof_body=tuple(int(b) for b in m.dof_bodyid),
            armature=tuple(float(a) for a in m.dof_armature),
            damping=tuple(float(a) for a in m.dof_damping), fast_math=fast_math)

    @property
    def stiffness(self) -> tuple:
        """Model joint stiffness in joint order (free joints: 0)."""
        return tuple(j.stiffness for b in self.bodies for j in self.joints[b])


@dataclasses.dataclass(frozen=True)
class Kinematics:
    """Per-body world pose and the motion subspace of every dof (world-origin coordinates).

    xpos, xmat: body frame origin and orientation; com: centre of mass; motion[k]: (w, v0) of
    dof k, so that a point p of the moved subtree gets velocity w x p + v0 per unit qvel[k].
    """

    xpos: dict
    xmat: dict
    com: dict
    motion: tuple


def kinematics(tm: TreeModel, qpos) -> Kinematics:
    """Forward kinematics (`mj_kinematics`) of one state; qpos is a sequence of scalars."""
    xpos, xmat, com = {0: (0.0, 0.0, 0.0)}, {0: const(np.eye(3))}, {}
    motion = [None] * tm.nv
    for b in tm.bodies:
        p = tm.parent[b]
        pos = vadd(xpos[p], matvec(xmat[p], tm.body_pos[b]))
        mat = matmul(xmat[p], tm.body_mat[b])
        for j in tm.joints[b]:
            q = qpos[j.qadr]
            if j.kind == mujoco.mjtJoint.mjJNT_FREE:
                pos = tuple(qpos[j.qadr + i] for i in range(3))
                mat = quat_to_mat(_normalize4(tuple(qpos[j.qadr + 3 + i] for i in range(4))))
                for i in range(3):
                    e = tuple(1.0 if r == i else 0.0 for r in range(3))
                    motion[j.dadr + i] = ((0.0, 0.0, 0.0), e)
                    w = tuple(mat[r][i] for r in range(3))   # body axis i, about the origin
                    motion[j.dadr + 3 + i] = (w, cross(pos, w))
                continue
            anchor = vadd(pos, matvec(mat, j.pos))
            axis = matvec(mat, j.axis)
            if j.kind == mujoco.mjtJoint.mjJNT_SLIDE:
                motion[j.dadr] = ((0.0, 0.0, 0.0), axis)
                pos = vadd(pos, scale(_sub(q, j.qpos0), axis))
            else:  # hinge
                motion[j.dadr] = (axis, cross(anchor, axis))
                mat = matmul(mat, _axis_rotation(j.axis, _sub(q, j.qpos0), tm.fast_math))
                pos = vsub(anchor, matvec(mat, j.pos))
        xpos[b], xmat[b] = pos, mat
        com[b] = vadd(pos, matvec(mat, tm.com_local[b]))
    return Kinematics(xpos=xpos, xmat=xmat, com=com, motion=tuple(motion))


def _cross_motion(v, s):
    """Spatial motion cross product v x s, v = (w, v0)."""
    return (cross(v[0], s[0]), vadd(cross(v[0], s[1]), cross(v[1], s[0])))


def _cross_force(v, f):
    """Spatial force cross product v x* f, f = (n, f)."""
    return (vadd(cross(v[0], f[0]), cross(v[1], f[1])), cross(v[0], f[1]))


def _sadd(a, b):
    return (vadd(a[0], b[0]), vadd(a[1], b[1]))


def _sdot(s, f):
    """Power of motion s against force f."""
    return _add(dot(s[0], f[0]), dot(s[1], f[1]))


def _symmetric(entry):
    """3x3 tuple from entry(i, j) evaluated for i <= j only (the mirror shares the value)."""
    upper = {(i, j): entry(i, j) for i in range(3) for j in range(i, 3)}
    return tuple(tuple(upper[min(i, j), max(i, j)] for j in range(3)) for i in range(3))


class _Inertia:
    """Spatial inertia about the world origin: mass m, first moment h = m c, rotational
    inertia J about the origin (symmetric 3x3, each off-diagonal entry computed once)."""

    def __init__(self, m, h, J):
        self.m, self.h, self.J = m, h, J

    @classmethod
    def of_body(cls, tm: TreeModel, kin: Kinematics, b: int) -> "_Inertia":
        m, c = tm.mass[b], kin.com[b]
        r = matmul(kin.xmat[b], tm.inertia_frame[b])             # principal axes, world
        diag = tm.inertia[b]
        cc = dot(c, c)
        J = _symmetric(lambda i, j: _add(
            _sum(_mul(_mul(r[i][k], r[j][k]), diag[k]) for k in range(3)),   # R I R^T
            _mul(m, _sub(cc if i == j else 0.0, _mul(c[i], c[j])))))       # parallel axes
        return cls(m, scale(m, c), J)

    def __add__(self, other):
        return _Inertia(_add(self.m, other.m), vadd(self.h, other.h),
                        _symmetric(lambda i, j: _add(self.J[i][j], other.J[i][j])))

    def apply(self, s):
        """Spatial force (n about the origin, f) of momentum rate for motion s = (w, v0)."""
        w, v0 = s
        f = vadd(scale(self.m, v0), cross(w, self.h))
        n = vadd(matvec(self.J, w), cross(self.h, v0))
        return (n, f)


def velocities(tm: TreeModel, kin: Kinematics, qvel):
    """Spatial velocity (w, v0) of every body (a point p moves at w x p + v0) and its
    velocity-product acceleration with qacc = 0 and the base accelerated by -gravity, as
    `mj_comVel` / `mj_rne` (a free joint's rotational rates use the velocity before them)."""
    vel, acc = {0: ((0.0,) * 3, (0.0,) * 3)}, {0: ((0.0,) * 3, scale(-1.0, tm.gravity))}

    def moved(v, k):
        return _sadd(v, tuple(scale(qvel[k], x) for x in kin.motion[k]))

    for b in tm.bodies:
        v, a = vel[tm.parent[b]], acc[tm.parent[b]]
        for j in tm.joints[b]:
            if j.kind == mujoco.mjtJoint.mjJNT_FREE:
                for k in range(j.dadr, j.dadr + 3):             # translations: Sdot = 0
                    v = moved(v, k)
                rates = range(j.dadr + 3, j.dadr + 6)
            else:
                rates = range(j.dadr, j.dadr + 1)
            v_pre = v
            for k in rates:
                a = _sadd(a, tuple(scale(qvel[k], x)
                                   for x in _cross_motion(v_pre, kin.motion[k])))
            for k in rates:
                v = moved(v, k)
        vel[b], acc[b] = v, a
    return vel, acc


def generalized_forces(tm: TreeModel, kin: Kinematics, vel: dict, acc: dict,
                       body_forces: dict):
    """Mass matrix (dict (i, j) -> M_ij, j ancestor-or-self of i) and the generalised force
    -qfrc_bias + J^T f_ext (tuple of nv scalars). vel, acc: from `velocities`;
    `body_forces[b]` is a spatial force (torque about the world origin, force) on body b."""
    inertia = {b: _Inertia.of_body(tm, kin, b) for b in tm.bodies}
    net = {}
    for b in tm.bodies:
        f = _sadd(inertia[b].apply(acc[b]), _cross_force(vel[b], inertia[b].apply(vel[b])))
        if b in body_forces:
            f = (vsub(f[0], body_forces[b][0]), vsub(f[1], body_forces[b][1]))
        net[b] = f
    composite = dict(inertia)
    for b in reversed(tm.bodies):                                # subtree sums, leaves first
        p = tm.parent[b]
        if p in net:
            net[p] = _sadd(net[p], net[b])
            composite[p] = composite[p] + composite[b]
    force = tuple(-_sdot(kin.motion[k], net[tm.dof_body[k]]) for k in range(tm.nv))
    mass = {}
    for j in range(tm.nv):
        fj = composite[tm.dof_body[j]].apply(kin.motion[j])
        i = j
        while i >= 0:
            mass[(j, i)] = _sdot(kin.motion[i], fj)
            i = tm.dof_parent[i]
        mass[(j, j)] = _add(mass[(j, j)], tm.armature[j])
    return mass, force


def solve_tree(tm: TreeModel, mass: dict, rhs):
    """x = A^-1 rhs for the tree-sparse symmetric A (`mass` as from `generalized_forces`),
    by MuJoCo's reverse-order L^T D L factorisation (`mj_factorI`, `mj_solveLD`)."""
    a, par = dict(mass), tm.dof_parent
    for k in reversed(range(tm.nv)):
        i = par[k]
        while i >= 0:
            tmp = a[(k, i)] / a[(k, k)]
            j = i
            while j >= 0:
                a[(i, j)] = a[(i, j)] - tmp * a[(k, j)]
                j = par[j]
            a[(k, i)] = tmp
            i = par[i]
    x = list(rhs)
    for i in reversed(range(tm.nv)):                  # x <- L^-T x
        j = par[i]
        while j >= 0:
            x[j] = _sub(x[j], _mul(a[(i, j)], x[i]))
            j = par[j]
    x = [xi / a[(i, i)] for i, xi in enumerate(x)]    # x <- D^-1 x
    for i in range(tm.nv):                            # x <- L^-1 x
        j = par[i]
        while j >= 0:
            x[i] = _sub(x[i], _mul(a[(i, j)], x[j]))
            j = par[j]
    return tuple(x)


def integrate(tm: TreeModel, qpos, qvel, h):
    """`mj_integratePos`: positions advanced by h with the (new) velocities."""
    out = list(qpos)
    for b in tm.bodies:
        for j in tm.joints[b]:
            if j.kind == mujoco.mjtJoint.mjJNT_FREE:
                for i in range(3):
                    out[j.qadr + i] = qpos[j.qadr + i] + h * qvel[j.dadr + i]
                w = tuple(qvel[j.dadr + 3 + i] for i in range(3))
                norm2 = dot(w, w)
                # sin(h|w|/2)/|w|, finite at w = 0 (a settled body starts at rest)
                xp = xp_of(norm2)
                moving = norm2 > 1e-30
                norm = xp.sqrt(xp.where(moving, norm2, 1.0))
                sin, cos = sincos(0.5 * h * norm, tm.fast_math)
                half = xp.where(moving, sin / norm, 0.5 * h)
                rot = (xp.where(moving, cos, 1.0),) + scale(half, w)
                quat = _normalize4(tuple(qpos[j.qadr + 3 + i] for i in range(4)))
                new = _quat_mul(quat, rot)
                for i in range(4):
                    out[j.qadr + 3 + i] = new[i]
            else:
                out[j.qadr] = qpos[j.qadr] + h * qvel[j.dadr]
    return tuple(out)


def passive_forces(tm: TreeModel, qpos, qvel, stiffness, damping):
    """`mj_passive`: joint springs about qpos_spring and dof dampers (tuple of nv scalars).
    `stiffness` is per joint (order of `TreeModel.stiffness`), `damping` per dof."""
    out = [0.0] * tm.nv
    jid = 0
    for b in tm.bodies:
        for j in tm.joints[b]:
            if j.kind != mujoco.mjtJoint.mjJNT_FREE:
                out[j.dadr] = -_mul(stiffness[jid], _sub(qpos[j.qadr], j.qpos_spring))
            jid += 1
    return tuple(_sub(out[k], _mul(damping[k], qvel[k])) for k in range(tm.nv))


def euler_step(tm: TreeModel, qpos, qvel, stiffness, damping, body_forces, kin=None,
               vel_acc=None):
    """One MuJoCo Euler step with implicit joint damping; returns (qpos, qvel) tuples.

    body_forces: {body: (torque about the world origin, force)} applied this step; `kin`
    and `vel_acc` are `kinematics(tm, qpos)` and `velocities(...)` if already computed.
    """
    h = tm.timestep
    kin = kin or kinematics(tm, qpos)
    vel, acc = velocities(tm, kin, qvel) if vel_acc is None else vel_acc
    mass, force = generalized_forces(tm, kin, vel, acc, body_forces)
    qfrc = tuple(_add(f, p) for f, p in zip(force, passive_forces(tm, qpos, qvel, stiffness,
                                                                   damping)))
    for k in range(tm.nv):
        mass[(k, k)] = _add(mass[(k, k)], _mul(h, damping[k]))
    qacc = solve_tree(tm, mass, qfrc)
    qvel_new = tuple(_add(v, _mul(h, a)) for v, a in zip(qvel, qacc))
    return integrate(tm, qpos, qvel_new, h), qvel_new


def sum_spatial(a, b):
    """Sum of two spatial vectors (w, v) given as pairs of 3-tuples."""
    return _sadd(a, b)
