"""The `identify:` step of a sweep (docs/identify.md); `mjx-shm identify` (sweep/commands.py)
runs it on its own.

The analysis itself is `mjx_shm.identify` (which never reads a sweep definition); this module
turns a sweep definition into its settings: the simulation, reference, criterion and free
parameters (by default those of the sweep's pairs).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from mjx_shm.identify import jacobian, recovery, study
from mjx_shm.search.evaluate import sweep_reference
from mjx_shm.search.space import LogSpace
from mjx_shm.sweep.config import IdentifySpec

log = logging.getLogger(__name__)


def analysis_simulation(config):
    """The simulation of the analysis of `config`: its long record, fixed-length settle
    (`jacobian.fixed_settle_simulation`)."""
    return jacobian.fixed_settle_simulation(config.simulation.long_record())


def identify_after_search(config, theta, out: str | Path, reference=None,
                          spec: IdentifySpec | None = None,
                          reference_folder: str | Path | None = None,
                          label: str = "the sweep's result", simulation=None) -> dict:
    """The analysis at `theta` (32,) with `config`'s settings, written into `out`
    (identify.parquet, plots/identify_*.png, identify_report.md; `identify.study`).

    Args:
      config: the sweep definition (`SweepConfig`).
      theta: (32,) the parameter set analysed (the sweep's result).
      out: folder written.
      reference: the evaluator's reference (None: the sweep's, from its file or cached).
      spec: settings (default `config.identify`, or the defaults when it has none).
      reference_folder: where a synthetic reference is cached (default `out`).
      label: how messages name `theta` (`identify.study.identify_at`).
      simulation: the `analysis_simulation` of `config` to use, kept open (e.g. shared by
        several analyses side by side, `simulate.coalesce`); default: a new one.
    """
    spec = spec or config.identify or IdentifySpec()
    out = Path(out)
    settings = config.simulation
    sim = simulation if simulation is not None else analysis_simulation(config)
    try:
        # a set that itself diverges is refused before a synthetic reference is simulated
        # and cached in `out`
        study.check_set(sim, theta, spec.motions, label,
                        LogSpace.of(spec.free_params(config.pairs)))
        if reference is None:
            reference = sweep_reference(config.reference, settings, out)
        return _analyse(config, theta, out, reference, spec, label, sim)
    finally:
        if simulation is None:
            sim.close()


def _analyse(config, theta, out: Path, reference, spec: IdentifySpec, label: str, sim) -> dict:
    settings = config.simulation
    rs = (recovery.RecoverySettings(n=spec.recovery, noise=spec.noise, seed=spec.seed,
                                    iterations=spec.iterations, step=spec.step,
                                    same_excitation=spec.same_excitation,
                                    excitation_draws=spec.excitation_draws)
          if spec.recovery > 0 else None)
    ids = study.IdentifySettings(params=spec.free_params(config.pairs), motions=spec.motions,
                                 criterion=config.criterion.name, g_ref=config.criterion.g_ref,
                                 jacobian=spec.jacobian, step=spec.step, sigma=spec.sigma,
                                 excitation_draws=spec.excitation_draws, recovery=rs,
                                 interval_scale=spec.interval_scale)
    log.info("identify: %d parameters (%s), jacobian %s, excitation draws %s%s -> %s",
             len(ids.params), ", ".join(ids.params), ids.jacobian,
             "auto" if ids.excitation_draws is None else ids.excitation_draws,
             f", recovery study of {rs.n} hidden sets" if rs else "", out)
    return study.identify_at(settings, reference, np.asarray(theta, dtype=float), ids, out,
                             base_recovery=config.start_theta(), label=label, simulation=sim)
