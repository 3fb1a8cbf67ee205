"""CLI: ``mjx-shm sweep FILE.yaml``, ``recover``, ``refine``, ``reference synth`` and
``identify``."""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import asdict, fields, replace
from pathlib import Path

import numpy as np

from mjx_shm import files
from mjx_shm.console import log_to_stderr
from mjx_shm.model import names, params as params_lib
from mjx_shm.simulate.engines import distributed
from mjx_shm.simulate.physics import stability
from mjx_shm.sweep import runner
from mjx_shm.sweep.blocks import parse_identify
from mjx_shm.sweep.config import (SIMULATION_KEYS, IdentifySpec, default_refine, load_config,
                                  simulation_spec, with_overrides)
from mjx_shm.sweep.identify_step import identify_after_search
from mjx_shm.sweep.inputs import ConfigError, Ctx
from mjx_shm.sweep.recovery import RecoverySpec, recover
from mjx_shm.sweep.refine_step import refine_after_search
from mjx_shm.sweep.store import PARAMS


# Steps the primary process runs on a finished sweep's output folder, unless --no-report: the
# plot stage adds its report here when it registers its commands (plot/commands.py), so the
# sweep stage never imports the stage above it.
AFTER_SWEEP: list = []


def register(subparsers) -> None:
    """Add the `sweep` and `reference` subcommands."""
    p = subparsers.add_parser("sweep", help="run or resume a grid-search sweep (YAML file)",
                              description="Run or resume the sweep defined in FILE.yaml "
                                          "(docs/sweeps.md).")
    p.add_argument("file", help="sweep definition, e.g. sweeps/demo.yaml")
    p.add_argument("--out", help="output folder (default: the file's `output`)")
    p.add_argument("--restart", action="store_true",
                   help="move existing results in the output folder aside and start afresh")
    p.add_argument("--max-passes", type=int, help="override loop.max_passes")
    # loop.SCHEDULES, spelled out: importing the search here would load NumPy for every command
    p.add_argument("--schedule", choices=("sequential", "concurrent"),
                   help="override loop.schedule (concurrent: the motions' chains side by side)")
    # blocks.STRATEGIES, spelled out for the same reason
    p.add_argument("--strategy", choices=("least_squares", "pairwise"),
                   help="override loop.strategy (pairwise: the thesis's two-parameter grid "
                        "search; least_squares: every parameter at once, the default)")
    p.add_argument("--force", action="store_true",
                   help="accept more grid nodes per pass than max_nodes (default 1,000,000), "
                        "and drop the stored passes beyond a lower --max-passes")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bars (the default when stderr is not a terminal)")
    p.add_argument("--no-report", action="store_true", help="skip the plot report")
    d = p.add_argument_group("several hosts (jax.distributed; docs/multi_gpu.md)")
    d.add_argument("--distributed", action="store_true",
                   help="join a multi-process run; alone, JAX detects the cluster (SLURM, MPI)")
    d.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address")
    d.add_argument("--num-processes", type=int, metavar="N", help="processes in the run")
    d.add_argument("--process-id", type=int, metavar="I", help="this process, 0..N-1")
    p.set_defaults(func=_sweep, before_jax=_distributed)

    r = subparsers.add_parser(
        "recover", help="recovery study through the sweep itself: hidden sets, SYNTHETIC "
                        "references, the sweep's search on each",
        description="Draw N hidden parameter sets (every parameter the sweep tunes at a random "
                    "node of its grid, the others at the start set's values), make SYNTHETIC "
                    "references of them (noise-free with the fit's excitation, noise-free "
                    "with another excitation, noisy with another excitation), run the sweep's "
                    "search on each and report how close it came (docs/search.md).")
    r.add_argument("--sweep", required=True, help="sweep definition (pairs, grids, simulation, "
                                                  "criterion, strategy)")
    r.add_argument("--hidden", type=int, default=8, metavar="N", help="hidden sets (default 8)")
    r.add_argument("--seed", type=int, default=0, help="seed of the hidden nodes (default 0)")
    r.add_argument("--noise", type=float, default=0.05,
                   help="relative gain noise of the noisy condition (default 0.05)")
    r.add_argument("--conditions", default="same,other,noisy",
                   help="comma-separated: same, other, noisy (default all three)")
    r.add_argument("--strategies", help="comma-separated strategies to compare (default: the "
                                        "sweep's own), e.g. least_squares,pairwise")
    r.add_argument("--no-labels", action="store_true",
                   help="skip the identifiability analysis at each hidden set (its labels)")
    r.add_argument("--no-identify", action="store_true",
                   help="skip the analysis at each fit's answer (the intervals' coverage)")
    r.add_argument("--side-by-side", type=int, metavar="W",
                   help="fits run at once, their simulations in shared batches (default: all "
                        "hidden sets of a condition and strategy on a GPU, 1 on CPU)")
    r.add_argument("--out", help="output folder (default: <the sweep's output>/recovery)")
    r.set_defaults(func=_recover)

    f = subparsers.add_parser(
        "refine", help="gradient refinement alone, with a sweep YAML's settings",
        description="Run only the `refine:` stage of FILE.yaml (defaults if it has none) from "
                    "its `start` set or --start, without the grid search (docs/refine.md). "
                    "Writes refine.parquet and params_refined.yaml.")
    f.add_argument("file", help="sweep definition: reference, simulation, criterion, refine")
    f.add_argument("--start", help="bundled parameter set name or a YAML file of all 32 "
                                   "values (default: the file's `start`)")
    f.add_argument("--base", metavar="SET",
                   help="bundled set that completes a --start file lacking some names "
                        "(default: such a file is refused)")
    f.add_argument("--out", help="output folder (default: <the file's output>/refine)")
    f.set_defaults(func=_refine)

    r = subparsers.add_parser("reference", help="reference gains tables",
                              description="Make reference gains tables for a sweep's "
                                          "`reference: {file: ...}` (docs/sweeps.md).")
    rsub = r.add_subparsers(dest="reference_command", required=True)
    s = rsub.add_parser("synth", help="synthesise a reference from a bundled parameter set",
                        description="Simulate a bundled parameter set and write its gains, "
                                    "with multiplicative noise, as a SYNTHETIC reference table.")
    s.add_argument("--params", default="thesis_grid", help="bundled parameter set")
    s.add_argument("--seed", type=int, default=0, help="noise seed")
    s.add_argument("--noise", type=float, default=0.05, help="relative noise level")
    s.add_argument("--out", required=True, help="output table (.parquet or .csv)")
    s.add_argument("--sweep", help="take the simulation settings from this sweep YAML")
    for flag, kind in (("--timestep", float), ("--duration", float), ("--sample-rate", float),
                       ("--settle-time", float), ("--signal-seed", int), ("--backend", str)):
        s.add_argument(flag, type=kind, help="simulation setting (overrides --sweep)")
    s.set_defaults(func=_synth)
    _register_identify(subparsers)


