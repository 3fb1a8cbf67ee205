"""Nothing outside a sweep's output folder is written through a link, and a sweep writes only
into its own kind of folder (issue 32): the lock is a regular file opened without following
links; a folder of other files, `--out ""`, a dangling link and dropping stored passes are
refused before anything is written (the last unless --force); `--restart` never renames a
folder that is not a sweep's; a full disk ends a run with one line and status "failed", and
the same command then resumes to the uninterrupted result.

Reference: the uninterrupted run of the same definition (its nodes table); the bytes of the
files a link points at, before and after.

Fast: a fake evaluator (a quadratic), nothing simulated.
"""

import errno
import json
import os
from pathlib import Path

import pandas as pd
import pytest
import yaml

from conftest import QuadraticEvaluator, small_sweep
from mjx_shm import cli
from mjx_shm.sweep import config as config_lib, runner, store as store_lib
from mjx_shm.sweep.lock import LOCK_NAME, FolderLock, FolderLocked

DEF = small_sweep("folders", 3)


def Fake():
    return QuadraticEvaluator("fake-folders")


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): (os.readlink(p) if p.is_symlink() else p.read_bytes())
            for p in sorted(folder.rglob("*")) if p.is_file() or p.is_symlink()}


def _status(out: Path) -> dict:
    return json.loads((out / "sweep.json").read_text())


@pytest.fixture
def sweep(tmp_path, monkeypatch, capsys):
    """`mjx-shm sweep` in-process with the fake evaluator: (exit status, stderr)."""
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(DEF))
    monkeypatch.setattr(runner, "build_default_evaluator", lambda cfg: Fake())

    def run(*extra):
        code = cli.main(["sweep", str(path), "--no-progress", "--no-report",
                         *map(str, extra)])
        return code, capsys.readouterr().err
    return run


def _refused(code, err, *words):
    line = err.strip().splitlines()[-1]
    assert code == 2 and "Traceback" not in err, err
    assert line.startswith("mjx-shm sweep: error: "), err
    for w in words:
        assert w in line, (w, line)


# --- The lock. ---------------------------------------------------------------------------

def test_a_planted_lock_link_is_refused_and_its_target_untouched(tmp_path, sweep):
    thesis = tmp_path / "thesis.tex"
    thesis.write_text("years of work")
    out = tmp_path / "out"
    out.mkdir()
    (out / LOCK_NAME).symlink_to(thesis)
    code, err = sweep("--out", out)
    _refused(code, err, str(out / LOCK_NAME), "symbolic link")
    assert thesis.read_text() == "years of work"
    assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]


def test_a_lock_that_is_not_a_regular_file_is_refused(tmp_path):
    os.mkfifo(tmp_path / LOCK_NAME)
    with pytest.raises(FolderLocked, match="not a regular file"):
        FolderLock(tmp_path).acquire()


# --- Which folders a sweep writes into. ---------------------------------------------------

