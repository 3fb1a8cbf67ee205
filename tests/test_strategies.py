"""The sweep's search strategies end to end, through `run_sweep` and `mjx-shm recover`, on
SYNTHETIC references made by the model itself at hidden grid nodes (these check the search,
never the model).

Tolerances: GOLDEN_RTOL between the pair-wise search's criteria now and as recorded before
strategies existed (tests/data/pairwise_before_strategies.json; the same float64 arithmetic,
so only a different compiler's round-off may differ); choices and the definition hash exact.
A recovered parameter must be within ONE grid node of its hidden value.
"""

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from mjx_shm import cli
from mjx_shm.model import names, params
from mjx_shm.sweep import recovery
from mjx_shm.sweep.config import parse_config
from mjx_shm.sweep.runner import run_sweep

GOLDEN_RTOL = 1e-9
GOLDEN = Path(__file__).parent / "data" / "pairwise_before_strategies.json"

SIM = {"duration": 4.0, "sample_rate": 50.0, "settle_time": 1.0, "backend": "native"}

# The definition the golden file was made with (a pair-wise sweep, written before `strategy`
# existed: it must keep its definition hash).
GOLDEN_DEF = {
    "name": "golden",
    "reference": {"synthetic": {"params": "thesis_grid", "seed": 3, "noise": 0.05}},
    "start": "thesis_initial",
    "simulation": SIM,
    "criterion": "new",
    "pairs": [
        {"motion": "vertical", "params": ["Sp", "Ds"],
         "grid": {"Sp": {"values": [70000, 85000, 100000]}, "Ds": {"values": [0, 500, 1500]}}},
        {"motion": "vertical", "params": ["Sth", "Dss"],
         "grid": {"Sth": {"values": [10000, 40000, 100000]}, "Dss": {"values": [0, 250, 1000]}}},
        {"motion": "fore_aft", "params": ["Sto", "Dsb"],
         "grid": {"Sto": {"values": [20000, 40000, 60000]}, "Dsb": {"values": [0, 800, 1600]}}},
    ],
    "loop": {"strategy": "pairwise", "max_passes": 2, "abs_tol": None, "rel_tol": None},
    "batch": {"chunk_size": 16},
    "identify": False,
}

# Three vertical pairs on their Table 3-5 grids (6 parameters), short records: the small
# problem on which the thesis's procedure stops at a pair-wise minimum.
VERTICAL = {
    "name": "vertical",
    "reference": {"synthetic": {"params": "thesis_grid", "seed": 0, "noise": 0.0}},
    "start": "thesis_initial",
    "simulation": SIM,
    "criterion": "new",
    "pairs": [{"motion": "vertical", "params": p, "grid": "table"}
              for p in (["Swt", "Dwt"], ["Sp", "Ds"], ["Sth", "Dss"])],
    "loop": {"max_passes": 2},      # the pair-wise runs' limit (least squares by default)
    "batch": {"chunk_size": 16},
}


def test_pairwise_is_the_thesis_search_as_before(tmp_path, monkeypatch):
    want = json.loads(GOLDEN.read_text())
    config = parse_config(GOLDEN_DEF)
    assert config.definition_hash() == want["definition_hash"]
    monkeypatch.chdir(tmp_path)
    result = run_sweep(config, out=tmp_path / "out", progress=False)
    # the synthetic reference is cached in the folder written, not in the definition's
    # default output (results/golden under the current directory)
    assert (tmp_path / "out" / "reference_synthetic.parquet").is_file()
    assert not (tmp_path / "results").exists()
    nodes = pd.read_parquet(tmp_path / "out" / "nodes.parquet")
    assert nodes["chosen"].tolist() == want["chosen"]
    np.testing.assert_allclose(nodes["criterion"], want["criterion"], rtol=GOLDEN_RTOL, atol=0)
    np.testing.assert_allclose(result.theta, want["theta"], rtol=GOLDEN_RTOL, atol=0)


@pytest.fixture(scope="module")
def vertical_recovery(tmp_path_factory):
    """Two hidden sets, noise-free with the fit's own excitation, both strategies."""
    out = tmp_path_factory.mktemp("recovery")
    config = parse_config(VERTICAL | {"output": str(out / "sweep")})
    spec = recovery.RecoverySpec(hidden=2, seed=4, conditions=("same",),
                                 strategies=("least_squares", "pairwise"), labels=False,
                                 identify=False)
    return config, recovery.recover(config, spec, out / "recovery"), out / "recovery"


