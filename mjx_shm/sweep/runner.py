"""Run a sweep: build (or take) an evaluator, open the results store, search, finish.

`run_sweep` is what ``mjx-shm sweep FILE.yaml`` calls. Re-running it on the same
output folder resumes: finished nodes come from nodes.parquet, so an interrupted
run continues where it stopped and a finished one is replayed without evaluating.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from mjx_shm.search.loop import Evaluator, SearchResult, search
from mjx_shm.sweep.config import SweepConfig
from mjx_shm.sweep.store import ResultStore

log = logging.getLogger(__name__)


def build_default_evaluator(config: SweepConfig) -> Evaluator:
    """The simulator-backed evaluator (`mjx_shm.search.evaluate.build_evaluator`)."""
    try:
        from mjx_shm.search.evaluate import build_evaluator   # lazy: heavy (JAX, MuJoCo)
    except ModuleNotFoundError as err:
        if err.name != "mjx_shm.search.evaluate":
            raise
        raise ValueError("the simulator-backed evaluator (mjx_shm.search.evaluate) is not "
                         "available in this installation") from err
    return build_evaluator(config)


def run_sweep(config: SweepConfig, evaluator: Evaluator | None = None,
              out: str | Path | None = None, restart: bool = False, *,
              progress: bool = True, refine_objective=None) -> SearchResult:
    """Run (or resume) the sweep `config`.

    Args:
      config: the sweep definition (`config.load_config`).
      evaluator: None builds the real one; tests pass fakes.
      out: output folder (default `config.output`).
      restart: move existing results in `out` aside and start afresh.
      progress: tqdm bars.
      refine_objective: a `refine.Objective` for the `refine:` step to reuse (tests).

    Returns:
      The `SearchResult`; the same tables are in `out` (see `store`).

    Raises:
      store.SweepMismatch: `out` holds results of another definition or evaluator.
    """
    out = Path(out) if out is not None else config.output
    if "jax" in sys.modules:          # under jax.distributed, process i > 0 keeps a mirror
        from mjx_shm.simulate import distributed

        out = distributed.output_folder(out)
    start = config.start_theta()      # fails early on an unknown start set
    if evaluator is None:
        evaluator = build_default_evaluator(config)
    store = ResultStore(out, definition_hash=config.definition_hash(),
                        fingerprint=evaluator.fingerprint(), criterion_name=config.criterion.name,
                        name=config.name, restart=restart)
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
    try:
        result = search(evaluator, start, config.pairs, config.loop, cache=cache,
                        on_grid_done=store.add_step, on_pass_done=store.add_pass,
                        progress=progress)
    except KeyboardInterrupt:
        store.mark_interrupted()
        log.warning("interrupted: finished grids are saved in %s; run the same command "
                    "again to resume", out)
        raise
    store.finish(result)
    write_gains(evaluator, result, out)
    if config.refine is not None:     # optional gradient refinement (docs/refine.md)
        from mjx_shm.search.refine import refine_after_search   # lazy: heavy (JAX)

        refine_after_search(config, result.theta, out,
                            reference=getattr(evaluator, "reference", None),
                            objective=refine_objective)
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
    import numpy as np

    from mjx_shm.response import table as table_lib

    thetas = np.stack([p.theta for p in result.passes])
    df = table(thetas, [p.pass_index for p in result.passes])
    synthetic = bool(getattr(getattr(evaluator, "reference", None), "synthetic", False))
    path = Path(out) / "gains.parquet"
    table_lib.write_gains(df, path, metadata={"synthetic": str(synthetic).lower()})
    return path
