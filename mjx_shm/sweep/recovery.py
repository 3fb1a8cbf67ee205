"""Recovery through the sweep itself: does a sweep's search find parameters that are known?

`mjx-shm recover --sweep FILE --hidden N` draws N hidden sets: every parameter the sweep tunes
at a random node of its grid (seeded), every other parameter at the start set's value, so the
truth is reachable. Each hidden set becomes SYNTHETIC references in up to three conditions:

  same     noise-free, simulated with the sweep's own excitation (the fit's records);
  other    noise-free, another excitation (signal seed + 10 (k + 1), as `identify.recovery`);
  noisy    the same other excitation, gains times (1 + noise N(0, 1)) (`evaluate.
           noisy_gains_table`), the condition of a measurement.

and the sweep is run on each (`runner.run_sweep`, the whole search with its store, each in its
own folder, all sharing one `Simulation`), once per strategy asked for. A study run again in
the same folder resumes: its references and labels at the truth are read back where made of
the same inputs, and each fit resumes or replays from its store. With `--side-by-side
W` (by default all N sets of a condition and strategy on a GPU) W fits run at once, each in
its own thread, and their simulations are merged into shared batches (`simulate.coalesce`):
on a GPU a batch of N fits' rows costs about what one fit's does. Per set and
parameter the table gives the hidden and found values, the error in grid nodes (index on the
parameter's grid axis) and in u (`search.space`), the identify label at the truth (the noisy
condition's analysis at the hidden set), and whether the found answer's 95 % interval covers
the truth; per set: the total criterion at found, truth and start, the gap left
R = (C_found - C_truth) / (C_start - C_truth), the stop reason and the wall time.

All references and results are SYNTHETIC: they test the search, not the model.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd

from mjx_shm import files
from mjx_shm.console import PACKAGE
from mjx_shm.criterion import reference as reference_lib
from mjx_shm.identify import information
from mjx_shm.interrupt import Terminated
from mjx_shm.model import names
from mjx_shm.search import evaluate
from mjx_shm.search.least_squares import LeastSquaresSettings
from mjx_shm.simulate.coalesce import Coalesced
from mjx_shm.simulate.settings import SimSettings
from mjx_shm.simulate.simulation import Simulation
from mjx_shm.sweep.blocks import STRATEGIES, ReferenceSpec
from mjx_shm.sweep.config import SweepConfig
from mjx_shm.sweep.fitting import grid_space
from mjx_shm.sweep.identify_step import analysis_simulation, identify_after_search
from mjx_shm.sweep.runner import SweepInterrupted, run_sweep
from mjx_shm.sweep.store import SweepMismatch

log = logging.getLogger(__name__)

CONDITIONS = ("same", "other", "noisy")
REFERENCE_KEY = "recovery_key"  # a reference's metadata: what it was made of (`_reference`)
LABELS_FILE = "labels.json"     # in identify_at_truth: the labels and what they were made of
SEED_STRIDE = 10            # set k's other excitation: signal_seed + SEED_STRIDE (k + 1)


@dataclasses.dataclass(frozen=True)
class RecoverySpec:
    """A recovery study of a sweep.

    Attributes:
      hidden: hidden sets N.
      seed: draws of the hidden nodes (and, + k, of set k's noise).
      noise: relative gain noise of the `noisy` condition.
      conditions: which of `CONDITIONS`.
      strategies: the sweep strategies run on every reference.
      labels: run the identifiability analysis at the truth (noisy reference) for the labels.
      identify: run the sweep's own analysis at its answer (the intervals' coverage).
      side_by_side: fits run at once, their simulations in shared batches (None: all N fits
        of a condition and strategy on an accelerated backend, 1 on CPU; `side_by_side_width`).
    """

    hidden: int = 8
    seed: int = 0
    noise: float = 0.05
    conditions: tuple[str, ...] = CONDITIONS
    strategies: tuple[str, ...] = ("least_squares",)
    labels: bool = True
    identify: bool = True
    side_by_side: int | None = None

    def __post_init__(self):
        if self.hidden < 1:
            raise ValueError(f"recover: --hidden must be >= 1, got {self.hidden}")
        if not self.noise >= 0:
            raise ValueError(f"recover: --noise must be >= 0, got {self.noise}")
        bad = [c for c in self.conditions if c not in CONDITIONS]
        if bad or not self.conditions:
            raise ValueError(f"recover: unknown condition(s) {bad} (valid: "
                             f"{', '.join(CONDITIONS)})")
        bad = [s for s in self.strategies if s not in STRATEGIES]
        if bad or not self.strategies:
            raise ValueError(f"recover: unknown strategy(ies) {bad} (valid: "
                             f"{', '.join(STRATEGIES)})")
        if self.side_by_side is not None and self.side_by_side < 1:
            raise ValueError(f"recover: --side-by-side must be >= 1, got {self.side_by_side}")


def grid_axes(config: SweepConfig) -> dict[str, np.ndarray]:
    """Each tuned parameter's grid nodes (the union over the pairs that search it)."""
    axes: dict[str, set] = {}
    for g in config.pairs:
        for axis in (g.stiffness, g.damping):
            axes.setdefault(axis.name, set()).update(float(v) for v in axis.values)
    return {n: np.array(sorted(v)) for n, v in axes.items()}