def _logging() -> None:
    log_to_stderr()


def _distributed(args: argparse.Namespace) -> None:
    """`jax.distributed.initialize` when asked; must run before any JAX backend starts."""
    if args.distributed or args.coordinator or args.num_processes or args.process_id is not None:
        distributed.initialize(args.coordinator, args.num_processes, args.process_id)


def _sweep(args: argparse.Namespace) -> int:
    from tqdm.contrib.logging import logging_redirect_tqdm

    _logging()
    config = with_overrides(load_config(args.file, force=args.force), output=args.out,
                            max_passes=args.max_passes, schedule=args.schedule,
                            strategy=args.strategy)
    import jax                    # already started by the CLI (jax.distributed or not)

    primary = jax.process_index() == 0
    if not primary:               # one voice: the others only warn
        log_to_stderr(logging.WARNING)
    # tqdm's bars are escape sequences in a redirected log: bars only on a terminal
    progress = primary and not args.no_progress and sys.stderr.isatty()
    # SIGTERM and Ctrl-C are the CLI's (`mjx_shm.interrupt`): the sweep saves its manifest
    # as "interrupted" and ends its workers for both
    with logging_redirect_tqdm():
        runner.run_sweep(config, restart=args.restart, progress=progress, force=args.force,
                         after=AFTER_SWEEP if primary and not args.no_report else ())
    return 0


