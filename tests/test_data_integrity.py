"""Nothing false downstream (issue 32, data integrity), through the command line:

- a diverged run is never a number: `simulate` refuses it (or writes NaN rows flagged
  diverged with --keep-diverged), `gains` refuses such a time series (or writes NaN gains
  flagged diverged), and such a gains table is refused as a sweep's reference, naming the file
  and the rows;
- one rule for partial parameter files in every command: refused, or completed from the
  bundled set given by --base and named in the output;
- impossible inputs are refused before anything runs: body sizes <= 0, noise < 0, a time
  step above the stability limit (`simulate.physics.stability`), bad `identify` options;
- `identify` tells a diverging set from a diverged perturbation.

Every refusal is exit 2 with one line on stderr and no file written. References: the
simulations' own flags (`simulate.physics.divergence`), the thesis's Table 2-4 names.
"""

import pandas as pd
import pyarrow.parquet as pq
import pytest
import yaml

from mjx_shm import cli
from mjx_shm.model import builder, params

# Short native runs: 2 s of shaking after a settle of at most 0.5 s.
QUICK = ["--duration", "2", "--settle-time", "0.5", "--backend", "native"]


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def _set_file(path, base="thesis_grid", drop=(), **values):
    data = params.get_set(base).to_dict() | values
    path.write_text(yaml.safe_dump({k: v for k, v in data.items() if k not in drop}))
    return path


def test_the_issues_diverging_set_fails_loudly_at_every_step(tmp_path, capsys):
    # `mjx-shm params thesis_grid | sed 's/^Swx: .*/Swx: 1.0e9/; s/^Dwx: .*/Dwx: 0.0/'`
    swx = _set_file(tmp_path / "swx.yaml", Swx=1.0e9, Dwx=0.0)
    ts = tmp_path / "ts.parquet"
    simulate = ["simulate", "--params", str(swx), "--motion", "lateral", "--out", str(ts)]
    # 1 ms is far above this set's step limit: refused before anything is simulated
    assert cli.main(simulate + QUICK) == 2
    err = _one_line(capsys)
    assert "stability limit" in err and "Swx = 1e+09" in err and not ts.exists()
    # kept on request: simulated, diverged, written as NaN rows flagged diverged
    assert cli.main(simulate + QUICK + ["--keep-diverged"]) == 0
    out = capsys.readouterr().out
    assert "simulated anyway" in out and "written as NaN" in out
    df = pd.read_parquet(ts)
    body = df[df.segment != "platform"]
    assert df.diverged.all() and body.value.isna().all()
    assert pq.read_schema(ts).metadata[b"diverged"] == b"true"
    # gains: refused, or NaN gains flagged diverged
    gains = tmp_path / "gains.parquet"
    assert cli.main(["gains", str(ts), "--out", str(gains)]) == 2
    assert "diverged" in _one_line(capsys) and not gains.exists()
    assert cli.main(["gains", str(ts), "--out", str(gains), "--keep-diverged",
                     "--nperseg-seconds", "0.5"]) == 0
    g = pd.read_parquet(gains)
    assert g.diverged.all() and g.gain.isna().all()
    # and that table is no sweep reference: one line naming the file and the rows
    sweep = tmp_path / "ref.yaml"
    sweep.write_text(yaml.safe_dump({
        "name": "ref", "output": str(tmp_path / "out"), "reference": {"file": str(gains)},
        "pairs": [{"motion": "lateral", "params": ["Swx", "Dwx"],
                   "grid": {"Swx": {"values": [500, 1000]}, "Dwx": {"values": [0, 10]}}}]}))
    assert cli.main(["sweep", str(sweep), "--no-progress", "--no-report"]) == 2
    err = _one_line(capsys)
    assert "gains.parquet" in err and f"{len(g)} rows come from a diverged simulation" in err
    assert f"rows 0-{len(g) - 1}" in err and not (tmp_path / "out").exists()


def test_simulate_refuses_a_run_that_diverges_within_the_step_limit(tmp_path, capsys):
    # waist, spine and neck roll springs 0: the head topples (docs/sweeps.md, "Divergence")
    fall = _set_file(tmp_path / "fall.yaml", Swx=0.0, Dwx=0.0, Strx=0.0, Dtrx=0.0, Snx=0.0,
                     Dnx=0.0)
    ts = tmp_path / "ts.parquet"
    assert cli.main(["simulate", "--params", str(fall), "--motion", "lateral", "--out",
                     str(ts)] + QUICK) == 2
    err = _one_line(capsys)
    assert f"the lateral simulation of '{fall}' diverged" in err and "--keep-diverged" in err
    assert not ts.exists()