def test_a_folder_of_other_files_is_refused_and_never_moved_aside(tmp_path, sweep):
    out = tmp_path / "papers"
    out.mkdir()
    (out / "thesis.tex").write_text("years of work")
    before = _snapshot(tmp_path)
    for extra in ([], ["--restart"]):
        code, err = sweep("--out", out, *extra)
        _refused(code, err, str(out), "not a sweep's output folder", "thesis.tex")
        assert _snapshot(tmp_path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["papers", "s.yaml"]


@pytest.mark.parametrize("out, words", [("", "empty path"), (".", "not a sweep's")])
def test_the_current_folder_is_not_a_default(out, words, tmp_path, sweep, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err = sweep("--out", out)
    _refused(code, err, words)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.yaml"]


def test_a_dangling_link_as_out_is_one_line(tmp_path, sweep):
    (tmp_path / "out").symlink_to(tmp_path / "missing")
    code, err = sweep("--out", tmp_path / "out")
    _refused(code, err, "is a link to", "does not exist")
    assert not (tmp_path / "missing").exists()


def test_what_a_sweep_writes_before_its_manifest_is_its_own(tmp_path, sweep):
    """An interrupted start leaves the lock, the synthetic reference's cache or a temporary
    file: the folder is still the sweep's."""
    out = tmp_path / "out"
    out.mkdir()
    for name in (store_lib.BEFORE_MANIFEST[1], ".sweep.json.tmp-123", "identify"):
        (out / name).write_text("")
    code, err = sweep("--out", out)
    assert code == 0, err
    assert _status(out)["status"] == "finished"


def test_the_reference_cache_name_is_the_evaluators():
    from mjx_shm.search import evaluate

    assert evaluate.SYNTHETIC_REFERENCE in store_lib.BEFORE_MANIFEST


# --- Stored passes are not dropped without --force. ---------------------------------------

def test_dropping_stored_passes_needs_force(tmp_path, sweep):
    out = tmp_path / "out"
    assert sweep("--out", out)[0] == 0
    assert _status(out)["passes_done"] == 3
    before = _snapshot(out)
    code, err = sweep("--out", out, "--max-passes", 1)
    _refused(code, err, "holds 3 passes", "passes 2-3", "--force")
    assert _snapshot(out) == before
    code, err = sweep("--out", out, "--max-passes", 2, "--force")
    assert code == 0, err
    assert sorted(pd.read_parquet(out / "passes.parquet")["pass"]) == [0, 1, 2]
    assert sweep("--out", out, "--max-passes", 3)[0] == 0          # more passes: extended


# --- Links inside a sweep's folder are replaced, never written through. -------------------

def test_links_in_the_folder_are_replaced_not_followed(tmp_path, sweep):
    out = tmp_path / "out"
    assert sweep("--out", out, "--max-passes", 1, "--force")[0] == 0
    outside = {name: tmp_path / f"outside_{name}" for name in ("params.yaml", "tmp")}
    for path in outside.values():
        path.write_text("years of work")
    (out / "params.yaml").unlink()
    (out / "params.yaml").symlink_to(outside["params.yaml"])
    # what `files.atomic_write` of sweep.json by this process would write first
    (out / f".sweep.json.tmp-{os.getpid()}").symlink_to(outside["tmp"])
    code, err = sweep("--out", out, "--max-passes", 2)
    assert code == 0, err
    assert all(p.read_text() == "years of work" for p in outside.values())
    assert not (out / "params.yaml").is_symlink() and "Sp:" in (out / "params.yaml").read_text()
    assert not list(out.glob(".*.tmp-*"))


# --- A full disk. ------------------------------------------------------------------------

def test_a_full_disk_is_one_line_status_failed_and_resumes(tmp_path, sweep, monkeypatch):
    out = tmp_path / "out"
    writes = {"n": 0}
    real_to_parquet, real_write_text = pd.DataFrame.to_parquet, Path.write_text

    def no_space(*args, **kwargs):
        raise OSError(errno.ENOSPC, "Error writing bytes to file. Detail: [errno 28] No "
                                    "space left on device")

    def to_parquet(self, path, *args, **kwargs):      # the disk fills at the 4th table
        writes["n"] += 1
        if writes["n"] >= 4:
            no_space()
        return real_to_parquet(self, path, *args, **kwargs)

    monkeypatch.setattr(pd.DataFrame, "to_parquet", to_parquet)
    monkeypatch.setattr(Path, "write_text", lambda self, *a, **k: (
        no_space() if writes["n"] >= 4 else real_write_text(self, *a, **k)))
    code, err = sweep("--out", out)
    line = err.strip().splitlines()[-1]
    assert code == 1 and "Traceback" not in err, err
    assert line.startswith(f"mjx-shm sweep: error: {out}") and line.endswith(
        "No space left on device"), line
    manifest = _status(out)                  # written in place: no room for a new file
    assert manifest["status"] == "failed" and "No space left" in manifest["error"]
    assert not list(out.glob(".*.tmp-*"))

    monkeypatch.setattr(pd.DataFrame, "to_parquet", real_to_parquet)   # room again
    monkeypatch.setattr(Path, "write_text", real_write_text)
    code, err = sweep("--out", out)
    assert code == 0, err
    assert _status(out)["status"] == "finished" and "error" not in _status(out)
    runner.run_sweep(config_lib.parse_config(DEF), Fake(), tmp_path / "ref", progress=False)
    key = ["pass", "step", "node", "motion"]
    got, want = (pd.read_parquet(p / "nodes.parquet").sort_values(key).reset_index(drop=True)
                 for p in (out, tmp_path / "ref"))
    pd.testing.assert_frame_equal(got, want)


def test_a_linked_plots_folder_is_replaced_not_written_into(tmp_path, sweep):
    from mjx_shm.plot import make_report

    out = tmp_path / "out"
    assert sweep("--out", out, "--max-passes", 1, "--force")[0] == 0
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "criterion_history.png").write_text("someone's figure")
    (out / "plots").symlink_to(elsewhere)
    make_report(out, surfaces="none")
    assert [p.name for p in elsewhere.iterdir()] == ["criterion_history.png"]
    assert (elsewhere / "criterion_history.png").read_text() == "someone's figure"
    assert not (out / "plots").is_symlink()
    assert (out / "plots" / "criterion_history.png").read_bytes()[:4] == b"\x89PNG"