def hidden_sets(config: SweepConfig, n: int, seed: int) -> np.ndarray:
    """(n, 32): the start set with every tuned parameter at a random node of its grid."""
    rng = np.random.default_rng(seed)
    base = config.start_theta()
    out = np.repeat(base[None], n, axis=0)
    for name, nodes in grid_axes(config).items():
        out[:, names.PARAM_INDEX[name]] = rng.choice(nodes, size=n)
    return out


def node_error(nodes: np.ndarray, hidden: float, found: float) -> int:
    """Nodes between the found value's nearest grid node and the hidden one (signed)."""
    near = lambda v: int(np.argmin(np.abs(nodes - v)))                 # noqa: E731
    return near(found) - near(hidden)


def _reference(config: SweepConfig, sim, theta, k: int, condition: str, noise: float,
               seed: int, folder: Path) -> Path:
    """Set k's SYNTHETIC reference in `condition`, written to `folder` (returns its path);
    where a study run before wrote it of the same inputs, that file is kept: a resumed study
    then fits the very references its stored fits were made on, whatever the backend's
    round-off from one process to the next."""
    settings = config.simulation.long_record()
    level = noise if condition == "noisy" else 0.0
    signal_seed = None if condition == "same" else settings.signal_seed + SEED_STRIDE * (k + 1)
    path = folder / f"reference_{condition}.parquet"
    key = _inputs_key({"theta": theta, "settings": repr(settings), "seed": seed + k,
                       "noise": level, "signal_seed": signal_seed})
    if path.is_file():
        try:
            if reference_lib.load_reference(path).meta.get(REFERENCE_KEY) == key:
                log.info("recover: set %d's %s reference read back from %s", k, condition, path)
                return path
        except (OSError, ValueError):
            pass                                    # not readable: made again
    df, meta = evaluate.synthesize_table(theta, settings, seed + k, level, f"hidden set {k}",
                                         simulation=sim, signal_seed=signal_seed)
    meta["note"] = f"SYNTHETIC: recovery study, hidden set {k}, condition {condition}"
    meta[REFERENCE_KEY] = key
    folder.mkdir(parents=True, exist_ok=True)
    reference_lib.write_reference(df, path, synthetic=True, meta=meta)
    return path


def _total(ev, theta, motions) -> float:
    res = ev.evaluate_many([(m, np.asarray(theta)[None]) for m in motions])
    return float(sum(r.criterion[0] for r in res))


def side_by_side_width(spec: RecoverySpec, accelerated: bool) -> int:
    """Fits run side by side (`RecoverySpec.side_by_side`; default: all N fits of a condition
    and strategy at once on an accelerated backend, where a batch of N times the rows costs
    about what one fit's does, and 1 on a CPU backend, where rows cost their time whatever
    shares the batch: bench/RECOVERY.md)."""
    if spec.side_by_side is not None:
        return spec.side_by_side
    return spec.hidden if accelerated else 1


