"""Every user error and every path error is one line naming what is wrong (issue 32): YAML
aliases and long values, `render`'s options told apart from a missing OpenGL, `simulate
--out` (a folder, a suffix, CSV really written as CSV), a run bigger than the machine's
memory; and the command line's own polish (--version, help for every option, a user's
description, no stray %%).

References: the version in pyproject.toml; pandas' CSV reader for the CSV time series; the
machine's memory from os.sysconf for the memory floor's refusal.

Fast: nothing is simulated (the simulator is replaced where a command would start it).
"""

import argparse
import json
import os
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from conftest import small_sweep
from mjx_shm import cli, files
from mjx_shm.console import MAX_VALUE_CHARS, one_line, short
from mjx_shm.model import params as params_lib
from mjx_shm.simulate import settings as settings_lib, simulation, timeseries
from mjx_shm.sweep import config as config_lib

REPO = Path(__file__).resolve().parents[1]
MAX_LINE = 1000                 # console.MAX_MESSAGE_CHARS plus the "mjx-shm CMD: error: "


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert len(lines[0]) <= MAX_LINE + 40, len(lines[0])
    return lines[0]


def _run(args, capsys) -> tuple[int, str]:
    try:
        code = cli.main([str(a) for a in args])
    except SystemExit as stop:          # argparse's usage errors
        code = stop.code
    return code, capsys.readouterr().err


# --- YAML: aliases refused, long values cut. ---------------------------------------------

def _alias_bomb(path: Path) -> Path:
    """Nested aliases: 9 references per level, 9 levels, 9**9 (387 million) strings when
    expanded; a few hundred bytes (issue 32: a 362-byte file gave a 613 MB message)."""
    lines = ['a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for prev, name in zip("abcdefgh", "bcdefghi"):
        lines.append(f"{name}: &{name} [{','.join(['*' + prev] * 9)}]")
    lines.append("name: *i")
    path.write_text("\n".join(lines) + "\n")
    assert path.stat().st_size < 400
    return path


@pytest.mark.parametrize("command", [
    lambda p: ["sweep", p],
    lambda p: ["simulate", "--params", p, "--motion", "vertical", "--out", "x.parquet"],
    lambda p: ["render", "--params", p, "--out", "x.png"],
    lambda p: ["comfort", "--sweep", p],
])
def test_yaml_aliases_are_refused_in_one_short_line(command, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    path = _alias_bomb(tmp_path / "bomb.yaml")
    code, err = _run(command(path.name), capsys)
    assert code == 2
    assert "aliases" in _one_line(err) and "bomb.yaml" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bomb.yaml"]


def test_merge_keys_are_aliases_too_and_anchors_alone_are_fine():
    with pytest.raises(files.YamlError, match="aliases"):
        files.load_yaml("base: &b {x: 1}\nother:\n  <<: *b\n  y: 2\n")
    assert files.load_yaml("a: &anchor 1\nb: 2\n") == {"a": 1, "b": 2}


@pytest.mark.parametrize("value", ["A" * 100_000, list(range(5000)),
                                   {f"k{i}": i for i in range(2000)}])
def test_long_values_are_cut_to_200_characters(value, tmp_path, capsys):
    d = small_sweep("long", 1)
    d["simulation"]["duration"] = value
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(d))
    code, err = _run(["sweep", path, "--out", tmp_path / "out", "--no-report"], capsys)
    line = _one_line(err)
    assert code == 2 and "simulation.duration" in line
    assert len(line) < 2 * MAX_VALUE_CHARS + len(str(path)) + 100, len(line)
    assert not (tmp_path / "out").exists()


def test_short_and_one_line():
    assert len(short("x" * 10_000)) == MAX_VALUE_CHARS and short(1.5) == "1.5"
    deep = [[[[[[1]]]]]]
    assert short(deep) == "[[[[...]]]]"
    err = OSError(28, "No space left on device", "results/x/nodes.parquet")
    assert one_line(err) == "results/x/nodes.parquet: No space left on device"
    assert one_line(ValueError("a\nb")) == "a b"


# --- render: the user's errors, not "no OpenGL". ------------------------------------------

@pytest.fixture
def no_gl_child(monkeypatch):
    """`render` without MUJOCO_GL tries each backend in a child: none may start for a user
    error (it would then be reported as a missing OpenGL)."""
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(subprocess, "run", lambda *a, **k: pytest.fail("a GL child started"))


@pytest.mark.parametrize("args, words", [
    (["--height", "-5"], "--height"),
    (["--width", "0"], "--width"),
    (["--width", "wide"], "--width"),
    (["--camera", "nope"], "front_left"),                      # the scene's cameras named
    (["--params", "Foo.yaml"], "Foo.yaml"),                    # no such file
    (["--params", "unknown.yaml"], "Foo"),                     # an unknown parameter
    (["--params", "no_such_set"], "no_such_set"),
    (["--out", "folder"], "is a folder"),
    (["--out", "m.jpg"], ".jpg"),
])
def test_render_user_errors_are_one_line_and_not_opengl(args, words, tmp_path, monkeypatch,
                                                        capsys, no_gl_child):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "folder").mkdir()
    (tmp_path / "unknown.yaml").write_text("Sp: 95000\nFoo: 1\n")
    full = ["render", "--out", "m.png", *args] if "--out" not in args else ["render", *args]
    code, err = _run(full, capsys)
    line = _one_line(err)
    assert code == 2 and words in line, line
    assert "OpenGL" not in line and "MUJOCO_GL" not in line
    assert not (tmp_path / "m.png").exists()


