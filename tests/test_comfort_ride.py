"""Combined three-axis ride signals: measured files (checks, integration) and the SYNTHETIC road ride.

References: `physics.signal.from_csv` (the single-axis loader the ride must agree with), the
analytic integrals of whole-period sinusoids, the ISO 8608:2016 class values (Gd(n0) at
n0 = 0.1 cycle/m: A 16e-6 m^3, each class 4x the previous), the integral of the ISO 8608 PSD,
and the closed-form 2-DOF quarter-car transmissibility.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from mjx_shm.comfort import ride
from mjx_shm.simulate.physics import signal as signal_lib

SAME_TOL = 1e-12       # m, m/s, m/s^2: ride column vs from_csv on the same data
EXACT_TOL = 1e-9       # relative: whole-period sines integrated in the frequency domain
SPECTRAL_TOL = 1e-9    # relative: FFT derivative relations of the synthetic ride (no ramp)
ROAD_RMS_TOL = 0.01    # relative: line sum vs integral of the PSD (rectangle rule; 0.26 % here)
QUARTER_CAR_TOL = 1e-9  # relative: 7x7 solve vs closed-form 2-DOF


def _write_csv(path, **cols):
    pd.DataFrame(cols).to_csv(path, index=False)
    return path


def _lines(t):
    """Two whole-period components per axis on a 10 s record (0.5 and 3 Hz; 1.2 Hz for y)."""
    w1, w2 = 2 * math.pi * 0.5, 2 * math.pi * 3.0
    ax = 0.4 * np.cos(w1 * t) + 0.2 * np.sin(w2 * t)
    x_ref = -0.4 * np.cos(w1 * t) / w1 ** 2 - 0.2 * np.sin(w2 * t) / w2 ** 2
    return ax, x_ref


# ---- file checks ---------------------------------------------------------------------------

def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such file"):
        ride.read_acceleration_file(tmp_path / "nope.csv")


@pytest.mark.parametrize("cols,match", [
    (dict(t=[0, 0.01, 0.02], az=[0, 1, 2]), "missing time column 'time'"),
    (dict(time=[0, 0.01, 0.02], acc=[0, 1, 2]), r"none of the acceleration columns"),
    (dict(time=[0, 0.01, 0.02], az=[0, "nan", 2]), r"column 'az' has 1 .* on line 3"),
    (dict(time=[0, 0.01, 0.02], az=[0, "x", 2]), r"column 'az' has 1 .*'x' on line 3"),
    (dict(time=[0, 0.02, 0.01], az=[0, 1, 2]), r"column 'time' is not sorted"),
    (dict(time=[0, 0.01, 0.01], az=[0, 1, 2]), r"column 'time' repeats the time 0.01 s on lines 3 and 4"),
    (dict(time=[0, 0.05, 0.1], az=[0, 1, 2]), r"sampled at 20 Hz .* below 2 x the 12 Hz band"),
])
def test_file_errors_name_file_and_column(tmp_path, cols, match):
    path = _write_csv(tmp_path / "rec.csv", **cols)
    with pytest.raises(ValueError, match=match) as err:
        ride.read_acceleration_file(path)
    assert str(path) in str(err.value)


def test_unsupported_suffix(tmp_path):
    path = tmp_path / "rec.txt"
    path.write_text("time,az\n0,0\n")
    with pytest.raises(ValueError, match="unsupported file type '.txt'"):
        ride.read_acceleration_file(path)


def test_parquet_with_synthetic_flag(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    t = np.arange(1000) / 100.0
    table = pa.table({"time": t, "ay": np.sin(t), "az": np.cos(t)})
    table = table.replace_schema_metadata({b"synthetic": b"true"})
    pq.write_table(table, tmp_path / "rec.parquet")
    rec = ride.read_acceleration_file(tmp_path / "rec.parquet")
    assert rec.synthetic and sorted(rec.acceleration) == ["y", "z"]
    assert rec.fs == pytest.approx(100.0) and rec.uniform


# ---- integration ---------------------------------------------------------------------------

def test_ride_axis_equals_single_axis_from_csv(tmp_path):
    t = np.arange(2000) / 200.0                                   # 200 Hz, 10 s
    a, _ = _lines(t)
    _write_csv(tmp_path / "three.csv", time=t, ax=0.5 * a, az=a)
    _write_csv(tmp_path / "one.csv", time=t, acceleration=a)
    r = ride.ride_from_file(tmp_path / "three.csv", dt=1e-3, fade_in=0.5)
    one = signal_lib.from_csv(tmp_path / "one.csv", dt=1e-3, fade_in=0.5)
    z = r.axis_signal("z")
    for name in ("acceleration", "velocity", "displacement"):
        np.testing.assert_allclose(getattr(z, name), getattr(one, name), rtol=0, atol=SAME_TOL)
    np.testing.assert_allclose(r.displacement[:, 0], 0.5 * one.displacement, rtol=0, atol=SAME_TOL)
    assert r.axes == ("x", "z") and not r.synthetic
    assert np.all(r.acceleration[:, 1] == 0) and np.all(r.displacement[:, 1] == 0)


def test_ride_from_file_integrates_exactly(tmp_path):
    t = np.arange(10000) / 1000.0                                 # 10 s at the time step
    a, x_ref = _lines(t)
    _write_csv(tmp_path / "rec.csv", time=t, ay=a)
    r = ride.ride_from_file(tmp_path / "rec.csv", dt=1e-3)
    scale = np.max(np.abs(x_ref))
    np.testing.assert_allclose(r.displacement[:, 1], x_ref, rtol=0, atol=EXACT_TOL * scale)
    np.testing.assert_allclose(r.acceleration[:, 1], a, rtol=0, atol=EXACT_TOL)


# ---- synthetic ride --------------------------------------------------------------------------

def test_iso8608_class_values():
    expected = dict(A=16e-6, B=64e-6, C=256e-6, D=1024e-6, E=4096e-6, F=16384e-6,
                    G=65536e-6, H=262144e-6)
    for cls, gd in expected.items():
        assert float(ride.road_psd(0.1, cls)) == pytest.approx(gd, rel=1e-12)
    assert float(ride.road_psd(0.2, "C")) == pytest.approx(64e-6, rel=1e-12)   # (n/n0)^-2
    with pytest.raises(ValueError, match="road class"):
        ride.road_psd(0.1, "Z")


def test_synthetic_ride_road_rms_matches_psd_integral():
    v = 80 / 3.6
    r = ride.synthetic_ride("C", 80.0, duration=400.0, dt=0.01, seed=1, fade_in=0.0)
    f1, f2 = r.meta["f_first"], r.meta["f_last"]
    # int Gd(n0) (f/(v n0))^-2 / v df = Gd(n0) n0^2 v (1/f1 - 1/f2)
    var = 256e-6 * 0.1 ** 2 * v * (1 / f1 - 1 / f2)
    assert r.meta["road_rms_m"] == pytest.approx(math.sqrt(var), rel=ROAD_RMS_TOL)


def test_synthetic_ride_is_labelled_seeded_and_consistent():
    r = ride.synthetic_ride("D", 60.0, duration=20.0, dt=2e-3, seed=3, fade_in=0.0)
    assert r.synthetic and r.meta["synthetic"] and r.axes == ("x", "y", "z")
    again = ride.synthetic_ride("D", 60.0, duration=20.0, dt=2e-3, seed=3, fade_in=0.0)
    np.testing.assert_array_equal(r.acceleration, again.acceleration)
    other = ride.synthetic_ride("D", 60.0, duration=20.0, dt=2e-3, seed=4, fade_in=0.0)
    assert not np.allclose(r.acceleration, other.acceleration)
    w = 2j * math.pi * np.fft.rfftfreq(r.n_samples, r.dt)
    for i in range(3):
        X, V, A = (np.fft.rfft(getattr(r, n)[:, i]) for n in ("displacement", "velocity", "acceleration"))
        np.testing.assert_allclose(V, w * X, rtol=0, atol=SPECTRAL_TOL * np.abs(V).max())
        np.testing.assert_allclose(A, w * V, rtol=0, atol=SPECTRAL_TOL * np.abs(A).max())
    ramped = ride.synthetic_ride("D", 60.0, duration=20.0, dt=2e-3, seed=3, fade_in=1.0)
    assert np.all(ramped.displacement[0] == 0) and np.all(ramped.velocity[0] == 0)


def test_full_car_reduces_to_closed_form_quarter_car():
    car = ride.CarParams(a=1.3, b=1.3, k_f=21e3, k_r=21e3, c_f=1.5e3, c_r=1.5e3)
    f = np.geomspace(0.1, 30.0, 60)
    h = ride.car_response(f, car).sum(axis=-1)          # the same road under all four wheels
    w = 2 * math.pi * f
    ms, mu, k, c, kt = car.m_body / 4, car.m_u, car.k_f, car.c_f, car.k_t
    s = k + 1j * w * c
    zs = kt * s / ((-w ** 2 * ms + s) * (-w ** 2 * mu + s + kt) - s ** 2)
    np.testing.assert_allclose(h[:, 0], zs, rtol=QUARTER_CAR_TOL)
    np.testing.assert_allclose(h[:, 1:3], 0.0, atol=QUARTER_CAR_TOL)     # no roll, no pitch


def test_seat_transmissibility_limits():
    seat = ride.SeatParams(f_n=4.0, zeta=0.3)
    assert abs(seat.transmissibility(1e-4)) == pytest.approx(1.0, abs=1e-6)
    # at resonance |T| = sqrt(1 + (2 zeta)^2) / (2 zeta)
    assert abs(seat.transmissibility(4.0)) == pytest.approx(math.sqrt(1 + 0.36) / 0.6, rel=1e-12)