def wide(settings: SimSettings, width: int) -> SimSettings:
    """`settings` whose batch chunk holds `width` times the rows (`chunk_size`): a batched
    backend runs a batch chunk after chunk (`engines.rollout`), and on a GPU a chunk of 2,048
    rows costs ~1.2 times one of 256 (bench/RESULTS.md), so W fits' merged batches stay one
    chunk as one fit's were. The chunk is no part of a sweep's definition or fingerprint."""
    return settings if width <= 1 else dataclasses.replace(
        settings, chunk_size=settings.chunk_size * width)


@dataclasses.dataclass(frozen=True)
class _Study:
    """What every step of a study shares."""

    config: SweepConfig
    spec: RecoverySpec
    sim: object                  # the `Simulation` (or its `Coalesced` wrapper) of them all
    motions: tuple[str, ...]
    start: np.ndarray

    def evaluator(self, ref_path: Path) -> evaluate.SimEvaluator:
        c = self.config.criterion
        return evaluate.SimEvaluator(self.config.simulation,
                                     reference_lib.load_reference(ref_path),
                                     criterion=c.name, g_ref=c.g_ref, simulation=self.sim)


def _references(study: _Study, k: int, theta, folder: Path) -> dict:
    """Set k's references ({condition: path}, with the noisy one for the labels where they
    are asked and the noisy condition is not) and, per condition, the total criterion at the
    truth and at the start ({condition: (C_truth, C_start)})."""
    spec = study.spec
    conditions = list(spec.conditions)
    if spec.labels and "noisy" not in conditions:
        conditions.append("noisy")
    refs = {c: _reference(study.config, study.sim, theta, k, c, spec.noise, spec.seed, folder)
            for c in conditions}
    totals = {}
    for c in spec.conditions:
        ev = study.evaluator(refs[c])
        totals[c] = (_total(ev, theta, study.motions), _total(ev, study.start, study.motions))
    return {"refs": refs, "totals": totals}


def _inputs_key(parts: dict) -> str:
    """A digest of what a stored reference or analysis was made of (`parts`: JSON values,
    `theta` an array of the hidden set), to read it back only where they are the same."""
    parts = parts | {"theta": [float(x) for x in np.asarray(parts["theta"], float)]}
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


def _labels_key(config: SweepConfig, theta, noisy: Path) -> str:
    """What the labels at the truth depend on: the hidden set, the noisy reference's bytes,
    the simulation, criterion, free parameters and analysis settings (not the strategy, so a
    study run again with another strategy or its settings reuses them)."""
    return _inputs_key({"theta": theta,
                        "reference": hashlib.sha256(Path(noisy).read_bytes()).hexdigest(),
                        "simulation": repr(config.simulation),
                        "criterion": repr(config.criterion),
                        "params": list(dict.fromkeys(n for g in config.pairs for n in g.names)),
                        "identify": repr(config.identify)})


def _labels(config: SweepConfig, sim, theta, folder: Path, noisy: Path) -> dict[str, str]:
    """The identify labels at the truth: the analysis of the noisy reference at the hidden
    set, by `sim` (the analyses' own simulation, `identify_step.analysis_simulation`); read
    back from the set's folder where a study run before made them of the same inputs
    (`_labels_key`)."""
    where = folder / "identify_at_truth"
    key = _labels_key(config, theta, noisy)
    try:
        saved = json.loads((where / LABELS_FILE).read_text())
        if saved.get("key") == key:
            log.info("recover: labels at the truth read back from %s", where / LABELS_FILE)
            return dict(saved["labels"])
    except (OSError, ValueError, KeyError, TypeError):
        pass                                    # none, or not readable: made again
    cfg = dataclasses.replace(config, reference=ReferenceSpec(file=noisy))
    got = identify_after_search(cfg, theta, where,
                                reference=reference_lib.load_reference(noisy), simulation=sim)
    labels = dict(zip(got["summary"]["param"], got["summary"]["label"]))
    where.mkdir(parents=True, exist_ok=True)
    files.atomic_write(where / LABELS_FILE, lambda path: Path(path).write_text(
        json.dumps({"key": key, "labels": labels}, indent=1) + "\n"))
    return labels