def test_partial_parameter_files_follow_one_rule_in_every_command(tmp_path, capsys):
    part = _set_file(tmp_path / "part.yaml", drop=("Swx", "Dwx"))
    sweep = tmp_path / "s.yaml"
    sweep.write_text(yaml.safe_dump({
        "name": "s", "output": str(tmp_path / "out"),
        "reference": {"synthetic": {"params": "thesis_grid"}},
        "pairs": [{"motion": "vertical", "params": ["Sp", "Ds"],
                   "grid": {"Sp": {"values": [80000, 95000]}, "Ds": {"values": [0, 750]}}}]}))
    comfort_sweep = tmp_path / "c.yaml"
    comfort_sweep.write_text(yaml.safe_dump({"name": "c", "params": str(part),
                                             "grid": {"Sp": [80000, 95000]}}))
    commands = {
        "simulate": ["simulate", "--params", str(part), "--motion", "vertical", "--out",
                     str(tmp_path / "ts.parquet")],
        "comfort": ["comfort", "--params", str(part), "--road", "C", "--out",
                    str(tmp_path / "comfort")],
        "comfort sweep": ["comfort", "--sweep", str(comfort_sweep), "--out",
                          str(tmp_path / "comfort_sweep")],
        "render": ["render", "--params", str(part), "--out", str(tmp_path / "m.png")],
        "identify": ["identify", "--sweep", str(sweep), "--params", str(part), "--out",
                     str(tmp_path / "identify")],
        "refine": ["refine", str(sweep), "--start", str(part), "--out", str(tmp_path / "r")],
    }
    for what, argv in commands.items():
        assert cli.main(argv) == 2, what
        err = _one_line(capsys)
        assert f"{part}: missing parameters Swx, Dwx (2 of 32)" in err, (what, err)
        assert "--base thesis_initial | thesis_manual | thesis_gradient | thesis_grid" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.yaml", "part.yaml", "s.yaml"]
    # a sweep's own start file follows the rule without a base
    sweep.write_text(sweep.read_text() + f"start: {{file: {part}}}\n")
    assert cli.main(["sweep", str(sweep), "--no-progress"]) == 2
    err = _one_line(capsys)
    assert "missing parameters Swx, Dwx" in err and "--base" not in err


def test_base_completes_a_partial_file_and_every_output_names_it(tmp_path, capsys):
    part = _set_file(tmp_path / "part.yaml", drop=("Swx", "Dwx"))
    source = params.load_params(str(part), "thesis_initial")
    assert source.completed == ("Swx", "Dwx") and source.base == "thesis_initial"
    expected = params.get_set("thesis_grid").to_dict() | {"Swx": 10000.0, "Dwx": 10.0}
    assert source.params.to_dict() == expected               # Table 4-1 initial Swx, Dwx
    assert source.label() == f"{part} (2 of 32 values from thesis_initial)"
    ts = tmp_path / "ts.parquet"
    assert cli.main(["simulate", "--params", str(part), "--base", "thesis_initial",
                     "--motion", "vertical", "--out", str(ts)] + QUICK) == 0
    assert "2 of 32 values from thesis_initial" in capsys.readouterr().out
    meta = pq.read_schema(ts).metadata
    assert meta[b"params_base"] == b"thesis_initial" and meta[b"params_from_base"] == b"Swx,Dwx"
    # a complete file or a bundled set is not completed: no base named
    full = params.load_params(str(_set_file(tmp_path / "full.yaml")), "thesis_initial")
    assert full.base is None and full.meta() == {"params": str(tmp_path / "full.yaml")}
    with pytest.raises(ValueError, match="--base 'thesis_final': unknown parameter set"):
        params.load_params("thesis_grid", "thesis_final")
    with pytest.raises(ValueError, match="unknown parameter set 'thesis_gird'"):
        params.load_params("thesis_gird")
    with pytest.raises(FileNotFoundError, match="parameter file .*nope.yaml does not exist"):
        params.load_params(str(tmp_path / "nope.yaml"))


@pytest.mark.parametrize("flag", ["--subject-mass", "--subject-height"])
@pytest.mark.parametrize("value", ["0", "-70", "nan"])
def test_body_sizes_must_be_positive(tmp_path, capsys, flag, value):
    # `--subject-mass 0` once rendered the default 77 kg without a word
    with pytest.raises(SystemExit) as exit_:
        cli.main(["render", flag, value, "--out", str(tmp_path / "m.png")])
    assert exit_.value.code == 2
    assert f"argument {flag}: expected a number > 0, got '{value}'" in capsys.readouterr().err
    assert not (tmp_path / "m.png").exists()
    with pytest.raises(ValueError, match="height and mass must be > 0"):
        builder.build(mass=0.0)