def test_default_strategy_recovers_every_parameter(vertical_recovery):
    config, res, _ = vertical_recovery
    assert config.strategy == "least_squares"          # a new sweep's default
    p = res["params"][res["params"]["strategy"] == "least_squares"]
    assert len(p) == 2 * 6
    assert (p["node_error"].abs() <= 1).all(), p[["set", "param", "hidden", "found"]]
    s = res["sets"][res["sets"]["strategy"] == "least_squares"]
    assert (s["gap_left"] <= 0.01).all()


def test_pairwise_stops_short_where_least_squares_does_not(vertical_recovery):
    """The thesis's procedure on the same references leaves more of the criterion's gap (a
    pair-wise minimum): the reason the default changed."""
    _, res, _ = vertical_recovery
    s = res["sets"].set_index(["strategy", "set"])["gap_left"]
    assert (s["pairwise"].to_numpy() > s["least_squares"].to_numpy()).all()


def test_recovery_tables_are_labelled_synthetic(vertical_recovery):
    _, res, folder = vertical_recovery
    assert res["params"]["synthetic"].all() and res["sets"]["synthetic"].all()
    text = (folder / "recovery.md").read_text()
    assert "SYNTHETIC" in text and "| least_squares | same | 2 |" in text
    # no other-excitation fit, nothing to calibrate: the file says so with a scale of 1
    cal = json.loads((folder / "calibration.json").read_text())
    assert cal["interval_scale"] == 1.0 and cal["parameters"] == 0 and cal["synthetic"]
    assert "Interval calibration" in text
    ref = pd.read_parquet(folder / "set_0" / "reference_same.parquet")
    assert len(ref) > 0
    # every hidden value is a grid node, and the untuned parameters are the start's
    hidden = recovery.hidden_sets(parse_config(VERTICAL), 2, 4)
    axes = recovery.grid_axes(parse_config(VERTICAL))
    start = params.get_set("thesis_initial").to_array()
    for name, nodes in axes.items():
        assert np.isin(hidden[:, names.PARAM_INDEX[name]], nodes).all()
    untuned = [i for n, i in names.PARAM_INDEX.items() if n not in axes]
    np.testing.assert_array_equal(hidden[:, untuned], start[None, untuned].repeat(2, 0))


@pytest.fixture(scope="module")
def default_sweep(tmp_path_factory):
    """A least-squares sweep with the default identify step, through the CLI."""
    tmp = tmp_path_factory.mktemp("default_sweep")
    d = VERTICAL | {"pairs": VERTICAL["pairs"][1:2], "output": str(tmp / "out"),
                    "reference": {"synthetic": {"params": "thesis_grid", "seed": 0,
                                                "noise": 0.05}}}
    path = tmp / "s.yaml"
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    assert cli.main(["sweep", str(path), "--no-progress"]) == 0
    return tmp / "out"


def test_params_yaml_carries_intervals_and_loads_back(default_sweep):
    out = default_sweep
    text = (out / "params.yaml").read_text()
    summary = pd.read_parquet(out / "identify.parquet")
    assert list(summary["param"]) == ["Sp", "Ds"]
    for r in summary.itertuples():
        line = next(x for x in text.splitlines() if x.startswith(f"{r.param}:"))
        assert "95 % interval" in line and r.label in line
    assert "not analysed (not tuned)" in next(x for x in text.splitlines()
                                              if x.startswith("Swt:"))
    loaded = params.Params.from_yaml(out / "params.yaml").to_array()
    passes = pd.read_parquet(out / "passes.parquet").sort_values("pass")
    np.testing.assert_array_equal(loaded, passes.iloc[-1][list(names.PARAM_NAMES)].to_numpy(float))


def test_report_opens_with_what_the_data_determine(default_sweep):
    report = (default_sweep / "report.md").read_text()
    opening = report.split("## What the data determine", 1)[1].split("\n## ", 1)[0]
    assert "**determined**" in opening and "**not determined**" in opening
    assert "new criterion" in opening
    # thesis_grid differs from the start in parameters this sweep does not tune
    assert "out of this sweep's reach" in opening
    manifest = json.loads((default_sweep / "sweep.json").read_text())
    assert manifest["fit"]["strategy"] == "least_squares" and manifest["fit"]["free"] == ["Sp", "Ds"]