def _fit(study: _Study, k: int, theta, condition: str, strategy: str, ref_path: Path,
         totals: tuple[float, float], folder: Path) -> tuple[list[dict], dict]:
    """One fit (`run_sweep` in `folder`/<condition>_<strategy>, with its own evaluator):
    its rows of the parameter table (labels still empty) and of the sets table."""
    config, spec = study.config, study.spec
    run_out = folder / f"{condition}_{strategy}"
    ls = ((config.least_squares or LeastSquaresSettings())
          if strategy == "least_squares" else None)
    cfg = dataclasses.replace(
        config, reference=ReferenceSpec(file=ref_path), output=run_out, strategy=strategy,
        least_squares=ls, identify=config.identify if spec.identify else None)
    t0 = time.perf_counter()
    result = _run(cfg, study.evaluator(ref_path))
    wall = time.perf_counter() - t0
    found, start = result.theta, study.start
    c_truth, c_start = totals
    c_found = float(result.passes[-1].total)
    gap = c_start - c_truth
    intervals = _intervals(run_out)
    axes, space = grid_axes(config), grid_space(config.pairs)
    u_h = space.to_u(space.free_of(theta))
    u_f = space.to_u(space.free_of(found))
    rows = []
    for j, name in enumerate(space.names):
        i = names.PARAM_INDEX[name]
        lo, hi, half = intervals.get(name, (np.nan, np.nan, np.nan))
        rows.append({
            "set": k, "condition": condition, "strategy": strategy,
            "param": name, "hidden": theta[i], "found": found[i],
            "start": start[i], "node_error": node_error(axes[name], theta[i], found[i]),
            "log_error": float(u_f[j] - u_h[j]),
            "label_at_truth": "",
            "ci95_lower": lo, "ci95_upper": hi,
            "covered": bool(lo <= theta[i] <= hi) if np.isfinite(lo) else None,
            "half_width_u": half,
            "interval_ratio": (abs(float(u_f[j] - u_h[j])) / half if half > 0 else np.nan),
            "synthetic": True})
    errs = np.abs([r["node_error"] for r in rows])
    set_row = {
        "set": k, "condition": condition, "strategy": strategy,
        "criterion_found": c_found, "criterion_truth": c_truth, "criterion_start": c_start,
        "gap_left": (c_found - c_truth) / gap if gap > 0 else np.nan,
        "on_node": int((errs == 0).sum()), "within_one": int((errs <= 1).sum()),
        "params": len(rows), "stop": result.stop_reason, "wall_s": wall,
        "noise": _fit_noise(run_out), "synthetic": True}
    log.info("recover: set %d %s %s: R %.3g, %d of %d within one node, %.0f s", k, condition,
             strategy, set_row["gap_left"], set_row["within_one"], len(rows), wall)
    return rows, set_row