def test_negative_noise_and_unstable_steps_are_refused_first(tmp_path, capsys):
    ref = tmp_path / "ref.parquet"
    assert cli.main(["reference", "synth", "--noise", "-0.05", "--out", str(ref)]) == 2
    assert "--noise: expected a relative noise level >= 0, got -0.05" in _one_line(capsys)
    assert cli.main(["reference", "synth", "--timestep", "0.002", "--sample-rate", "100",
                     "--out", str(ref)]) == 2
    assert "simulation.timestep: 0.002 s is above the stability limit" in _one_line(capsys)
    assert not ref.exists()
    sweep = tmp_path / "dt.yaml"
    sweep.write_text(yaml.safe_dump({
        "name": "dt", "output": str(tmp_path / "out"),
        "reference": {"synthetic": {"params": "thesis_grid"}},
        "simulation": {"timestep": 0.01, "sample_rate": 100.0},
        "pairs": [{"motion": "vertical", "params": ["Sp", "Ds"],
                   "grid": {"Sp": {"values": [80000, 95000]}, "Ds": {"values": [0, 750]}}}]}))
    assert cli.main(["sweep", str(sweep), "--no-progress"]) == 2
    err = _one_line(capsys)
    assert err.startswith(f"mjx-shm sweep: error: {sweep}: simulation.timestep: 0.01 s is above")
    assert "for the start set" in err and "Swy = 50000" in err and "diverged" not in err
    assert not (tmp_path / "out").exists()
    assert cli.main(["recover", "--sweep", str(sweep), "--noise", "-1"]) == 2
    assert "--noise" in _one_line(capsys)


TINY = {"name": "tiny", "reference": {"synthetic": {"params": "thesis_grid"}},
        "start": "thesis_grid",
        "simulation": {"timestep": 0.001, "duration": 2.0, "sample_rate": 50.0,
                       "settle_time": 0.3, "backend": "native"},
        "pairs": [{"motion": "vertical", "params": ["Sp", "Ds"],
                   "grid": {"Sp": {"values": [80000, 95000]}, "Ds": {"values": [750]}}}],
        "identify": {"motions": ["vertical"]}}


@pytest.mark.parametrize("argv, message", [
    (["--free", "Spp"], "--free: unknown parameter 'Spp'; did you mean 'Sp'?"),
    (["--free", "Sp,Sp"], "--free: a parameter is listed twice"),
    (["--step", "-1"], "--step: must be > 0, got -1.0"),
    (["--step", "0"], "--step: must be > 0, got 0.0"),
    (["--noise", "-0.1"], "--noise: must be >= 0, got -0.1"),
    (["--motions", "up"], "--motions: unknown value 'up'"),
    (["--recovery", "-2"], "--recovery: must be >= 0, got -2"),
    (["--chunk-size", "0"], "--chunk-size: expected an integer >= 1, got 0"),
])
def test_identify_checks_every_option_before_writing(tmp_path, capsys, argv, message):
    sweep = tmp_path / "tiny.yaml"
    sweep.write_text(yaml.safe_dump(TINY | {"output": str(tmp_path / "out")}))
    assert cli.main(["identify", "--sweep", str(sweep), "--out", str(tmp_path / "id")]
                    + argv) == 2
    assert message in _one_line(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny.yaml"]


def test_identify_tells_a_diverging_set_from_a_diverged_perturbation(tmp_path, capsys):
    sweep = tmp_path / "tiny.yaml"
    sweep.write_text(yaml.safe_dump(TINY | {"output": str(tmp_path / "out")}))
    fall = _set_file(tmp_path / "fall.yaml", Swx=0.0, Dwx=0.0, Strx=0.0, Dtrx=0.0, Snx=0.0,
                     Dnx=0.0)
    out = tmp_path / "id"
    assert cli.main(["identify", "--sweep", str(sweep), "--params", str(fall), "--motions",
                     "lateral", "--free", "Sp", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "fall.yaml itself diverges (lateral motion:" in err and "smaller step" not in err
    assert not out.exists()                       # not even the synthetic reference's cache
    # thesis_grid is stable; a step of 2 in log space multiplies Swy by e^2 = 7.4, which puts
    # it above the 1 ms step's limit (simulate.physics.stability)
    assert cli.main(["identify", "--sweep", str(sweep), "--free", "Swy", "--step", "2",
                     "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "a perturbed simulation (u +- 2 in log space) diverged although" in err
    assert "itself does not; try a smaller step" in err
    assert not (out / "identify.parquet").exists()
