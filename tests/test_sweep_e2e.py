"""End to end: `mjx-shm sweep` with the real simulator (the native backend) at tiny settings.

One sweep, run three times into one folder:
  1. from scratch: every output file, its columns, steps that never worsen their motion, and
     PARAMETER RECOVERY (the issue's requirement: "against a synthetic reference made at known
     values, a sweep starting elsewhere recovers the pairs it tunes to within one grid
     resolution"): the reference is synthesised from thesis_grid with noise 0, the start is
     thesis_grid with Sp/Ds moved to (60000, 0) and Sto/Dsb to (20000, 800), and the grids hold
     the true Sp/Ds (95000, 750) and Sto/Dsb (40000, 1600). With noise 0 the criterion is exactly
     0 at the truth and positive elsewhere, so recovery is exact (measured: pass 1 already lands
     on both; at the truth Sp/Ds with Sto/Dsb still off the vertical criterion is 0.033, the
     other Sp/Ds nodes 0.098 or more);
  2. the same command again: resumes, evaluates nothing;
  3. a changed YAML into the same folder: refused with a clear error, results untouched.

Cost (2 cores): 36 simulations of 7 s (1 s settling + 6 s shaking) in run 1 (3 for the
reference, 24 nodes, 9 for the gains table), 9 in run 2 (the gains table), ~1.5 min in all.
"""

import json

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import yaml

from mjx_shm import cli
from mjx_shm.model import names

TRUTH = {"Sp": 95000.0, "Ds": 750.0, "Sto": 40000.0, "Dsb": 1600.0}   # thesis_grid (Table 4-1)
RESOLUTION = {"Sp": 15000.0, "Ds": 750.0, "Sto": 20000.0, "Dsb": 800.0}

SWEEP = {
    "name": "e2e",
    "reference": {"synthetic": {"params": "thesis_grid", "seed": 0, "noise": 0.0}},
    "start": {"set": "thesis_grid", "values": {"Sp": 60000, "Ds": 0, "Sto": 20000, "Dsb": 800}},
    "simulation": {"timestep": 0.001, "duration": 6.0, "sample_rate": 50.0, "settle_time": 1.0,
                   "signal_seed": 0, "backend": "native"},
    "criterion": "new",
    "pairs": [
        {"motion": "vertical", "params": ["Sp", "Ds"],
         "grid": {"Sp": {"lower": 65000, "upper": 95000, "resolution": 15000},
                  "Ds": {"lower": 0, "upper": 1500, "resolution": 750}}},
        {"motion": "fore_aft", "params": ["Sto", "Dsb"],
         "grid": {"Sto": {"lower": 20000, "upper": 40000, "resolution": 20000},
                  "Dsb": {"lower": 800, "upper": 1600, "resolution": 800}}},
    ],
    "loop": {"strategy": "pairwise", "max_passes": 2, "abs_tol": None, "rel_tol": None},
    "identify": False,
    "batch": {"chunk_size": 10},
}

NODE_COLUMNS = ["pass", "step", "pair", "motion", "node", *names.PARAM_NAMES, "criterion_name",
                "criterion", "diverged", "chosen", "is_incumbent", "key"]
GAINS_COLUMNS = ["motion", "segment", "dof", "freq_hz", "gain", "phase_deg", "coherence",
                 "source"]


def _write(path, definition):
    path.write_text(yaml.safe_dump(definition, sort_keys=False))
    return path


def _sweep(path, out):
    return cli.main(["sweep", str(path), "--out", str(out), "--no-progress"])


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep_e2e")
    path, out = _write(tmp / "e2e.yaml", SWEEP), tmp / "out"
    assert _sweep(path, out) == 0
    return path, out