def recover(config: SweepConfig, spec: RecoverySpec, out: str | Path) -> dict:
    """The study (module docstring). Returns {"params": DataFrame, "sets": DataFrame} (also
    written to `out` as recovery_params.parquet and recovery_sets.parquet, which hold every
    finished fit's rows from the moment it finishes: a study cut off keeps them;
    calibration.json and recovery.md come at the end).

    The fits run `side_by_side_width` at a time, each in its own thread with its own
    evaluator and folder, their simulations merged into shared batches (`simulate.coalesce`);
    the sets' references and their analyses at the truth too (the latter in a simulation of
    their own). The tables are the same whatever the width, in the same order (set,
    condition, strategy), wall times aside."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    hidden = hidden_sets(config, spec.hidden, spec.seed)
    motions = tuple(dict.fromkeys(g.motion for g in config.pairs))
    sim = Simulation(config.simulation)
    width = side_by_side_width(spec, sim.accelerated)
    if width > 1:                        # a chunk of the backend's batches holds W fits' rows
        sim.close()
        config = dataclasses.replace(config, simulation=wide(config.simulation, width))
        sim = Simulation(config.simulation)
    shared = Coalesced(sim) if width > 1 else sim
    study = _Study(config, spec, shared, motions, config.start_theta())
    folders = [out / f"set_{k}" for k in range(spec.hidden)]
    fits = [(c, s, k) for c in spec.conditions for s in spec.strategies
            for k in range(spec.hidden)]
    log.info("recover: %d hidden sets, %d fits, %d side by side (backend %s)", spec.hidden,
             len(fits), width, shared.backend)
    t0, ok = time.perf_counter(), False
    try:
        made = _each([(f"set {k}", functools.partial(_references, study, k, theta, folders[k]))
                      for k, theta in enumerate(hidden)], width, shared, out)
        labels = (_all_labels(config, hidden, folders, [m["refs"]["noisy"] for m in made],
                              width, out) if spec.labels else [{} for _ in hidden])
        done = {}

        def keep(i, result):         # the tables so far: a study cut off keeps its fits'
            done[fits[i]] = result
            write_tables(out, *tables(done, labels, spec))

        _each([(f"set {k} {c} {s}",
                functools.partial(_fit, study, k, hidden[k], c, s, made[k]["refs"][c],
                                  made[k]["totals"][c], folders[k]))
               for c, s, k in fits], width, shared, out, on_result=keep)
        ok = True
    finally:
        shared.close(kill=not ok)      # an error or interrupt: end the workers at once
    log.info("recover: %d fits in %.0f s", len(fits), time.perf_counter() - t0)
    params_df, sets_df = tables(done, labels, spec)    # written by the last fit's `keep`
    cal = calibration(params_df, _calibrated_strategy(config, spec))
    cal.update(sweep=config.name, hidden=spec.hidden, seed=spec.seed, noise=spec.noise,
               synthetic=True)
    (out / CALIBRATION).write_text(json.dumps(cal, indent=2) + "\n")
    (out / "recovery.md").write_text(summary_markdown(params_df, sets_df, config, spec)
                                     + calibration_markdown(cal))
    return {"params": params_df, "sets": sets_df, "calibration": cal}


def tables(done: dict, labels: list[dict], spec: RecoverySpec
           ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The parameter and set tables of the fits in `done` ({(condition, strategy, set): (rows,
    set row)} of `_fit`), in the order of the sequential study whatever ran first, with the
    labels at the truth of each set (`labels[k]`)."""
    param_rows, set_rows = [], []
    for k in range(spec.hidden):
        for c in spec.conditions:
            for s in spec.strategies:
                if (c, s, k) not in done:
                    continue
                rows, set_row = done[(c, s, k)]
                param_rows += [r | {"label_at_truth": labels[k].get(r["param"], "")}
                               for r in rows]
                set_rows.append(set_row)
    return pd.DataFrame(param_rows), pd.DataFrame(set_rows)


def write_tables(out: Path, params: pd.DataFrame, sets: pd.DataFrame) -> None:
    """recovery_params.parquet and recovery_sets.parquet in `out`, each replaced at once
    (`files.atomic_write`): a reader sees the old tables or the new."""
    for name, df in ((PARAMS_TABLE, params), (SETS_TABLE, sets)):
        files.atomic_write(out / name, functools.partial(df.to_parquet, index=False))


def _all_labels(config: SweepConfig, hidden, folders, noisy, width: int, out: Path) -> list:
    """Every set's labels at the truth (`_labels`), `width` at a time, the analyses' rows in
    shared batches of one simulation of their own."""
    sim = analysis_simulation(config)
    shared = Coalesced(sim) if width > 1 else sim
    ok = False
    try:
        got = _each([(f"set {k}", functools.partial(_labels, config, shared, theta, folders[k],
                                                     noisy[k]))
                     for k, theta in enumerate(hidden)], width, shared, out)
        ok = True
        return got
    finally:
        shared.close(kill=not ok)


ABORT_WAIT_S = 30.0     # after Ctrl-C: how long the fits' threads get to save their state


_JOB = threading.local()     # the label of the job a thread runs side by side


class _JobTag(logging.Filter):
    """Opens each log line of a thread running a job side by side with the job's label
    ("[set 3 same least_squares] least squares: iteration 4, ...")."""

    def filter(self, record: logging.LogRecord) -> bool:
        label = getattr(_JOB, "label", None)
        if label and not getattr(record, "job", None):
            record.msg, record.job = f"[{label}] {record.msg}", label
        return True


