"""The longest stable time step of the model, from its springs and masses, checked before a
run starts (issue 32: `timestep: 0.01` was refused only after the evaluator was built, as
"parameter set 'thesis_grid' diverged", with no word of the step).

The integrator is MuJoCo's semi-implicit Euler (docs/simulation.md, "Integrator"): joint
springs, contact springs and contact damping are explicit, joint damping is implicit.

*One spring.* A spring k on an inertia m, stepped by h with the velocity first and the
position with the new velocity (v' = v - h w^2 x, x' = x + h v', w^2 = k / m), has the step
matrix [[1, -h w^2], [h, 1 - h^2 w^2]]: determinant 1, trace 2 - h^2 w^2. Its eigenvalues stay
on the unit circle while |trace| <= 2, i.e. for

    h <= 2 / w = 2 sqrt(m / k),

and one of them leaves it (the run blows up) beyond. Implicit damping c widens the bound to
h^2 k <= 4 m + 2 h c; explicit damping narrows it to h <= (sqrt(c^2 + 4 k m) - c) / k.

*The body.* Linearised about its built posture the body is M q'' = -K q, with M the joint-space
mass matrix (`mujoco.mj_fullM`) and K the joint springs (the 32 parameters' S values and the
fixed knees and ankles, on the diagonal) plus each contact pair as a spring at its contact
point: J^T (k n n^T + k_t (I - n n^T)) J, J the point's translational Jacobian, n the seat
surface's normal, k_t = `contact.SHEAR_RATIO` k its shear stiffness. Its modes are the
eigenvectors of K x = w^2 M x; each one is the spring above, so the stiffest mode decides:

    h_max = 2 / sqrt(lambda_max(M^-1 K)).

The step matrix, the masses and the Jacobians are those of the built posture, where every
contact counts as engaged; damping is left out (the joint damping only widens the limit; the
contact damping of the thesis's values narrows it by about 1 %).

Measured against the simulation itself (`bench/step_limit.py`: MuJoCo C, float64, 1 s settle
and 2000 steps of vertical random vibration, bisection over the step; 2-core AMD EPYC VM,
2026-12-22; tests/test_step_limit.py checks the first row at 3 %):

| set | computed h_max | measured: stable ... diverges |
|---|---|---|
| thesis_grid (Swy 80000 on the waist decides) | 1.460 ms | 1.446 ... 1.451 ms |
| thesis_grid, Sp = 5e6 N/m | 1.400 ms | 1.386 ... 1.391 ms |
| thesis_grid, Snx = 1e6 N m/rad (Dnx 20: implicit damping) | 0.456 ms | 0.476 ... 0.478 ms |

So the computed limit is within 1 % of where the runs start to diverge (above it by that much
where explicit contact damping counts, below it where joint damping does): a step above it
is refused, naming the spring that decides, before anything is built or simulated. The
thesis's 1 ms (Sec 3.2, "the longest time step allowing the model to work") is below the limit
of every node of its grids (the stiffest, Swy = 100000, gives 1.33 ms).

Layer: physics (`simulate.physics`): imports `mjx_shm.model` and other physics modules only.
"""

from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np
import scipy.linalg

from mjx_shm.model import builder, names, params as params_lib
from mjx_shm.simulate.physics import contact

_HINGE_OR_SLIDE = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))


class StepError(ValueError):
    """A time step above the stability limit (the message names the step, the limit and the
    spring that sets it)."""


@dataclasses.dataclass(frozen=True)
class StepLimit:
    """The longest stable step of one parameter set.

    Attributes:
      limit: s, 2 / sqrt(lambda_max(M^-1 K)) (module docstring).
      spring: the spring holding most of the stiffest mode's energy, in words, e.g.
        "Swy = 80000 N m/rad (waist_ry)".
      frequency_hz: that mode's frequency (Hz).
    """

    limit: float
    spring: str
    frequency_hz: float


@dataclasses.dataclass(frozen=True)
class _Body:
    """What the limit needs of the built model, whatever the parameters: the mass matrix,
    each spring's place (joint dofs, contact Jacobians) and the fixed springs' values."""

    mass: np.ndarray                          # (nv, nv) kg, kg m^2
    joints: tuple[tuple[str, str, int], ...]  # (parameter or "", joint, dof) of each spring
    fixed: np.ndarray                         # (len(joints),) the model's stiffness there
    contact_jac: np.ndarray                   # (P, 3, nv) contact point Jacobians
    normal: np.ndarray                        # (P, 3) seat surface normals


