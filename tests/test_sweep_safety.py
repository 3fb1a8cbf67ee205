"""A sweep that never lies and never loses (issue 25): bad inputs refused before anything is
written, one writer per output folder, SIGTERM/SIGKILL/Ctrl-C leave resumable results and no
live worker processes.

Fast: the sweeps here use a fake evaluator (a quadratic, optionally slowed down); only the
orphan test starts real MuJoCo C workers (spawned, ~3 s each to import).
"""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from conftest import SMALL_SWEEP_TARGET, QuadraticEvaluator, small_sweep
from mjx_shm import cli
from mjx_shm.criterion import reference as reference_lib
from mjx_shm.model import names
from mjx_shm.sweep import config as config_lib, runner
from mjx_shm.sweep.lock import LOCK_NAME, FolderLock, FolderLocked

ORPHAN_DEADLINE_S = 10.0      # the "no process of it is alive 10 s later"
START_DEADLINE_S = 60.0       # a subprocess must reach its first grid within this
REPO = Path(__file__).resolve().parents[1]

DEF = small_sweep("safety", 3)
TARGET = SMALL_SWEEP_TARGET

# The fake evaluator as source: the subprocess sweeps below import it from a file.
FAKE = '''
import time
import numpy as np
from mjx_shm.model import names
from mjx_shm.search.loop import EvalResult

TARGET = %r

class Fake:
    def __init__(self, delay=0.0):
        self.delay = delay

    def evaluate(self, motion, thetas):
        time.sleep(self.delay)
        c = [1 + sum((np.log1p(t[names.PARAM_INDEX[n]]) - np.log1p(v)) ** 2
                     for n, v in TARGET.items()) for t in thetas]
        return EvalResult(np.array(c), np.zeros(len(thetas), bool))

    def fingerprint(self):
        return "fake"
''' % (TARGET,)


Fake = QuadraticEvaluator


def _write(path, definition):
    path.write_text(yaml.safe_dump(definition, sort_keys=False))
    return path


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _cli(args, monkeypatch, capsys):
    monkeypatch.setattr(runner, "build_default_evaluator", lambda cfg: Fake())
    code = cli.main(["sweep", *map(str, args), "--no-progress", "--no-report"])
    return code, capsys.readouterr().err


@pytest.fixture
def finished(tmp_path, monkeypatch, capsys):
    """A finished fake sweep in tmp_path/out and its definition file."""
    path = _write(tmp_path / "s.yaml", DEF)
    code, _ = _cli([path, "--out", tmp_path / "out"], monkeypatch, capsys)
    assert code == 0
    return path, tmp_path / "out"


# --- Bad inputs: exit 2, one line naming the key or file, nothing written. ---------------

def _edit(d, **kw):
    d = json.loads(json.dumps(d))
    for k, v in kw.items():
        d[k] = v
    return d


def _partial_reference(tmp_path):
    """A reference file with vertical and fore-aft gains only (no lateral)."""
    f = np.arange(0.1, 12.01, 0.1)
    rows = [{"motion": m, "segment": s, "dof": dof, "freq_hz": x, "gain": 1.0}
            for m in ("vertical", "fore_aft") for s in names.RESPONSE_SEGMENTS
            for dof in names.DOFS for x in f]
    path = tmp_path / "partial.csv"
    pd.DataFrame(rows).to_csv(path, index=False)
    return path