def test_an_interrupted_fit_resumes_on_the_same_path(tmp_path, monkeypatch):
    # without the pre-fit this small fit takes the iterations the interruption needs (the
    # pre-fit's own resume: tests/test_least_squares.py)
    d = VERTICAL | {"pairs": VERTICAL["pairs"][1:2], "identify": False,
                    "loop": {"max_passes": 2, "least_squares": {"prefit_starts": 0}}}
    whole = run_sweep(parse_config(d), out=tmp_path / "whole", progress=False)
    from mjx_shm.sweep import store as store_lib

    calls = {"n": 0}
    save = store_lib.ResultStore.save_text

    def interrupt(self, name, text):
        save(self, name, text)
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(store_lib.ResultStore, "save_text", interrupt)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(parse_config(d), out=tmp_path / "cut", progress=False)
    monkeypatch.setattr(store_lib.ResultStore, "save_text", save)
    assert (tmp_path / "cut" / "fit_state.json").is_file()
    resumed = run_sweep(parse_config(d), out=tmp_path / "cut", progress=False)
    np.testing.assert_array_equal(resumed.theta, whole.theta)
    assert [p.total for p in resumed.passes] == [p.total for p in whole.passes]
    assert not (tmp_path / "cut" / "fit_state.json").exists()
    # a finished fit run again is replayed from its stored rows: nothing is simulated
    again = run_sweep(parse_config(d), out=tmp_path / "cut", progress=False)
    np.testing.assert_array_equal(again.theta, whole.theta)
    assert again.n_evaluated == 0
    assert json.loads((tmp_path / "cut" / "sweep.json").read_text())["run_evaluated"] == 0


def test_a_lateral_pair_gives_each_fit_more_from_its_starts(tmp_path):
    """With a pair of a motion the linearised model does not serve (lateral), the pre-fit
    starts its parameters from random points too, and a fit from the best of them by each
    ranking runs beside the first (`prefit_rest_starts`, `prefit_rest_rank`: both by
    default, three fits; `surrogate`, two); the answer is the best's. 0 gives the one fit
    of before and the definition hash of a sweep stored before the keys existed."""
    small = {"prefit_starts": 4, "prefit_iterations": 3, "iterations": 2}
    d = VERTICAL | {
        "pairs": [VERTICAL["pairs"][1],
                  {"motion": "lateral", "params": ["Snz", "Dnz"], "grid": "table"}],
        "identify": False,
        "loop": {"max_passes": 2, "least_squares": small | {"prefit_rest_starts": 4}}}
    off = d | {"loop": {"max_passes": 2, "least_squares": small | {"prefit_rest_starts": 0}}}
    assert "prefit_rest_starts" not in json.dumps(parse_config(off).definition())
    assert parse_config(off).definition_hash() != parse_config(d).definition_hash()
    run_sweep(parse_config(d), out=tmp_path / "three", progress=False)
    fit = json.loads((tmp_path / "three" / "sweep.json").read_text())["fit"]
    assert len(fit["criterion_per_start"]) == 3
    assert fit["started_from"] in ("pre-fit", "pre-fit, other parameters' starts", "start",
                                   "pre-fit, other parameters' starts ranked on the records")
    two = d | {"loop": {"max_passes": 2, "least_squares": small | {
        "prefit_rest_starts": 4, "prefit_rest_rank": "surrogate"}}}
    assert "prefit_rest_rank" not in json.dumps(parse_config(two).definition())
    run_sweep(parse_config(two), out=tmp_path / "two", progress=False)
    fit = json.loads((tmp_path / "two" / "sweep.json").read_text())["fit"]
    assert len(fit["criterion_per_start"]) == 2
    run_sweep(parse_config(off), out=tmp_path / "one", progress=False)
    fit = json.loads((tmp_path / "one" / "sweep.json").read_text())["fit"]
    assert len(fit["criterion_per_start"]) == 1


