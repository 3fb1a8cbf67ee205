"""Penalty contact: superellipsoid support geometry, force law, friction (numpy and JAX paths)."""

import types

import jax.numpy as jnp
import numpy as np
import pytest

from mjx_shm.simulate.physics import contact

_TOL = 1e-9


def _rot(axis, angle):
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def _brute_support(a, n, direction, samples=400):
    """Max of direction.p over a dense parametrisation of the superellipsoid surface."""
    eta = np.linspace(-np.pi / 2, np.pi / 2, samples)[:, None]
    om = np.linspace(-np.pi, np.pi, 2 * samples)[None, :]
    e = 2.0 / n

    def f(w, p):
        return np.sign(w) * np.abs(w) ** p

    x = a[0] * f(np.cos(eta), e) * f(np.cos(om), e)
    y = a[1] * f(np.cos(eta), e) * f(np.sin(om), e)
    z = a[2] * f(np.sin(eta), e) * np.ones_like(om)
    pts = np.stack([x, y, z], -1).reshape(-1, 3)
    return np.max(pts @ direction)


@pytest.mark.parametrize("degree", [2.0, 3.0, 4.0])
@pytest.mark.parametrize("seed", [0, 1])
def test_support_point_on_surface_and_maximal(degree, seed):
    rng = np.random.default_rng(seed)
    a = np.array([0.11, 0.17, 0.07])
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    p, h = contact.superellipsoid_support(a, np.array(degree), d)
    assert np.sum(np.abs(p / a) ** degree) == pytest.approx(1.0, abs=1e-6)
    assert p @ d == pytest.approx(h, rel=1e-6)
    # No surface point reaches further along d (dense sampling; its error is ~1e-5 m).
    assert _brute_support(a, degree, d) <= h + 1e-9
    assert _brute_support(a, degree, d) == pytest.approx(h, abs=2e-4)


def test_support_axis_aligned_is_semi_axis():
    a = np.array([0.1, 0.2, 0.3])
    for n in (2.0, 3.0, 4.0):
        p, h = contact.superellipsoid_support(a, np.array(n), np.array([0.0, 0.0, -1.0]))
        np.testing.assert_allclose(p, [0, 0, -0.3], atol=1e-8)
        assert h == pytest.approx(0.3, abs=1e-9)


def _pair_geometry(semi_axes, degree, normal=(0, 0, 1), point=(0, 0, 0), mu=0.8):
    """One body superellipsoid against a plane through `point` with unit `normal`."""
    return contact.ContactGeometry(
        names=("p",), body_id=np.array([1]), semi_axes=np.array([semi_axes], float),
        degree=np.array([degree], float), geom_pos=np.zeros((1, 3)), geom_mat=np.eye(3)[None],
        surface_plane=np.array([True]), surface_centre=np.array([point], float),
        surface_mat=np.eye(3)[None], surface_axes=np.ones((1, 3)),
        surface_degree=np.array([2.0]), surface_normal=np.array([normal], float),
        friction=np.array([mu]), nbody=2)


def _seat_geometry(semi_axes, degree, seat_axes, seat_degree, seat_centre, seat_rot=np.eye(3),
                   face=(0, 0, 1), mu=0.8):
    """One body superellipsoid against a seat superellipsoid."""
    return contact.ContactGeometry(
        names=("p",), body_id=np.array([1]), semi_axes=np.array([semi_axes], float),
        degree=np.array([degree], float), geom_pos=np.zeros((1, 3)), geom_mat=np.eye(3)[None],
        surface_plane=np.array([False]), surface_centre=np.array([seat_centre], float),
        surface_mat=np.asarray(seat_rot, float)[None], surface_axes=np.array([seat_axes], float),
        surface_degree=np.array([seat_degree], float),
        surface_normal=np.array([np.asarray(seat_rot) @ np.asarray(face, float)]),
        friction=np.array([mu]), nbody=2)


def _forces(geom, state, px=np.zeros(3), pv=np.zeros(3), k=1e5, c=0.0, z=None, **law):
    z = np.zeros((1, 3)) if z is None else z
    return contact.contact_forces(geom, *state, px, pv, np.array([k]), np.array([c]), z,
                                  contact.ContactLaw(**law), 1e-3)


