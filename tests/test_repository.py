"""The repository speaks of the project, not of how it was written (issue 20).

(a) No work-period labels ("session 8", "NOTES.md entry 7", per-run paths such as
    results_h100/s8) in tracked files outside tests/; CHANGELOG.md is history and is written by
    date, so it is not scanned. Dates say when something was measured.
(b) No per-run log folders tracked under bench/ (bench/out, bench/results_*): bench/RESULTS.md
    carries the numbers that are kept; those folders and MUJOCO_LOG.TXT are git-ignored.
(c) No access to another module's or object's private names inside mjx_shm: attribute access
    `x._name` (`\\._[a-z]\\w*`) on anything but `self` or `cls`, found in the syntax tree (so
    comments and strings do not count). A module's own `_helpers` called by name are fine.
(d) No references to the removed lab-notebook files (bench/NOTES.md, bench/gpu_todo.sh, the
    per-run folders).
(e) No upward imports between the pipeline packages of mjx_shm (`PIPELINE`, lowest first):
    a package imports only itself and the packages below it, at module level or inside a
    function alike.

Each check has an allow-list of the offenders present when it was written (committed or in the
working tree), so the suite passes now and fails on a new offender; a listed offender that is
gone is reported as a warning, to be struck off. Issue 20 shrinks every list to zero. The owners
of mjx_shm/ fix the code; tests/ is not scanned.
"""

from __future__ import annotations

import ast
import re
import subprocess
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# --- (a) work-period labels ---------------------------------------------------------------

LABEL = re.compile(
    r"\bsessions?[ -]\d+"                        # "session 8", "Session 10", "sessions 9-10"
    r"|\bwork[ -]periods? \d+"                   # "work period 3"
    r"|(?-i:NOTES)(?:\.md)?,? entr(?:y|ies)\b"   # "NOTES.md entry 7", "NOTES entries 12"
    r"|results_\w+/s\d{1,2}\b"                   # per-run paths: results_h100/s8
    r"|\bs\d{1,2}/s\d{1,2}\b",                   # the label pair "s8/s10"
    re.IGNORECASE)

# (path, label in lower case): code comments that issue 20's owners of mjx_shm/ rewrite to
# keep the reason and a link to bench/FINDINGS.md, without the numbers.
LABEL_ALLOW_LIST: set = set()

# --- (c) private names across modules ------------------------------------------------------

PRIVATE = re.compile(r"_[a-z]\w*")
# Public API that happens to start with an underscore.
PUBLIC_UNDERSCORE = {"_replace", "_asdict", "_fields", "_field_defaults", "_make"}
PUBLIC_QUALIFIED = {("os", "_exit"), ("sys", "_getframe")}

# (path, attribute): another module's or object's private member used here. Issue 20 replaces
# them by public functions (a backend protocol, public step/settle/excite) and shrinks this
# list to zero.
PRIVATE_ALLOW_LIST: set = set()

# --- (d) references to the removed notebook -----------------------------------------------

REMOVED = re.compile(r"bench/NOTES\.md|gpu_todo\.sh|results_h100|results_cpu_2core")
REMOVED_ALLOW_LIST: set = set()


# --- (e) upward imports -----------------------------------------------------------------

# The pipeline, lowest first. identify sits between search and sweep (the sweep's identify:
# step runs it); comfort uses the simulation and the plot helpers, and nothing uses it.
PIPELINE = ("model", "simulate", "response", "criterion", "search", "identify", "sweep",
            "plot", "comfort")

# (path, imported package): upward imports present when the check was written.
UPWARD_ALLOW_LIST: set = set()


def _tracked() -> list[str]:
    """Paths git tracks (relative to the root), present in the working tree."""
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True,
                             check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [p for p in out.decode().split("\0") if p and (ROOT / p).is_file()]


def _texts(skip=("tests/",), skip_files=()):
    """(path, text) of the tracked text files outside `skip` folders and `skip_files`."""
    for path in _tracked():
        if path.startswith(skip) or path in skip_files:
            continue
        data = (ROOT / path).read_bytes()
        if b"\0" in data:                                          # parquet, png, ...
            continue
        yield path, data.decode("utf-8", errors="replace")


def _matches(pattern, texts, key=lambda s: s):
    """{(path, key(match)): ["path:line: line text", ...]} of every match."""
    found: dict[tuple[str, str], list[str]] = {}
    for path, text in texts:
        for n, line in enumerate(text.splitlines(), 1):
            for m in pattern.finditer(line):
                found.setdefault((path, key(m.group(0))), []).append(
                    f"{path}:{n}: {line.strip()[:120]}")
    return found


def _label_key(label: str) -> str:
    """'NOTES.md entries 5' -> 'notes.md entries': one key per kind of label and file."""
    label = re.sub(r"\s+", " ", label.lower())
    return label if label.startswith("session") else re.sub(r" \d+$", "", label)


def _labels():
    return _matches(LABEL, _texts(skip_files=("CHANGELOG.md",)), _label_key)


def _private_accesses():
    """{(path, attribute): ["path:line: ..."]} of `x._name` in mjx_shm/, x not self/cls."""
    found: dict[tuple[str, str], list[str]] = {}
    for path in _tracked():
        if not (path.startswith("mjx_shm/") and path.endswith(".py")):
            continue
        source = (ROOT / path).read_text()
        for node in ast.walk(ast.parse(source, path)):
            if not (isinstance(node, ast.Attribute) and PRIVATE.fullmatch(node.attr)):
                continue
            owner = node.value.id if isinstance(node.value, ast.Name) else None
            if owner in ("self", "cls") or node.attr in PUBLIC_UNDERSCORE \
                    or (owner, node.attr) in PUBLIC_QUALIFIED:
                continue
            line = source.splitlines()[node.lineno - 1].strip()
            found.setdefault((path, node.attr), []).append(f"{path}:{node.lineno}: {line[:120]}")
    return found


