"""Divergence rule (mjx_shm.simulate.physics.divergence): implausible responses and MuJoCo's own
instability warnings flag a run, it is scored +inf and named in the log (issue 25).

The unstable joint of the issue (Swx = 1e9, Dwx = 0 in lateral motion) runs through the real
MuJoCo C backend (one worker process, 2 s of shaking): before the rule it was stored as valid
with finite criteria from the state MuJoCo reset to its default pose.
"""

import logging

import numpy as np
import pytest

from mjx_shm.model import names, params
from mjx_shm.search.evaluate import _criteria, criterion_function, welch_for
from mjx_shm.simulate.engines.rollout import Responses
from mjx_shm.simulate.physics import divergence
from mjx_shm.simulate.settings import SimSettings
from mjx_shm.simulate.simulation import Simulation

T, DT = 200, 0.01                 # samples of the synthetic responses, s between them
PLATFORM_PEAK = 0.06              # m, about the sweeps' random vibration (0.3 m/s^2 rms)


def _calm(batch=2):
    """Responses like a settled body following a 0.06 m platform (rotations < 0.02 rad)."""
    t = np.arange(T) * DT
    plat = PLATFORM_PEAK * np.sin(2 * np.pi * 0.5 * t)
    segs = np.zeros((batch, T, 3, 6))
    segs[..., 2] = plat[None, :, None]
    segs[..., 3:] = 0.02 * np.sin(2 * np.pi * 1.0 * t)[None, :, None, None]
    return segs, plat


def test_calm_runs_pass():
    segs, plat = _calm()
    assert divergence.check_responses(segs, plat, DT) == [None, None]


@pytest.mark.parametrize("seg, dof, value, words", [
    (2, 3, 1.2, "pelvis roll 1.2 rad > 1 rad"),          # rolled over (or reset pose)
    (0, 2, 0.35, "head z 0.35 m > 0.31 m"),               # beyond platform peak + 0.25 m
    (1, 0, np.nan, "non-finite"),
])
def test_each_bound_names_its_channel(seg, dof, value, words):
    segs, plat = _calm()
    segs[1, T // 2:, seg, dof] = value
    reasons = divergence.check_responses(segs, plat, DT)
    assert reasons[0] is None and words in reasons[1]


def test_a_jump_between_samples_is_a_reset():
    # 0.2 m within one 10 ms sample (20 m/s), amplitude itself within bounds: a teleport
    segs, plat = _calm()
    segs[0, T // 2:, 0, 1] += 0.2
    reason = divergence.check_responses(segs, plat, DT)[0]
    assert "head y jumps" in reason and "m/s" in reason


def test_judge_combines_backend_flags_warnings_and_bounds():
    segs, plat = _calm(batch=3)
    segs[2, :, 2, 4] = 1.5
    warnings = [{}, {"mjWARN_BADQACC": 1}, {}]
    flags, reasons = divergence.judge([False, False, False], segs, plat, DT, warnings)
    assert flags.tolist() == [False, True, True]
    assert "reset" in reasons[1] and "BADQACC x1" in reasons[1]
    assert "pelvis pitch" in reasons[2]
    flags, reasons = divergence.judge([True, False, False], segs[:, :0], plat[:0], DT)
    assert flags.tolist() == [True, False, False] and "simulator" in reasons[0]


def test_diverged_row_scores_inf():
    segs, plat = _calm(batch=2)
    flags, _ = divergence.judge([False, False], np.where(np.arange(2)[:, None, None, None],
                                                         segs * 30, segs), plat, DT)
    settings = SimSettings(duration=2.0, sample_rate=100.0)
    welch = welch_for(settings)
    ref = np.ones((3, 6, len(welch.freqs())))
    resp = Responses(time=np.arange(T) * DT, platform=plat, segments=segs, diverged=flags,
                     settle_time=np.zeros(2))
    res = _criteria(criterion_function("new", welch.freqs()), resp, ref, "vertical", welch)
    assert np.isfinite(res.criterion[0]) and not res.diverged[0]
    assert res.criterion[1] == np.inf and res.diverged[1]


def test_unstable_joint_in_mujoco_c_is_flagged_and_named(caplog, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)                  # MuJoCo's log file must not appear here
    base = params.get_set("thesis_initial").to_array()
    unstable = base.copy()
    unstable[names.PARAM_INDEX["Swx"]], unstable[names.PARAM_INDEX["Dwx"]] = 1e9, 0.0
    sim = Simulation(SimSettings(duration=2.0, sample_rate=100.0, settle_time=0.5,
                                 backend="mujoco"), workers=1)
    try:
        with caplog.at_level(logging.WARNING, logger="mjx_shm.simulate.simulation"):
            resp = sim.run("lateral", np.stack([base, unstable]))
    finally:
        sim.close()
    assert resp.diverged.tolist() == [False, True]
    # a diverged run is no number downstream: NaN responses, the reason beside them (issue 32)
    assert np.isnan(resp.segments[1]).all() and np.isfinite(resp.segments[0]).all()
    assert resp.reasons[0] is None and "BADQACC" in resp.reasons[1]
    (line,) = [r.getMessage() for r in caplog.records if "diverged" in r.getMessage()]
    assert "lateral run 2 of 2" in line and "Swx=1e+09, Dwx=0" in line and "BADQACC" in line
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def _with(base, **values):
    theta = base.copy()
    for k, v in values.items():
        theta[names.PARAM_INDEX[k]] = v
    return theta


def test_free_waist_stays_seated_free_trunk_falls():
    """docs/sweeps.md, "Divergence": at thesis_grid, Swx = Dwx = 0 alone is a seated body
    (the spine, hips and backrest hold the trunk; 40 s measured: trunk roll 0.0034 rad),
    while with the waist's, spine's and neck's roll springs all 0 the head topples within
    1 s of lateral shaking and the run is flagged. Native backend, 5 s of shaking."""
    base = params.get_set("thesis_grid").to_array()
    waist = _with(base, Swx=0.0, Dwx=0.0)
    trunk = _with(waist, Strx=0.0, Dtrx=0.0, Snx=0.0, Dnx=0.0)
    sim = Simulation(SimSettings(duration=5.0, sample_rate=100.0, backend="native"), workers=1)
    try:
        resp = sim.run("lateral", np.stack([waist, trunk]))
    finally:
        sim.close()
    assert resp.diverged.tolist() == [False, True]
    roll = np.abs(resp.segments[0, :, :2, 3]).max()          # head and trunk roll, rad
    assert 1e-4 < roll < 0.05 * divergence.LIMITS.max_rotation
