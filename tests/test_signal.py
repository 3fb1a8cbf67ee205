"""Tests of simulate.physics.signal: the Sec 2.7 random vibration and measured-record import.

Tolerances are derived from the sampling (each test says how); the signals are NumPy float64.
"""

import numpy as np
import pandas as pd
import pytest
from scipy import signal as sps

from mjx_shm.simulate.physics.signal import PlatformSignal, from_csv, random_vibration, ramp_in

DT = 1e-3
DURATION = 40.0
F_LO, F_HI, RMS = 0.1, 12.0, 0.3


@pytest.fixture(scope="module")
def vib():
    """The thesis's signal: 40 s, 0.1-12 Hz, 0.3 m/s^2 rms, 1 s ramp-in."""
    return random_vibration(DURATION, DT, F_LO, F_HI, RMS, seed=0, fade_in=1.0, axis="x")


@pytest.fixture(scope="module")
def vib_plain():
    """The same multisine without the ramp: exactly one period."""
    return random_vibration(DURATION, DT, F_LO, F_HI, RMS, seed=0, fade_in=0.0)


def _harmonics():
    """Excited harmonic numbers k (f = k / duration) and the angular frequencies."""
    k = np.arange(round(F_LO * DURATION), round(F_HI * DURATION) + 1)
    return k, 2 * np.pi * k / DURATION


def test_shapes_and_types(vib):
    assert isinstance(vib, PlatformSignal)
    assert vib.n_samples == round(DURATION / DT) == vib.time.shape[0]
    for arr in (vib.time, vib.acceleration, vib.velocity, vib.displacement):
        assert arr.dtype == np.float64 and arr.shape == (vib.n_samples,)
        assert not arr.flags.writeable
    np.testing.assert_allclose(vib.time, np.arange(vib.n_samples) * DT, rtol=0, atol=1e-12)
    assert vib.axis == "x" and vib.with_axis("z").axis == "z"
    assert vib.meta["n_components"] == 477 and vib.meta["f_first"] == F_LO
    assert vib.meta["f_last"] == F_HI


@pytest.mark.parametrize("fade_in", [0.0, 1.0, 5.0])
def test_rms_is_exact(fade_in):
    s = random_vibration(DURATION, DT, F_LO, F_HI, RMS, seed=3, fade_in=fade_in)
    np.testing.assert_allclose(np.sqrt(np.mean(s.acceleration ** 2)), RMS, rtol=1e-12)


def test_spectrum_of_the_period_is_exactly_flat(vib_plain):
    """Without the ramp the record is one period: its DFT holds exactly the excited bins."""
    spec = np.abs(np.fft.rfft(vib_plain.acceleration))
    k, _ = _harmonics()
    band = np.zeros(spec.shape[0], bool)
    band[k] = True
    amp = 0.5 * vib_plain.n_samples * vib_plain.meta["component_amplitude"]
    np.testing.assert_allclose(spec[band], amp, rtol=1e-10)
    assert spec[~band].max() < 1e-10 * amp
    # Equal amplitudes and rms: sum of A^2/2 = rms^2.
    np.testing.assert_allclose(vib_plain.meta["component_amplitude"],
                               RMS * np.sqrt(2.0 / k.shape[0]), rtol=1e-12)


def test_welch_psd_is_flat_in_band(vib):
    """Welch (Hann, 2 s segments: 0.5 Hz bins, 39 half-overlapping averages), ramp included.

    Each 0.5 Hz bin sums ~20 equal lines with random phases; averaging 39 segments leaves a
    relative scatter of ~1/sqrt(39) ~ 0.16 per bin, so over the ~23 interior bins max/min
    stays well below 2 (2 is a ~3 sigma bound each side). The mean level must be the flat
    spectrum rms^2 / (f_hi - f_lo) within 5 % (the ramp moves ~1 % of the power). Above the
    band the Hann sidelobes of lines >= 4 bins away are below ~1e-4 of the level.
    """
    f, psd = sps.welch(vib.acceleration, fs=1 / DT, nperseg=2000)
    level = RMS ** 2 / (F_HI - F_LO)
    band = (f >= F_LO + 0.4) & (f <= F_HI - 0.5)  # one bin clear of each band edge
    assert psd[band].max() / psd[band].min() < 2.0
    np.testing.assert_allclose(psd[band].mean(), level, rtol=0.05)
    assert psd[f >= F_HI + 2.0].max() < 1e-4 * level
    # Parseval: the one-sided PSD integrates to the mean square.
    np.testing.assert_allclose(np.sum(psd) * (f[1] - f[0]), RMS ** 2, rtol=0.05)


