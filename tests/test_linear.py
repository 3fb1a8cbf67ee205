"""The linearised model (response/dual.py, response/linear.py) against independent references.

References: `jax.jacfwd` (JAX's own forward-mode rules) for the dual numbers on the contact
law; central differences of the generated C step (`native.step_source`, called through
ctypes) for the whole step's Jacobian; `scipy.signal.dlsim` (a direct time-domain simulation
of the state-space model) for the frequency response; the nonlinear native simulation at
small amplitude for the model itself, in the time domain and as Welch gains.
"""

from __future__ import annotations

import ctypes

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from mjx_shm.model import names, params
from mjx_shm.response import dual, linear, spectra
from mjx_shm.simulate.engines import native
from mjx_shm.simulate.physics import contact, signal, tree

# Dual numbers against jax.jacfwd on the same float64 program (absolute, derivatives of O(1e4)).
JACFWD_ATOL = 1e-9
# Dual Jacobian against central differences of the C step with h = 1e-7 (truncation ~h^2 and
# round-off ~eps/h), relative to each column's largest entry (measured 8e-8).
CENTRAL_RTOL = 1e-6
# The dlsim response to a sine from its steady state against Re(H e^{iwt}), relative to the
# largest output.
DLSIM_RTOL = 1e-8
# Nonlinear against linear time-domain responses at 0.01 m/s^2 rms (2 s), relative to the
# largest required response of the motion (measured 3e-4 - 1e-3).
SMALL_AMPLITUDE_RTOL = 3e-3
# Nonlinear Welch gains at 0.03 m/s^2 rms (40 s) against the linear gains: median relative
# difference over the criterion band, per required channel (the 1 %).
GAINS_MEDIAN_RTOL = 0.01

pytestmark = pytest.mark.skipif(native.compiler() is None, reason="no C compiler")


@pytest.fixture(scope="module")
def lin():
    out = linear.Linearizer(threads=2)
    yield out
    out.close()


@pytest.fixture(scope="module")
def theta():
    return params.get_set("thesis_grid").to_array()


@pytest.fixture(scope="module")
def ss(lin, theta):
    return lin.state_space(theta[None])


def _pair_inputs(lin, ss, p):
    """Pair p's kinematic inputs at the settled state (as `contact.contact_wrenches` forms them)."""
    tm, geom = lin.tree, lin.geom
    q = tuple(float(x) for x in ss.settled[0, :tm.nq])
    kin = tree.kinematics(tm, q)
    vel, _ = tree.velocities(tm, kin, (0.0,) * tm.nv)
    b = int(geom.body_id[p])
    rot = tree.matmul(kin.xmat[b], tree.const(geom.geom_mat[p]))
    centre = tree.vadd(kin.xpos[b], tree.matvec(kin.xmat[b], tree.const(geom.geom_pos[p])))
    z = tuple(ss.settled[0, tm.nq + tm.nv + 3 * p + i] for i in range(3))
    return np.array(centre + sum(rot, ()) + vel[b][0] + vel[b][1] + z)


@pytest.mark.parametrize("pair,slip", [("C1", False), ("C1", True), ("C5_r", False),
                                       ("C2_upper", True)])