def _state(centre, rot=np.eye(3), omega=(0, 0, 0), v=(0, 0, 0)):
    xpos = np.zeros((2, 3))
    xpos[1] = centre
    xmat = np.stack([np.eye(3), rot])
    cvel = np.zeros((2, 6))
    cvel[1, :3], cvel[1, 3:] = omega, v
    com = np.zeros((2, 3))
    com[1] = centre
    return xpos, xmat, cvel, com


@pytest.mark.parametrize("degree", [2.0, 4.0])
def test_penetration_tilted_superellipsoid_by_hand(degree):
    # Rotated by angle t about y, the lowest point of a degree-2 ellipsoid (a, c) is at depth
    # sqrt(a^2 sin^2 t + c^2 cos^2 t); for degree n the support is ||(a sin t, c cos t)||_q.
    a, b, c = 0.12, 0.2, 0.05
    t = 0.3
    q = degree / (degree - 1)
    h = (abs(a * np.sin(t)) ** q + abs(c * np.cos(t)) ** q) ** (1 / q)
    geom = _pair_geometry((a, b, c), degree)
    centre = np.array([0.0, 0.0, h - 0.004])      # 4 mm into the plane z=0
    out = _forces(geom, _state(centre, _rot(1, t)))
    assert out["penetration"][0] == pytest.approx(0.004, abs=1e-7)
    assert out["normal_force"][0] == pytest.approx(400.0, rel=1e-4)
    # The point's location is smoothed by POINT_EPS near flat faces (depth is exact): 1e-6 m.
    assert out["point"][0, 2] == pytest.approx(-0.004, abs=1e-6)


def test_force_law_damping_no_pull_and_platform_motion():
    geom = _pair_geometry((0.1, 0.1, 0.1), 2.0, mu=0.0)
    kw = dict(k=1e5, c=1e3, damping_onset=0.0)
    # Penetrating 2 mm and approaching at 0.1 m/s: F = k*d + c*v.
    out = _forces(geom, _state([0, 0, 0.098], v=(0, 0, -0.1)), **kw)
    assert out["normal_force"][0] == pytest.approx(200.0 + 100.0, rel=1e-6)
    # Leaving fast: k*d - c*v < 0 -> zero, never pulling.
    out = _forces(geom, _state([0, 0, 0.098], v=(0, 0, 0.5)), **kw)
    assert out["normal_force"][0] == 0.0
    # Separated: zero even when approaching.
    out = _forces(geom, _state([0, 0, 0.101], v=(0, 0, -0.5)), **kw)
    assert out["normal_force"][0] == 0.0
    # A platform raised by 1 mm and moving up at 0.1 m/s: the same as the body moving down.
    out = _forces(geom, _state([0, 0, 0.099]), np.array([0, 0, 0.001]), np.array([0, 0, 0.1]),
                  **kw)
    assert out["normal_force"][0] == pytest.approx(200.0 + 100.0, rel=1e-6)
    # The damping onset ramps c in over the first damping_onset of penetration.
    out = _forces(geom, _state([0, 0, 0.09975], v=(0, 0, -0.1)), k=1e5, c=1e3,
                  damping_onset=5e-4)
    assert out["normal_force"][0] == pytest.approx(25.0 + 0.5 * 100.0, rel=1e-6)


def test_friction_sticks_as_a_shear_spring_below_the_cap():
    # 2 mm penetration, F_n = 200 N, shear stiffness 0.5 k. A deflection of 0.5 mm along x
    # gives -k_t z = -25 N (< mu F_n = 100 N): sticking, z kept.
    geom = _pair_geometry((0.1, 0.1, 0.1), 2.0, mu=0.5)
    z = np.array([[5e-4, 0.0, 0.0]])
    out = _forces(geom, _state([0, 0, 0.098]), z=z, shear_ratio=0.5)
    np.testing.assert_allclose(out["force"][0], [-0.5 * 1e5 * 5e-4, 0.0, 200.0], rtol=1e-9)
    np.testing.assert_allclose(out["bristle"][0], z[0], rtol=1e-12)
    # The deflection advances by v_t dt and loses its normal component.
    out = _forces(geom, _state([0, 0, 0.098], v=(0.1, 0, 0)),
                  z=np.array([[0.0, 0.0, 1e-3]]), shear_ratio=0.5)
    np.testing.assert_allclose(out["bristle"][0], [1e-4, 0.0, 0.0], atol=1e-15)