@functools.lru_cache(maxsize=1)
def _body() -> _Body:
    m = builder.load_model()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    mass = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, mass)
    param_of = {j: p for p, joints in names.JOINT_PARAMS.items() if p[0] == "S" for j in joints}
    joints, fixed = [], []
    for j in range(m.njnt):
        if int(m.jnt_type[j]) in _HINGE_OR_SLIDE:
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
            joints.append((param_of.get(name, ""), name, int(m.jnt_dofadr[j])))
            fixed.append(float(m.jnt_stiffness[j]))
    geom = contact.ContactGeometry.from_model(m)
    jac, normal = [], []
    for p in range(geom.n_pairs):
        b, n = int(geom.body_id[p]), geom.surface_normal[p]
        rot = d.xmat[b].reshape(3, 3)
        centre = d.xpos[b] + rot @ geom.geom_pos[p]
        # the body's support point towards the seat, for an ellipsoid of its semi-axes
        reach = np.linalg.norm(geom.semi_axes[p] * ((rot @ geom.geom_mat[p]).T @ n))
        jacp = np.zeros((3, m.nv))
        mujoco.mj_jac(m, d, jacp, None, centre - reach * n, b)
        jac.append(jacp)
        normal.append(n)
    return _Body(mass, tuple(joints), np.asarray(fixed), np.asarray(jac), np.asarray(normal))


def step_limit(theta, fixed: params_lib.FixedParams | None = None) -> StepLimit:
    """The longest stable step at the parameter vector `theta` (32,) (module docstring)."""
    theta = np.asarray(theta, dtype=float).reshape(-1)
    fixed = fixed or params_lib.FixedParams()
    body = _body()
    nv = body.mass.shape[0]
    springs = []                                         # (words, (nv, nv) stiffness)
    for (param, joint, dof), k0 in zip(body.joints, body.fixed):
        k = theta[names.PARAM_INDEX[param]] if param else k0
        unit = params_lib.PARAM_UNITS[param] if param else (
            "N/m" if joint.endswith("tz") else "N m/rad")
        words = f"{param} = {k:g} {unit} ({joint})" if param else \
            f"the fixed {joint} stiffness {k:g} {unit} (Table 2-5)"
        stiff = np.zeros((nv, nv))
        stiff[dof, dof] = k
        springs.append((words, stiff))
    for p, (pair, body_name, surface, kname, _) in enumerate(names.CONTACT_PAIRS):
        k = theta[names.PARAM_INDEX[kname]] if kname else fixed.feet_stiffness
        n = body.normal[p]
        local = k * np.outer(n, n) + contact.SHEAR_RATIO * k * (np.eye(3) - np.outer(n, n))
        what = f"{kname} = {k:g} N/m" if kname else f"the feet stiffness {k:g} N/m (Table 2-5)"
        springs.append((f"{what} (contact {pair}, {body_name} on {surface})",
                        body.contact_jac[p].T @ local @ body.contact_jac[p]))
    total = sum(s for _, s in springs)
    lam, vec = scipy.linalg.eigh(total, body.mass)       # K x = lambda M x, ascending
    top = float(lam[-1])
    if not top > 0:
        return StepLimit(np.inf, "no spring", 0.0)
    x = vec[:, -1]
    energy = [float(x @ s @ x) for _, s in springs]
    return StepLimit(limit=2.0 / np.sqrt(top), spring=springs[int(np.argmax(energy))][0],
                     frequency_hz=np.sqrt(top) / (2 * np.pi))


def check_timestep(timestep: float, theta, label: str, key: str = "timestep",
                   fixed: params_lib.FixedParams | None = None) -> StepLimit:
    """Refuses a step above `step_limit(theta)`, before anything is built or simulated.

    Args:
      timestep: s.
      theta: (32,) the parameter set the step must carry.
      label: how the message names the set, e.g. "'thesis_grid'" or "the start set".
      key: how the message names the step (a YAML key or a flag).

    Returns:
      The `StepLimit` (for a log line).

    Raises:
      StepError: one line with the step, the limit, the deciding spring and the formula.
    """
    lim = step_limit(theta, fixed)
    if timestep > lim.limit:
        raise StepError(
            f"{key}: {timestep:g} s is above the stability limit of the time step, "
            f"{lim.limit:.3g} s, for {label}: its stiffest mode ({lim.frequency_hz:.0f} Hz, "
            f"mostly {lim.spring}) needs dt <= 2 / omega with the explicit (semi-implicit "
            f"Euler) springs; use a step <= {lim.limit:.3g} s or a softer set "
            f"(docs/simulation.md, \"Time step\")")
    return lim


def step_warning(timestep: float, theta, label: str, keep_diverged: bool,
                 key: str = "timestep") -> str | None:
    """`check_timestep`, or with `keep_diverged` its message as a warning line (the run is
    simulated, and written NaN where it diverges); None where the step is stable."""
    try:
        check_timestep(timestep, theta, label, key=key)
    except StepError as err:
        if not keep_diverged:
            raise
        return f"warning: {err}; simulated anyway (--keep-diverged)"
    return None
