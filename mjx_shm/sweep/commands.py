"""CLI: ``mjx-shm sweep FILE.yaml`` and ``mjx-shm reference synth``."""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading
from pathlib import Path

from mjx_shm.console import log_to_stderr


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
                   help="accept more grid nodes per pass than max_nodes (default 1,000,000)")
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
    r.add_argument("--out", help="output folder (default: <the sweep's output>/recovery)")
    r.set_defaults(func=_recover)

    f = subparsers.add_parser(
        "refine", help="gradient refinement alone, with a sweep YAML's settings",
        description="Run only the `refine:` stage of FILE.yaml (defaults if it has none) from "
                    "its `start` set or --start, without the grid search (docs/refine.md). "
                    "Writes refine.parquet and params_refined.yaml.")
    f.add_argument("file", help="sweep definition: reference, simulation, criterion, refine")
    f.add_argument("--start", help="bundled parameter set name or a params YAML file "
                                   "(default: the file's `start`)")
    f.add_argument("--out", help="output folder (default: <the file's output>/refine)")
    f.set_defaults(func=_refine)

    r = subparsers.add_parser("reference", help="reference gains tables")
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


def _logging() -> None:
    log_to_stderr()


def _distributed(args: argparse.Namespace) -> None:
    """`jax.distributed.initialize` when asked; must run before any JAX backend starts."""
    if args.distributed or args.coordinator or args.num_processes or args.process_id is not None:
        from mjx_shm.simulate.engines import distributed

        distributed.initialize(args.coordinator, args.num_processes, args.process_id)


@contextlib.contextmanager
def terminate_on_sigterm():
    """SIGTERM raises `runner.Terminated` (a KeyboardInterrupt) in the main thread, so a
    terminated sweep saves its manifest as "interrupted" and ends its workers, as Ctrl-C
    does, instead of dying with status "running" and orphaned workers (issue 25)."""
    from mjx_shm.sweep.runner import Terminated

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Terminated()

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _sweep(args: argparse.Namespace) -> int:
    from tqdm.contrib.logging import logging_redirect_tqdm

    from mjx_shm.sweep.config import load_config, with_overrides
    from mjx_shm.sweep.runner import run_sweep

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
    with terminate_on_sigterm(), logging_redirect_tqdm():
        run_sweep(config, restart=args.restart, progress=progress)
    if primary and not args.no_report:
        for step in AFTER_SWEEP:
            try:
                step(config.output)
            except ImportError as err:
                logging.getLogger(__name__).info("no report (%s)", err)
    return 0


def _recover(args: argparse.Namespace) -> int:
    from mjx_shm.sweep.config import load_config
    from mjx_shm.sweep.recovery import RecoverySpec, recover

    _logging()
    config = load_config(args.sweep)
    split = lambda text: tuple(x.strip() for x in text.split(",") if x.strip())  # noqa: E731
    spec = RecoverySpec(hidden=args.hidden, seed=args.seed, noise=args.noise,
                        conditions=split(args.conditions),
                        strategies=split(args.strategies) if args.strategies
                        else (config.strategy,),
                        labels=not args.no_labels, identify=not args.no_identify)
    out = Path(args.out) if args.out else config.output / "recovery"
    res = recover(config, spec, out)
    print((out / "recovery.md").read_text(), end="")
    print(f"wrote {out / 'recovery_sets.parquet'} and {out / 'recovery_params.parquet'} "
          f"(SYNTHETIC references, {len(res['sets'])} fits)")
    return 0


def _refine(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from mjx_shm.model import params as params_lib
    from mjx_shm.sweep.config import default_refine, load_config
    from mjx_shm.sweep.refine_step import refine_after_search

    _logging()
    config = load_config(args.file)
    if config.refine is None:
        config = replace(config, refine=default_refine(config.pairs))
    theta = config.start_theta()
    if args.start:
        start = Path(args.start)
        theta = (params_lib.Params.from_yaml(start) if start.is_file()
                 else params_lib.get_set(args.start)).to_array()
    out = Path(args.out) if args.out else config.output / "refine"
    refine_after_search(config, theta, out)
    return 0


def _synth(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from mjx_shm.sweep.config import SIMULATION_KEYS, load_config, simulation_spec

    _logging()
    base = asdict(load_config(args.sweep).simulation) if args.sweep else {}
    for key in SIMULATION_KEYS:   # no flags for the ensemble keys: references are long records
        if getattr(args, key, None) is not None:
            base[key] = getattr(args, key)
    sim = simulation_spec(base, source="command line")
    try:
        from mjx_shm.search.evaluate import synthesize_reference
    except ModuleNotFoundError as err:
        if err.name != "mjx_shm.search.evaluate":
            raise
        raise ValueError("reference synthesis (mjx_shm.search.evaluate) is not available") from err
    out = synthesize_reference(args.params, args.seed, args.noise, Path(args.out), sim)
    print(f"wrote SYNTHETIC reference gains of {args.params!r} (seed {args.seed}, noise "
          f"{args.noise:g}) to {out or args.out}")
    return 0
