"""Ctrl-C and SIGTERM are honoured at any instant (issue 32): one line, exit 130 (SIGINT) or
143 (SIGTERM), a sweep's manifest "interrupted" once it has one, never a traceback, never a
run that goes on, the plot report included.

Reference: POSIX shells report a process ended by signal N as 128 + N (130, 143); CPython's
documented behaviour that an exception raised in a gc callback is passed to
`sys.unraisablehook` and dropped (the control case below shows it).

Cost: the subprocess cases start the real entry point, `python -m mjx_shm sweep`, where the
handler must be in place before the heavy imports, and signal it 0.2-3 s after its start:
each instant lands in another phase of the start-up (the stages' imports, JAX's, MuJoCo's,
the native backend's), so they cannot be made shorter; ~15 s in all on 2 cores.
"""

import gc
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from conftest import QuadraticEvaluator, small_sweep
from mjx_shm import cli, interrupt
from mjx_shm.plot import commands as plot_commands
from mjx_shm.sweep import commands as sweep_commands, runner

REPO = Path(__file__).resolve().parents[1]
LOG_LINE = re.compile(r"\d\d:\d\d:\d\d\.\d{3} ")      # console.FORMAT's time stamp
EXIT_DEADLINE_S = 60.0          # a signalled process must have ended within this

# A real sweep on the native backend, long enough never to end before its signal.
TINY = {
    "name": "tiny",
    "reference": {"synthetic": {"params": "thesis_grid", "seed": 0, "noise": 0.0}},
    "simulation": {"timestep": 0.001, "duration": 8.0, "sample_rate": 50.0,
                   "settle_time": 0.5, "backend": "native"},
    "pairs": [{"motion": "vertical", "params": ["Sp", "Ds"],
               "grid": {"Sp": {"values": [65000, 80000, 95000]},
                        "Ds": {"values": [0, 750, 1500]}}}],
    "loop": {"strategy": "pairwise", "max_passes": 2, "abs_tol": None, "rel_tol": None},
    "identify": False,
}




# --- The handler: nothing swallows the exception. ----------------------------------------

@pytest.fixture
def sigint_raises():
    """SIGINT handled as at a terminal (a suite run in the background may inherit it
    ignored, and `interrupt.handled` leaves an ignored signal ignored)."""
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, old)


def _collect_with_signal_in_callback() -> list:
    """gc.collect() with a callback in which SIGINT arrives (as JAX's `_xla_gc_callback`
    runs at every collection): Python runs the handler inside that callback."""
    hits = []

    def callback(phase, info):
        if phase == "start" and not hits:
            hits.append(phase)
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):        # bytecodes: the handler runs between two of them
                pass

    gc.callbacks.append(callback)
    try:
        gc.collect()
    finally:
        gc.callbacks.remove(callback)
    return hits


def test_control_a_gc_callback_swallows_a_plain_keyboard_interrupt(sigint_raises, monkeypatch):
    dropped = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: dropped.append(u.exc_type))
    assert _collect_with_signal_in_callback()           # returned: the interrupt was lost
    assert dropped == [KeyboardInterrupt]


def test_an_interrupt_in_a_gc_callback_is_raised_after_it(sigint_raises, monkeypatch):
    dropped = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: dropped.append(u.exc_type))
    with interrupt.handled():
        with pytest.raises(interrupt.Interrupted):
            _collect_with_signal_in_callback()
            time.sleep(5)                # the signal, delivered again, ends this sleep
        assert interrupt.received() == signal.SIGINT
    assert dropped == []
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler   # restored


def test_a_library_error_made_of_the_interrupt_is_reported_as_one(sigint_raises, capsys,
                                                                 monkeypatch):
    """pybind11 turns a KeyboardInterrupt in a module's initialisation into ImportError
    "initialization failed" (as `import mujoco._specs` did at 0.5 s)."""
    def build_parser():
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)
        except KeyboardInterrupt:
            raise ImportError("initialization failed") from None

    monkeypatch.setattr(cli, "build_parser", build_parser)
    assert cli.main(["sweep", "x.yaml"]) == 130
    assert capsys.readouterr().err == "mjx-shm sweep: interrupted\n"


def test_an_interrupt_a_library_swallows_is_raised_again(sigint_raises):
    """trimesh (imported by `mujoco.mjx`) catches BaseException around scipy's import and
    goes on: the watchdog delivers the signal again, and it is raised after the swallow."""
    with interrupt.handled():
        t0 = time.monotonic()
        with pytest.raises(interrupt.Interrupted):
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(5)
            except BaseException:       # as `except BaseException as E: wrapped = E`
                pass
            time.sleep(5)               # the delivery again ends this sleep
        assert time.monotonic() - t0 < 2.5
        interrupt.acknowledge()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_cleanup_after_the_interrupt_runs_undisturbed(sigint_raises):
    """While the interrupt is being handled (its `except` block, a `finally`, an error made
    of it), the watchdog's deliveries raise nothing; a second signal from outside does."""
    cleaned = []
    with interrupt.handled():
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)
        except interrupt.Interrupted:
            try:
                raise ValueError("a library's error made of it")
            except ValueError:
                time.sleep(12 * interrupt.RETRY_S)      # a dozen deliveries
            time.sleep(6 * interrupt.RETRY_S)
            cleaned.append("done")
            with pytest.raises(interrupt.Interrupted):
                os.kill(os.getpid(), signal.SIGINT)        # Ctrl-C twice: now
                time.sleep(5)
        interrupt.acknowledge()
        time.sleep(4 * interrupt.RETRY_S)                  # acknowledged: no more
    assert cleaned == ["done"]


