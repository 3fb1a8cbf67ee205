"""CLI: ``mjx-shm plot RESULTS_DIR`` writes the plots and report.md of a sweep;
``mjx-shm reproduce`` writes docs/REPRODUCTION.md (the thesis's findings, judged)."""

from __future__ import annotations

import argparse
from pathlib import Path

from mjx_shm.sweep import commands as sweep_commands


def register(subparsers) -> None:
    """Add the `plot` and `reproduce` subcommands; `mjx-shm sweep` then ends with the report."""
    if _report_after_sweep not in sweep_commands.AFTER_SWEEP:
        sweep_commands.AFTER_SWEEP.append(_report_after_sweep)
    p = subparsers.add_parser(
        "plot", help="plots and report.md of a sweep's results folder",
        description="Write RESULTS_DIR/plots/*.png (gains and coherence, criterion surfaces, "
                    "criterion per pass) and RESULTS_DIR/report.md.")
    p.add_argument("results_dir", metavar="RESULTS_DIR", help="a sweep's output folder")
    p.add_argument("--surfaces", choices=("all", "last", "none"), default="all",
                   help="criterion surfaces of all passes, the last pass only, or none")
    p.add_argument("--all-dofs", action="store_true",
                   help="gains figures with all six dofs, not only the required ones")
    p.set_defaults(func=_plot)

    r = subparsers.add_parser(
        "reproduce", help="simulate the thesis's model variants and judge its findings",
        description="Simulate the variants the thesis compares (backrest friction and shape, "
                    "time step, no-waist, masses, parameter sets) at its own values with the "
                    "MuJoCo C backend, and write a markdown table of the findings of Secs "
                    "4.3-4.4, 5.3 and 6.3-6.6 with measured numbers and verdicts, plus "
                    "gain/coherence figures (PNG, beside the document in img/reproduction/).")
    r.add_argument("--out", default="docs/REPRODUCTION.md", help="markdown file to write")
    r.add_argument("--duration", type=float, help="record length per run, s (default 40; "
                                                  "12 with --quick)")
    r.add_argument("--quick", action="store_true",
                   help="a subset of variants (default, no friction, single backrest, "
                        "no-waist) and 12 s records")
    r.add_argument("--workers", type=int, default=2, help="simulation processes")
    r.add_argument("--img-dir", help="figure folder (default: <out folder>/img/reproduction)")
    r.set_defaults(func=_reproduce)


def _plot(args: argparse.Namespace) -> int:
    out = Path(args.results_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"{out}: no such folder")
    if not (out / "nodes.parquet").is_file():
        raise FileNotFoundError(f"{out}: no nodes.parquet (not a sweep results folder; "
                                f"run `mjx-shm sweep FILE.yaml` first)")
    from mjx_shm.plot.report import make_report   # at call time: matplotlib loads for a report

    report = make_report(out, surfaces=args.surfaces, all_dofs=args.all_dofs)
    print(wrote_line(report))
    return 0


def wrote_line(report: Path) -> str:
    """What `make_report` wrote, e.g. "wrote R/report.md and 13 figures in R/plots (3 gains,
    9 criterion surfaces, criterion history)"."""
    from mjx_shm.plot.report import PLOTS   # at call time: matplotlib loads for a report

    plots = Path(report).parent / PLOTS
    kinds = (("gains_*.png", "gains"), ("surface_p*.png", "criterion surfaces"),
             ("criterion_history.png", "criterion history"),
             ("refine_history.png", "refinement history"))
    counts = [(len(list(plots.glob(pattern))), what) for pattern, what in kinds]
    n = sum(c for c, _ in counts)
    parts = [what if pattern.endswith("history.png") else f"{c} {what}"
             for (c, what), (pattern, _) in zip(counts, kinds) if c]
    figs = f"{n} figure{'s' if n != 1 else ''} in {plots}" + (f" ({', '.join(parts)})"
                                                             if parts else "")
    return f"wrote {report} and {figs}"


def _reproduce(args: argparse.Namespace) -> int:
    from mjx_shm.plot.reproduce import reproduce   # at call time: matplotlib, simulators

    duration = args.duration if args.duration is not None else (12.0 if args.quick else 40.0)
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    reproduce(out=args.out, duration=duration, quick=args.quick, workers=args.workers,
              img_dir=args.img_dir)
    return 0


def _report_after_sweep(output) -> None:
    """The plots and report.md of a sweep just finished (`mjx-shm sweep` without --no-report)."""
    from mjx_shm.plot.report import make_report   # at call time: matplotlib loads for a report

    make_report(output)