def test_friction_slips_at_coulomb_and_shortens_the_deflection():
    geom = _pair_geometry((0.1, 0.1, 0.1), 2.0, mu=0.5)
    # 5 mm deflection: k_t z = 250 N > mu F_n = 100 N: the force is capped at 100 N along -z
    # and z is cut back to the slider's reach mu F_n / k_t = 2 mm.
    out = _forces(geom, _state([0, 0, 0.098]), z=np.array([[3e-3, 4e-3, 0.0]]),
                  shear_ratio=0.5)
    f_t = out["force"][0, :2]
    assert np.linalg.norm(f_t) == pytest.approx(100.0, rel=1e-9)
    np.testing.assert_allclose(f_t / 100.0, [-0.6, -0.8], rtol=1e-9)
    assert np.linalg.norm(out["bristle"][0]) == pytest.approx(2e-3, rel=1e-9)
    # Out of contact the deflection resets.
    out = _forces(geom, _state([0, 0, 0.101]), z=np.array([[1e-3, 0.0, 0.0]]))
    np.testing.assert_allclose(out["bristle"][0], 0.0)


def test_point_velocity_uses_rotation_about_root_com():
    # omega_x = 1 rad/s about the centre: the contact point 0.1 m below slips at
    # w x r = (1,0,0) x (0,0,-0.1) = (0, 0.1, 0); with damping only (z = 0 before the
    # step, k_t z + c_t v_t = 5 + 500 N > mu F_n) friction is -y at mu F_n.
    geom = _pair_geometry((0.1, 0.1, 0.1), 2.0, mu=1.0)
    out = _forces(geom, _state([0, 0, 0.098], omega=(1.0, 0, 0)), c=1e4, damping_onset=0.0)
    f = out["force"][0]
    assert f[1] == pytest.approx(-200.0, rel=1e-6)
    # z advanced by v_t dt = 1e-4 m, within the slider's reach mu F_n / k_t = 4 mm
    assert out["bristle"][0][1] == pytest.approx(1e-4, rel=1e-9)


def test_numpy_and_jax_paths_agree_and_xfrc_torque():
    rng = np.random.default_rng(3)
    geom = _seat_geometry((0.12, 0.17, 0.06), 4.0, (0.3, 0.25, 0.05), 6.0, (0.05, 0, -0.05),
                          _rot(1, -0.15))
    rot = _rot(0, 0.1) @ _rot(1, -0.2)
    state = _state([0.01, -0.02, 0.055], rot, omega=rng.normal(size=3), v=rng.normal(size=3))
    args = (np.array([0.0, 0.003, 0.0]), np.array([0.05, 0.0, 0.0]), np.array([9e4]),
            np.array([700.0]), np.array([[1e-4, -2e-4, 0.0]]))
    law = contact.ContactLaw()
    ref = contact.contact_forces(geom, *state, *args, law, 1e-3)
    got = contact.contact_forces(geom, *[jnp.asarray(s) for s in state],
                                 *[jnp.asarray(a) for a in args], law, 1e-3, xp=jnp)
    for key in ("force", "point", "penetration", "normal_force", "normal", "bristle"):
        np.testing.assert_allclose(np.asarray(got[key]), ref[key], rtol=1e-12, atol=1e-12)
    assert ref["normal_force"][0] > 0
    xipos = state[0]
    xfrc = contact.to_xfrc(geom, ref["force"], ref["point"], xipos)
    np.testing.assert_allclose(xfrc[1, :3], ref["force"][0])
    np.testing.assert_allclose(xfrc[1, 3:], np.cross(ref["point"][0] - xipos[1], ref["force"][0]))
    assert np.all(xfrc[0] == 0)