def test_a_command_that_returned_after_a_swallowed_interrupt_reports_it(capsys,
                                                                       monkeypatch,
                                                                       sigint_raises):
    """Where a library swallowed the signal and the command ended before the watchdog's
    next delivery, the exit status is still 128 + the signal, with one line."""
    def command(args):
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
        except BaseException:
            pass
        return 0

    class Parser:
        def parse_args(self, argv):
            return type("Args", (), {"command": "sweep", "func": staticmethod(command)})()

    monkeypatch.setattr(cli, "build_parser", Parser)
    assert cli.main(["sweep", "x.yaml"]) == 143
    assert capsys.readouterr().err == "mjx-shm sweep: interrupted\n"


# --- The entry point at several instants. ------------------------------------------------

def _handler_installed(pid: int) -> bool:
    """Whether the process catches SIGTERM (/proc's SigCgt): `interrupt.handled` installs
    it, after the interpreter's start-up."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("SigCgt:"):
                    return bool(int(line.split()[1], 16) & (1 << (signal.SIGTERM - 1)))
    except OSError:
        pass
    return False


@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="reads /proc's SigCgt")
@pytest.mark.parametrize("sig, at", [(signal.SIGINT, 0.2), (signal.SIGINT, 0.5),
                                     (signal.SIGINT, 1.0), (signal.SIGINT, 2.0),
                                     (signal.SIGTERM, 0.3), (signal.SIGTERM, 3.0)])
def test_sweep_signalled_during_its_start(sig, at, tmp_path, sigint_raises):
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(TINY))
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "mjx_shm", "sweep", str(path), "--out", str(out),
         "--no-progress"], cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True, env=os.environ | {"PYTHONPATH": str(REPO)})   # SIGINT as at a terminal:
    # this process handles it (`sigint_raises`), so the child starts with the default
    t0 = time.monotonic()
    # the instant, or later where the interpreter itself has not started the CLI by then
    # (a loaded machine): no program can handle a signal before its own code runs
    while not _handler_installed(proc.pid) and proc.poll() is None:
        time.sleep(0.002)
    time.sleep(max(0.0, at - (time.monotonic() - t0)))
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=EXIT_DEADLINE_S)
    assert proc.returncode == 128 + sig, err
    lines = [x for x in err.splitlines() if not LOG_LINE.match(x)]
    assert len(lines) == 1 and lines[0].startswith("mjx-shm sweep: interrupted"), err
    assert "Traceback" not in err and "Exception ignored" not in err
    if (out / "sweep.json").exists():
        assert json.loads((out / "sweep.json").read_text())["status"] == "interrupted"


# --- During the report. ------------------------------------------------------------------

def test_interrupt_during_the_report(tmp_path, monkeypatch, capsys):
    written = []

    def report(out):                     # two figures of ten, then Ctrl-C
        for k in range(10):
            if k == 2:
                raise interrupt.Interrupted()
            written.append(k)

    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(small_sweep("report", 1)))
    monkeypatch.setattr(runner, "build_default_evaluator", lambda cfg: QuadraticEvaluator("fake-interrupts"))
    # the plot stage's report step, as `plot.commands.register` adds it to the sweep's
    monkeypatch.setattr(sweep_commands, "AFTER_SWEEP", [])
    monkeypatch.setattr(plot_commands, "_report_after_sweep", report)
    args = ["sweep", str(path), "--out", str(tmp_path / "out"), "--no-progress"]
    assert cli.main(args) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("mjx-shm sweep: interrupted: the results are saved in ")
    assert "report is not complete" in err and "mjx-shm plot" in err
    manifest = json.loads((tmp_path / "out" / "sweep.json").read_text())
    assert (manifest["status"], manifest["interrupted_during"], manifest["report"]) == (
        "interrupted", "report", "pending")
    assert written == [0, 1]
    # the same command again: the stored search replayed, the report written this time
    monkeypatch.setattr(sweep_commands, "AFTER_SWEEP", [])
    monkeypatch.setattr(plot_commands, "_report_after_sweep", written.append)
    assert cli.main(args) == 0
    assert written == [0, 1, tmp_path / "out"]
    manifest = json.loads((tmp_path / "out" / "sweep.json").read_text())
    assert (manifest["status"], manifest["report"]) == ("finished", "written")
    assert "interrupted_during" not in manifest