def test_dual_numbers_equal_jax_jacfwd_on_the_contact_law(lin, ss, theta, pair, slip):
    """Force and next deflection of one contact pair, differentiated in its 21 kinematic
    inputs plus platform position and velocity: the dual numbers equal `jax.jacfwd` of the
    same program. At the settled state (sticking) and with a large tangential deflection and
    a sideways slip velocity (slipping at the Coulomb cap)."""
    p = lin.geom.names.index(pair)
    consts = lin.geom.pair(p)
    k, c = (float(a[0, p]) for a in lin.native.coefficients(theta[None]))
    x = _pair_inputs(lin, ss, p)
    x = np.concatenate([x, [1e-3, -2e-3, 5e-4, 0.02, 0.01, -0.03]])     # platform d, v
    if slip:
        x[18:21] += np.array([0.0, 0.02, 0.0])       # lateral: tangential to every surface
        x[15:18] += np.array([0.0, -0.2, 0.0])
    law, dt = lin.config.contact_law, lin.config.timestep

    def f(x):
        vec = lambda i: tuple(x[i + j] for j in range(3))                 # noqa: E731
        rot = tuple(vec(3 + 3 * r) for r in range(3))
        out = contact.pair_contact(consts, vec(0), rot, vec(12), vec(15), (0.0, 0.0, 0.0),
                                   vec(21), vec(24), k, c, vec(18), law, dt)
        return (list(out["force"]) + list(out["bristle"]) + list(out["normal"])
                + [out["normal_force"]])

    want = np.asarray(jax.jacfwd(lambda x: jnp.stack(f(x)))(jnp.asarray(x)))
    xs = dual.seeds(x[None], len(x))
    vals, got = dual.values_and_jacobian(f(xs), len(x), 1)
    force, normal, f_n = vals[0, :3], vals[0, 6:9], vals[0, -1]
    tangential = np.linalg.norm(force - force.dot(normal) * normal)
    assert f_n > 0                                         # the pair is in contact
    if slip:
        np.testing.assert_allclose(tangential, consts["friction"] * f_n, rtol=1e-9)
    else:
        assert tangential < consts["friction"] * f_n
    assert np.abs(want).max() > 1.0
    np.testing.assert_allclose(got[0], want, rtol=0, atol=JACFWD_ATOL)


def _c_step(lin, theta):
    """The generated C step (`shm_step` of the native library) as x, u -> next x."""
    tm, n_pairs = lin.tree, lin.geom.n_pairs
    fn = lin.native._lib.shm_step
    fn.restype = None
    stiff, damp = lin.native.joint_arrays(theta)
    k, c = (np.ascontiguousarray(a[0]) for a in lin.native.coefficients(theta[None]))
    ptr = ctypes.POINTER(ctypes.c_double)

    def step(x, u):
        ins = [np.ascontiguousarray(a) for a in (x[:tm.nq], x[tm.nq:tm.nq + tm.nv],
                                                 x[tm.nq + tm.nv:], stiff, damp, k, c, u[:3],
                                                 u[3:])]
        outs = [np.zeros(tm.nq), np.zeros(tm.nv), np.zeros(3 * n_pairs),
                np.zeros(12 * len(lin.native.response_bodies)), np.zeros(3)]
        fn(*[a.ctypes.data_as(ptr) for a in ins + outs])
        return np.concatenate(outs[:3])
    return step


def test_jacobian_equals_central_differences_of_the_c_step(lin, theta, ss):
    """A, B_d, B_v at the settled thesis_grid state equal central differences (h = 1e-7) of
    the generated C step, column by column; the C step's value at the settled state is the
    linearisation's (residual)."""
    step, n = _c_step(lin, theta), lin.n_state
    x0, u0 = ss.settled[0], np.zeros(6)
    np.testing.assert_allclose(step(x0, u0) - x0, ss.residual[0], rtol=0, atol=1e-15)
    h = 1e-7
    fd = np.zeros((n, n + 6))
    for j in range(n + 6):
        e = np.zeros(n + 6)
        e[j] = h
        fd[:, j] = (step(x0 + e[:n], u0 + e[n:]) - step(x0 - e[:n], u0 - e[n:])) / (2 * h)
    exact = np.concatenate([ss.a[0], ss.b_disp[0], ss.b_vel[0]], axis=1)
    scale = np.abs(exact).max(axis=0) + 1e-300
    assert np.abs(exact).max() > 100.0
    assert (np.abs(fd - exact).max(axis=0) / scale).max() < CENTRAL_RTOL


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_gains_equal_dlsim_of_the_state_space_model_driven_by_a_sine(ss, axis):
    """The state-space model driven by a platform sine (displacement cos, velocity its exact
    derivative) from its steady state, simulated by `scipy.signal.dlsim`, outputs
    Re(H e^{i w t}) at every step for all 18 outputs: H of `linear.frequency_response` is the
    model's steady-state response, time alignment included."""
    freqs = np.array([0.3, 2.0, 5.5])
    h = linear.frequency_response(ss, freqs, (axis,))[0, 0]               # (18, F)
    n, dt = ss.a.shape[1], ss.dt
    steps = np.arange(1500)
    for j, f in enumerate(freqs):
        w = 2 * np.pi * f
        b = ss.b_disp[0][:, axis] + 1j * w * ss.b_vel[0][:, axis]
        x0 = np.linalg.solve(np.exp(1j * w * dt) * np.eye(n) - ss.a[0], b)
        u = np.stack([np.cos(w * steps * dt), -w * np.sin(w * steps * dt)], axis=1)
        bu = np.stack([ss.b_disp[0][:, axis], ss.b_vel[0][:, axis]], axis=1)
        _, y, _ = scipy.signal.dlsim((ss.a[0], bu, ss.c[0], np.zeros((18, 2)), dt), u,
                                     x0=x0.real)
        want = np.real(h[:, j][None] * np.exp(1j * w * steps * dt)[:, None])
        assert np.abs(want).max() > 1e-3
        np.testing.assert_allclose(y, want, rtol=0, atol=DLSIM_RTOL * np.abs(want).max())