def test_output_files_and_columns(first_run):
    _, out = first_run
    for name in ("nodes.parquet", "passes.parquet", "gains.parquet", "params.yaml", "report.md",
                 "sweep.json", "sweep.yaml"):
        assert (out / name).is_file(), name

    nodes = pd.read_parquet(out / "nodes.parquet")
    assert list(nodes.columns) == NODE_COLUMNS
    assert set(nodes["pass"]) == {0, 1, 2}
    assert set(nodes["criterion_name"]) == {"new"}
    assert not nodes["diverged"].any()
    grid_rows = nodes[nodes["step"] >= 0]
    assert set(grid_rows["pair"]) == {"Sp/Ds", "Sto/Dsb"}
    assert (grid_rows.groupby(["pass", "step"])["chosen"].sum() == 1).all()
    # 3x3 and 2x2 grids plus one incumbent row per step.
    sizes = grid_rows.groupby(["pass", "step"]).size()
    assert sizes.loc[(1, 0)] == 10 and sizes.loc[(1, 1)] == 5

    passes = pd.read_parquet(out / "passes.parquet")
    assert list(passes["pass"]) == [0, 1, 2]
    for col in ("criterion_vertical", "criterion_fore_aft", "total", "change", *names.PARAM_NAMES):
        assert col in passes.columns, col

    gains = pd.read_parquet(out / "gains.parquet")
    assert set(GAINS_COLUMNS) <= set(gains.columns)
    assert set(gains["source"]) == {"model", "reference_synthetic"}
    model = gains[gains["source"] == "model"]
    for motion in names.MOTIONS:       # every pass (node = pass index), every motion
        assert set(model.loc[model["motion"] == motion, "node"]) == {0, 1, 2}
    meta = pq.read_schema(out / "gains.parquet").metadata
    assert meta[b"synthetic"] == b"true"

    manifest = json.loads((out / "sweep.json").read_text())
    assert manifest["status"] == "finished" and manifest["passes_done"] == 2
    assert manifest["run_evaluated"] > 0
    assert "SYNTHETIC" in (out / "report.md").read_text()


def test_steps_never_worsen_their_motion(first_run):
    _, out = first_run
    nodes = pd.read_parquet(out / "nodes.parquet")
    for (p, s), rows in nodes[nodes["step"] >= 0].groupby(["pass", "step"]):
        before = rows.loc[rows["is_incumbent"], "criterion"].item()
        after = rows.loc[rows["chosen"], "criterion"].item()
        assert after <= before, (p, s)
    # Here (noise 0, truth on the grids) every motion's pass-end criterion also never rises.
    passes = pd.read_parquet(out / "passes.parquet")
    for col in ("criterion_vertical", "criterion_fore_aft"):
        assert np.all(np.diff(passes[col].to_numpy()) <= 0), col
    assert passes["criterion_vertical"].iloc[0] > 0


def test_recovers_the_tuned_pairs(first_run):
    _, out = first_run
    final = yaml.safe_load((out / "params.yaml").read_text())
    for name, true in TRUTH.items():
        assert abs(final[name] - true) <= RESOLUTION[name], (name, final[name])
        assert final[name] == true, (name, final[name])    # noise 0: exact
    passes = pd.read_parquet(out / "passes.parquet")
    assert passes["total"].iloc[-1] < 1e-9


def test_second_run_evaluates_nothing(first_run):
    path, out = first_run
    before = pd.read_parquet(out / "nodes.parquet")
    assert _sweep(path, out) == 0
    manifest = json.loads((out / "sweep.json").read_text())
    assert manifest["run_evaluated"] == 0
    assert manifest["run_skipped"] > 0
    assert manifest["runs"] == 2
    after = pd.read_parquet(out / "nodes.parquet")
    pd.testing.assert_frame_equal(before.sort_values("key").reset_index(drop=True),
                                  after.sort_values("key").reset_index(drop=True))


def test_changed_definition_is_refused(first_run, capsys):
    path, out = first_run
    changed = json.loads(json.dumps(SWEEP))
    changed["pairs"][1]["grid"]["Dsb"] = {"values": [800, 1200]}
    other = _write(path.with_name("changed.yaml"), changed)
    nodes = (out / "nodes.parquet").read_bytes()
    capsys.readouterr()
    assert _sweep(other, out) == 2
    err = capsys.readouterr().err
    assert "different sweep definition" in err and "--restart" in err, err
    assert (out / "nodes.parquet").read_bytes() == nodes