def test_starts_at_rest(vib, vib_plain):
    assert vib.displacement[0] == vib.velocity[0] == vib.acceleration[0] == 0.0
    # The ramp's first derivatives also vanish: the next sample moves by O(dt^3) only.
    assert abs(vib.displacement[1]) < 1e-8 and abs(vib.velocity[1]) < 1e-5
    # After the ramp the signal is the plain multisine.
    after = vib.time >= 1.0
    scale = vib.meta["component_amplitude"] / vib_plain.meta["component_amplitude"]
    np.testing.assert_allclose(vib.displacement[after], scale * vib_plain.displacement[after],
                               rtol=0, atol=1e-14)
    # Without the ramp the platform would start moving (here at about its rms speed).
    assert abs(vib_plain.velocity[0]) > 1e-3


def _fd_bound(s, order):
    """Worst-case central-difference error sum_k |c_k| (w_k dt)^2 / 6, c_k the amplitudes."""
    _, w = _harmonics()
    amp = s.meta["component_amplitude"] / w ** order  # order 0: a, 1: v
    return np.sum(amp * (w * DT) ** 2 / 6)


def test_finite_differences_are_consistent(vib):
    """np.gradient (central, O(dt^2)) of x and v matches v and a within the derived bound.

    For cos(w t) the central difference is exact up to a factor sin(w dt)/(w dt), an error
    <= (w dt)^2/6 per line; after the ramp the signal is the pure multisine. During the ramp
    w(t) varies at <= 1/fade_in Hz, far below 12 Hz, so the same bound holds with margin 2.
    """
    x, v, a = vib.displacement, vib.velocity, vib.acceleration
    err_v = np.abs(np.gradient(x, DT) - v)[1:-1]  # np.gradient is one-sided at the ends
    err_a = np.abs(np.gradient(v, DT) - a)[1:-1]
    after = vib.time[1:-1] > 1.0 + DT
    assert err_v[after].max() < _fd_bound(vib, 1)
    assert err_a[after].max() < _fd_bound(vib, 0)
    assert err_v.max() < 2 * _fd_bound(vib, 1)
    assert err_a.max() < 2 * _fd_bound(vib, 0)


def test_finite_difference_error_is_second_order():
    coarse = random_vibration(10.0, 2e-3, 0.5, 12.0, RMS, seed=1, fade_in=1.0)
    fine = random_vibration(10.0, 1e-3, 0.5, 12.0, RMS, seed=1, fade_in=1.0)
    def err(s):
        return np.abs(np.gradient(s.displacement, s.dt) - s.velocity)[1:-1].max()
    assert 3.5 < err(coarse) / err(fine) < 4.5


def test_no_drift(vib, vib_plain):
    """Zero mean over the period, and the record continues seamlessly into the next period."""
    for arr in (vib_plain.acceleration, vib_plain.velocity, vib_plain.displacement):
        assert abs(np.mean(arr)) < 1e-13 * np.max(np.abs(arr))
    # Taylor step from the last sample lands on the first: nothing accumulated (error dt^3).
    x, v, a = vib_plain.displacement, vib_plain.velocity, vib_plain.acceleration
    jerk = np.sum(vib_plain.meta["component_amplitude"] * _harmonics()[1])
    assert abs(x[-1] + v[-1] * DT + 0.5 * a[-1] * DT ** 2 - x[0]) <= jerk * DT ** 3 / 6
    # The ramp changes x only on [0, fade_in], where 1 - w integrates to fade_in/2.
    xmax = np.max(np.abs(vib.displacement))
    assert abs(np.mean(vib.displacement)) <= 0.5 * 1.0 / DURATION * xmax
    # Least-squares trend: a drift-free multisine's trend over one period is bounded by
    # sum_k 6 |X_k| / (pi k) (the projection of X cos(2 pi k t/T + phi) onto t); a velocity
    # offset c would add c * T on top.
    k, w = _harmonics()
    bound = np.sum(6 * vib_plain.meta["component_amplitude"] / w ** 2 / (np.pi * k))
    slope = np.polyfit(vib_plain.time, vib_plain.displacement, 1)[0]
    assert abs(slope * DURATION) < bound


def test_seed_determinism():
    a = random_vibration(5.0, DT, 0.2, 12.0, RMS, seed=7)
    b = random_vibration(5.0, DT, 0.2, 12.0, RMS, seed=7)
    c = random_vibration(5.0, DT, 0.2, 12.0, RMS, seed=8)
    np.testing.assert_array_equal(a.displacement, b.displacement)
    np.testing.assert_array_equal(a.acceleration, b.acceleration)
    assert np.max(np.abs(a.acceleration - c.acceleration)) > 0.1 * RMS