@pytest.mark.parametrize("motion", names.MOTIONS)
def test_small_amplitude_responses_equal_the_linear_model(lin, ss, theta, motion):
    """2 s of 0.01 m/s^2 rms vibration: the nonlinear native run's recorded responses equal
    the state-space model's (dlsim, the settling residual as a constant input), required
    dofs of every segment."""
    sig = signal.random_vibration(duration=2.0, rms=0.01, seed=3, fade_in=0.5,
                                  axis=names.motion_axis_letter(motion))
    resp = lin.native.simulate(theta, sig)
    disp, vel = signal.translation(sig)
    bu = np.concatenate([ss.b_disp[0], ss.b_vel[0], ss.residual[0][:, None]], axis=1)
    u = np.concatenate([disp, vel, np.ones((len(disp), 1))], axis=1)
    _, y, _ = scipy.signal.dlsim((ss.a[0], bu, ss.c[0], np.zeros((18, 7)), ss.dt), u)
    sub = lin.config.substeps
    y = y[sub - 1::sub].reshape(-1, 3, 6)
    dofs = [names.DOFS.index(d) for d in names.REQUIRED_DOFS[motion]]
    got, want = resp.segments[0][..., dofs], y[..., dofs]
    assert np.abs(want).max() > 1e-4
    assert np.abs(got - want).max() < SMALL_AMPLITUDE_RTOL * np.abs(want).max()


def test_nonlinear_gains_at_003_rms_equal_the_linear_gains(lin, ss, theta):
    """The issue's check: 40 s of each motion at 0.03 m/s^2 rms, Welch gains of the nonlinear
    run; every required channel's median relative difference to the linear gains over the
    criterion band is below 1 %."""
    welch = spectra.WelchConfig.default(100.0)
    freqs = welch.freqs()
    band = np.asarray(spectra.band_mask(freqs, 0.25, 8.0))
    lin_gains = linear.gains(ss, freqs)
    worst = 0.0
    for motion in names.MOTIONS:
        sig = signal.random_vibration(duration=40.0, rms=0.03, seed=names.MOTION_AXIS[motion],
                                      axis=names.motion_axis_letter(motion))
        resp = lin.native.simulate(theta, sig)
        g = np.asarray(spectra.gains_for_responses(resp.platform, resp.segments, welch).gain)
        for s in range(len(names.RESPONSE_SEGMENTS)):
            for d in (names.DOFS.index(x) for x in names.REQUIRED_DOFS[motion]):
                rel = g[0, s, d, band] / lin_gains[motion].gain[0, s, d, band] - 1.0
                worst = max(worst, float(np.median(np.abs(rel))))
    assert 0 < worst < GAINS_MEDIAN_RTOL


