"""The seated body against the world: how the seat carries it, friction at rest, and
transmissibility at the thesis's own parameter values (Wu 2022, Table 4-1 outcome).

References (docs/model.md, "Checks against seated-human data"): seat-to-head vertical
transmissibility of seated people with a backrest peaks at ~1.2-2 between ~4 and 6 Hz
(Paddan & Griffin 1998, J Sound Vib 215; Mirakhorlo et al. 2022, Int J Ind Ergon 91); every
gain tends to 1 at low frequency (the body follows the seat).
"""

import mujoco
import numpy as np
import pytest

from mjx_shm.model import builder, names, params
from mjx_shm.response import spectra
from mjx_shm.simulate.engines import mujoco_c, rollout
from mjx_shm.simulate.physics import signal

_WEIGHT_RTOL = 0.01      # contacts carry the weight at rest
_CREEP_M = 5e-4          # pelvis drift at rest over 40 s (issue 19)
_PEAK_MAX = 3.0          # every excited-axis gain at the thesis's values
_VERTICAL_PEAK_HZ = (3.5, 6.5)
_LOW_FREQ_TOL = 0.05     # |gain - 1| at 0.5 Hz
_IN_CONTACT = 0.95       # fraction of the fore-aft run both torso segments touch the backrest

GRID = params.get_set("thesis_grid").to_array()
INITIAL = params.get_set("thesis_initial").to_array()
BACK = [names.CONTACT_PAIRS.index(p) for p in names.CONTACT_PAIRS if p[2].startswith("backrest")]


@pytest.fixture(scope="module")
def csim():
    return mujoco_c.CSimulator(rollout.SimConfig(settle_time=3.0))


def _coefficients(theta):
    return (np.asarray(x) for x in params.contact_coefficients(theta))


@pytest.mark.parametrize("theta", [GRID, INITIAL], ids=["thesis_grid", "thesis_initial"])
def test_backrest_is_loaded_after_settling(csim, theta):
    m, d, z, t = csim.settle(theta)
    k, c = _coefficients(theta)
    mujoco.mj_forward(m, d)
    out = csim.contact_state(m, d, z, k, c)
    weight = mujoco.mj_getTotalmass(m) * -m.opt.gravity[2]
    assert out["force"][:, 2].sum() == pytest.approx(weight, rel=_WEIGHT_RTOL)
    back = out["normal_force"][BACK]
    # Both torso segments lean on it with tens of newtons (the upper body's weight moment);
    # the seat pan still carries most of the weight.
    assert np.all(back > 20.0), back
    assert back.sum() < 0.5 * weight
    # Friction never exceeds Coulomb's mu F_n (at thesis_initial the torso slid down the
    # backrest while the pelvis sank into the seat, and rests with the backrest's friction at
    # its limit: an equilibrium, which the creep test below checks).
    mu_fn = csim.geom.friction * out["normal_force"]
    shear = np.linalg.norm(out["force"] - out["normal_force"][:, None] * out["normal"], axis=1)
    assert np.all(shear <= mu_fn * (1 + 1e-9) + 1e-12)


def _zero_signal(duration, dt):
    n = int(round(duration / dt))
    zero = np.zeros(n)
    return signal.PlatformSignal(time=np.arange(n) * dt, acceleration=zero, velocity=zero,
                                 displacement=zero, dt=dt, axis="x")


@pytest.mark.parametrize("theta, duration", [(GRID, 40.0), (INITIAL, 20.0)],
                         ids=["thesis_grid", "thesis_initial"])
def test_no_creep_at_rest(csim, theta, duration):
    # Settled, then a still seat: friction holds the body where it settled (at
    # thesis_initial the backrest's friction rests at its limit: the harder case).
    r = csim.simulate(theta, _zero_signal(duration, csim.config.timestep))
    pelvis = names.RESPONSE_SEGMENTS.index("pelvis")
    drift = np.linalg.norm(r.segments[0, :, pelvis, :3], axis=-1)
    assert drift.max() < _CREEP_M
    assert not r.diverged[0]