def _recover(args: argparse.Namespace) -> int:
    _logging()
    config = load_config(args.sweep)
    if not args.noise >= 0:
        raise ValueError(f"--noise: expected a relative noise level >= 0, got {args.noise:g}")
    split = lambda text: tuple(x.strip() for x in text.split(",") if x.strip())  # noqa: E731
    spec = RecoverySpec(hidden=args.hidden, seed=args.seed, noise=args.noise,
                        conditions=split(args.conditions),
                        strategies=split(args.strategies) if args.strategies
                        else (config.strategy,),
                        labels=not args.no_labels, identify=not args.no_identify,
                        side_by_side=args.side_by_side)
    out = Path(args.out) if args.out else config.output / "recovery"
    res = recover(config, spec, out)
    print((out / "recovery.md").read_text(), end="")
    print(f"wrote {out / 'recovery_sets.parquet'}, {out / 'recovery_params.parquet'} and "
          f"{out / 'calibration.json'} (SYNTHETIC references, {len(res['sets'])} fits; interval "
          f"scale {res['calibration']['interval_scale']:.3g})")
    return 0


def _refine(args: argparse.Namespace) -> int:
    _logging()
    config = load_config(args.file)
    if config.refine is None:
        config = replace(config, refine=default_refine(config.pairs))
    theta, label = config.start_theta(), "the start set"
    if args.start:
        source = params_lib.load_params(args.start, args.base)
        theta, label = source.params.to_array(), repr(source.label())
    stability.check_timestep(config.simulation.timestep, theta, label, key="simulation.timestep")
    out = Path(args.out) if args.out else config.output / "refine"
    refine_after_search(config, theta, out, start_label=label)
    return 0


def _synth(args: argparse.Namespace) -> int:
    files.check_target(args.out, (".parquet", ".csv"))    # before anything is simulated
    _logging()
    base = asdict(load_config(args.sweep).simulation) if args.sweep else {}
    for key in SIMULATION_KEYS:   # no flags for the ensemble keys: references are long records
        if getattr(args, key, None) is not None:
            base[key] = getattr(args, key)
    sim = simulation_spec(base, source="command line")
    if not args.noise >= 0:
        raise ValueError(f"--noise: expected a relative noise level >= 0, got {args.noise:g}")
    stability.check_timestep(sim.timestep, params_lib.get_set(args.params).to_array(),
                             repr(args.params), key="simulation.timestep")
    try:   # at call time: a simulator stack that cannot load is one line, not a traceback
        from mjx_shm.search.evaluate import synthesize_reference
    except ModuleNotFoundError as err:
        if err.name != "mjx_shm.search.evaluate":
            raise
        raise ValueError("reference synthesis (mjx_shm.search.evaluate) is not available") from err
    out = synthesize_reference(args.params, args.seed, args.noise, Path(args.out), sim)
    print(f"wrote SYNTHETIC reference gains of {args.params!r} (seed {args.seed}, noise "
          f"{args.noise:g}) to {out or args.out}")
    return 0


def _register_identify(subparsers) -> None:
    """Add the `identify` subcommand (the sweep's `identify:` step on its own)."""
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
    d = {f.name: getattr(base, f.name) for f in fields(IdentifySpec)}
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
    return replace(spec, calibration=calibration)


def _identify(args: argparse.Namespace) -> int:
    log_to_stderr()
    config = load_config(args.sweep)
    spec = identify_spec(config, args)
    if args.chunk_size is not None and args.chunk_size < 1:
        raise ValueError(f"--chunk-size: expected an integer >= 1, got {args.chunk_size}")
    # identify simulates long records (identify.study.identify_at): an override of the
    # duration then need not suit the sweep's ensemble
    sim = asdict(config.simulation.long_record())
    for key in ("duration", "settle_time", "backend"):
        if getattr(args, key) is not None:
            sim[key] = getattr(args, key)
    config = replace(config, simulation=simulation_spec(sim, source="command line"))
    if args.chunk_size is not None:
        config = replace(config, simulation=replace(config.simulation, chunk_size=args.chunk_size))
    theta, where = _theta(config, args.params, args.base)
    stability.check_timestep(config.simulation.timestep, theta, where, key="simulation.timestep")
    out = Path(args.out) if args.out else Path(config.output) / "identify"
    logging.getLogger(__name__).info("identify: parameter set from %s", where)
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
