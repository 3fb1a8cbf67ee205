"""The `identify:` step of a sweep and the `mjx-shm identify` command (docs/identify.md).

The analysis itself is `mjx_shm.identify` (which never reads a sweep definition); this module
turns a sweep definition into its settings: the simulation, reference, criterion and free
parameters (by default those of the sweep's pairs).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from dataclasses import replace
from pathlib import Path

import numpy as np

from mjx_shm.console import log_to_stderr
from mjx_shm.model import names
from mjx_shm.sweep.blocks import parse_identify
from mjx_shm.sweep.config import IdentifySpec
from mjx_shm.sweep.inputs import ConfigError, Ctx

log = logging.getLogger(__name__)


def identify_after_search(config, theta, out: str | Path, reference=None,
                          spec: IdentifySpec | None = None,
                          reference_folder: str | Path | None = None,
                          label: str = "the sweep's result") -> dict:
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
    """
    from mjx_shm.identify import jacobian, study
    from mjx_shm.search.evaluate import sweep_reference
    from mjx_shm.search.space import LogSpace

    spec = spec or config.identify or IdentifySpec()
    out = Path(out)
    settings = config.simulation
    sim = jacobian.fixed_settle_simulation(settings.long_record())
    try:
        # a set that itself diverges is refused before a synthetic reference is simulated
        # and cached in `out`
        study.check_set(sim, theta, spec.motions, label,
                        LogSpace.of(spec.free_params(config.pairs)))
        if reference is None:
            reference = sweep_reference(config.reference, settings, out)
        return _analyse(config, theta, out, reference, spec, label, sim)
    finally:
        sim.close()


def _analyse(config, theta, out: Path, reference, spec: IdentifySpec, label: str, sim) -> dict:
    from mjx_shm.identify import recovery, study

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


def register(subparsers) -> None:
    """Add the `identify` subcommand."""
    p = subparsers.add_parser(
        "identify", help="which parameters the gains determine: sensitivities, intervals, "
                         "recovery study",
        description="Gauss-Newton identifiability of a parameter set against a sweep's "
                    "reference (docs/identify.md): Jacobian of the criterion's weighted "
                    "residuals in log space, information matrix, standard errors, 95 % "
                    "intervals, correlations and labels; optionally a recovery study of N "
                    "hidden sets with SYNTHETIC references. Settings not given here come from "
                    "the sweep's `identify:` block, else the defaults.")
    p.add_argument("--sweep", required=True, help="sweep definition (reference, simulation, "
                                                  "criterion, pairs)")
    p.add_argument("--params", help="bundled parameter set or a YAML file of all 32 values "
                                    "(default: the sweep's params.yaml if it finished, else "
                                    "its start)")
    p.add_argument("--base", metavar="SET",
                   help="bundled set that completes a --params file lacking some names "
                        "(default: such a file is refused); the report names it")
    p.add_argument("--out", help="output folder (default: <the sweep's output>/identify)")
    p.add_argument("--free", help="comma-separated free parameters, or 'all' (default: the "
                                  "sweep's pairs)")
    p.add_argument("--motions", help="comma-separated motions (default: all three)")
    p.add_argument("--jacobian", choices=("central", "autodiff", "both"),
                   help="central differences, forward-mode autodiff (MJX), or both compared "
                        "(default central)")
    p.add_argument("--sigma", choices=("residuals", "coherence"),
                   help="the gains' noise level: from the fit's residuals, or from the "
                        "reference's coherence (default residuals)")
    p.add_argument("--step", type=float, help="central-difference step in log space")
    p.add_argument("--recovery", type=int, metavar="N", help="hidden sets of a recovery study")
    p.add_argument("--noise", type=float, help="recovery references' relative noise")
    p.add_argument("--iterations", type=int, help="Levenberg-Marquardt iterations per fit")
    p.add_argument("--seed", type=int, help="recovery draws' seed")
    p.add_argument("--same-excitation", action="store_true", default=None,
                   help="recovery references with the fit's own excitation (noise only)")
    p.add_argument("--excitation-draws", type=_draws, metavar="M",
                   help="simulations with other excitation seeds for the intervals' excitation "
                        "term, or 'auto' (default: 8 where the reference's excitation differs "
                        "from the model's, 0 where it is the same)")
    p.add_argument("--duration", type=float, help="override simulation.duration (s)")
    p.add_argument("--settle-time", type=float, help="override simulation.settle_time (s)")
    p.add_argument("--backend", help="override simulation.backend")
    p.add_argument("--chunk-size", type=int, help="override batch.chunk_size (rows per "
                                                  "compiled batch call on a GPU)")
    p.set_defaults(func=_identify)


