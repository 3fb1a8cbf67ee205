"""Issue 25's remaining items: an exact `n_evaluated_total` after kills, a one-line error for
a missing GL backend, `mjx-shm plot` saying what it wrote, units and "lower is better" on
criterion surfaces, the known answer of a SYNTHETIC reference in the report, and progress
bars only on a terminal. Fake evaluators only: nothing is simulated."""

import builtins
import ctypes.util
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml

from conftest import SMALL_SWEEP_TARGET, small_sweep
from mjx_shm import cli
from mjx_shm.model import names
from mjx_shm.plot import criterion_surface, make_report
from mjx_shm.search.loop import EvalResult
from mjx_shm.sweep import runner
from mjx_shm.sweep.config import parse_config
from mjx_shm.sweep.runner import run_sweep
from mjx_shm.sweep.store import ResultStore

REPO = Path(__file__).resolve().parents[1]
IDX = names.PARAM_INDEX
DEF = small_sweep("newcomer", 2, start="thesis_initial")
TARGET = SMALL_SWEEP_TARGET


class Killed(BaseException):
    """Stands in for SIGKILL: not a KeyboardInterrupt, so no handler marks anything."""


class Fake:
    """Counts every parameter vector it is sent; `stop_at`: raise `stop` at that call."""

    def __init__(self, stop_at=None, stop=Killed):
        self.stop_at, self.stop, self.calls, self.sent = stop_at, stop, 0, 0

    def evaluate(self, motion, thetas):
        self.calls += 1
        self.sent += len(thetas)          # the simulator has them: a kill now loses them
        if self.calls == self.stop_at:
            raise self.stop
        c = [1 + sum((np.log1p(t[IDX[n]]) - np.log1p(v)) ** 2 for n, v in TARGET.items())
             for t in thetas]
        return EvalResult(np.array(c), np.zeros(len(thetas), bool))

    def fingerprint(self):
        return "fake-newcomer"


def _manifest(out: Path) -> dict:
    return json.loads((out / "sweep.json").read_text())


# --- 1. n_evaluated_total: every evaluation sent to the simulator, kills included. ------

@pytest.fixture
def uninterrupted(tmp_path):
    ev = Fake()
    res = run_sweep(parse_config(DEF), ev, tmp_path / "ref", progress=False)
    assert _manifest(tmp_path / "ref")["n_evaluated_total"] == ev.sent == res.n_evaluated
    return ev.sent


@pytest.mark.parametrize("stop_at, stop", [
    (2, Killed),               # the start's checks: a kill mid-batch
    (5, Killed),               # a grid of pass 1, mid-simulation
    (5, KeyboardInterrupt),    # the same, Ctrl-C (manifest "interrupted")
])
def test_evaluations_a_kill_lost_are_counted(tmp_path, uninterrupted, stop_at, stop):
    out = tmp_path / "run"
    killed = Fake(stop_at=stop_at, stop=stop)
    with pytest.raises(BaseException):
        run_sweep(parse_config(DEF), killed, out, progress=False)
    assert _manifest(out)["n_evaluated_total"] == killed.sent      # on disk before the kill
    resumed = Fake()
    run_sweep(parse_config(DEF), resumed, out, progress=False)
    manifest = _manifest(out)
    assert manifest["status"] == "finished"
    assert manifest["n_evaluated_total"] == killed.sent + resumed.sent
    assert manifest["run_evaluated"] == resumed.sent
    assert manifest["n_evaluated_total"] > uninterrupted     # the lost batch ran twice


def test_a_grid_simulated_but_not_stored_is_counted(tmp_path, uninterrupted, monkeypatch):
    out = tmp_path / "run"
    add_step, calls = ResultStore.add_step, []

    def dies_before_storing(self, step):
        calls.append(step)
        if len(calls) == 2:
            raise Killed                    # the grid came back; the kill beat the write
        add_step(self, step)

    monkeypatch.setattr(ResultStore, "add_step", dies_before_storing)
    killed = Fake()
    with pytest.raises(Killed):
        run_sweep(parse_config(DEF), killed, out, progress=False)
    monkeypatch.setattr(ResultStore, "add_step", add_step)
    lost = len(calls[1].records.keys) - calls[1].n_skipped
    assert lost > 0 and _manifest(out)["n_evaluated_total"] == killed.sent
    resumed = Fake()
    run_sweep(parse_config(DEF), resumed, out, progress=False)
    assert _manifest(out)["n_evaluated_total"] == killed.sent + resumed.sent == \
        uninterrupted + lost


def test_replayed_run_adds_nothing(tmp_path, uninterrupted):
    again = Fake()
    run_sweep(parse_config(DEF), again, tmp_path / "ref", progress=False)
    manifest = _manifest(tmp_path / "ref")
    assert again.sent == 0 and manifest["run_evaluated"] == 0
    assert manifest["n_evaluated_total"] == uninterrupted


