"""A sweep's optional `refine:` step (docs/refine.md): gradient refinement of the grid
search's result (`search.refine`), its history (refine.parquet, written after every
iteration) and its best vector (params_refined.yaml)."""

from __future__ import annotations

import logging
from pathlib import Path

import pandas as pd

from mjx_shm.criterion import reference as reference_lib
from mjx_shm.search import refine as refine_lib
from mjx_shm.search import objective as objective_lib
from mjx_shm.search.evaluate import sweep_reference
from mjx_shm.sweep.config import SweepConfig
from mjx_shm.sweep.store import REFINE_HISTORY, REFINED_PARAMS, atomic_write, params_yaml

log = logging.getLogger(__name__)


def write_history(out: Path, history: pd.DataFrame) -> Path:
    """refine.parquet in `out`, written atomically."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / REFINE_HISTORY
    atomic_write(path, lambda tmp: history.to_parquet(tmp, index=False))
    return path


def refine_after_search(config: SweepConfig, theta0, out: str | Path,
                        reference: reference_lib.Reference | None = None,
                        objective: objective_lib.Objective | None = None,
                        start_label: str | None = None) -> refine_lib.RefineResult:
    """Refines the grid search's result (`config.refine` set).

    Writes refine.parquet (history) and params_refined.yaml (best vector) in `out`.

    Args:
      config: the sweep definition with `refine`.
      theta0: (32,) the grid search's final vector.
      out: the sweep's output folder.
      reference: the evaluator's reference (None: `config.reference`'s, `sweep_reference`).
      objective: an `Objective` to reuse (its compiled stages; tests), built here if None.
        It must have been built for `config`'s reference, settings, criterion and motions.
      start_label: how params_refined.yaml names `theta0` (e.g. a --start file and the base
        that completed it); None: not named.
    """
    rs, out, crit = config.refine, Path(out), config.criterion
    if reference is None and objective is None:
        reference = sweep_reference(config.reference, config.simulation, out)
    if objective is None:
        objective = objective_lib.Objective(config.simulation, reference, motions=rs.motions,
                                         criterion=crit.name, g_ref=crit.g_ref)
    elif (objective.motions, objective.criterion_name) != (rs.motions, crit.name):
        raise ValueError(f"refine: the given objective is for motions {objective.motions} and "
                         f"criterion {objective.criterion_name!r}, the sweep asks for "
                         f"{rs.motions} and {crit.name!r}")
    log.info("refine: Adam on %s (%s mode), %d iterations x %d start(s), motions %s",
             ", ".join(rs.params), rs.mode, rs.iterations, rs.n_starts, ", ".join(rs.motions))
    if config.simulation.ensemble > 1:
        log.info("refine: the objective simulates the %g s long record, not the search's "
                 "ensemble of %d records (docs/refine.md)", config.simulation.duration,
                 config.simulation.ensemble)
    result = refine_lib.refine(objective, theta0, rs,
                               on_history=lambda history: write_history(out, history))
    header = (f"Gradient refinement of sweep {config.name!r}: best criterion "
              f"({crit.name}, summed over {', '.join(rs.motions)}) "
              f"{result.criterion:.6g} after {result.n_evaluations} evaluations.",
              "Criterion with a fixed-length settle (docs/refine.md).") + (
                  (f"Started from {start_label}.",) if start_label else ())
    atomic_write(out / REFINED_PARAMS,
                 lambda tmp: tmp.write_text(params_yaml(result.theta, header)))
    log.info("refine: criterion %.6g -> %.6g; %s, %s", float(result.history["criterion"].iloc[0]),
             result.criterion, out / REFINE_HISTORY, out / REFINED_PARAMS)
    return result
