"""Penalty contact: superellipsoid support geometry, force law, friction (numpy and JAX paths)."""

import types

import jax.numpy as jnp
import numpy as np
import pytest

from mjx_shm.simulate import contact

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
    return contact.ContactGeometry(
        names=("p",), body_id=np.array([1]), semi_axes=np.array([semi_axes], float),
        degree=np.array([degree], float), geom_pos=np.zeros((1, 3)), geom_mat=np.eye(3)[None],
        plane_point=np.array([point], float), plane_normal=np.array([normal], float),
        friction=np.array([mu]), nbody=2)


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
    out = contact.contact_forces(geom, *_state(centre, _rot(1, t)), np.zeros(3), np.zeros(3),
                                 np.array([1e5]), np.array([0.0]))
    assert out["penetration"][0] == pytest.approx(0.004, abs=1e-7)
    assert out["normal_force"][0] == pytest.approx(400.0, rel=1e-4)
    # The point's location is smoothed by POINT_EPS near flat faces (depth is exact): 1e-6 m.
    assert out["point"][0, 2] == pytest.approx(-0.004, abs=1e-6)


def test_force_law_damping_no_pull_and_platform_motion():
    geom = _pair_geometry((0.1, 0.1, 0.1), 2.0, mu=0.0)
    k, c = np.array([1e5]), np.array([1e3])
    # Penetrating 2 mm and approaching at 0.1 m/s: F = k*d + c*v.
    out = contact.contact_forces(geom, *_state([0, 0, 0.098], v=(0, 0, -0.1)),
                                 np.zeros(3), np.zeros(3), k, c)
    assert out["normal_force"][0] == pytest.approx(200.0 + 100.0, rel=1e-6)
    # Leaving fast: k*d - c*v < 0 -> zero, never pulling.
    out = contact.contact_forces(geom, *_state([0, 0, 0.098], v=(0, 0, 0.5)),
                                 np.zeros(3), np.zeros(3), k, c)
    assert out["normal_force"][0] == 0.0
    # Separated: zero even when approaching.
    out = contact.contact_forces(geom, *_state([0, 0, 0.101], v=(0, 0, -0.5)),
                                 np.zeros(3), np.zeros(3), k, c)
    assert out["normal_force"][0] == 0.0
    # A platform raised by 1 mm and moving up at 0.1 m/s: the same as the body moving down.
    out = contact.contact_forces(geom, *_state([0, 0, 0.099]), np.array([0, 0, 0.001]),
                                 np.array([0, 0, 0.1]), k, c)
    assert out["normal_force"][0] == pytest.approx(200.0 + 100.0, rel=1e-6)


def test_friction_opposes_slip_and_saturates_at_coulomb():
    geom = _pair_geometry((0.1, 0.1, 0.1), 2.0, mu=0.5)
    k, c = np.array([1e5]), np.array([0.0])
    for v_eps in (0.01, 0.02):
        out = contact.contact_forces(geom, *_state([0, 0, 0.098], v=(1.0, 0.5, 0)),
                                     np.zeros(3), np.array([0.0, 0.5, 0.0]), k, c,
                                     friction_velocity=v_eps)
        f = out["force"][0]
        assert f[0] < 0 and abs(f[1]) < 1e-9                 # slip is +x only (platform moves in y)
        expected = 0.5 * 200.0 / np.sqrt(1 + v_eps**2)        # mu F_n |v|/sqrt(v^2+eps^2)
        assert -f[0] == pytest.approx(expected, rel=1e-9)
    # Small slip: viscous regime, force ~ mu F_n v / v_eps.
    out = contact.contact_forces(geom, *_state([0, 0, 0.098], v=(1e-4, 0, 0)),
                                 np.zeros(3), np.zeros(3), k, c, friction_velocity=0.02)
    assert -out["force"][0, 0] == pytest.approx(0.5 * 200 * 1e-4 / 0.02, rel=1e-4)


def test_point_velocity_uses_rotation_about_root_com():
    # Spinning about z at the root com: contact point 0.1 m below the centre does not slip
    # from omega_z, but omega_x = 1 rad/s gives slip -(w x r) = ... y velocity of +0.1 m/s.
    geom = _pair_geometry((0.1, 0.1, 0.1), 2.0, mu=1.0)
    out = contact.contact_forces(geom, *_state([0, 0, 0.098], omega=(1.0, 0, 0)),
                                 np.zeros(3), np.zeros(3), np.array([1e5]), np.array([0.0]),
                                 friction_velocity=1e-6)
    f = out["force"][0]
    # v = w x r = (1,0,0) x (0,0,-0.1) = (0, 0.1, 0): friction -y, magnitude mu F_n.
    assert f[1] == pytest.approx(-200.0, rel=1e-6)


def test_numpy_and_jax_paths_agree_and_xfrc_torque():
    rng = np.random.default_rng(3)
    geom = _pair_geometry((0.12, 0.17, 0.06), 4.0, mu=0.8)
    rot = _rot(0, 0.1) @ _rot(1, -0.2)
    state = _state([0.01, -0.02, 0.055], rot, omega=rng.normal(size=3), v=rng.normal(size=3))
    args = (np.array([0.0, 0.003, 0.0]), np.array([0.05, 0.0, 0.0]), np.array([9e4]),
            np.array([700.0]))
    ref = contact.contact_forces(geom, *state, *args)
    got = contact.contact_forces(geom, *[jnp.asarray(s) for s in state],
                                 *[jnp.asarray(a) for a in args], xp=jnp)
    for key in ("force", "point", "penetration", "normal_force"):
        np.testing.assert_allclose(np.asarray(got[key]), ref[key], rtol=1e-12, atol=1e-12)
    assert ref["normal_force"][0] > 0
    xipos = state[0]
    xfrc = contact.to_xfrc(geom, ref["force"], ref["point"], xipos)
    np.testing.assert_allclose(xfrc[1, :3], ref["force"][0])
    np.testing.assert_allclose(xfrc[1, 3:], np.cross(ref["point"][0] - xipos[1], ref["force"][0]))
    assert np.all(xfrc[0] == 0)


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