@pytest.mark.parametrize("kwargs, match", [
    (dict(duration=40.0005), "whole number"),
    (dict(f_hi=600.0), "Nyquist"),
    (dict(f_lo=0.01, f_hi=0.02, duration=10.0), "no multiple"),
    (dict(fade_in=50.0), "fade_in"),
    (dict(axis="w"), "axis"),
])
def test_random_vibration_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        random_vibration(**kwargs)


# ---- CSV import -----------------------------------------------------------------------------

FS_CSV = 200.0  # Hz, a typical measurement rate
AMPS = np.array([0.2, 0.15, 0.1, 0.1, 0.05])  # m/s^2
PHASES = np.array([0.3, 1.1, 2.0, -0.7, 2.5])


def _sines(t, freqs):
    """Analytic (a, v, x) of sum A cos(w t + phi)."""
    w = 2 * np.pi * np.asarray(freqs)
    arg = np.outer(t, w) + PHASES
    return ((AMPS * np.cos(arg)).sum(1), (AMPS / w * np.sin(arg)).sum(1),
            (-AMPS / w ** 2 * np.cos(arg)).sum(1))


def _at_rest(t, freqs, duration, ramp=2.0):
    """Sines ramped in and out (a test record that starts and ends at rest), exactly."""
    a, v, x = _sines(t, freqs)
    x, v, a = ramp_in(t, x, v, a, ramp)
    x, v, a = ramp_in(duration - t, x, -v, a, ramp)  # time-reversed ramp: v changes sign
    return a, -v, x


def _write(path, t, a, **names):
    cols = {names.get("time", "time"): t, names.get("acc", "acceleration"): a}
    pd.DataFrame(cols).to_csv(path, index=False)
    return path


def _highpass(x, dt, f_hp):
    spec = np.fft.rfft(x)
    spec[np.fft.rfftfreq(x.shape[0], dt) < f_hp] = 0
    return np.fft.irfft(spec, x.shape[0])


@pytest.mark.parametrize("case", ["periodic", "at_rest"])
def test_csv_round_trip(tmp_path, case):
    """200 Hz record -> from_csv at dt = 1 ms -> displacement vs the analytic one.

    `periodic`: sines at multiples of 1/40 Hz, one 40 s period, periodic=True.
    `at_rest`: sines off the 1/40 Hz grid, ramped in and out over 2 s, 40 s + one sample.
    The reference is the analytic displacement with the same components below f_hp removed.
    Linear interpolation scales a line at f by sinc^2(f/fs) ~ 1 - (pi f/fs)^2/3, so the
    displacement error is ~ |A/w^2| (pi f/fs)^2/3 = |a|/(12 fs^2) at any f: the tolerance is
    1.5 max|a| / (12 fs^2) ~ 2e-6 m (1e-4 of the displacement), 1.5 covering the images.
    """
    if case == "periodic":
        freqs, n_in, periodic = [0.5, 1.25, 3.0, 7.5, 11.0], 8000, True
        t_in = np.arange(n_in) / FS_CSV
        a_in = _sines(t_in, freqs)[0]
    else:
        freqs, n_in, periodic = [0.53, 1.27, 3.1, 7.3, 11.1], 8001, False
        t_in = np.arange(n_in) / FS_CSV
        a_in = _at_rest(t_in, freqs, DURATION)[0]
    path = _write(tmp_path / "record.csv", t_in, a_in)
    s = from_csv(path, dt=DT, axis="y", periodic=periodic)
    assert s.axis == "y" and s.dt == DT
    assert s.n_samples == (40000 if periodic else 40001)
    a, _, x = _sines(s.time, freqs) if periodic else _at_rest(s.time, freqs, DURATION)
    ref = _highpass(x, DT, s.meta["f_hp"])
    tol = 1.5 * np.max(np.abs(a)) / (12 * FS_CSV ** 2)
    assert np.max(np.abs(s.displacement - ref)) < tol
    assert tol < 2e-4 * np.max(np.abs(x))  # the tolerance is meaningful
    # a, v, x are consistent among themselves like the multisine's.
    np.testing.assert_allclose(np.gradient(s.displacement, DT)[1:-1], s.velocity[1:-1],
                               rtol=0, atol=1e-3 * np.max(np.abs(s.velocity)))
    assert s.meta["n_input"] == n_in and s.meta["input_uniform"]
    np.testing.assert_allclose(s.meta["input_dt"], 1 / FS_CSV, rtol=1e-9)


