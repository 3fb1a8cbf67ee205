"""Tests of simulate.timeseries: the long-format time-series table and its parquet file."""

import numpy as np
import pandas as pd
import pytest

from mjx_shm.model.names import DOFS, RESPONSE_SEGMENTS
from mjx_shm.simulate import timeseries as ts

T, B = 50, 3


@pytest.fixture
def arrays():
    rng = np.random.default_rng(0)
    time = np.arange(T) * 1e-3
    return time, rng.normal(size=T), rng.normal(size=(B, T, 3, 6))


def test_long_table_layout(arrays):
    time, plat, segs = arrays
    df = ts.to_long_table(time, plat, "z", segs, sim_ids=[10, 11, 12])
    assert list(df.columns) == ["time", "segment", "dof", "value", "sim"]
    assert len(df) == B * T * 19
    assert df["segment"].dtype == "category" and df["dof"].dtype == "category"
    assert df["time"].dtype == np.float64 and df["value"].dtype == np.float64
    assert df["sim"].dtype == np.int32
    # Every (sim, segment, dof) channel holds exactly the array it came from.
    for b, sim in enumerate([10, 11, 12]):
        rows = df[df["sim"] == sim]
        p = rows[rows["segment"] == "platform"]
        assert set(p["dof"].astype(str)) == {"z"}
        np.testing.assert_array_equal(p["value"], plat)
        np.testing.assert_array_equal(p["time"], time)
        for i, seg in enumerate(RESPONSE_SEGMENTS):
            for j, dof in enumerate(DOFS):
                ch = rows[(rows["segment"] == seg) & (rows["dof"] == dof)]
                np.testing.assert_array_equal(ch["value"], segs[b, :, i, j])
                np.testing.assert_array_equal(ch["time"], time)


def test_single_record_has_no_sim_column(arrays):
    time, plat, segs = arrays
    df = ts.to_long_table(time, plat, "x", segs[0])
    assert "sim" not in df.columns and len(df) == T * 19
    one = ts.to_long_table(time, plat, "x", segs[0], sim_ids=[4])
    assert set(one["sim"]) == {4}


def test_inverse(arrays):
    time, plat, segs = arrays
    plat_b = plat[None] * np.arange(1, B + 1)[:, None]  # a platform record per simulation
    df = ts.to_long_table(time, plat_b, "y", segs, sim_ids=[7, 3, 5])
    t, p, axis, s, ids = ts.from_long_table(df)
    order = np.argsort([7, 3, 5])  # from_long_table sorts by id
    np.testing.assert_array_equal(t, time)
    np.testing.assert_array_equal(p, plat_b[order])
    np.testing.assert_array_equal(s, segs[order])
    assert axis == "y" and list(ids) == [3, 5, 7]


@pytest.mark.parametrize("kwargs, match", [
    (dict(axis="roll"), "axis"),
    (dict(segments=np.zeros((T, 2, 6))), "segments must have shape"),
    (dict(platform=np.zeros(T + 1)), "platform must have shape"),
    (dict(sim_ids=[1, 2]), "sim_ids must have 3"),
])
def test_long_table_rejects_bad_input(arrays, kwargs, match):
    time, plat, segs = arrays
    args = dict(time=time, platform=plat, axis="z", segments=segs) | kwargs
    with pytest.raises(ValueError, match=match):
        ts.to_long_table(**args)


def test_parquet_round_trip(tmp_path, arrays):
    time, plat, segs = arrays
    df = ts.to_long_table(time, plat, "x", segs)
    path = tmp_path / "fore_aft.parquet"
    ts.write_timeseries(df, path, {"motion": "fore_aft", "params": "table_4_1",
                                   "synthetic": True, "dt": 1e-3})
    back, meta = ts.read_timeseries(path)
    pd.testing.assert_frame_equal(back, df)
    assert meta == {"units": "m, rad", "motion": "fore_aft", "params": "table_4_1",
                    "synthetic": "true", "dt": "0.001"}
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind
    ts.write_timeseries(df, path, {"units": "mm, deg"})  # overwrite; units can be set
    assert ts.read_timeseries(path)[1]["units"] == "mm, deg"


def test_read_restores_categories_of_plain_string_files(tmp_path, arrays):
    """A file written by other tools (plain string columns) reads back with the categories."""
    time, plat, segs = arrays
    df = ts.to_long_table(time, plat, "z", segs[0])
    path = tmp_path / "plain.parquet"
    df.astype({"segment": str, "dof": str}).to_parquet(path)
    back, _ = ts.read_timeseries(path)
    pd.testing.assert_frame_equal(back, df)


def test_read_errors_name_the_file(tmp_path):
    missing = tmp_path / "absent.parquet"
    with pytest.raises(FileNotFoundError, match="absent.parquet"):
        ts.read_timeseries(missing)
    no_value = tmp_path / "no_value.parquet"
    pd.DataFrame({"time": [0.0], "segment": ["head"], "dof": ["x"]}).to_parquet(no_value)
    with pytest.raises(ValueError, match=r"no_value.parquet.*missing column\(s\) \['value'\]"):
        ts.read_timeseries(no_value)
    not_parquet = tmp_path / "text.parquet"
    not_parquet.write_text("time,value\n")
    with pytest.raises(ValueError, match="text.parquet.*not a readable parquet"):
        ts.read_timeseries(not_parquet)


def test_write_rejects_unknown_names(tmp_path):
    df = pd.DataFrame({"time": [0.0], "segment": ["neck"], "dof": ["x"], "value": [1.0]})
    with pytest.raises(ValueError, match="unknown segment"):
        ts.write_timeseries(df, tmp_path / "x.parquet")


def test_diverged_sims_from_column_metadata_or_values(arrays):
    time, plat, segs = arrays
    df = ts.to_long_table(time, plat, "z", segs, sim_ids=[10, 11, 12],
                          diverged=[False, True, False])
    assert df.groupby("sim")["diverged"].all().tolist() == [False, True, False]
    assert list(ts.diverged_sims(df)) == [11]
    # a file written before the column: its metadata says so (one simulation, zeros stored)
    old = ts.to_long_table(time, plat, "z", segs[0])
    assert ts.diverged_sims(old) == {} and list(ts.diverged_sims(old, {"diverged": "true"})) == [0]
    # NaN body values are a diverged run's; NaN in the platform's own row is not
    nan = df.assign(diverged=False)
    nan.loc[(nan.sim == 12) & (nan.segment == "head"), "value"] = np.nan
    nan.loc[(nan.sim == 10) & (nan.segment == "platform"), "value"] = np.nan
    assert "not finite" in ts.diverged_sims(nan)[12] and list(ts.diverged_sims(nan)) == [12]
    with pytest.raises(ValueError, match="diverged must have 3 entries"):
        ts.to_long_table(time, plat, "z", segs, diverged=[True])
