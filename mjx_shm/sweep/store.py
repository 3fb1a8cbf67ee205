"""Results of a sweep in its output folder, written atomically after every grid.

Files:
  sweep.json      manifest: definition hash, evaluator fingerprint, status, counts
                  (`n_evaluated_total`: every evaluation sent to the simulator for this
                  folder, over all runs, those a kill lost included; see `CountingEvaluator`).
  sweep.yaml      copy of the definition that produced the results.
  nodes.parquet   one row per evaluation (`NODE_COLUMNS`); rows with step -1 are the
                  end-of-pass checks (pass 0: the start vector).
  passes.parquet  one row per pass: criterion per motion, total, change, the 32 parameters.
  params.yaml     the final parameter set, loadable as ``start: {file: .../params.yaml}``.

Resume: every row carries its node key (`loop.node_key`); reopening a folder loads
the rows into a `NodeCache` so finished nodes are not evaluated again. A folder
whose manifest has another definition hash or fingerprint is refused (use a new
folder, or ``restart=True`` which moves the old one aside).
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Iterable

import numpy as np
import pandas as pd

from mjx_shm.console import short
from mjx_shm.files import TEMP_FILE, atomic_write
from mjx_shm.model import names
from mjx_shm.model.params import Params
from mjx_shm.search.loop import NodeCache, NodeRecords, PassSummary, SearchResult, StepResult
from mjx_shm.sweep.lock import LOCK_NAME

log = logging.getLogger(__name__)

MANIFEST, DEFINITION = "sweep.json", "sweep.yaml"
NODES, PASSES, PARAMS = "nodes.parquet", "passes.parquet", "params.yaml"
REFINE_HISTORY, REFINED_PARAMS = "refine.parquet", "params_refined.yaml"   # `refine:` step
NODE_COLUMNS = ("pass", "step", "pair", "motion", "node", *names.PARAM_NAMES,
                "criterion_name", "criterion", "diverged", "chosen", "is_incumbent", "key")
_NODE_ID = ["pass", "step", "node", "motion"]   # a row's place in the (deterministic) run
# mjx_shm.identify.information.LABELS (the store does not import the analysis)
IDENTIFY_LABELS = ("determined", "weakly determined", "not determined")


class SweepMismatch(ValueError):
    """The output folder holds results of a different sweep definition or evaluator."""


# --- Tables. -------------------------------------------------------------------------

def records_frame(records: Iterable[NodeRecords], criterion_name: str) -> pd.DataFrame:
    """Rows of `NodeRecords` as a DataFrame with `NODE_COLUMNS`."""
    frames = []
    for r in records:
        m = len(r.keys)
        cols = {"pass": np.full(m, r.pass_index, np.int64), "step": np.full(m, r.step, np.int64),
                "pair": [r.pair] * m, "motion": [r.motion] * m,
                "node": np.asarray(r.node, np.int64)}
        cols.update({n: r.thetas[:, i] for i, n in enumerate(names.PARAM_NAMES)})
        cols.update({"criterion_name": [criterion_name] * m, "criterion": r.criterion,
                     "diverged": r.diverged, "chosen": r.chosen, "is_incumbent": r.is_incumbent,
                     "key": list(r.keys)})
        frames.append(pd.DataFrame(cols, columns=list(NODE_COLUMNS)))
    if not frames:
        return pd.DataFrame(columns=list(NODE_COLUMNS))
    return pd.concat(frames, ignore_index=True)


def passes_frame(passes: Iterable[PassSummary]) -> pd.DataFrame:
    """One row per pass: pass, criterion_<motion>..., total, change, the 32 parameters."""
    rows = []
    for p in passes:
        row = {"pass": p.pass_index}
        row.update({f"criterion_{m}": c for m, c in p.criteria.items()})
        row.update({"total": p.total, "change": np.nan if p.change is None else p.change})
        row.update({n: float(v) for n, v in zip(names.PARAM_NAMES, p.theta)})
        rows.append(row)
    return pd.DataFrame(rows)


def cache_from_frame(nodes: pd.DataFrame) -> NodeCache:
    """A `NodeCache` of the rows of a nodes table."""
    return NodeCache({k: (float(c), bool(d)) for k, c, d in
                      zip(nodes["key"], nodes["criterion"], nodes["diverged"])})


def params_yaml(theta: np.ndarray, header: Iterable[str] = ()) -> str:
    """``name: value  # unit`` lines (`Params.to_yaml`), loadable as a start set."""
    return Params.from_array(np.asarray(theta, dtype=float)).to_yaml(header="\n".join(header))