def _report(found, keys) -> str:
    return "\n".join(site for k in sorted(keys) for site in found[k])


def _warn_stale(allow_list, found, name) -> None:
    """Warns about allow-list entries no longer found: fixed, to be struck off `name`. (A
    warning, not a failure: mjx_shm/ is rewritten while this list is in use.)"""
    stale = allow_list - set(found)
    if stale:
        warnings.warn(f"fixed, strike off {name}: {sorted(stale)}", stacklevel=2)


def test_no_work_period_labels():
    found = _labels()
    new = set(found) - LABEL_ALLOW_LIST
    assert not new, ("work-period labels (write a date, or name the topic in "
                     "bench/FINDINGS.md):\n" + _report(found, new))


def test_label_allow_list_is_current():
    _warn_stale(LABEL_ALLOW_LIST, _labels(), "LABEL_ALLOW_LIST")


def test_label_pattern():
    hits = ["session 8", "Session 10", "sessions 9-10", "session-10 results",
            "bench/NOTES.md entry 11", "NOTES entries 12 and 13", "raw: results_h100/s8/",
            "the s8/s10 runs", "work period 3"]
    misses = ["a jax.distributed session", "s0 = x / s1", "notes", "entry 3 of the matrix",
              "results/demo", "2026-12-13"]
    assert all(LABEL.search(t) for t in hits), [t for t in hits if not LABEL.search(t)]
    assert not any(LABEL.search(t) for t in misses), [t for t in misses if LABEL.search(t)]


def test_no_run_logs_tracked_under_bench():
    logs = [p for p in _tracked() if re.match(r"bench/(out|results_[^/]*)/", p)]
    assert not logs, f"per-run logs tracked under bench/ (keep numbers in RESULTS.md): {logs}"
    assert "MUJOCO_LOG.TXT" not in _tracked()
    probe = ["bench/out/x.json", "bench/results_h100/x.jsonl", "MUJOCO_LOG.TXT"]
    ignored = subprocess.run(["git", "check-ignore", "--no-index", *probe], cwd=ROOT,
                             capture_output=True, text=True).stdout.split()
    assert sorted(ignored) == sorted(probe), f"not git-ignored: {set(probe) - set(ignored)}"


def test_no_private_access_across_modules():
    found = _private_accesses()
    new = set(found) - PRIVATE_ALLOW_LIST
    assert not new, ("another module's or object's private name (make it public, or move the "
                     "code to its owner):\n" + _report(found, new))


def test_private_allow_list_is_current():
    _warn_stale(PRIVATE_ALLOW_LIST, _private_accesses(), "PRIVATE_ALLOW_LIST")


def test_no_references_to_removed_notebook():
    found = _matches(REMOVED, _texts(skip_files=("CHANGELOG.md",)))
    new = set(found) - REMOVED_ALLOW_LIST
    assert not new, ("references to removed files (bench/FINDINGS.md and bench/RESULTS.md "
                     "replace them):\n" + _report(found, new))
    _warn_stale(REMOVED_ALLOW_LIST, found, "REMOVED_ALLOW_LIST")


def _imported_packages(tree: ast.AST) -> set[str]:
    """mjx_shm packages a module imports (`import mjx_shm.x.y`, `from mjx_shm.x import y`,
    `from mjx_shm import x`), anywhere in its syntax tree."""
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            mods = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            mods = ([f"{node.module}.{a.name}" for a in node.names]
                    if node.module == "mjx_shm" else [node.module])
        else:
            continue
        found |= {m.split(".")[1] for m in mods
                  if m.startswith("mjx_shm.") and m.count(".") >= 1}
    return found


def _upward_imports():
    """{(path, package): ["path imports mjx_shm.package (layer i > j)"]} for every import of
    a higher pipeline package."""
    rank = {p: i for i, p in enumerate(PIPELINE)}
    found: dict[tuple[str, str], list[str]] = {}
    for path in _tracked():
        parts = path.split("/")
        if not (len(parts) >= 3 and parts[0] == "mjx_shm" and parts[1] in rank
                and path.endswith(".py")):
            continue
        tree = ast.parse((ROOT / path).read_text(), path)
        for pkg in _imported_packages(tree):
            if pkg in rank and rank[pkg] > rank[parts[1]]:
                found.setdefault((path, pkg), []).append(
                    f"{path} ({parts[1]}) imports mjx_shm.{pkg}, a later stage")
    return found


def test_import_scan_sees_every_form():
    tree = ast.parse("import mjx_shm.plot.report\nfrom mjx_shm.sweep import store\n"
                     "from mjx_shm import comfort\ndef f():\n    from mjx_shm.search.loop "
                     "import search\nimport os\nfrom . import x\n")
    assert _imported_packages(tree) == {"plot", "sweep", "comfort", "search"}


def test_no_upward_imports_between_pipeline_packages():
    found = _upward_imports()
    new = set(found) - UPWARD_ALLOW_LIST
    assert not new, ("an import of a later pipeline stage (move the code down, or pass what "
                     "it needs in as an argument):\n" + _report(found, new))
    _warn_stale(UPWARD_ALLOW_LIST, found, "UPWARD_ALLOW_LIST")