def test_counting_evaluator_keeps_evaluate_many_and_the_rest(tmp_path):
    class Many(Fake):
        def evaluate_many(self, requests):
            return [self.evaluate(m, t) for m, t in requests]

        gains_table = "passed through"

    store = ResultStore(tmp_path, definition_hash="h", fingerprint="fake-newcomer",
                        criterion_name="new")
    ev = store.counting(Many())
    assert ev.fingerprint() == "fake-newcomer" and ev.gains_table == "passed through"
    ev.evaluate_many([("vertical", np.zeros((3, 32))), ("lateral", np.zeros((2, 32)))])
    assert _manifest(tmp_path)["n_evaluated_total"] == 5
    assert not hasattr(store.counting(Fake()), "evaluate_many")


# --- 2. A missing GL backend: one line naming MUJOCO_GL, exit 2. ------------------------

def _mujoco_import_fails(monkeypatch, err):
    """`import mujoco` raises `err`, as it does when MUJOCO_GL's library is missing."""
    real = builtins.__import__

    def fake(name, *args, **kwargs):
        if name == "mujoco":
            raise err
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake)


def test_missing_gl_backend_is_one_line(monkeypatch, capsys):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    _mujoco_import_fails(monkeypatch, AttributeError(
        "'NoneType' object has no attribute 'glGetError'"))     # PyOpenGL without libOSMesa
    assert cli.main(["render", "--out", "x.png"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert "MUJOCO_GL=osmesa" in err and "apt-get install libosmesa6" in err
    assert "MUJOCO_GL=egl" in err
    assert "libegl1" in cli.gl_message("egl", RuntimeError("x"))


def test_gl_check_is_silent_without_mujoco_gl(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    _mujoco_import_fails(monkeypatch, AttributeError("x"))
    assert cli.gl_import_error() is None
    monkeypatch.setenv("MUJOCO_GL", "egl")
    assert "MUJOCO_GL=egl" in cli.gl_import_error()
    not_installed = ModuleNotFoundError("No module named 'mujoco'", name="mujoco")
    _mujoco_import_fails(monkeypatch, not_installed)
    assert cli.gl_import_error() is None              # not a GL problem


@pytest.mark.skipif(ctypes.util.find_library("OSMesa") is not None,
                    reason="OSMesa is installed here: osmesa renders")
def test_render_with_osmesa_missing_subprocess(tmp_path):
    run = subprocess.run([sys.executable, "-m", "mjx_shm", "render", "--out",
                          str(tmp_path / "m.png")], capture_output=True, text=True, cwd=REPO,
                         env=os.environ | {"MUJOCO_GL": "osmesa"}, timeout=120)
    assert run.returncode == 2, run.stderr
    assert "Traceback" not in run.stderr and len(run.stderr.strip().splitlines()) == 1
    assert "MUJOCO_GL=osmesa" in run.stderr and "libosmesa6" in run.stderr
    assert not (tmp_path / "m.png").exists()


def test_renderer_without_a_context_is_one_line(monkeypatch, capsys, tmp_path):
    import mujoco

    def no_context(*args, **kwargs):
        raise mujoco.FatalError("gladLoadGL error")

    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setattr(mujoco, "Renderer", no_context)
    assert cli.main(["render", "--out", str(tmp_path / "m.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "MUJOCO_GL=egl" in err and "gladLoadGL" in err


def test_render_without_any_backend_is_one_line(monkeypatch, capsys, tmp_path):
    # No MUJOCO_GL: render tries egl, then osmesa, each in a child; both fail here.
    def child(argv, env, **kwargs):
        return subprocess.CompletedProcess(argv, 2, "", f"mjx-shm: error: MUJOCO_GL="
                                           f"{env['MUJOCO_GL']}: MuJoCo cannot load it\n")

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(subprocess, "run", child)
    assert cli.main(["render", "--out", str(tmp_path / "m.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "MUJOCO_GL=egl" in err and "MUJOCO_GL=osmesa" in err
    assert "libosmesa6" in err and "libegl1" in err


def test_render_options_have_help():
    sub = next(a for a in cli.build_parser()._actions if a.dest == "command")
    text = sub.choices["render"].format_help()
    for flag, words in (("--width", "pixels"), ("--height", "pixels"), ("--camera", "camera")):
        action = next(a for a in sub.choices["render"]._actions if flag in a.option_strings)
        assert action.help and words in action.help, flag
    assert "front_left" in text


# --- 3-5. plot output, surface labels, the known answer. --------------------------------

@pytest.fixture(scope="module")
def results(tmp_path_factory):
    root = tmp_path_factory.mktemp("newcomer")
    (root / "s.yaml").write_text(yaml.safe_dump(DEF))
    out = root / "out"
    run_sweep(parse_config(DEF), Fake(), out, progress=False)
    shutil.copy(root / "s.yaml", out / "sweep.yaml")
    return out


def test_plot_says_what_it_wrote(results, tmp_path, capsys):
    out = tmp_path / "r"
    shutil.copytree(results, out)
    assert cli.main(["plot", str(out)]) == 0
    line = capsys.readouterr().out.strip()
    n = len(list((out / "plots").glob("*.png")))
    assert line == (f"wrote {out / 'report.md'} and {n} figures in {out / 'plots'} "
                    f"(4 criterion surfaces, criterion history)")


def test_surface_axes_have_units_and_say_lower_is_better(results):
    nodes = pd.read_parquet(results / "nodes.parquet")
    fig = criterion_surface(nodes, 1, 0)                # Sp (N/m) / Ds (N s/m)
    heat, bar, surf = fig.axes                          # heat map, its colour bar, 3-D
    assert heat.get_xlabel() == "Ds [N s/m] (damping axis)"
    assert heat.get_ylabel() == "Sp [N/m] (stiffness axis)"
    assert bar.get_ylabel() == "criterion new (lower is better)"
    assert "[N s/m]" in surf.get_xlabel() and "[N/m]" in surf.get_ylabel()
    assert "lower is better" in surf.get_zlabel()
    fig = criterion_surface(nodes, 1, 1)                # Swx (N m/rad) / Dwx (N m s/rad)
    assert fig.axes[0].get_xlabel() == "Dwx [N m s/rad] (damping axis)"
    assert fig.axes[0].get_ylabel() == "Swx [N m/rad] (stiffness axis)"


def test_report_shows_the_known_answer_of_a_synthetic_reference(results, tmp_path):
    out = tmp_path / "r"
    shutil.copytree(results, out)
    text = make_report(out, surfaces="none").read_text()
    assert "known answer (SYNTHETIC, thesis_grid)" in text and "**known answer**" in text
    # thesis_grid (Table 4-1 outcome): Sp 95000, Ds 750, Swx 500, Dwx 0
    assert "| Sp | N/m | 80000 | 95000 | yes | 95000 | 1 |" in text
    assert "| Swx | N m/rad | 10000 | 500 | yes | 500 | 1 |" in text
    assert "| Dwx | N m s/rad | 10 | 10 |  | 0 |  |" in text
    tuned_table = text.split("## Tuned parameters")[1].split("## ")[0]
    assert "| Sto |" not in tuned_table                 # only the parameters the sweep tuned


def test_known_answer_from_a_synthetic_reference_table(results, tmp_path):
    out = tmp_path / "r"
    shutil.copytree(results, out)
    d = yaml.safe_load((out / "sweep.yaml").read_text())
    d["reference"] = {"file": "elsewhere/ref.parquet"}
    (out / "sweep.yaml").write_text(yaml.safe_dump(d))
    table = pa.table({"a": [1]}).replace_schema_metadata(
        {"synthetic": "true", "params": "thesis_initial"})
    pq.write_table(table, out / "reference.parquet")
    text = make_report(out, surfaces="none").read_text()
    assert "known answer (SYNTHETIC, thesis_initial)" in text
    (out / "reference.parquet").unlink()               # measured: no known answer
    text = make_report(out, surfaces="none").read_text()
    assert "known answer" not in text and "SYNTHETIC" not in text


# --- 6. Progress bars only on a terminal. -----------------------------------------------

@pytest.mark.parametrize("tty, flag, expected", [
    (False, [], False), (True, [], True), (True, ["--no-progress"], False)])
def test_progress_only_on_a_terminal(tmp_path, monkeypatch, tty, flag, expected):
    seen = {}

    def fake_run_sweep(config, restart=False, progress=True, **_):
        seen["progress"] = progress

    (tmp_path / "s.yaml").write_text(yaml.safe_dump(DEF))
    monkeypatch.setattr(runner, "run_sweep", fake_run_sweep)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: tty, raising=False)
    code = cli.main(["sweep", str(tmp_path / "s.yaml"), "--out", str(tmp_path / "o"),
                     "--no-report", *flag])
    assert code == 0 and seen["progress"] is expected


def test_redirected_log_has_no_escape_sequences(tmp_path, monkeypatch, capsys):
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(DEF))
    monkeypatch.setattr(runner, "build_default_evaluator", lambda cfg: Fake())
    assert cli.main(["sweep", str(tmp_path / "s.yaml"), "--out", str(tmp_path / "o"),
                     "--no-report"]) == 0
    err = capsys.readouterr().err
    assert "pass 1 step 0" in err                 # the log itself did come through
    assert "\r" not in err and "\x1b[" not in err and "node/s" not in err


@pytest.mark.parametrize("host_handler", [logging.NullHandler, logging.StreamHandler])
def test_cli_log_reaches_stderr_whatever_the_host_installed(tmp_path, monkeypatch, capsys,
                                                          host_handler):
    """A host process (a notebook, a runner) that configured the root logger before calling
    the CLI still gets the CLI's log on stderr: the CLI configures the package's logger."""
    root = logging.getLogger()
    handler = host_handler()
    root.addHandler(handler)
    try:
        (tmp_path / "s.yaml").write_text(yaml.safe_dump(DEF))
        monkeypatch.setattr(runner, "build_default_evaluator", lambda cfg: Fake())
        assert cli.main(["sweep", str(tmp_path / "s.yaml"), "--out", str(tmp_path / "o"),
                         "--no-report"]) == 0
    finally:
        root.removeHandler(handler)
    assert "pass 1 step 0" in capsys.readouterr().err