def _num(v: float) -> str:
    return f"{float(v):.4g}"


# --- Atomic writes (`files.atomic_write`: a link at the target is replaced, never followed).

def _write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(text))


def _write_parquet(path: Path, frame: pd.DataFrame) -> None:
    atomic_write(path, lambda tmp: frame.to_parquet(tmp, index=False))


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S")


def has_results(out: Path) -> bool:
    """Anything in `out` but its lock file."""
    return any(p.name != LOCK_NAME for p in Path(out).iterdir())


def move_aside(out: Path) -> Path:
    """Rename `out` to ``<out>.old-<timestamp>[-n]``; returns the new path."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    target, n = out.with_name(f"{out.name}.old-{stamp}"), 1
    while target.exists():
        n += 1
        target = out.with_name(f"{out.name}.old-{stamp}-{n}")
    out.rename(target)
    return target


_ADVICE = "use a new output folder (--out) or --restart to move the old results aside"
# What a sweep folder may hold before its manifest is written: the lock, the synthetic
# reference's cache (search.evaluate.SYNTHETIC_REFERENCE), temporary files of atomic writes,
# and the subfolders of `mjx-shm identify`, `refine` and `recover` run without --out.
BEFORE_MANIFEST = (LOCK_NAME, "reference_synthetic.parquet", "identify", "refine",
                   "recovery")


def _foreign(out: Path) -> list[str]:
    """Entries of `out` that no sweep writes before its manifest (empty: `out` may be one)."""
    return sorted(p.name for p in out.iterdir()
                  if p.name not in BEFORE_MANIFEST and not TEMP_FILE.fullmatch(p.name))


def check_output(out: Path, definition_hash: str | None, restart: bool = False
                 ) -> dict | None:
    """Read-only checks of an output folder before anything is written or simulated.

    Returns:
      The manifest found in `out` (None: a new or empty folder).

    Raises:
      ValueError: `out` is empty text, a link to nothing, a file (or a folder above it is), a
        folder of other files (a sweep writes, and `--restart` moves, only a sweep's folder),
        or it cannot be created/written.
      SweepMismatch: `out` holds results of another definition (unless `restart`).
    """
    if not str(out):
        raise ValueError("output folder: empty path; name a folder (--out or `output:`)")
    out = Path(out)
    for p in (out, *out.parents):
        if p.is_symlink() and not p.exists():
            raise ValueError(f"output folder {str(out)!r}: {str(p)!r} is a link to "
                             f"{os.readlink(p)!r}, which does not exist; remove the link or "
                             f"choose another output (--out)")
        if p.exists():
            if not p.is_dir():
                raise ValueError(f"output folder {str(out)!r}: {str(p)!r} is a file, not a "
                                 f"folder; choose another output (--out)")
            if not os.access(p, os.W_OK | os.X_OK):
                raise ValueError(f"output folder {str(out)!r}: {str(p)!r} is not writable")
            break
    if not out.is_dir():
        return None
    manifest = out / MANIFEST
    if not manifest.is_file():
        if (out / NODES).exists():
            if restart:
                return None            # a sweep's folder that lost its manifest: moved aside
            raise SweepMismatch(f"{out} has {NODES} but no {MANIFEST}; {_ADVICE}")
        foreign = _foreign(out)
        if foreign:
            raise ValueError(f"{out} is not a sweep's output folder (it holds {len(foreign)} "
                             f"other entr{'y' if len(foreign) == 1 else 'ies'}, e.g. "
                             f"{short(foreign[0])}); a sweep writes only into a new, empty or "
                             f"sweep folder: choose another output (--out)")
        return None
    if restart:
        return None                    # a sweep's folder, moved aside whatever it holds
    try:
        stored = json.loads(manifest.read_text())
        if not isinstance(stored, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as err:
        raise ValueError(f"{manifest}: unreadable manifest ({err}); {_ADVICE}") from None
    if definition_hash is not None and stored.get("definition_hash") != definition_hash:
        raise SweepMismatch(f"{out} holds results of a different sweep definition "
                            f"(definition_hash {stored.get('definition_hash')} != "
                            f"{definition_hash}); {_ADVICE}")
    return stored


def clean_temp_files(out: Path) -> int:
    """Removes `atomic_write`'s leftovers (``.NAME.tmp-PID``) of killed runs; call it only
    while holding the folder's lock (no other writer). Returns how many were removed."""
    n = 0
    for tmp in Path(out).iterdir():
        if TEMP_FILE.fullmatch(tmp.name) and (tmp.is_file() or tmp.is_symlink()):
            tmp.unlink(missing_ok=True)
            n += 1
    return n


# --- The store. ----------------------------------------------------------------------

class CountingEvaluator:
    """`evaluator` with every batch counted in the store's manifest *before* it is sent.

    So `n_evaluated_total` stays exact whatever ends a run: a grid whose simulations a
    SIGKILL, SIGTERM or Ctrl-C cut short (or that finished but was not stored yet) is
    counted, and counted again when a resume simulates it again (issue 25: the manifest
    said 37 where 49 evaluations had been simulated). Everything else is the evaluator's.
    """

    def __init__(self, evaluator, store: "ResultStore"):
        self._evaluator, self._store = evaluator, store
        if getattr(evaluator, "evaluate_many", None) is not None:
            self.evaluate_many = self._evaluate_many

    def evaluate(self, motion, thetas):
        self._store.sending(len(thetas))
        return self._evaluator.evaluate(motion, thetas)

    def _evaluate_many(self, requests):
        requests = list(requests)
        self._store.sending(sum(len(thetas) for _, thetas in requests))
        return self._evaluator.evaluate_many(requests)

    def __getattr__(self, name):
        return getattr(self._evaluator, name)


class ResultStore:
    """One sweep's output folder.

    Args:
      out: output folder (created).
      definition_hash: `SweepConfig.definition_hash()`.
      fingerprint: the evaluator's fingerprint.
      criterion_name: written in every row.
      name: the sweep's name (manifest).
      restart: move existing results aside instead of resuming.

    Raises:
      SweepMismatch: the folder holds results of another definition or evaluator.
    """

    def __init__(self, out: str | Path, *, definition_hash: str, fingerprint: str,
                 criterion_name: str, name: str = "", restart: bool = False):
        self.out = Path(out)
        self.criterion_name = criterion_name
        self.moved_to: Path | None = None
        if restart and self.out.exists() and has_results(self.out):
            self.moved_to = move_aside(self.out)
            log.info("moved previous results to %s", self.moved_to)
        self.out.mkdir(parents=True, exist_ok=True)
        self.manifest = self._check(definition_hash, fingerprint, name)
        self.previous_status = self.manifest.get("status")   # of the run found in the folder
        nodes = self.out / NODES
        self._old = pd.read_parquet(nodes) if nodes.exists() else records_frame([], "")
        passes = self.out / PASSES
        self._old_passes = pd.read_parquet(passes) if passes.exists() else pd.DataFrame()
        self._frames: list[pd.DataFrame] = []
        self._passes: list[PassSummary] = []
        self._n_steps = 0
        self.n_evaluated = self.n_skipped = 0     # this run
        self._counting = False                    # `counting` sets it: sends are counted
        self._evaluated_before = int(self.manifest.get("n_evaluated_total", 0))
        for key in ("error", "interrupted_during", "report"):   # of the run found in the folder
            self.manifest.pop(key, None)
        self._write_manifest(status="running", runs=int(self.manifest.get("runs", 0)) + 1,
                             stop_reason=None)

    def _check(self, definition_hash: str, fingerprint: str, name: str) -> dict:
        path = self.out / MANIFEST
        advice = _ADVICE
        if not path.exists():
            if (self.out / NODES).exists():
                raise SweepMismatch(f"{self.out} has {NODES} but no {MANIFEST}; {advice}")
            return {"format": 1, "name": name, "definition_hash": definition_hash,
                    "fingerprint": fingerprint, "created": _now()}
        manifest = json.loads(path.read_text())
        for key, value, what in (("definition_hash", definition_hash, "sweep definition"),
                                 ("fingerprint", fingerprint, "evaluator (model, simulation, "
                                                              "reference or criterion)")):
            if manifest.get(key) != value:
                raise SweepMismatch(f"{self.out} holds results of a different {what} "
                                    f"({key} {manifest.get(key)} != {value}); {advice}")
        return manifest

    def counting(self, evaluator) -> CountingEvaluator:
        """`evaluator` counted as it is sent batches (`CountingEvaluator`); pass this one to
        `search`. Without it, the steps and passes stored are counted instead."""
        self._counting = True
        return CountingEvaluator(evaluator, self)

    def sending(self, n: int) -> None:
        """`n` evaluations are about to go to the simulator: counted on disk first."""
        if n:
            self.n_evaluated += int(n)
            self._write_manifest()

    @property
    def n_stored(self) -> int:
        """Rows found in the folder when it was opened."""
        return len(self._old)

    def cache(self) -> NodeCache:
        """Finished evaluations found in the folder."""
        return cache_from_frame(self._old)

    def save_definition(self, text: str) -> None:
        _write_text(self.out / DEFINITION, text)

    def save_text(self, name: str, text: str) -> None:
        """A strategy's own file in the folder (e.g. its resumable state), written atomically."""
        _write_text(self.out / name, text)

    def stored_pass_thetas(self) -> np.ndarray:
        """(K, 32) the parameters of the passes found in the folder, in pass order."""
        if self._old_passes.empty:
            return np.zeros((0, len(names.PARAM_NAMES)))
        old = self._old_passes.sort_values("pass")
        return old[list(names.PARAM_NAMES)].to_numpy(dtype=float)

    def note_fit(self, info: dict) -> None:
        """What a fitting strategy reports beside its passes (manifest key `fit`)."""
        self._write_manifest(fit=info)

    # Hooks of `search` (also called for steps served from the cache: rows are replaced
    # by identity, so a replayed prefix never duplicates or drops stored rows).
    def add_step(self, step: StepResult) -> None:
        self._frames.append(records_frame([step.records], self.criterion_name))
        if not self._counting:
            self.n_evaluated += step.n_evaluated
        self.n_skipped += step.n_skipped
        self._n_steps += 1
        self._write_nodes(keep_old=True)
        self._write_manifest(grids_done=self._n_steps)

    def add_pass(self, summary: PassSummary) -> None:
        self._frames.append(records_frame(summary.records, self.criterion_name))
        self._passes.append(summary)
        if not self._counting:
            self.n_evaluated += summary.n_evaluated
        self.n_skipped += len(summary.records) - summary.n_evaluated
        self._write_nodes(keep_old=True)
        frame = passes_frame(self._passes)
        if not self._old_passes.empty:
            rest = self._old_passes[~self._old_passes["pass"].isin(frame["pass"])]
            frame = pd.concat([frame, rest], ignore_index=True)
        _write_parquet(self.out / PASSES, frame)
        self._write_manifest(passes_done=summary.pass_index)

    def finish(self, result: SearchResult) -> None:
        """Final tables (this run's rows only), params.yaml and manifest status."""
        dropped = self._write_nodes(keep_old=False)
        if dropped:
            log.info("dropped %d stored rows beyond this run's last pass", dropped)
        _write_parquet(self.out / PASSES, passes_frame(result.passes))
        last = result.passes[-1]
        header = (f"Parameter set from sweep {self.manifest.get('name', '')!r}: pass "
                  f"{last.pass_index}, stop {result.stop_reason}, total criterion "
                  f"({self.criterion_name}) {last.total:.6g}.",
                  f"Load as a start set with   start: {{file: {self.out / PARAMS}}}")
        _write_text(self.out / PARAMS, params_yaml(result.theta, header))
        self._write_manifest(status="finished", stop_reason=result.stop_reason,
                             passes_done=last.pass_index)

    def annotate_params(self, summary: pd.DataFrame) -> None:
        """params.yaml again, each analysed parameter's line with its 95 % interval and label
        from the identifiability analysis (`summary`: identify.parquet's rows) as a comment;
        it still loads as the same parameter set (`Params.from_yaml`)."""
        path = self.out / PARAMS
        if not path.is_file():
            return
        rows = {r.param: r for r in summary.itertuples()}
        lines = []
        for line in path.read_text().splitlines():
            name = line.split(":", 1)[0].strip() if ":" in line and not line.startswith("#") \
                else None
            r = rows.get(name)
            if r is not None:
                line += (f"; 95 % interval {_num(r.ci95_lower)} .. {_num(r.ci95_upper)}, "
                         f"{r.label}")
            elif name in names.PARAM_INDEX:
                line += "; not analysed (not tuned)"
            lines.append(line)
        counts = summary["label"].value_counts()
        lines.insert(next(i for i, x in enumerate(lines) if not x.startswith("#")),
                     "# Identifiability at this set (identify.parquet): " + ", ".join(
                         f"{int(counts.get(lab, 0))} {lab}" for lab in IDENTIFY_LABELS)
                     + _calibration_note(summary))
        _write_text(path, "\n".join(lines) + "\n")

    def note_report(self, state: str) -> None:
        """The manifest's `report`: "pending" while the report is written, then "written"
        (a manifest of a finished sweep without "written" has no complete report)."""
        self._write_manifest(report=state)

    def mark_interrupted(self, during: str | None = None) -> None:
        """Status "interrupted" (`during`: what was cut short, e.g. "report")."""
        self._write_manifest(status="interrupted", last_resort=True,
                             **({"interrupted_during": during} if during else {}))

    def mark_failed(self, error: str) -> None:
        """Status "failed" and the one-line `error` (e.g. a full disk): what is stored is
        kept, and running the same command again resumes."""
        self._write_manifest(status="failed", error=error, last_resort=True)

    def _write_nodes(self, keep_old: bool) -> int:
        new = pd.concat(self._frames, ignore_index=True) if self._frames else self._old.iloc[:0]
        rest = self._old.iloc[:0]
        if len(self._old):
            known = pd.MultiIndex.from_frame(new[_NODE_ID])
            rest = self._old[~pd.MultiIndex.from_frame(self._old[_NODE_ID]).isin(known)]
        frame = pd.concat([new, rest], ignore_index=True) if keep_old and len(rest) else new
        _write_parquet(self.out / NODES, frame)
        return 0 if keep_old else len(rest)

    def _write_manifest(self, last_resort: bool = False, **changes) -> None:
        """sweep.json, atomically; `last_resort` (a failed or interrupted run's status): where
        the atomic write fails (a full disk has no room for the temporary file), the file is
        overwritten in place, into the blocks it already has."""
        self.manifest.update(changes, updated=_now(),
                             n_evaluated_total=self._evaluated_before + self.n_evaluated,
                             run_evaluated=self.n_evaluated, run_skipped=self.n_skipped)
        text = json.dumps(self.manifest, indent=2, sort_keys=True) + "\n"
        try:
            _write_text(self.out / MANIFEST, text)
        except OSError:
            if not last_resort:
                raise
            _overwrite(self.out / MANIFEST, text.encode())


def _overwrite(path: Path, data: bytes) -> None:
    """`data` into the existing file `path` from its first byte, then cut to its length (no
    link followed); a last resort that may leave a half-written file if it fails too."""
    fd = os.open(path, os.O_WRONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    try:
        os.pwrite(fd, data, 0)
        os.ftruncate(fd, len(data))
    finally:
        os.close(fd)


def _calibration_note(summary: pd.DataFrame) -> str:
    """'; intervals calibrated x k' or '; intervals uncalibrated' (identify's interval_scale)."""
    if "interval_scale" not in summary or summary["interval_scale"].isna().all():
        return ""
    k = float(summary["interval_scale"].iloc[0])
    return (f"; intervals calibrated (half widths x {k:.3g}, a recovery study)" if k != 1.0
            else "; intervals linearised, uncalibrated")