def _draws(text: str) -> str | int:
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected auto or an integer >= 0, got {text!r}")
    return value


def _theta(config, given: str | None, base: str | None = None) -> tuple[np.ndarray, str]:
    """The analysed set and how to name it: --params by the rule of every command
    (`model.params.load_params`), else the finished sweep's params.yaml, else its start."""
    from mjx_shm.model import params as params_lib
    from mjx_shm.sweep.store import PARAMS

    if given:
        source = params_lib.load_params(given, base)
        return source.params.to_array(), source.label()
    done = Path(config.output) / PARAMS
    if done.is_file():
        return params_lib.load_params(str(done)).params.to_array(), str(done)
    return config.start_theta(), "the sweep's start"


class _Flags(Ctx):
    """The `identify:` parser's checks on command-line values: errors name the flag."""

    FLAGS = {"params": "--free"}

    def error(self, path: str, problem: str) -> ConfigError:
        key = path.split(".", 1)[-1].split("[", 1)[0]
        return ConfigError(f"{self.FLAGS.get(key, '--' + key.replace('_', '-'))}: {problem}")


def identify_spec(config, args: argparse.Namespace) -> IdentifySpec:
    """The sweep's `identify:` settings with the command line's on top, checked by the
    same parser as the YAML (`sweep.blocks.parse_identify`): an unknown --free name, a
    --step <= 0 or a negative --noise is refused before anything runs or is written."""
    base = config.identify or IdentifySpec()
    d = {f.name: getattr(base, f.name) for f in dataclasses.fields(IdentifySpec)}
    d["params"], d["motions"] = list(d["params"]), list(d["motions"])
    if args.free:
        d["params"] = list(names.PARAM_NAMES) if args.free == "all" else [
            n.strip() for n in args.free.split(",") if n.strip()]
    if args.motions:
        d["motions"] = [m.strip() for m in args.motions.split(",")]
    for key in ("jacobian", "sigma", "step", "recovery", "noise", "iterations", "seed",
                "same_excitation", "excitation_draws"):
        if getattr(args, key) is not None:
            d[key] = getattr(args, key)
    if d["excitation_draws"] is None:
        d["excitation_draws"] = "auto"
    calibration = d.pop("calibration")      # read once already: its scale travels as a number
    spec = parse_identify(_Flags("mjx-shm identify", Path.cwd()), d)
    return dataclasses.replace(spec, calibration=calibration)


def _identify(args: argparse.Namespace) -> int:
    from mjx_shm.simulate import stability
    from mjx_shm.sweep.config import load_config, simulation_spec

    log_to_stderr()
    config = load_config(args.sweep)
    spec = identify_spec(config, args)
    if args.chunk_size is not None and args.chunk_size < 1:
        raise ValueError(f"--chunk-size: expected an integer >= 1, got {args.chunk_size}")
    # identify simulates long records (identify.study.identify_at): an override of the
    # duration then need not suit the sweep's ensemble
    sim = dataclasses.asdict(config.simulation.long_record())
    for key in ("duration", "settle_time", "backend"):
        if getattr(args, key) is not None:
            sim[key] = getattr(args, key)
    config = replace(config, simulation=simulation_spec(sim, source="command line"))
    if args.chunk_size is not None:
        config = replace(config, simulation=replace(config.simulation, chunk_size=args.chunk_size))
    theta, where = _theta(config, args.params, args.base)
    stability.check_timestep(config.simulation.timestep, theta, where, key="simulation.timestep")
    out = Path(args.out) if args.out else Path(config.output) / "identify"
    log.info("identify: parameter set from %s", where)
    # a synthetic reference the sweep has already simulated is reused from its folder (never
    # written there: with changed simulation settings it is simulated into `out`)
    cached = Path(config.output) / "reference_synthetic.parquet"
    folder = (config.output if cached.is_file() and args.duration is None
              and args.settle_time is None else out)
    res = identify_after_search(config, theta, out, spec=spec, reference_folder=folder,
                                label=where)
    labels = res["summary"]["label"].value_counts().to_dict()
    print(f"wrote {out / 'identify.parquet'} and {out / 'identify_report.md'}: "
          + ", ".join(f"{v} {k}" for k, v in labels.items()))
    if res["recovery"] is not None:
        cov = res["recovery"]["coverage"]
        print(f"recovery study (SYNTHETIC references): coverage of 95 % intervals "
              f"{float(cov['coverage'].iloc[-1]):.2f} over {int(cov['fits'].iloc[-1])} "
              f"parameter fits (noise-only intervals "
              f"{float(cov['coverage_noise_only'].iloc[-1]):.2f}; excitation term "
              f"{res['recovery']['excitation'][2]})")
    return 0
