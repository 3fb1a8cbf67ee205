"""Gains converge as the time step shrinks (thesis Sec 6.3; the CI-sized bench/timestep_study.py).

thesis_grid is shaken by the same 12 s random vibration (0.5-12 Hz; the multisine is a
continuous function of time, sampled at each dt) at dt = 1 ms, 0.5 ms and 0.2 ms on the native
backend (equal to MuJoCo C to round-off, tests/test_native.py), and the required gains
(`names.REQUIRED_DOFS`) of head, trunk and pelvis are compared over 0.5-8 Hz (Welch, 4 s
segments: 0.25 Hz bins). The error measure is the rms over channels and bins of
|G_dt - G_0.2ms| / G_0.2ms.

Measured on the 2-core developer machine (mujoco 4.0.1, these exact settings):

    motion     1 ms     0.5 ms   ratio
    lateral    0.51 %   0.17 %   0.33
    vertical   0.47 %   0.17 %   0.36
    fore_aft   1.19 %   0.35 %   0.29   (not run here: a pointwise notch, max 14 %, at 1 ms)

Semi-implicit Euler is first order, so the difference to a finer reference scales as
dt - dt_ref: the predicted ratio is (0.5 - 0.2) / (1 - 0.2) = 0.375. The bounds below leave a
factor ~4 over the measured errors (a different MuJoCo build or BLAS moves round-off, not the
discretisation error), and the ratio bound only asks that the 0.5 ms error be clearly smaller.
40 s records (bench/TIMESTEP.md) give the same picture: rms 0.45-1.0 % at 1 ms.
"""

import numpy as np
import pytest

from mjx_shm.model import names, params
from mjx_shm.response import spectra
from mjx_shm.simulate.engines import native, rollout
from mjx_shm.simulate.physics import signal

TIMESTEPS = (1e-3, 5e-4, 2e-4)
SEEDS = {"lateral": 1, "vertical": 2}          # as the evaluator's signal_seed 0 + offset
DURATION, F_LO, SEGMENT_S, BAND = 12.0, 0.5, 4.0, (0.5, 8.0)
_RMS_BOUND = {1e-3: 0.02, 5e-4: 0.007}        # rms relative difference to 0.2 ms
_RATIO_BOUND = 0.6                            # err(0.5 ms) / err(1 ms); first order: 0.375


def _gains(motion: str, dt: float) -> tuple[np.ndarray, np.ndarray]:
    theta = params.get_set("thesis_grid").to_array()
    sig = signal.random_vibration(duration=DURATION, dt=dt, f_lo=F_LO, seed=SEEDS[motion],
                                  axis=names.motion_axis_letter(motion))
    sim = native.NativeSimulator(rollout.SimConfig(timestep=dt, settle_time=2.0), threads=1)
    resp = sim.simulate(theta, sig)
    assert not resp.diverged[0]
    g = spectra.gains_for_responses(np.asarray(resp.platform), np.asarray(resp.segments),
                                    spectra.WelchConfig.default(fs=100.0, segment_s=SEGMENT_S))
    return np.asarray(g.freqs), np.asarray(g.gain)[0]        # (F,), (3, 6, F)


@pytest.mark.parametrize("motion", sorted(SEEDS))
def test_gains_converge_as_timestep_shrinks(motion):
    runs = {dt: _gains(motion, dt) for dt in TIMESTEPS}
    freqs = runs[2e-4][0]
    band = (freqs >= BAND[0] - 1e-9) & (freqs <= BAND[1] + 1e-9)
    dofs = [names.DOFS.index(d) for d in names.REQUIRED_DOFS[motion]]
    ref = runs[2e-4][1][:, dofs][..., band]                    # (3, n_dofs, F_band)
    assert np.all(ref > 0)

    err = {}
    for dt in (1e-3, 5e-4):
        g = runs[dt][1][:, dofs][..., band]
        err[dt] = float(np.sqrt(np.mean(((g - ref) / ref) ** 2)))
    print(f"{motion}: rms relative difference to 0.2 ms: 1 ms {err[1e-3]:.3%}, "
          f"0.5 ms {err[5e-4]:.3%}, ratio {err[5e-4] / err[1e-3]:.2f}")

    assert err[1e-3] > err[5e-4]
    assert err[5e-4] / err[1e-3] < _RATIO_BOUND
    for dt, bound in _RMS_BOUND.items():
        assert err[dt] < bound, f"{motion}, dt {dt}: {err[dt]:.3%} >= {bound:.1%}"
