"""The model driven by a combined ride (comfort.run), `mjx-shm comfort --params` and
`--sweep`: known answers for the metric chain, and short MuJoCo C runs for the commands
(~10 s together on the 2-core machine)."""

from __future__ import annotations

import argparse
import warnings

import numpy as np
import pandas as pd
import pytest

from mjx_shm.comfort import commands, metrics, ride, run, sweep

# Second difference of a sampled sine against its exact gain (sin(pi f/fs)/(pi f/fs))^2,
# then the FFT weighting of whole periods: round-off only.
KNOWN_ANSWER_TOL = 1e-9


def _record(fs=100.0, seconds=10.0, f=4.0, amp=1e-3):
    """A hand-made record: platform still, head z = amp sin(2 pi f t), all else zero."""
    t = np.arange(int(seconds * fs) + 2) / fs
    segs = np.zeros((1, t.size, 3, 6))
    segs[0, :, 0, 2] = amp * np.sin(2 * np.pi * f * t)
    return run.RideRecord(time=t, platform=np.zeros((1, t.size, 3)), segments=segs,
                          which=np.zeros(1, int), diverged=np.zeros(1, bool),
                          settle_time=np.zeros(1), backend="test")


def test_response_rows_know_the_answer_of_a_sine():
    fs, f, amp = 100.0, 4.0, 1e-3
    rows = pd.DataFrame(run.response_rows(_record(fs, 10.0, f, amp), 0, source="t"))
    got = rows[(rows.location == "head") & (rows.axis == "z") & (rows.metric == "rms")]
    x = np.pi * f / fs
    want = amp * (2 * np.pi * f) ** 2 * (np.sin(x) / x) ** 2 * metrics.get_weighting(
        "Wk").magnitude(f) / np.sqrt(2)
    # 1000 samples after the two end samples: exactly 40 periods
    assert got.value.iloc[0] == pytest.approx(float(want), rel=KNOWN_ANSWER_TOL)
    seat = rows[(rows.location == "seat") & (rows.metric == "rms")]
    assert set(seat.axis) == {"x", "y", "z"} and np.all(seat.value == 0)
    assert set(rows.location) == {"seat", "head", "trunk", "pelvis"}


def test_ride_file_with_angular_columns_warns_and_names_them(tmp_path):
    t = np.arange(0, 4, 0.01)
    path = tmp_path / "ride.csv"
    pd.DataFrame({"time": t, "az": np.sin(2 * np.pi * t), "roll_acc": 0 * t,
                  "apitch": 0 * t}).to_csv(path, index=False)
    with pytest.warns(UserWarning, match=r"\['roll_acc', 'apitch'\] ignored"):
        r = ride.ride_from_file(path, 1e-3)
    assert r.displacement.shape[1] == 3


def _args(**kw):
    base = dict(seat=None, params=None, ride=None, sweep=None, backend="mujoco", skip=0.5,
                road=None, speed=80.0, duration=2.0, seed=0, write_ride=None, timeseries=None,
                method="fft", tau=1.0, out=None, base=None, keep_diverged=False)
    return argparse.Namespace(**{**base, **kw})


def test_comfort_params_road_writes_table_figures_report(tmp_path, capsys):
    out = tmp_path / "demo"
    assert commands._run(_args(params="thesis_grid", road="C", out=out)) == 0
    for name in ("comfort.parquet", "comfort.csv", "ride.csv", "spectra.png",
                 "running_rms.png", "comfort_bands.png", "report.md"):
        assert (out / name).stat().st_size > 0, name
    df = pd.read_csv(out / "comfort.csv")
    assert set(df.location) == {"seat", "head", "trunk", "pelvis"}
    assert df.synthetic.all()
    # The seat rows are the ride's own motion: its displacement, recorded at 100 Hz,
    # second-differenced and weighted independently here.
    r = run.model_ride(road="C", speed=80.0, duration=2.0, seed=0)
    x = r.displacement[9::10]
    acc = (x[2:, 2] - 2 * x[1:-1, 2] + x[:-2, 2]) * 100.0 ** 2
    acc = acc[50:]
    a_w = metrics.weighted(acc - acc.mean(), 100.0, "Wk")
    seat_z = df[(df.location == "seat") & (df.axis == "z") & (df.metric == "rms")].value
    assert seat_z.iloc[0] == pytest.approx(float(metrics.rms(a_w)), rel=1e-9)
    head = df[(df.location == "head") & (df.metric == "rms") & (df.axis.isin(list("xyz")))]
    assert np.all(head.value > 0)                  # the body moved along every axis
    assert "SYNTHETIC" in (out / "report.md").read_text()
    with pytest.raises(ValueError, match="one of --ride FILE or --road"):
        commands._run(_args(params="thesis_grid", out=out))


def test_comfort_sweep_runs_the_grid_as_one_batch(tmp_path, monkeypatch):
    spec_path = tmp_path / "s.yaml"
    spec_path.write_text(
        "name: t\nride: {road: D, speed: 80, duration: 1.5}\nskip: 0.5\n"
        "metric: {location: head, axis: z, metric: vdv}\n"
        "grid: {Sp: [60000, 130000], speed: [50, 100]}\n"
        "simulation: {backend: mujoco, settle_time: 0.5}\n")
    calls = []
    real = run.simulate_rides
    monkeypatch.setattr(run, "simulate_rides",
                        lambda *a, **k: calls.append(a) or real(*a, **k))
    assert commands._run(_args(sweep=spec_path, backend=None, out=tmp_path / "o")) == 0
    assert len(calls) == 1                                   # one batch for the grid
    thetas, rides, which = calls[0][:3]
    assert thetas.shape[0] == 4 and len(rides) == 2 and list(which) == [0, 1, 0, 1]
    grid = pd.read_csv(tmp_path / "o" / "sweep.csv")
    tidy = pd.read_csv(tmp_path / "o" / "comfort.csv")
    assert list(grid.Sp) == [60000, 60000, 130000, 130000]
    want = tidy[(tidy.location == "head") & (tidy.axis == "z") & (tidy.metric == "vdv")]
    np.testing.assert_allclose(grid.value, want.sort_values("sim").value, rtol=0)
    assert grid.value.iloc[1] > grid.value.iloc[0]             # faster is rougher
    assert (tmp_path / "o" / "sweep.png").stat().st_size > 0
    assert "4 rows in one batch" in (tmp_path / "o" / "report.md").read_text()
    bad = tmp_path / "bad.yaml"
    bad.write_text("grid: {Swx: [1, 2]}\n")
    with pytest.raises(ValueError, match="grid axis 'Swx'"):
        sweep.load(bad)


def test_example_sweep_definition_loads():
    spec = sweep.load("sweeps/comfort_seat.yaml")
    assert list(spec["grid"]) == ["Sp", "Ds"] and len(sweep.grid_points(spec["grid"])) == 9
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        run.resolve("auto")