@pytest.mark.parametrize("args, match", [
    (["--hidden", "0"], "--hidden must be >= 1"),
    (["--conditions", "same,windy"], r"unknown condition\(s\) \['windy'\]"),
    (["--strategies", "grid"], r"unknown strategy\(ies\) \['grid'\]"),
    (["--noise", "-0.1"], "--noise: expected a relative noise level >= 0"),
    (["--side-by-side", "0"], "--side-by-side must be >= 1, got 0"),
])
def test_recover_refuses_bad_options_in_one_line(tmp_path, capsys, args, match):
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(VERTICAL, sort_keys=False))
    assert cli.main(["recover", "--sweep", str(path), "--out", str(tmp_path / "r"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(match, err[0]), err
    assert not (tmp_path / "r").exists()


def test_interval_calibration_is_the_coverage_quantile():
    """`recovery.calibration` on a table whose interval ratios are known: the scale is their
    95 % quantile (never below 1), only the sweep's strategy, the other-excitation conditions
    and determined/weakly labels count, and the leave-one-set-out coverage applies the other
    sets' factor to each set."""
    rng = np.random.default_rng(1)
    rows = []
    for k in range(10):
        for j in range(10):
            rows.append({"set": k, "condition": "noisy", "strategy": "least_squares",
                         "label_at_truth": "determined", "interval_ratio": rng.exponential(1.0)})
    rows += [{"set": 0, "condition": "same", "strategy": "least_squares",
              "label_at_truth": "determined", "interval_ratio": 100.0},
             {"set": 0, "condition": "noisy", "strategy": "pairwise",
              "label_at_truth": "determined", "interval_ratio": 100.0},
             {"set": 0, "condition": "noisy", "strategy": "least_squares",
              "label_at_truth": "not determined", "interval_ratio": 100.0}]
    df = pd.DataFrame(rows)
    cal = recovery.calibration(df, "least_squares")
    counted = df.iloc[:100]["interval_ratio"].to_numpy()
    assert cal["parameters"] == 100
    assert cal["interval_scale"] == pytest.approx(np.quantile(counted, 0.95, method="higher"))
    assert cal["coverage_uncalibrated"] == pytest.approx(np.mean(counted <= 1.0))
    assert cal["coverage_calibrated_in_sample"] >= 0.95
    held = [r <= max(1.0, np.quantile(counted[np.arange(100) // 10 != k], 0.95,
                                      method="higher"))
            for k in range(10) for r in counted[k * 10:(k + 1) * 10]]
    assert cal["coverage_cross_validated"] == pytest.approx(np.mean(held))
    tight = df.assign(interval_ratio=df["interval_ratio"] * 1e-3)
    assert recovery.calibration(tight, "least_squares")["interval_scale"] == 1.0
    assert recovery.calibration(df.iloc[:0], "least_squares")["parameters"] == 0


def test_labels_at_the_truth_are_read_back_only_for_the_same_inputs(tmp_path, monkeypatch):
    """A study run again (another strategy, a resumed GPU job) reuses each set's analysis at
    the truth where its inputs are the same, and makes it again where any differs."""
    calls = []

    def analysis(cfg, theta, where, reference, simulation):
        calls.append(float(theta[0]))
        return {"summary": pd.DataFrame({"param": ["Sp", "Ds"],
                                         "label": ["determined", f"weakly {len(calls)}"]})}

    monkeypatch.setattr(recovery, "identify_after_search", analysis)
    monkeypatch.setattr(recovery.reference_lib, "load_reference", lambda path: None)
    config = parse_config(VERTICAL)
    noisy = tmp_path / "reference_noisy.parquet"
    noisy.write_bytes(b"gains of set 0")
    theta = params.get_set("thesis_initial").to_array()
    first = recovery._labels(config, None, theta, tmp_path, noisy)
    assert recovery._labels(config, None, theta, tmp_path, noisy) == first
    assert len(calls) == 1
    noisy.write_bytes(b"other gains")                       # another reference: made again
    assert recovery._labels(config, None, theta, tmp_path, noisy)["Ds"] == "weakly 2"
    other = parse_config(VERTICAL | {"criterion": "original"})   # another criterion: again
    recovery._labels(other, None, theta, tmp_path, noisy)
    moved = theta.copy()
    moved[0] *= 2                                           # another hidden set: again
    recovery._labels(other, None, moved, tmp_path, noisy)
    assert len(calls) == 4
    recovery._labels(other, None, moved, tmp_path, noisy)
    assert len(calls) == 4


def test_a_study_run_again_keeps_references_made_of_the_same_inputs(tmp_path, monkeypatch):
    """A resumed study fits the references its stored fits were made on (not a second
    simulation of them, whose round-off may differ on a GPU); other inputs make them again."""
    made = []
    real = recovery.evaluate.synthesize_table

    def counted(*args, **kwargs):
        made.append(args[3])                                  # the noise level
        return real(*args, **kwargs)

    monkeypatch.setattr(recovery.evaluate, "synthesize_table", counted)
    config = parse_config(VERTICAL | {"simulation": SIM | {"duration": 2.0, "settle_time": 0.5}})
    theta = params.get_set("thesis_initial").to_array()
    first = recovery._reference(config, None, theta, 0, "noisy", 0.05, 0, tmp_path)
    data = first.read_bytes()
    assert recovery._reference(config, None, theta, 0, "noisy", 0.05, 0, tmp_path) == first
    assert len(made) == 1 and first.read_bytes() == data
    recovery._reference(config, None, theta, 0, "noisy", 0.10, 0, tmp_path)    # other noise
    moved = theta.copy()
    moved[names.PARAM_INDEX["Sp"]] *= 1.5
    recovery._reference(config, None, moved, 0, "noisy", 0.10, 0, tmp_path)    # other set
    assert made == [0.05, 0.10, 0.10]
