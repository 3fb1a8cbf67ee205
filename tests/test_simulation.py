"""Seat-vibration simulation on the MuJoCo C backend: equilibrium, one-axis and combined
signals, physics sanity (same model, parameters, contact function and signal as MJX, fast on
CPU). tests/test_sharding.py ties the MJX rollout to it, row by row, with the batch sharded.
"""

import dataclasses

import mujoco
import numpy as np
import pytest

from mjx_shm.model import builder, names, params
from mjx_shm.response import spectra
from mjx_shm.simulate.engines import mujoco_c, rollout
from mjx_shm.simulate.physics import signal

GRID = params.get_set("thesis_grid").to_array()


def _welch(fs, seconds=10.0):
    return spectra.WelchConfig.default(fs=fs, segment_s=seconds)


@pytest.fixture(scope="module")
def csim():
    return mujoco_c.CSimulator(rollout.SimConfig(settle_time=3.0))


def test_settled_state_carries_body_weight_and_is_at_rest(csim):
    m, d, z, t = csim.settle(GRID)
    assert t < csim.config.settle_time              # came to rest before the cap
    mujoco.mj_forward(m, d)
    k, c = (np.asarray(x) for x in params.contact_coefficients(GRID))
    out = csim.contact_state(m, d, z, k, c)
    weight = mujoco.mj_getTotalmass(m) * -m.opt.gravity[2]
    assert out["force"][:, 2].sum() == pytest.approx(weight, rel=0.01)
    # Pelvis, both thighs, both feet and both torso segments (leaning on the backrest)
    # carry load; nothing pulls.
    fn = dict(zip(csim.geom.names, out["normal_force"]))
    for pair in ("C1", "C2_lower", "C2_upper", "C3", "C4", "C5_r", "C5_l"):
        assert fn[pair] > 1.0
    assert np.all(out["normal_force"] >= 0)
    # Left/right symmetric.
    assert fn["C3"] == pytest.approx(fn["C4"], rel=1e-6)


def _as_three_columns(sig):
    """A one-axis signal as a combined (T, 3) one: its axis's column, two zero columns."""
    j = "xyz".index(sig.axis)
    cols = [np.zeros((sig.n_samples, 3)) for _ in range(3)]
    for arr, x in zip(cols, (sig.acceleration, sig.velocity, sig.displacement)):
        arr[:, j] = x
    return signal.PlatformSignal(time=sig.time, acceleration=cols[0], velocity=cols[1],
                                 displacement=cols[2], dt=sig.dt)


def test_mujoco_c_combined_signal_with_one_axis_is_the_one_axis_run(csim):
    """MuJoCo C: a one-axis signal, the same as a (T, 3) signal with two zero columns, and a
    hand-written loop that feeds the contact x(t) times the axis's unit vector per step (the
    single-axis path as it was) give identical responses, bit for bit."""
    sig = signal.random_vibration(duration=0.3, seed=8, axis="x", fade_in=0.1)
    one = csim.simulate(GRID, sig)
    three = csim.simulate(GRID, _as_three_columns(sig))
    np.testing.assert_array_equal(three.segments, one.segments)
    np.testing.assert_array_equal(three.platform[:, 0], one.platform)
    m, d, z, _ = csim.settle(GRID)
    k, c = (np.asarray(x, dtype=float) for x in params.contact_coefficients(GRID, csim.fixed))
    unit, sub = np.array([1.0, 0.0, 0.0]), csim.config.substeps
    bodies = csim.response_bodies
    pos0 = d.xpos[bodies].copy()
    for s in range(sig.n_samples):
        z = csim.step(m, d, z, k, c, sig.displacement[s] * unit, sig.velocity[s] * unit)
        if s % sub == sub - 1:
            np.testing.assert_array_equal(d.xpos[bodies] - pos0, one.segments[0, s // sub, :, :3])
    assert np.abs(one.segments).max() > 1e-5


def _stiffened(theta, factor):
    out = theta.copy()
    for i, n in enumerate(names.PARAM_NAMES):
        if n.startswith("S"):
            out[i] *= factor
    return out


def test_hundredfold_stiffness_moves_body_almost_rigidly():
    # 100x stiffer joints and contacts need a shorter step (explicit springs; the waist pitch
    # mode reaches ~9000 rad/s): 0.1 ms.
    cfg = rollout.SimConfig(timestep=1e-4, settle_time=1.0)
    base = params.FixedParams()
    fixed = dataclasses.replace(base, **{
        f.name: getattr(base, f.name) * 100
        for f in dataclasses.fields(base) if f.name.endswith("_stiffness")})
    # Knee and ankle stiffness live in the MJCF: rebuild the model with them.
    sim = mujoco_c.CSimulator(cfg, model=builder.load_model(fixed=fixed), fixed=fixed)
    sig = signal.random_vibration(duration=4.0, dt=1e-4, seed=1, axis="z", f_lo=0.5)
    soft = mujoco_c.CSimulator(cfg).simulate(GRID, sig)
    stiff = sim.simulate(_stiffened(GRID, 100.0), sig)
    w = _welch(cfg.sample_rate, 2.0)
    f = np.asarray(spectra.gains_for_responses(stiff.platform, stiff.segments, w).freqs)
    band = (f >= 1.0) & (f <= 8.0)
    g_stiff = np.asarray(spectra.gains_for_responses(stiff.platform, stiff.segments, w).gain)
    g_soft = np.asarray(spectra.gains_for_responses(soft.platform, soft.segments, w).gain)
    z = names.DOFS.index("z")
    # Every segment's vertical gain is ~1 up to 8 Hz when stiff; the soft model resonates.
    # Measured over 4 s (2 s segments): stiff within 0.014 of 1, soft 0.48 off (over 6 s with
    # 3 s segments: 0.014 and 0.43).
    np.testing.assert_allclose(g_stiff[0, :, z, band], 1.0, atol=0.05)
    assert np.max(np.abs(g_soft[0, :, z, band] - 1.0)) > 0.3