def test_csv_removes_mean_and_low_frequencies(tmp_path):
    """An accelerometer offset and a slow component below f_hp do not reach the motion."""
    t = np.arange(8000) / FS_CSV
    a_clean = _sines(t, [0.5, 1.25, 3.0, 7.5, 11.0])[0]
    slow = 0.05 * np.cos(2 * np.pi * 0.025 * t)  # bin 1 of the 40 s record, below 0.05 Hz
    path = _write(tmp_path / "offset.csv", t, a_clean + 0.02 + slow)
    s = from_csv(path, dt=DT, periodic=True)
    clean = from_csv(_write(tmp_path / "clean.csv", t, a_clean), dt=DT, periodic=True)
    np.testing.assert_allclose(s.meta["mean_removed"], 0.02, rtol=1e-9)
    assert s.meta["bins_removed"] == 2
    np.testing.assert_allclose(s.displacement, clean.displacement, rtol=0, atol=1e-12)


def test_csv_time_offset_columns_and_fade(tmp_path):
    t = 3.0 + np.arange(2001) / FS_CSV
    a = _sines(t - 3.0, [1.0, 2.0, 3.0, 4.0, 5.0])[0]
    path = _write(tmp_path / "named.csv", t, a, time="t_s", acc="ax")
    s = from_csv(path, dt=DT, time_column="t_s", acceleration_column="ax", fade_in=0.5)
    assert s.time[0] == 0.0 and s.meta["time_offset"] == 3.0
    assert s.displacement[0] == s.velocity[0] == s.acceleration[0] == 0.0


def test_csv_faster_than_dt_warns(tmp_path):
    t = np.arange(400) / 2000.0
    path = _write(tmp_path / "fast.csv", t, np.sin(2 * np.pi * 5 * t))
    with pytest.warns(UserWarning, match="aliases"):
        from_csv(path, dt=DT)


@pytest.mark.parametrize("content, match", [
    ("time,acc\n0,1\n0.1,2\n", r"missing column\(s\) \['acceleration'\]"),
    ("time,acceleration\n0,1\n0.1,abc\n", "non-numeric value.*'abc' on line 3"),
    ("time,acceleration\n0,1\n,2\n", "missing or non-numeric"),
    ("time,acceleration\n0,1\n0.2,2\n0.1,3\n", "increase strictly; line 4"),
    ("time,acceleration\n0,1\n0,2\n", "increase strictly"),
    ("time,acceleration\n0,1\n", "at least 2 samples"),
    ("time,acceleration\n", "at least 2 samples"),
    ("", "not a readable CSV"),
])
def test_csv_errors_name_the_file(tmp_path, content, match):
    path = tmp_path / "bad_record.csv"
    path.write_text(content)
    with pytest.raises(ValueError, match=match) as err:
        from_csv(path)
    assert str(path) in str(err.value)


def test_csv_missing_file_names_it(tmp_path):
    path = tmp_path / "nowhere.csv"
    with pytest.raises(FileNotFoundError, match="nowhere.csv"):
        from_csv(path)


def test_translation_of_one_axis_and_combined_signals():
    """`translation`: a one-axis signal becomes x(t) times its unit vector, the same floats
    the simulators' per-step products gave (bitwise, signed zeros included); a (T, 3) signal
    passes through; wrong shapes and a missing axis are refused."""
    from mjx_shm.simulate.physics.signal import translation

    sig = random_vibration(2.0, DT, seed=5, fade_in=0.5)
    for j, axis in enumerate("xyz"):
        disp, vel = translation(sig.with_axis(axis))
        unit = np.zeros(3)
        unit[j] = 1.0
        assert disp.shape == vel.shape == (sig.n_samples, 3)
        for i in (0, 333, sig.n_samples - 1):      # as rollout/mujoco_c formed them per step
            np.testing.assert_array_equal(disp[i], sig.displacement[i] * unit)
            np.testing.assert_array_equal(np.signbit(vel[i]), np.signbit(sig.velocity[i] * unit))
        np.testing.assert_array_equal(disp[:, j], sig.displacement)
        assert not disp[:, [k for k in range(3) if k != j]].any()
    both = np.stack([sig.displacement, -sig.displacement, 2 * sig.displacement], axis=1)
    combined = PlatformSignal(time=sig.time, acceleration=both, velocity=both,
                              displacement=both, dt=DT)
    np.testing.assert_array_equal(translation(combined)[0], both)
    with pytest.raises(ValueError, match="needs axis"):
        translation(sig)
    with pytest.raises(ValueError, match="axis must be None"):
        PlatformSignal(time=sig.time, acceleration=both, velocity=both, displacement=both,
                       dt=DT, axis="z")
    with pytest.raises(ValueError, match="already moves"):
        combined.with_axis("x")
    with pytest.raises(ValueError, match=r"\(T,\) or \(T, 3\)"):
        PlatformSignal(time=sig.time, acceleration=both[:, :2], velocity=both[:, :2],
                       displacement=both[:, :2], dt=DT)