def test_gains_layout_and_band_mask(ss):
    """Gains arrays in the DESIGN.md layout, coherence 1, nan outside the mask; the modal
    evaluation equals a direct solve per bin."""
    freqs = spectra.WelchConfig.default(100.0).freqs()
    mask = np.asarray(spectra.band_mask(freqs, 0.25, 8.0))
    g = linear.gains(ss, freqs, ("vertical",), mask=mask)["vertical"]
    assert g.gain.shape == (1, 3, 6, len(freqs))
    assert np.all(np.isnan(g.gain[..., ~mask])) and np.all(np.isfinite(g.gain[..., mask]))
    assert np.all(g.coherence[..., mask] == 1.0)
    z = g.gain[0, :, names.DOFS.index("z"), mask]
    assert np.all(np.abs(z[freqs[mask] < 1.0] - 1.0) < 0.05)     # the body follows the seat
    direct = linear._direct(ss.a, ss.c, np.concatenate([ss.b_disp, ss.b_vel], axis=2),
                            np.exp(2j * np.pi * freqs[mask] * ss.dt), 2 * np.pi * freqs[mask],
                            3)
    h = linear.frequency_response(ss, freqs[mask])
    np.testing.assert_allclose(h, direct, rtol=1e-8, atol=1e-10 * np.abs(direct).max())


def test_a_backrest_settled_at_its_coulomb_limit_is_linearised_sticking(lin):
    """thesis_grid with Sto = Swt = 20000 settles with both backrest contacts exactly at
    their Coulomb limit, where the step is not differentiable. Linearised sticking (elastic
    shakedown), the linear gains equal the nonlinear run's at 0.03 m/s^2 rms (40 s) within
    1 % median in vertical and fore-aft motion; the slipping branch missed by up to 55 % on
    such sets (docs/linear.md)."""
    theta = params.get_set("thesis_grid").to_array()
    theta[names.PARAM_INDEX["Sto"]] = theta[names.PARAM_INDEX["Swt"]] = 20000.0
    ss = lin.state_space(theta[None])
    geom = lin.geom
    k, c = lin.native.coefficients(theta[None])
    for pair in ("C2_lower", "C2_upper"):                 # at the cap: |F_t| = mu F_n
        p = geom.names.index(pair)
        x = _pair_inputs(lin, ss, p)
        out = contact.pair_contact(geom.pair(p), tuple(x[:3]), tuple(
            tuple(x[3 + 3 * r:6 + 3 * r]) for r in range(3)), (0.0,) * 3, (0.0,) * 3,
            (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, float(k[0, p]), float(c[0, p]), tuple(x[18:21]),
            lin.config.contact_law, lin.config.timestep)
        force, normal = np.array(out["force"]), np.array(out["normal"])
        tangential = np.linalg.norm(force - force.dot(normal) * normal)
        np.testing.assert_allclose(tangential, geom.friction[p] * out["normal_force"],
                                   rtol=1e-6)
    welch = spectra.WelchConfig.default(100.0)
    freqs = welch.freqs()
    band = np.asarray(spectra.band_mask(freqs, 0.25, 8.0))
    lin_gains = linear.gains(ss, freqs, ("fore_aft", "vertical"))
    for motion in ("fore_aft", "vertical"):
        sig = signal.random_vibration(duration=40.0, rms=0.03, seed=names.MOTION_AXIS[motion],
                                      axis=names.motion_axis_letter(motion))
        resp = lin.native.simulate(theta, sig)
        g = np.asarray(spectra.gains_for_responses(resp.platform, resp.segments, welch).gain)
        d = names.DOFS.index(names.REQUIRED_DOFS[motion][0])
        for s in range(3):
            rel = g[0, s, d, band] / lin_gains[motion].gain[0, s, d, band] - 1.0
            assert np.median(np.abs(rel)) < GAINS_MEDIAN_RTOL, (motion, s)