def test_scalar_form_equals_array_form():
    """The fused step calls `pair_contact` pair by pair with Python-float constants; it must
    give the array form's numbers."""
    rng = np.random.default_rng(5)
    geom = _seat_geometry((0.12, 0.17, 0.06), 4.0, (0.3, 0.25, 0.05), 6.0, (0.05, 0, -0.05),
                          _rot(1, -0.15))
    rot = _rot(0, 0.05) @ _rot(1, -0.25)
    centre, omega, v = np.array([0.01, -0.02, 0.056]), rng.normal(size=3), rng.normal(size=3)
    px, pv, z = np.array([0.0, 0.002, 0.0]), np.array([0.05, 0.0, 0.0]), np.array([1e-4, 0, 0])
    law = contact.ContactLaw()
    ref = contact.contact_forces(geom, *_state(centre, rot, omega, v), px, pv, np.array([9e4]),
                                 np.array([700.0]), z[None], law, 1e-3)
    t = lambda x: tuple(float(a) for a in x)                               # noqa: E731
    out = contact.pair_contact(geom.pair(0), t(centre), tuple(t(r) for r in rot), t(omega), t(v),
                               t(centre), t(px), t(pv), 9e4, 700.0, t(z), law, 1e-3)
    for key in ("force", "point", "normal", "bristle"):
        np.testing.assert_allclose(np.array(out[key], float), ref[key][0], rtol=1e-12,
                                   atol=1e-14)
    assert float(out["penetration"]) == pytest.approx(ref["penetration"][0], rel=1e-12)


def test_flat_face_point_moves_finitely_but_reaches_the_edge_side():
    # Degree 4: unsmoothed, the deepest point moves as tilt^(1/3) (infinite slope at 0).
    # Smoothed: finite slope at zero tilt, and beyond ~5e-3 rad the exact support point (2%).
    a = np.array([0.108, 0.172, 0.072])
    n = np.array(4.0)

    def p_y(t):
        d = np.array([0.0, np.sin(t), -np.cos(t)])
        return contact.superellipsoid_support(a, n, d, point_eps=contact.POINT_EPS)[0][1]

    slope0 = (p_y(1e-7) - p_y(-1e-7)) / 2e-7
    assert np.isfinite(slope0) and 0 < slope0 < 1e3       # m/rad, finite rocking lever
    q = 4.0 / 3.0
    for t in (5e-3, 1e-2, 0.1):
        u = a * np.array([0.0, np.sin(t), -np.cos(t)])
        h = np.sum(np.abs(u) ** q) ** (1 / q)
        exact = a[1] * np.abs(u[1]) ** (q - 1) / h ** (q - 1)
        assert p_y(t) == pytest.approx(exact, rel=2e-2)


# ---- against analytic cases ------------------------------------------------------------------

@pytest.mark.parametrize("offset", [(0.0, 0.0, 1.0), (0.3, -0.2, 0.9), (1.0, 0.5, 0.2)])
def test_sphere_on_sphere_penetration_and_normal_are_exact(offset):
    # Two spheres (degree 2, equal semi-axes): Madymo's minimum lambda is r1 + r2 - |d| along
    # the line of centres, whatever the direction the iteration starts from.
    r_body, r_seat = 0.07, 0.4
    d = np.asarray(offset, float) / np.linalg.norm(offset)
    centre = d * (r_body + r_seat - 0.003)
    geom = _seat_geometry((r_body,) * 3, 2.0, (r_seat,) * 3, 2.0, (0, 0, 0), face=(0, 0, 1))
    out = _forces(geom, _state(centre), iterations=8)
    assert out["penetration"][0] == pytest.approx(0.003, abs=_TOL)
    # the normal's error shrinks by r_body / |d| ~ 0.15 per fixed-point step
    np.testing.assert_allclose(out["normal"][0], d, atol=1e-5)
    np.testing.assert_allclose(out["point"][0], centre - r_body * d, atol=1e-6)