def _each(jobs: list, width: int, sim, out: Path, on_result=None) -> list:
    """[job() for label, job in jobs], `width` at a time: one after another in this thread
    for a width of 1; else in `width` threads, participants of the shared simulation `sim`
    (`Coalesced`), results in the jobs' order, each log line of a job opening with its label.

    A job that raises lets the running ones finish (their results are saved in their
    folders), starts no other, and its error is raised at the end (the first job's, in job
    order). Ctrl-C or SIGTERM (here, in the main thread) reaches every fit through the shared
    simulation (`Coalesced.abort`): each saves its state as an interrupted sweep does, and the
    study ends with one line saying that it resumes. `on_result(i, result)`, where given, is
    called as each job ends, one call at a time."""
    one_at_a_time = threading.Lock()

    def finished(i, result):
        if on_result is not None:
            with one_at_a_time:
                on_result(i, result)
        return result

    if width <= 1:
        return [finished(i, job()) for i, (_, job) in enumerate(jobs)]
    results, errors = [None] * len(jobs), {}
    todo, lock, failed = iter(range(len(jobs))), threading.Lock(), threading.Event()

    def work():
        with sim.participant():
            while not failed.is_set():
                with lock:
                    i = next(todo, None)
                if i is None:
                    return
                _JOB.label = jobs[i][0]
                try:
                    results[i] = finished(i, jobs[i][1]())
                except BaseException as err:  # noqa: BLE001 - raised by the main thread
                    errors[i] = err
                    failed.set()
                finally:
                    _JOB.label = None

    # daemon threads: a fit that cannot stop at once (its own identify simulation) must not
    # keep an interrupted process alive; what it stored stays resumable
    threads = [threading.Thread(target=work, name=f"mjx_shm-fit-{j}", daemon=True)
               for j in range(min(width, len(jobs)))]
    handlers = logging.getLogger(PACKAGE).handlers
    tag = _JobTag()
    for h in handlers:
        h.addFilter(tag)
    try:
        return _joined(threads, results, errors, sim, out)
    finally:
        for h in handlers:
            h.removeFilter(tag)


def _joined(threads, results, errors, sim, out: Path) -> list:
    """`_each`'s threads started and waited for; their results (module docstring of
    `_each` for errors and interrupts)."""
    for t in threads:
        t.start()
    try:
        for t in threads:
            t.join()
    except KeyboardInterrupt as err:
        sim.abort(err)
        end = time.monotonic() + ABORT_WAIT_S
        try:
            for t in threads:
                t.join(max(0.0, end - time.monotonic()))
        except KeyboardInterrupt:
            pass                             # a second Ctrl-C: end now
        how = " by SIGTERM" if isinstance(err, Terminated) else ""
        raise SweepInterrupted(f"interrupted{how}: the finished fits are saved in {out}; run "
                               f"the same command again to resume",
                               getattr(err, "exit_code", 130)) from None
    if errors:
        raise errors[min(errors)]
    return results


def _run(config: SweepConfig, evaluator):
    """The sweep of one reference: resumed where its folder holds the same run (a recovery
    study run again continues where it stopped), started afresh (the old folder moved aside,
    and logged) where it holds another."""
    try:
        return run_sweep(config, evaluator=evaluator, progress=False)
    except SweepMismatch as err:
        log.info("recover: %s; starting it afresh", err)
        return run_sweep(config, evaluator=evaluator, restart=True, progress=False)


def _fit_noise(run_out: Path) -> float:
    """The criterion's estimation noise at the answer that the strategy measured (manifest
    `fit.noise`; 0 where it measured none, nan for the pair-wise search)."""
    try:
        fit = json.loads((run_out / "sweep.json").read_text()).get("fit")
    except (OSError, ValueError):
        return np.nan
    return float(fit.get("noise", np.nan)) if fit else np.nan