# --- simulate --out: checked before simulating; CSV is CSV. -------------------------------

@pytest.mark.parametrize("out, words", [("folder", "is a folder"), ("ts.txt", "'.txt'"),
                                        ("", "empty path"), ("file/ts.parquet", "is a file")])
def test_simulate_out_is_checked_before_simulating(out, words, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "folder").mkdir()
    (tmp_path / "file").write_text("keep")
    monkeypatch.setattr(simulation.Simulation, "__init__",
                        lambda *a, **k: pytest.fail("simulated before checking --out"))
    code, err = _run(["simulate", "--motion", "vertical", "--out", out], capsys)
    assert code == 2 and words in _one_line(err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "folder"]


def _long_table(n_t=50):
    time = np.arange(n_t) / 50.0
    rng = np.random.default_rng(0)
    return timeseries.to_long_table(time, rng.normal(size=n_t), "z",
                                    rng.normal(size=(n_t, 3, 6)), sim_ids=[0])


def test_csv_time_series_is_csv_with_its_metadata_beside_it(tmp_path):
    df = _long_table()
    path = tmp_path / "ts.csv"
    timeseries.write_timeseries(df, path, {"motion": "vertical", "diverged": False})
    text = pd.read_csv(path)                          # pandas' reader: plain CSV
    assert list(text.columns) == ["time", "segment", "dof", "value", "sim"]
    np.testing.assert_array_equal(text["value"].to_numpy(), df["value"].to_numpy())
    meta = json.loads(timeseries.sidecar(path).read_text())
    assert meta["diverged"] == "false" and meta["units"] == "m, rad"
    back, meta = timeseries.read_timeseries(path)
    assert meta["motion"] == "vertical"
    pd.testing.assert_frame_equal(back, df.astype({"sim": np.int64}))
    assert path.read_bytes()[:4] != b"PAR1"           # not Parquet bytes under .csv
    with pytest.raises(ValueError, match="unknown time-series format '.txt'"):
        timeseries.write_timeseries(df, tmp_path / "ts.txt")


def test_gains_reads_a_csv_time_series(tmp_path, capsys):
    path = tmp_path / "ts.csv"
    timeseries.write_timeseries(_long_table(400), path)
    code, err = _run(["gains", path, "--out", tmp_path / "g.parquet", "--nperseg-seconds",
                      "2"], capsys)
    assert code == 0, err
    assert set(pd.read_parquet(tmp_path / "g.parquet")["motion"]) == {"vertical"}


# --- A run the machine cannot hold is refused before it starts. ---------------------------

def test_memory_floor_refuses_a_record_larger_than_the_machine(tmp_path, capsys):
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    huge = settings_lib.SimSettings(duration=1.0e9)
    assert settings_lib.memory_floor(huge) > total
    thesis = settings_lib.SimSettings()                           # 40 s at 1 ms
    assert settings_lib.memory_floor(thesis, 128) < 100 * 2 ** 20
    d = small_sweep("huge", 1)
    d["simulation"]["duration"] = 1.0e9
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(d))
    code, err = _run(["sweep", path, "--out", tmp_path / "out", "--no-report"], capsys)
    line = _one_line(err)
    assert code == 2 and "simulation.duration" in line and "GiB" in line, line
    code, err = _run(["simulate", "--motion", "vertical", "--duration", "1e9", "--out",
                      tmp_path / "ts.parquet"], capsys)
    assert code == 2 and "GiB" in _one_line(err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.yaml"]


# --- Command-line polish. ------------------------------------------------------------------

def _parsers(parser: argparse.ArgumentParser, name: str = "mjx-shm"):
    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub_name, sub in action.choices.items():
                yield from _parsers(sub, f"{name} {sub_name}")


def test_version_is_the_package_version(capsys):
    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    with pytest.raises(SystemExit) as stop:
        cli.main(["--version"])
    assert stop.value.code == 0 and capsys.readouterr().out == f"mjx-shm {version}\n"


def test_every_option_has_help_and_every_command_a_description():
    missing, bare, percent = [], [], []
    for name, parser in _parsers(cli.build_parser()):
        if not parser.description:
            bare.append(name)
        for action in parser._actions:
            if not isinstance(action, argparse._SubParsersAction) and not action.help:
                missing.append(f"{name} {'/'.join(action.option_strings) or action.dest}")
        if "%%" in parser.format_help():
            percent.append(name)
    assert (missing, bare, percent) == ([], [], [])


def test_top_help_is_a_users_description(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    text = capsys.readouterr().out
    assert "commands.py" not in text and "this file" not in text
    assert "mjx-shm COMMAND --help" in text and "sweep" in text


def test_a_usage_error_is_one_line(capsys):
    code, err = _run(["sweep", "x.yaml", "--max-passes", "many"], capsys)
    assert code == 2 and "--max-passes" in _one_line(err) and "mjx-shm sweep --help" in err
    code, err = _run(["no-such-command"], capsys)
    assert code == 2 and "invalid choice" in _one_line(err)


def test_parameter_file_errors_are_bounded(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text(f"Sp: '{'9' * 5000}x'\n")
    with pytest.raises(ValueError) as err:
        params_lib.Params.from_yaml(path, base=params_lib.get_set("thesis_grid"))
    assert "Sp" in str(err.value) and len(str(err.value)) < 300
    with pytest.raises(config_lib.ConfigError, match="aliases"):
        config_lib.load_param_file(_alias_bomb(tmp_path / "bomb.yaml"))