def test_sphere_on_sphere_with_the_default_iterations():
    # The default 3 fixed-point steps from a face normal 20 deg off: within 1e-6 m.
    r_body, r_seat = 0.07, 0.4
    d = np.array([np.sin(0.35), 0.0, np.cos(0.35)])
    geom = _seat_geometry((r_body,) * 3, 2.0, (r_seat,) * 3, 2.0, (0, 0, 0), face=(0, 0, 1))
    out = _forces(geom, _state(d * (r_body + r_seat - 0.002)))
    assert out["penetration"][0] == pytest.approx(0.002, abs=1e-6)


def test_flat_region_of_a_seat_superellipsoid_equals_a_plane():
    # A body on the flat top of a high-degree seat: the same depth, normal and force as on
    # the plane tangent to it (the surface drops by ~A_z (x/A_x)^N / N there).
    seat_axes, n_seat = (0.30, 0.25, 0.05), 6.0
    body = ((0.108, 0.17, 0.072), 4.0)
    rot = _rot(1, 0.02)
    centre = np.array([-0.05, 0.01, 0.05 + 0.072 - 0.004])
    seat = _seat_geometry(*body, seat_axes, n_seat, (0, 0, 0))
    plane = _pair_geometry(*body, normal=(0, 0, 1), point=(0, 0, 0.05))
    a = _forces(seat, _state(centre, rot), c=500.0)
    b = _forces(plane, _state(centre, rot), c=500.0)
    drop = 0.05 * (0.05 / 0.30) ** 6 / 6
    assert a["penetration"][0] == pytest.approx(b["penetration"][0] - drop, abs=1e-6)
    np.testing.assert_allclose(a["normal"][0], [0, 0, 1], atol=1e-4)


def _slide_on_incline(angle, mu, duration=2.0, dt=1e-3):
    """A box-like block (translation only) released on a plane inclined by `angle` about y.
    Returns (time, position along the slope) with semi-implicit Euler, as MuJoCo steps."""
    m, g = 10.0, 9.81
    normal = np.array([np.sin(angle), 0.0, np.cos(angle)])
    down = np.array([np.cos(angle), 0.0, -np.sin(angle)])    # down the slope (x-ward)
    geom = _pair_geometry((0.1, 0.1, 0.05), 8.0, normal=tuple(normal), mu=mu)
    k, c = 1e5, 2.0 * np.sqrt(1e5 * m)
    # start resting on the plane at its static penetration
    centre = normal * (0.05 - m * g * np.cos(angle) / k)
    rot = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0],
                    [-np.sin(angle), 0, np.cos(angle)]])       # the block's faces on the plane
    v, z = np.zeros(3), np.zeros((1, 3))
    path = []
    for _ in range(int(duration / dt)):
        out = _forces(geom, _state(centre, rot, v=v), k=k, c=c, z=z, damping_onset=0.0)
        z = out["bristle"]
        v = v + dt * (np.array([0.0, 0.0, -g]) + out["force"][0] / m)
        centre = centre + dt * v
        path.append(centre @ down)
    return np.arange(1, len(path) + 1) * dt, np.array(path)


@pytest.mark.parametrize("angle", [0.2, 0.5])          # tan: 0.20, 0.55 < mu = 0.6
def test_block_on_incline_sticks_below_the_static_limit(angle):
    t, s = _slide_on_incline(angle, mu=0.6)
    # It settles on its shear spring (static deflection m g sin / k_t) and then does not creep.
    creep = abs(s[-1] - s[len(s) // 2])
    assert creep < 1e-7
    # Released with an unloaded shear spring it overshoots (near the limit it may slip once
    # during that transient), so the rest position is at least the static deflection.
    static = 10.0 * 9.81 * np.sin(angle) / (0.5 * 1e5)
    assert static * 0.99 < abs(s[-1] - s[0]) < 3 * static


@pytest.mark.parametrize("angle", [0.6, 0.8])          # tan: 0.68, 1.03 > mu = 0.6
def test_block_on_incline_slips_with_coulomb_acceleration(angle):
    t, s = _slide_on_incline(angle, mu=0.6)
    g = 9.81
    expected = g * (np.sin(angle) - 0.6 * np.cos(angle))
    late = t > 1.0
    acc = np.polyfit(t[late], s[late], 2)[0] * 2.0
    assert acc == pytest.approx(expected, rel=1e-2)