@pytest.fixture(scope="module")
def thesis_grid_runs(csim):
    """40 s of each seat motion at thesis_grid (C backend), with the contact forces of the
    fore-aft run."""
    runs, log = {}, []
    for motion in names.MOTIONS:
        sig = signal.random_vibration(duration=40.0, seed=0,
                                      axis=names.motion_axis_letter(motion))
        runs[motion] = csim.simulate(GRID, sig, contact_log=log if motion == "fore_aft" else None)
    return runs, np.array(log)


def _gains(r, fs):
    g = spectra.gains_for_responses(r.platform, r.segments,
                                    spectra.WelchConfig.default(fs=fs, segment_s=10.0))
    return np.asarray(g.freqs), np.asarray(g.gain)[0]


@pytest.mark.slow
def test_transmissibility_is_plausible_at_the_thesis_values(csim, thesis_grid_runs):
    runs, _ = thesis_grid_runs
    for motion, r in runs.items():
        assert not r.diverged[0], motion
        f, g = _gains(r, csim.config.sample_rate)
        axis = names.MOTION_AXIS[motion]
        band = (f >= 0.5) & (f <= 8.0)
        low = np.argmin(np.abs(f - 0.5))
        for s, seg in enumerate(names.RESPONSE_SEGMENTS):
            gain = g[s, axis]
            assert abs(gain[low] - 1.0) < _LOW_FREQ_TOL, (motion, seg, gain[low])
            assert gain[band].max() <= _PEAK_MAX, (motion, seg, gain[band].max())
            if motion == "vertical" and seg in ("head", "trunk"):
                f_peak = f[band][np.argmax(gain[band])]
                assert _VERTICAL_PEAK_HZ[0] <= f_peak <= _VERTICAL_PEAK_HZ[1], (seg, f_peak)
                assert gain[band].max() > 1.1          # a resonance, not a rigid body


@pytest.mark.slow
def test_pelvis_follows_the_seat_at_low_frequency(csim, thesis_grid_runs):
    # the 0.2 and 0.3 Hz bins: gain 1 and coherence > 0.95 in the excited axis
    runs, _ = thesis_grid_runs
    pelvis = names.RESPONSE_SEGMENTS.index("pelvis")
    for motion, r in runs.items():
        g = spectra.gains_for_responses(r.platform, r.segments, spectra.WelchConfig.default(
            fs=csim.config.sample_rate, segment_s=10.0))
        freqs = np.asarray(g.freqs)
        low = (freqs > 0.15) & (freqs < 0.35)
        axis = names.MOTION_AXIS[motion]
        np.testing.assert_allclose(np.asarray(g.gain)[0, pelvis, axis, low], 1.0, atol=0.05)
        assert np.all(np.asarray(g.coherence)[0, pelvis, axis, low] > 0.95), motion


@pytest.mark.slow
def test_torso_stays_on_the_backrest_in_fore_aft_motion(thesis_grid_runs):
    _, log = thesis_grid_runs
    back = log[:, BACK]
    assert np.all(back[0] > 0)                                   # settled: leaning
    touching = (back > 0).mean(axis=0)
    assert np.all(touching >= _IN_CONTACT), touching
    assert np.all(back.mean(axis=0) > 20.0)


@pytest.mark.slow
def test_single_and_two_block_backrests_respond_differently():
    cfg = rollout.SimConfig(settle_time=2.0)
    sig = signal.random_vibration(duration=20.0, seed=0, axis="x")
    gains = {}
    for backrest in builder.BACKRESTS:
        sim = mujoco_c.CSimulator(cfg, model=builder.load_model(backrest=backrest))
        f, gains[backrest] = _gains(sim.simulate(GRID, sig), cfg.sample_rate)
    band = (f >= 0.5) & (f <= 8.0)
    a, b = gains["two_blocks"][..., band], gains["single"][..., band]
    x, pitch = names.DOFS.index("x"), names.DOFS.index("pitch")
    # the fore-aft gains the criterion uses differ by more than the estimation noise
    rel = np.abs(a[:, [x, pitch]] - b[:, [x, pitch]]) / np.maximum(b[:, [x, pitch]], 1e-6)
    assert rel.max() > 0.05
