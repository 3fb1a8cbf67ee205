"""Results store and runner: parquet tables, resume, interruption, changed definitions, CLI."""

import argparse
import json
import sys
import types

import numpy as np
import pandas as pd
import pytest
import yaml

from mjx_shm.model import names
from mjx_shm.search.loop import EvalResult
from mjx_shm.sweep import commands, runner
from mjx_shm.sweep.config import load_param_file, parse_config
from mjx_shm.sweep.store import NODE_COLUMNS, SweepMismatch
from mjx_shm.sweep.runner import run_sweep

IDX = names.PARAM_INDEX
DEF = {
    "name": "store-test",
    "reference": {"synthetic": {"params": "thesis_grid"}},
    "start": "thesis_initial",
    "simulation": {"duration": 12.0, "sample_rate": 50.0},
    "pairs": [
        {"motion": "vertical", "params": ["Sp", "Ds"],
         "grid": {"Sp": {"values": [80000, 95000, 100000]}, "Ds": {"values": [0, 750, 1500]}}},
        {"motion": "fore_aft", "params": ["Sto", "Dsb"],
         "grid": {"Sto": {"values": [20000, 40000]}, "Dsb": {"values": [800, 1600]}}},
        {"motion": "lateral", "params": ["Swx", "Dwx"],
         "grid": {"Swx": {"values": [500, 10000]}, "Dwx": {"values": [0, 10, 20]}}},
    ],
    "loop": {"strategy": "pairwise", "max_passes": 3, "rel_tol": None},
}
TARGET = {"Sp": 95000, "Ds": 750, "Sto": 40000, "Dsb": 1600, "Swx": 500, "Dwx": 0}
MOTION_OF = {"Sp": "vertical", "Ds": "vertical", "Sto": "fore_aft", "Dsb": "fore_aft",
             "Swx": "lateral", "Dwx": "lateral"}


class Fake:
    """Coupled quadratic in log1p(parameter); counts nodes; KeyboardInterrupt at call `stop_at`."""

    def __init__(self, stop_at=None, fp="fake-1"):
        self.stop_at, self.fp, self.calls, self.nodes = stop_at, fp, 0, 0

    def evaluate(self, motion, thetas):
        self.calls += 1
        if self.calls == self.stop_at:
            raise KeyboardInterrupt
        self.nodes += len(thetas)
        out = []
        for t in thetas:
            own = sum((np.log1p(t[IDX[n]]) - np.log1p(v)) ** 2 for n, v in TARGET.items()
                      if MOTION_OF[n] == motion)
            other = sum(np.sin(np.log1p(t[IDX[n]])) for n in TARGET if MOTION_OF[n] != motion)
            out.append(1 + own * (1 + 0.3 * other))
        return EvalResult(np.array(out), np.zeros(len(thetas), bool))

    def fingerprint(self):
        return self.fp


def config(**loop):
    d = json.loads(json.dumps(DEF))
    d["loop"].update(loop)
    return parse_config(d)


def test_tables(tmp_path):
    cfg, ev = config(), Fake()
    res = run_sweep(cfg, ev, tmp_path / "out", progress=False)
    out = tmp_path / "out"
    nodes = pd.read_parquet(out / "nodes.parquet")
    assert tuple(nodes.columns) == NODE_COLUMNS
    rows_per_pass = sum(g.size + 1 for g in cfg.pairs)
    assert len(nodes) == 3 * rows_per_pass + 4 * 3
    grid_rows = nodes[nodes.step >= 0]
    assert (grid_rows.groupby(["pass", "step"]).chosen.sum() == 1).all()
    assert set(nodes.pair) == {"Sp/Ds", "Sto/Dsb", "Swx/Dwx", "pass_end"}
    assert (nodes.criterion_name == "new").all() and nodes.key.str.len().eq(24).all()
    assert nodes.is_incumbent.sum() == 3 * 3 + 4 * 3
    np.testing.assert_array_equal(grid_rows[["pass", "step"]].drop_duplicates().shape, (9, 2))
    passes = pd.read_parquet(out / "passes.parquet")
    assert list(passes["pass"]) == [0, 1, 2, 3]
    assert {"criterion_vertical", "criterion_fore_aft", "criterion_lateral", "total",
            "change", *names.PARAM_NAMES} <= set(passes.columns)
    np.testing.assert_allclose(passes.iloc[-1][list(names.PARAM_NAMES)].to_numpy(float), res.theta)
    final = load_param_file(out / "params.yaml")
    np.testing.assert_array_equal([final[n] for n in names.PARAM_NAMES], res.theta)
    np.testing.assert_array_equal(res.params().to_array(), res.theta)
    assert "# N m/rad" in (out / "params.yaml").read_text()
    manifest = json.loads((out / "sweep.json").read_text())
    assert manifest["status"] == "finished" and manifest["fingerprint"] == "fake-1"
    assert manifest["n_evaluated_total"] == ev.nodes == res.n_evaluated