BAD = {
    "duplicate key": (lambda t: (t / "s.yaml").write_text(
        yaml.safe_dump(DEF) + "name: again\n"), ["duplicate key 'name'", "s.yaml"]),
    "not UTF-8": (lambda t: (t / "s.yaml").write_bytes(
        yaml.safe_dump(DEF).encode() + b"# caf\xe9\n"), ["s.yaml", "not UTF-8"]),
    "too large": (lambda t: (t / "s.yaml").write_text(
        yaml.safe_dump(DEF) + "#" * (config_lib.MAX_YAML_BYTES + 1) + "\n"),
        ["s.yaml", "larger than"]),
    "too many nodes": (lambda t: _write(t / "s.yaml", _edit(DEF, pairs=[
        {"motion": "vertical", "params": ["Sp", "Ds"],
         "grid": {"Sp": {"lower": 0, "upper": 2e6, "resolution": 1},
                  "Ds": {"lower": 0, "upper": 1000, "resolution": 1}}}])),
        ["s.yaml", "pairs", "max_nodes", "--force"]),
    "axis too long": (lambda t: _write(t / "s.yaml", _edit(DEF, pairs=[
        {"motion": "vertical", "params": ["Sp", "Ds"],
         "grid": {"Sp": {"lower": 0, "upper": 1e6, "resolution": 1e-6}, "Ds": "table"}}])),
        ["pairs[0].grid.Sp.resolution", "per axis"]),
    "table too fine": (lambda t: _write(t / "s.yaml", _edit(DEF, pairs=[
        {"motion": "vertical", "params": ["Sp", "Ds"], "grid": {"table": 10 ** 6}}])),
        ["pairs[0].grid.table", "finer"]),
    "reference lacks a motion": (lambda t: _write(t / "s.yaml", _edit(
        DEF, reference={"file": str(_partial_reference(t))})),
        ["reference.file", "partial.csv", "motion=lateral"]),
    "timestep too long": (lambda t: _write(t / "s.yaml", _edit(
        DEF, simulation={"timestep": 1.0, "sample_rate": 50.0})), ["simulation.timestep", "1 s"]),
    "duration too short": (lambda t: _write(t / "s.yaml", _edit(
        DEF, simulation={"duration": 0.5, "sample_rate": 50.0})),
        ["simulation.duration", "fade-in"]),
    "output is a file": (lambda t: (_write(t / "s.yaml", _edit(DEF, output=str(t / "out"))),
                                    (t / "out").write_text("keep me"))[0],
                         ["output folder", "is a file"]),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_exits_2_naming_it_and_writes_nothing(case, tmp_path, monkeypatch, capsys):
    make, words = BAD[case]
    make(tmp_path)
    before = _snapshot(tmp_path)
    monkeypatch.chdir(tmp_path)                 # the default output folder would be here
    monkeypatch.setattr(runner, "build_default_evaluator",
                        lambda cfg: pytest.fail("an evaluator was built for bad input"))
    code = cli.main(["sweep", str(tmp_path / "s.yaml"), "--no-progress", "--no-report"])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    assert _snapshot(tmp_path) == before


def test_short_duration_warns_of_coarse_bins(tmp_path, caplog):
    config = config_lib.parse_config(_edit(DEF, simulation={"duration": 3.0,
                                                            "sample_rate": 50.0}))
    runner.preflight(config, tmp_path / "out")
    assert "0.67 Hz frequency bins" in caplog.text
    assert not (tmp_path / "out").exists()


def test_force_lifts_the_node_limit(tmp_path, monkeypatch):
    d = _edit(DEF, max_nodes=4)
    with pytest.raises(config_lib.ConfigError, match="max_nodes 4"):
        config_lib.parse_config(d)
    assert config_lib.parse_config(d, force=True).n_nodes == 12
    assert config_lib.parse_config(_edit(DEF, max_nodes=12)).n_nodes == 12


def test_refused_runs_leave_a_finished_folder_unchanged(finished, tmp_path, monkeypatch,
                                                        capsys):
    path, out = finished
    before = _snapshot(out)
    changed = _write(tmp_path / "changed.yaml", _edit(DEF, simulation={"duration": 8.0,
                                                                       "sample_rate": 50.0}))
    code, err = _cli([changed, "--out", out], monkeypatch, capsys)
    assert code == 2 and "different sweep definition" in err
    assert _snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["changed.yaml", "out", "s.yaml"]


# --- One writer per folder. --------------------------------------------------------------

def _holder(folder: Path):
    """A live process holding `folder`'s lock (another sweep, as far as the lock can tell)."""
    code = textwrap.dedent(f"""
        import sys, time
        from mjx_shm.sweep.lock import FolderLock
        FolderLock({str(folder)!r}).acquire()
        print("locked", flush=True)
        time.sleep(120)
    """)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "locked"
    return p


def test_second_writer_and_restart_are_refused_then_stale_lock_taken_over(
        finished, tmp_path, monkeypatch, capsys):
    path, out = finished
    holder = _holder(out)
    try:
        before = _snapshot(out)
        for extra in ([], ["--restart"]):
            code, err = _cli([path, "--out", out, *extra], monkeypatch, capsys)
            assert code == 2 and "in use by another sweep" in err, err
            assert f"pid {holder.pid}" in err
            assert _snapshot(out) == before
        assert not [p for p in tmp_path.iterdir() if ".old-" in p.name]   # not moved aside
    finally:
        holder.kill()
        holder.wait()
    # The holder died without releasing: its lock file stays, the lock is free.
    assert (out / LOCK_NAME).exists()
    code, err = _cli([path, "--out", out, "--max-passes", "4"], monkeypatch, capsys)
    assert code == 0, err
    assert json.loads((out / "sweep.json").read_text())["status"] == "finished"
    assert not (out / LOCK_NAME).exists()          # released at the end


def test_lock_in_process(tmp_path):
    with FolderLock(tmp_path):
        with pytest.raises(FolderLocked, match=f"pid {os.getpid()}"):
            FolderLock(tmp_path).acquire()
    with FolderLock(tmp_path):                      # released: free again
        pass


# --- Signals: SIGTERM, SIGINT, SIGKILL of a sweep process. -------------------------------

def _sweep_process(tmp_path, delay, *extra):
    """`mjx-shm sweep` in a subprocess, with the slowed fake evaluator."""
    (tmp_path / "fake_eval.py").write_text(FAKE)
    path = _write(tmp_path / "s.yaml", DEF)
    code = textwrap.dedent(f"""
        import signal, sys
        # Ctrl-C as at a terminal: a suite started in the background by a non-interactive
        # shell passes SIGINT on ignored, and Python then never raises KeyboardInterrupt.
        signal.signal(signal.SIGINT, signal.default_int_handler)
        sys.path.insert(0, {str(tmp_path)!r})
        from fake_eval import Fake
        from mjx_shm import cli
        from mjx_shm.sweep import runner
        runner.build_default_evaluator = lambda cfg: Fake({delay})
        sys.exit(cli.main(sys.argv[1:]))
    """)
    args = [sys.executable, "-c", code, "sweep", str(path), "--out", str(tmp_path / "out"),
            "--no-report", *extra]
    return subprocess.Popen(args, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            cwd=REPO)


def _wait_for_grids(out: Path, n: int, proc) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < START_DEADLINE_S:
        try:
            if json.loads((out / "sweep.json").read_text()).get("grids_done", 0) >= n:
                return
        except (OSError, ValueError):
            pass
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    pytest.fail("the sweep did not get going")


def _reference_run(tmp_path) -> pd.DataFrame:
    from mjx_shm.sweep.runner import run_sweep

    run_sweep(config_lib.parse_config(DEF), Fake(), tmp_path / "ref", progress=False)
    return pd.read_parquet(tmp_path / "ref" / "nodes.parquet")


def _same_nodes(a: pd.DataFrame, b: pd.DataFrame) -> None:
    key = ["pass", "step", "node", "motion"]
    a, b = (x.sort_values(key).reset_index(drop=True) for x in (a, b))
    pd.testing.assert_frame_equal(a, b)


@pytest.mark.parametrize("sig, code, words", [
    (signal.SIGTERM, 143, "interrupted by SIGTERM"),
    (signal.SIGINT, 130, "interrupted: finished grids are saved"),
    (signal.SIGKILL, -9, None),
])
def test_signal_then_resume_gives_the_uninterrupted_result(sig, code, words, tmp_path):
    proc = _sweep_process(tmp_path, 0.3)
    out = tmp_path / "out"
    # After the first grid: the pass's second grid still has a slowed evaluation ahead, so
    # the signal lands mid-run.
    _wait_for_grids(out, 1, proc)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == code, err
    status = json.loads((out / "sweep.json").read_text())["status"]
    if words is not None:
        assert status == "interrupted"
        assert words in err and "Traceback" not in err, err
        lines = [x for x in err.splitlines() if x.startswith("mjx-shm sweep:")]
        assert len(lines) == 1, err
    else:
        assert status == "running"           # nothing can run after SIGKILL; resume mends it
    resumed = _sweep_process(tmp_path, 0.0)
    _, err = resumed.communicate(timeout=60)
    assert resumed.returncode == 0, err
    assert json.loads((out / "sweep.json").read_text())["status"] == "finished"
    assert not list(out.glob(".*.tmp-*"))
    _same_nodes(pd.read_parquet(out / "nodes.parquet"), _reference_run(tmp_path))


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().split(")")[-1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc for the worker pids")
def test_mujoco_workers_die_with_their_parent(tmp_path):
    # The MuJoCo C backend with two workers busy on 30 s runs; the parent is then SIGKILLed
    # (nothing of it runs after that: the workers must notice by themselves).
    code = textwrap.dedent("""
        import os, sys, threading
        import numpy as np
        from mjx_shm.model import params
        from mjx_shm.simulate.engines import mujoco_pool
        from mjx_shm.simulate.settings import SimSettings
        settings = SimSettings(duration=30.0, sample_rate=50.0, settle_time=0.5)
        pool = mujoco_pool.MujocoC(settings.sim_config(), workers=2)
        theta = params.get_set("thesis_initial").to_array()
        threading.Thread(target=pool.simulate, daemon=True, args=(
            np.stack([theta] * 4), [settings.signal("vertical")], np.zeros(4, int))).start()
        import time
        while len(pool.worker_pids()) < 2:
            time.sleep(0.05)
        print(" ".join(str(p) for p in pool.worker_pids()), flush=True)
        time.sleep(120)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                            cwd=tmp_path)
    workers = [int(p) for p in proc.stdout.readline().split()]
    assert len(workers) == 2 and all(_alive(p) for p in workers)
    workers += [p for p in _children(proc.pid) if p not in workers]   # + resource tracker
    time.sleep(1.0)                  # the workers are inside their first job now
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    t0 = time.monotonic()
    while any(_alive(p) for p in workers) and time.monotonic() - t0 < ORPHAN_DEADLINE_S:
        time.sleep(0.1)
    assert not [p for p in workers if _alive(p)]
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