def _intervals(run_out: Path) -> dict[str, tuple[float, float, float]]:
    """The sweep's own identify intervals at its answer, where it ran: per parameter the
    95 % interval in theta and its half width in u (quantile x se_u)."""
    path = run_out / "identify.parquet"
    if not path.is_file():
        return {}
    df = pd.read_parquet(path)
    half = (df["quantile"] if "quantile" in df else information.Z95) * df["se_u"]
    return {r.param: (float(r.ci95_lower), float(r.ci95_upper), float(h))
            for r, h in zip(df.itertuples(), half)}


# --- Calibration of the intervals (information.py, "Calibration"). -------------------------

CALIBRATION = "calibration.json"
PARAMS_TABLE, SETS_TABLE = "recovery_params.parquet", "recovery_sets.parquet"
CALIBRATION_CONDITIONS = ("other", "noisy")    # the fit's excitation is not the reference's
CALIBRATED_LABELS = ("determined", "weakly determined")
COVERAGE = 0.95                                # the intervals' nominal level


def _calibrated_strategy(config: SweepConfig, spec: RecoverySpec) -> str:
    """The strategy whose intervals are calibrated: the sweep's own where it ran."""
    return config.strategy if config.strategy in spec.strategies else spec.strategies[0]


def _scale_for(ratios: np.ndarray) -> float:
    """The factor (>= 1) on the half widths under which COVERAGE of `ratios` (|u_found -
    u_truth| / half width) are covered; 1 where there are none."""
    if not len(ratios):
        return 1.0
    return float(max(1.0, np.quantile(ratios, COVERAGE, method="higher")))


def calibration(params: pd.DataFrame, strategy: str) -> dict:
    """The interval calibration of a recovery study: over the fits of `strategy` whose
    reference's excitation is not the fit's (CALIBRATION_CONDITIONS) and the parameters labelled
    determined or weakly determined at the truth, the factor on the half widths that makes
    COVERAGE of them cover the truth (`interval_scale`), their coverage before it, and a
    leave-one-set-out estimate of the coverage after it (the factor from the other sets
    applied to each set: how a calibration from such a study does on a new reference)."""
    need = {"interval_ratio", "label_at_truth", "condition", "strategy", "set"}
    rows = (params[(params["strategy"] == strategy)
                   & params["condition"].isin(CALIBRATION_CONDITIONS)
                   & params["label_at_truth"].isin(CALIBRATED_LABELS)]
            if need <= set(params.columns) else params.iloc[:0])
    rows = rows[np.isfinite(rows["interval_ratio"].astype(float))] if len(rows) else rows
    ratio = rows["interval_ratio"].to_numpy(dtype=float) if len(rows) else np.zeros(0)
    scale = _scale_for(ratio)
    held_out = []
    for k in (rows["set"].unique() if len(rows) else []):
        mine = (rows["set"] == k).to_numpy()
        held_out += list(ratio[mine] <= _scale_for(ratio[~mine]))
    return {"interval_scale": scale, "strategy": strategy,
            "conditions": list(CALIBRATION_CONDITIONS), "labels": list(CALIBRATED_LABELS),
            "parameters": int(len(ratio)), "nominal": COVERAGE,
            "coverage_uncalibrated": float(np.mean(ratio <= 1.0)) if len(ratio) else None,
            "coverage_calibrated_in_sample": float(np.mean(ratio <= scale)) if len(ratio)
            else None,
            "coverage_cross_validated": float(np.mean(held_out)) if held_out else None}


def calibration_markdown(cal: dict) -> str:
    """The study's calibration section (recovery.md)."""
    if not cal["parameters"]:
        return ("\n## Interval calibration\n\nNo fit with another excitation and an interval "
                "at a determined or weakly determined parameter: nothing to calibrate "
                "(conditions other/noisy and the sweep's identify step are needed).\n")
    pct = lambda v: "-" if v is None else f"{v:.2f}"                   # noqa: E731
    return (f"\n## Interval calibration\n\n"
            f"Over {cal['parameters']} determined or weakly determined parameters of the "
            f"{cal['strategy']} fits with another excitation ({', '.join(cal['conditions'])}): "
            f"the 95 % intervals covered the truth in {pct(cal['coverage_uncalibrated'])} of "
            f"cases; half widths x {cal['interval_scale']:.3g} cover "
            f"{pct(cal['coverage_calibrated_in_sample'])} of them (in sample) and "
            f"{pct(cal['coverage_cross_validated'])} leaving each set out (the factor from the "
            f"other sets). A sweep of this definition uses it with `identify: {{calibration: "
            f"{CALIBRATION}}}` (the file beside this report).\n")


