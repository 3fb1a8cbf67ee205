"""`mjx-shm comfort`: tidy table from a seat file, a SYNTHETIC road ride and a simulated time series.

References: analytic sines. A position x = X sin(w t) sampled at fs has the exact second
difference -(2 fs sin(w/(2 fs)))^2 x, so the segment acceleration's weighted rms is
X (2 fs sin(pi f/fs))^2 |W(f)| / sqrt(2) when the differenced record is whole periods.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from mjx_shm import cli
from mjx_shm.comfort.weighting import get_weighting
from mjx_shm.simulate import timeseries

EXACT_TOL = 1e-9   # relative, whole-period sines through the FFT weighting


def _value(df, location, axis, metric):
    sel = df[(df.location == location) & (df.axis == axis) & (df.metric == metric)]
    assert len(sel) == 1, (location, axis, metric, len(sel))
    return float(sel.value.iloc[0])


def test_seat_file_known_sine(tmp_path, capsys):
    fs, f, amp = 200.0, 4.0, 0.8
    t = np.arange(int(20 * fs)) / fs
    pd.DataFrame({"time": t, "az": amp * np.sin(2 * math.pi * f * t),
                  "ax": 0.5 * amp * np.sin(2 * math.pi * f * t)}).to_csv(tmp_path / "s.csv", index=False)
    assert cli.main(["comfort", "--seat", str(tmp_path / "s.csv"), "--out", str(tmp_path / "o.csv")]) == 0
    df = pd.read_csv(tmp_path / "o.csv")
    wk, wd = float(get_weighting("Wk").magnitude(f)), float(get_weighting("Wd").magnitude(f))
    assert _value(df, "seat", "z", "rms") == pytest.approx(amp * wk / math.sqrt(2), rel=EXACT_TOL)
    assert _value(df, "seat", "x", "rms") == pytest.approx(0.5 * amp * wd / math.sqrt(2), rel=EXACT_TOL)
    a_v = math.hypot(amp * wk, 0.5 * amp * wd) / math.sqrt(2)            # comfort k = 1, 1
    assert _value(df, "seat", "xyz", "vtv_comfort") == pytest.approx(a_v, rel=EXACT_TOL)
    health = math.hypot(amp * wk, 1.4 * 0.5 * amp * wd) / math.sqrt(2)  # health kx = 1.4
    assert _value(df, "seat", "xyz", "vtv_health") == pytest.approx(health, rel=EXACT_TOL)
    assert not df.synthetic.any()
    assert "weighted rms" in capsys.readouterr().out


def test_timeseries_segments_by_double_differentiation(tmp_path):
    fs, f, X = 100.0, 4.0, 2e-3
    n = int(10 * fs) + 2                                 # whole periods after differencing
    time = np.arange(n) / fs
    x = X * np.sin(2 * math.pi * f * time)
    seg = np.zeros((n, 3, 6))
    seg[:, 0, 2] = 1.5 * x                               # head z
    seg[:, 2, 4] = 10.0 * x                              # pelvis pitch (rad)
    df = timeseries.to_long_table(time, x, "z", seg)
    timeseries.write_timeseries(df, tmp_path / "ts.parquet", {"synthetic": True})
    out = tmp_path / "c.parquet"
    assert cli.main(["comfort", "--timeseries", str(tmp_path / "ts.parquet"), "--out", str(out)]) == 0
    table = pd.read_parquet(out)
    acc_amp = X * (2 * fs * math.sin(math.pi * f / fs)) ** 2
    wk, we = float(get_weighting("Wk").magnitude(f)), float(get_weighting("We").magnitude(f))
    assert _value(table, "seat", "z", "rms") == pytest.approx(acc_amp * wk / math.sqrt(2), rel=EXACT_TOL)
    assert _value(table, "head", "z", "rms") == pytest.approx(1.5 * acc_amp * wk / math.sqrt(2), rel=EXACT_TOL)
    pitch = 10 * acc_amp * we / math.sqrt(2)
    assert _value(table, "pelvis", "pitch", "rms") == pytest.approx(pitch, rel=EXACT_TOL)
    assert _value(table, "pelvis", "all", "vtv_comfort") == pytest.approx(0.4 * pitch, rel=EXACT_TOL)
    assert table.synthetic.all()
    assert pq.read_schema(out).metadata[b"synthetic"] == b"true"


def test_synthetic_road_is_labelled(tmp_path):
    out, ride_csv = tmp_path / "r.parquet", tmp_path / "ride.csv"
    assert cli.main(["comfort", "--road", "B", "--speed", "50", "--duration", "10", "--out",
                     str(out), "--write-ride", str(ride_csv)]) == 0
    table = pd.read_parquet(out)
    assert table.synthetic.all() and table.source.str.startswith("SYNTHETIC").all()
    again = tmp_path / "again.parquet"
    assert cli.main(["comfort", "--seat", str(ride_csv), "--out", str(again)]) == 0
    seat = pd.read_parquet(again)
    assert seat.synthetic.all()                          # the label survives the CSV
    band = table[table.metric == "comfort_band"].text.iloc[0]
    assert band and all(b in _BANDS for b in band.split("; "))


_BANDS = {"not uncomfortable", "a little uncomfortable", "fairly uncomfortable",
          "uncomfortable", "very uncomfortable", "extremely uncomfortable"}


def test_no_input_is_a_clear_error(tmp_path, capsys):
    assert cli.main(["comfort", "--out", str(tmp_path / "x.csv")]) == 2
    assert "give at least one of" in capsys.readouterr().err


def test_diverged_timeseries_is_refused_or_kept_as_nan(tmp_path, capsys):
    # Issue 32: a diverged ride once read "0 m/s^2, not uncomfortable" in table, CSV and chart.
    fs, n = 100.0, 1002
    time = np.arange(n) / fs
    x = 2e-3 * np.sin(2 * math.pi * 4.0 * time)
    seg = np.full((n, 3, 6), np.nan)                     # what a diverged run's responses are
    df = timeseries.to_long_table(time, x, "z", seg, diverged=[True], sim_ids=[0])
    path = tmp_path / "ts.parquet"
    timeseries.write_timeseries(df, path, {"synthetic": True, "diverged": True})
    out = tmp_path / "c.csv"
    assert cli.main(["comfort", "--timeseries", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "diverged" in err and not out.exists()
    assert cli.main(["comfort", "--timeseries", str(path), "--out", str(out),
                     "--keep-diverged"]) == 0
    assert "DIVERGED" in capsys.readouterr().out
    table = pd.read_csv(out)
    body = table[table.location != "seat"]
    values = body[body.metric != "duration"]
    assert body.diverged.all() and values.value.isna().all()
    assert set(values.text) == {"diverged: no value"}                 # never a comfort band
    assert not (table.text.str.contains("not uncomfortable", na=False) & table.diverged).any()
    seat = table[table.location == "seat"]                           # the input is no response
    assert not seat.diverged.any() and seat.value.notna().all()


def test_sweep_figure_marks_diverged_points():
    from mjx_shm.comfort import plots

    grid = pd.DataFrame({"Sp": [1.0, 1.0, 2.0, 2.0], "Ds": [0.0, 1.0, 0.0, 1.0],
                         "value": [0.5, np.nan, 0.7, 0.9], "diverged": [False, True, False, False]})
    fig = plots.sweep_figure(grid, ["Sp", "Ds"], "value", "head z vdv")
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert texts.count("diverged") == 1 and "nan" not in texts
    line = plots.sweep_figure(grid[grid.Ds == 1.0], ["Sp"], "value", "head z vdv")
    assert "diverged (1): no value" in [t.get_text() for t in line.axes[0].get_legend().texts]