def test_resume_skips_finished_nodes(tmp_path):
    cfg = config()
    first = run_sweep(cfg, Fake(), tmp_path, progress=False)
    ev = Fake()
    again = run_sweep(cfg, ev, tmp_path, progress=False)
    assert ev.calls == 0 and again.n_evaluated == 0
    assert again.n_skipped == first.n_evaluated + first.n_skipped
    np.testing.assert_array_equal(again.theta, first.theta)
    assert len(pd.read_parquet(tmp_path / "nodes.parquet")) == sum(
        len(r.keys) for r in first.records())


@pytest.mark.parametrize("stop_at", [2, 5, 9])
def test_interrupted_run_resumes_to_same_result(tmp_path, stop_at):
    cfg = config()
    ref_ev = Fake()
    reference = run_sweep(cfg, ref_ev, tmp_path / "ref", progress=False)
    killed = Fake(stop_at=stop_at)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(cfg, killed, tmp_path / "run", progress=False)
    assert json.loads((tmp_path / "run" / "sweep.json").read_text())["status"] == "interrupted"
    # calls: 1-3 the start's checks, 4-6 the grids of pass 1, 7-8 its end checks, 9 ...
    nodes = tmp_path / "run" / "nodes.parquet"
    stored = pd.read_parquet(nodes) if nodes.exists() else pd.DataFrame({"step": [], "pass": []})
    finished_grids = stored[stored.step >= 0].groupby(["pass", "step"]).ngroups
    assert finished_grids == {2: 0, 5: 1, 9: 3}[stop_at]   # every grid done before the kill
    resumed_ev = Fake()
    resumed = run_sweep(cfg, resumed_ev, tmp_path / "run", progress=False)
    np.testing.assert_array_equal(resumed.theta, reference.theta)
    # nothing finished was redone, except pass-end checks of an unfinished pass (they are
    # saved with their pass: at most one vector per motion but the last)
    assert ref_ev.nodes <= killed.nodes + resumed_ev.nodes <= ref_ev.nodes + 2
    assert resumed_ev.calls > 0
    a = pd.read_parquet(tmp_path / "ref" / "nodes.parquet")
    b = pd.read_parquet(tmp_path / "run" / "nodes.parquet")
    pd.testing.assert_frame_equal(a, b)


def test_more_passes_extend_a_finished_run(tmp_path):
    run_sweep(config(max_passes=1), Fake(), tmp_path, progress=False)
    ev = Fake()
    res = run_sweep(config(max_passes=2), ev, tmp_path, progress=False)
    assert 0 < ev.nodes <= sum(g.size + 1 for g in config().pairs) + 3
    assert len(res.passes) == 3


def test_changed_definition_is_refused_then_restart(tmp_path):
    run_sweep(config(), Fake(), tmp_path / "out", progress=False)
    d = json.loads(json.dumps(DEF))
    d["pairs"][0]["grid"]["Ds"] = {"values": [0, 500, 1500]}
    with pytest.raises(SweepMismatch, match="different sweep definition.*--restart"):
        run_sweep(parse_config(d), Fake(), tmp_path / "out", progress=False)
    with pytest.raises(SweepMismatch, match="different evaluator"):
        run_sweep(config(), Fake(fp="fake-2"), tmp_path / "out", progress=False)
    ev = Fake()
    run_sweep(parse_config(d), ev, tmp_path / "out", restart=True, progress=False)
    assert ev.calls > 0
    old = [p for p in tmp_path.iterdir() if p.name.startswith("out.old-")]
    assert len(old) == 1 and (old[0] / "nodes.parquet").exists()


def test_params_yaml_is_a_start_set(tmp_path):
    res = run_sweep(config(max_passes=1), Fake(), tmp_path / "a", progress=False)
    d = json.loads(json.dumps(DEF))
    d["start"] = {"file": str(tmp_path / "a" / "params.yaml")}
    np.testing.assert_array_equal(parse_config(d).start_theta(), res.theta)


def _parser():
    parser = argparse.ArgumentParser()
    commands.register(parser.add_subparsers(dest="command", required=True))
    return parser


def test_cli_sweep_and_reference(tmp_path, monkeypatch):
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(DEF))
    monkeypatch.setattr(runner, "build_default_evaluator", lambda cfg: Fake())
    args = _parser().parse_args(["sweep", str(path), "--out", str(tmp_path / "o"),
                                 "--max-passes", "1", "--no-progress", "--no-report"])
    assert args.func(args) == 0
    assert list(pd.read_parquet(tmp_path / "o" / "passes.parquet")["pass"]) == [0, 1]

    calls = []
    fake = types.ModuleType("mjx_shm.search.evaluate")
    fake.synthesize_reference = lambda *a: calls.append(a)
    monkeypatch.setitem(sys.modules, "mjx_shm.search.evaluate", fake)
    args = _parser().parse_args(["reference", "synth", "--params", "thesis_grid", "--seed", "3",
                                 "--out", str(tmp_path / "ref.parquet"), "--sweep", str(path),
                                 "--duration", "8"])
    assert args.func(args) == 0
    (name, seed, noise, out, sim), = calls
    assert (name, seed, noise, out.name) == ("thesis_grid", 3, 0.05, "ref.parquet")
    assert sim.duration == 8.0 and sim.sample_rate == 50.0
    args = _parser().parse_args(["reference", "synth", "--out", "x.parquet", "--sample-rate",
                                 "7"])
    with pytest.raises(ValueError, match="sample_rate"):
        args.func(args)