AT_TRUTH_RTOL = 1e-6     # C_found within this fraction of C_start - C_truth counts as the truth's


def at_or_below_truth(sets: pd.DataFrame, margin=0.0) -> pd.Series:
    """Per fit: the criterion found is at or below the truth's plus `margin` (and within
    `AT_TRUTH_RTOL` of the start's gap: a noise-free truth's criterion is 0 up to round-off)."""
    gap = (sets["criterion_start"] - sets["criterion_truth"]).abs()
    return sets["criterion_found"] <= sets["criterion_truth"] + margin + AT_TRUTH_RTOL * gap


def summary_markdown(params: pd.DataFrame, sets: pd.DataFrame, config: SweepConfig,
                     spec: RecoverySpec) -> str:
    """The study's tables per strategy and condition (SYNTHETIC)."""
    md = [f"# Recovery study of sweep {config.name!r} (SYNTHETIC references)", "",
          f"{spec.hidden} hidden sets at random grid nodes of the {params['param'].nunique()} "
          f"tuned parameters (seed {spec.seed}); the other parameters at the start set's "
          f"values. Conditions: same = noise-free with the fit's excitation, other = "
          f"noise-free with another excitation, noisy = {spec.noise:g} relative noise with "
          f"another excitation. R = (C_found - C_truth) / (C_start - C_truth).", "",
          "C_found <= C_truth counts the fits whose criterion is at or below the truth's; "
          "'+ noise' allows the criterion's estimation noise at the answer, the margin within "
          "which the least-squares strategy undoes moves (docs/search.md).", "",
          "| strategy | condition | sets | median R | max R | C_found <= C_truth | "
          "C_found <= C_truth + noise | on node | within one node | determined at truth "
          "within one node | 95 % intervals covering (determined + weakly) | median wall s |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for (strategy, condition), s in sets.groupby(["strategy", "condition"], sort=False):
        p = params[(params["strategy"] == strategy) & (params["condition"] == condition)]
        det = p[p["label_at_truth"] == "determined"]
        det_ok = f"{(det['node_error'].abs() <= 1).mean():.2f} of {len(det)}" if len(det) else "-"
        cov = p[p["label_at_truth"].isin(["determined", "weakly determined"])
                & p["covered"].notna()]
        cov_s = f"{cov['covered'].astype(bool).mean():.2f} of {len(cov)}" if len(cov) else "-"
        md.append(
            f"| {strategy} | {condition} | {len(s)} | {s['gap_left'].median():.3g} | "
            f"{s['gap_left'].max():.3g} | "
            f"{int(at_or_below_truth(s).sum())} of {len(s)} | "
            f"{int(at_or_below_truth(s, s['noise'].fillna(0.0)).sum())} of {len(s)} | "
            f"{s['on_node'].sum()} of {s['params'].sum()} | "
            f"{s['within_one'].sum()} of {s['params'].sum()} | {det_ok} | {cov_s} | "
            f"{s['wall_s'].median():.0f} |")
    if params["label_at_truth"].astype(bool).any():
        md += ["", "Per identify label at the truth (the noisy reference's analysis at the hidden "
               "set): how often the answer is within one node, and how often its 95 % interval "
               "covers the truth (the labels' calibration).", "",
               "| strategy | condition | label at truth | parameters | within one node | "
               "interval covers the truth |", "|---|---|---|---|---|---|"]
        for (strategy, condition, label), p in params.groupby(
                ["strategy", "condition", "label_at_truth"], sort=False):
            cov = p[p["covered"].notna()]
            md.append(f"| {strategy} | {condition} | {label or '-'} | {len(p)} | "
                      f"{(p['node_error'].abs() <= 1).mean():.2f} | "
                      + (f"{cov['covered'].astype(bool).mean():.2f}" if len(cov) else "-")
                      + " |")
    return "\n".join(md) + "\n"
