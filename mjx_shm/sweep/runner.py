"""Run a sweep: build (or take) an evaluator, open the results store, search, finish.

`run_sweep` is what ``mjx-shm sweep FILE.yaml`` calls. Re-running it on the same
output folder resumes: finished nodes come from nodes.parquet, so an interrupted
run continues where it stopped and a finished one is replayed without evaluating.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from mjx_shm.console import one_line
from mjx_shm.interrupt import Terminated
from mjx_shm.model import names
from mjx_shm.response import table as table_lib
from mjx_shm.search.evaluate import build_evaluator, check_reference
from mjx_shm.search.linear import EVALUATORS
from mjx_shm.search.loop import Evaluator, SearchResult, search
from mjx_shm.simulate.engines import distributed
from mjx_shm.simulate.physics import stability
from mjx_shm.sweep.config import SweepConfig
from mjx_shm.sweep.inputs import bundled_set
from mjx_shm.sweep.fitting import fit_sweep
from mjx_shm.sweep.identify_step import identify_after_search
from mjx_shm.sweep.refine_step import refine_after_search
from mjx_shm.sweep.lock import FolderLock
from mjx_shm.sweep.store import (ResultStore, check_output, clean_temp_files, has_results,
                                 move_aside)

log = logging.getLogger(__name__)
MAX_BIN_HZ = 0.5      # coarser Welch bins than this get a warning (`preflight`)


def build_default_evaluator(config: SweepConfig) -> Evaluator:
    """The simulator-backed evaluator (`mjx_shm.search.evaluate.build_evaluator`)."""
    return build_evaluator(config.simulation, config.reference, config.criterion,
                           config.start_theta(), [g.size + 1 for g in config.pairs],
                           Path(config.output),
                           evaluator=EVALUATORS[config.simulation.method])


class SweepInterrupted(KeyboardInterrupt):
    """A sweep stopped by Ctrl-C or SIGTERM after its state was saved; the message is the
    one line the CLI prints. `exit_code`: 130 (Ctrl-C) or 143 (SIGTERM)."""

    def __init__(self, message: str, exit_code: int = 130):
        super().__init__(message)
        self.exit_code = exit_code


def preflight(config: SweepConfig, out: Path, restart: bool = False,
              force: bool = False) -> None:
    """Everything checkable before a byte is written or a run simulated (issues 25, 32): the
    output path (a sweep's folder or a new one), a stored definition in it, stored passes a
    lower max_passes would drop (unless `force`), and a reference file's coverage of every
    motion, segment and dof the criterion needs. The definition itself was checked by
    `load_config`.

    Raises:
      ValueError (SweepMismatch among them), FileNotFoundError: one line naming the problem.
    """
    stored = check_output(out, config.definition_hash(), restart)
    done = int((stored or {}).get("passes_done") or 0)
    if config.strategy == "pairwise" and done > config.loop.max_passes and not force:
        cut = config.loop.max_passes + 1
        raise ValueError(f"{out} holds {done} passes; max_passes {config.loop.max_passes} would "
                         f"drop pass{'es' if cut < done else ''} "
                         f"{cut}{f'-{done}' if cut < done else ''}: use --max-passes {done} "
                         f"(or more), --force to drop them, or another --out folder")
    # Welch segments are min(10 s, duration / 2) long (search.evaluate.welch_for): short runs have
    # coarse bins that the criterion band (0.25, 8] Hz barely samples. Allowed (tests use
    # them), never silently.
    sim = config.simulation
    if sim.method != "time" and "lateral" in sim.linear_motions:
        log.warning("simulation.linear_motions includes lateral: at 0.3 m/s^2 rms the "
                    "linearised model is not the model's lateral response (the backrest "
                    "friction slips; docs/linear.md), so method %s there evaluates another "
                    "model", sim.method)
    bin_hz = 1.0 / min(10.0, sim.duration / 2)
    if bin_hz > MAX_BIN_HZ:
        log.warning("simulation.duration %g s gives %.2g Hz frequency bins (coarser than "
                    "%g Hz): the criterion sees few bins; the thesis analyses 40 s (0.1 Hz)",
                    config.simulation.duration, bin_hz, MAX_BIN_HZ)
    if config.reference.file is not None:
        where = f"{config.source}: " if config.source is not None else ""
        try:
            check_reference(config.reference.file, config.simulation,
                            [g.motion for g in config.pairs])
        except ValueError as err:
            raise ValueError(f"{where}reference.file: {err}") from None


def check_step(config: SweepConfig) -> None:
    """The time step's stability limit (`simulate.physics.stability`) at the sets whose divergence
    would end the sweep, the start set and a synthetic reference's set, before the evaluator
    is built (issue 32); grid nodes above the limit only diverge, so they are named in the
    log (the stiffest node of each pair's stiffness axis, the other values the start's).

    Raises:
      stability.StepError: one line naming the file, the key, the limit and the spring.
    """
    where = f"{config.source}: " if config.source is not None else ""
    dt = config.simulation.timestep
    sets = [("the start set", config.start_theta())]
    if config.reference.synthetic is not None:
        name = config.reference.synthetic.params
        sets.append((f"the synthetic reference's set {name!r}", bundled_set(name)))
    for label, theta in sets:
        try:
            stability.check_timestep(dt, theta, label, key="simulation.timestep")
        except stability.StepError as err:
            raise stability.StepError(f"{where}{err}") from None
    start = config.start_theta()
    for g in config.pairs:
        theta = start.copy()
        theta[names.PARAM_INDEX[g.stiffness.name]] = float(np.max(g.stiffness.values))
        lim = stability.step_limit(theta)
        if dt > lim.limit:
            log.warning("%s %s: at %s = %g the step %g s is above the stability limit %.3g s "
                        "(mostly %s): such nodes will diverge", g.motion, g.label,
                        g.stiffness.name, float(np.max(g.stiffness.values)), dt, lim.limit,
                        lim.spring)


def _lock(out: Path) -> tuple[FolderLock, bool]:
    """(the held lock, whether `out` was created for it)."""
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        lock = FolderLock(out).acquire()
    except BaseException:
        if created:
            _remove_if_empty(out)
        raise
    if lock.took_over:
        log.info("took over the stale lock of %s (no longer running)", lock.took_over)
    return lock, created


def _remove_if_empty(out: Path) -> None:
    try:
        out.rmdir()                    # only an empty folder: what a refused run created
    except OSError:
        pass


def _restart(out: Path, lock: FolderLock) -> FolderLock:
    """Moves the results aside while holding their lock, then locks the new folder: no
    running sweep can be moved from under itself (its lock refuses us first)."""
    moved = move_aside(out)
    log.info("moved previous results to %s", moved)
    lock.path = moved / lock.path.name
    out.mkdir(parents=True, exist_ok=True)
    try:
        return FolderLock(out).acquire()
    finally:
        lock.release()


def run_sweep(config: SweepConfig, evaluator: Evaluator | None = None,
              out: str | Path | None = None, restart: bool = False, *,
              progress: bool = True, refine_objective=None, force: bool = False,
              after: Sequence[Callable[[Path], object]] = ()) -> SearchResult:
    """Run (or resume) the sweep `config`.

    Order (issues 25, 32): validate (`preflight`), lock the folder (`lock.FolderLock`; a
    folder in use by a live sweep is refused), move old results aside on `restart`, then
    build the evaluator (which may simulate a synthetic reference) and write; the `after`
    steps (the plot report) run last, under the same lock. A refused run writes nothing; a
    folder it created for its lock is removed again. The manifest's status ends "finished"
    (its `report` key "written" once the `after` steps are done), "interrupted" (Ctrl-C or
    SIGTERM at any point, the report's steps included) or "failed" (an error, e.g. a full
    disk); either of the last two resumes when run again.

    Args:
      config: the sweep definition (`config.load_config`).
      evaluator: None builds the real one (and closes it at the end); tests pass fakes.
      out: output folder (default `config.output`).
      restart: move existing results in `out` aside and start afresh.
      progress: tqdm bars.
      refine_objective: a `refine.Objective` for the `refine:` step to reuse (tests).
      force: drop stored passes beyond `loop.max_passes` (refused otherwise).
      after: steps run on `out` once the results are written (a step whose library is
        missing, an ImportError, is skipped with a log line).

    Returns:
      The `SearchResult`; the same tables are in `out` (see `store`).

    Raises:
      store.SweepMismatch: `out` holds results of another definition or evaluator.
      lock.FolderLocked: another sweep is writing into `out`.
      SweepInterrupted: Ctrl-C or SIGTERM; the manifest says "interrupted".
    """
    out = Path(out) if out is not None else config.output
    out = distributed.output_folder(out)   # under jax.distributed, process i > 0 keeps a mirror
    start = config.start_theta()      # fails early on an unknown start set
    preflight(config, out, restart, force)
    if evaluator is None:             # the real simulator: the step must be stable
        check_step(config)
    lock, created = _lock(out)
    own = evaluator is None
    store, ok, during = None, False, None
    try:
        if restart and has_results(out):
            lock = _restart(out, lock)
        removed = clean_temp_files(out)
        if removed:
            log.info("removed %d temporary file(s) left by an interrupted run", removed)
        if evaluator is None:
            # its synthetic reference is cached in the folder written, `out`
            evaluator = build_default_evaluator(
                config if Path(config.output) == out else replace(config, output=out))
        store = ResultStore(out, definition_hash=config.definition_hash(),
                            fingerprint=evaluator.fingerprint(),
                            criterion_name=config.criterion.name, name=config.name)
        result = _run(config, evaluator, store, start, out, progress, refine_objective)
        if after:
            during = "report"
            store.note_report("pending")
            _after(after, out)
            store.note_report("written")
        ok = True
        return result
    except KeyboardInterrupt as err:
        if store is not None:
            store.mark_interrupted(during)
        how = "by SIGTERM" if isinstance(err, Terminated) else ""
        if during == "report":
            saved = (f"the results are saved in {out}, the report is not complete: run the "
                     f"same command again, or `mjx-shm plot {out}`")
        elif store is not None:
            saved = f"finished grids are saved in {out}; run the same command again to resume"
        else:
            saved = "no results were stored yet"
        raise SweepInterrupted(f"interrupted{' ' + how if how else ''}: {saved}",
                               getattr(err, "exit_code", 130)) from None
    except Exception as err:
        if store is not None:         # e.g. a full disk: what is stored stays, resumable
            store.mark_failed(one_line(err))
        raise
    finally:
        if own and evaluator is not None:
            close = getattr(evaluator, "close", None)
            if close is not None:
                close(kill=not ok)     # an error or interrupt: end the workers at once
        lock.release()
        if created and store is None:
            _remove_if_empty(out)


def _after(steps, out: Path) -> None:
    for step in steps:
        try:
            step(out)
        except ImportError as err:    # e.g. no matplotlib: the results stand without it
            log.info("no report (%s)", err)


def _run(config, evaluator, store, start, out, progress, refine_objective) -> SearchResult:
    if config.source is not None and config.source.is_file():
        store.save_definition(config.source.read_text())
    if config.reference.file is not None:
        log.info("reference: %s (%s)", config.reference.file, config.reference.found_via)
    else:
        s = config.reference.synthetic
        log.info("reference: SYNTHETIC, from parameter set %r (seed %d, noise %g)",
                 s.params, s.seed, s.noise)
    cache = store.cache()
    log.info("sweep %r: %d pairs, %d nodes per pass, up to %d passes -> %s%s", config.name,
             len(config.pairs), config.n_nodes, config.loop.max_passes, out,
             f" (resuming: {len(cache)} evaluations stored)" if len(cache) else "")
    if config.strategy == "pairwise":
        result = search(store.counting(evaluator), start, config.pairs, config.loop,
                        cache=cache, on_grid_done=store.add_step, on_pass_done=store.add_pass,
                        progress=progress)
    else:
        result = fit_sweep(config, store.counting(evaluator), store, start, cache,
                           config.least_squares)
    store.finish(result)
    write_gains(evaluator, result, out)
    if config.refine is not None:     # optional gradient refinement (docs/refine.md)
        refined = refine_after_search(config, result.theta, out,
                                      reference=getattr(evaluator, "reference", None),
                                      objective=refine_objective)
    reference = getattr(evaluator, "reference", None)
    if config.identify is not None and reference is not None:
        # the identifiability analysis at the answer (docs/identify.md); `identify: false`
        # turns it off. Evaluators without a reference (test fakes) have nothing to analyse.
        theta = refined.theta if config.refine is not None else result.theta
        analysis = identify_after_search(config, theta, out, reference=reference)
        store.annotate_params(analysis["summary"])
    last = result.passes[-1]
    log.info("done after pass %d (%s): total criterion %.6g; %d nodes evaluated, %d skipped "
             "(already stored or repeated) -> %s", last.pass_index, result.stop_reason,
             last.total, result.n_evaluated, result.n_skipped, out)
    return result


def write_gains(evaluator: Evaluator, result: SearchResult, out: Path) -> Path | None:
    """gains.parquet: gains and coherence of the model after each pass (node = pass index,
    0 = start set) in all three motions, and the reference rows (labelled synthetic if so).

    Evaluators without `gains_table` (test fakes) skip it."""
    table = getattr(evaluator, "gains_table", None)
    if table is None:
        return None
    thetas = np.stack([p.theta for p in result.passes])
    df = table(thetas, [p.pass_index for p in result.passes])
    synthetic = bool(getattr(getattr(evaluator, "reference", None), "synthetic", False))
    path = Path(out) / "gains.parquet"
    table_lib.write_gains(df, path, metadata={"synthetic": str(synthetic).lower()})
    return path
