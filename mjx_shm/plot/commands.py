"""CLI: ``mjx-shm plot RESULTS_DIR`` writes the plots and report.md of a sweep."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers) -> None:
    """Add the `plot` subcommand."""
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


def _plot(args: argparse.Namespace) -> int:
    out = Path(args.results_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"{out}: no such folder")
    if not (out / "nodes.parquet").is_file():
        raise FileNotFoundError(f"{out}: no nodes.parquet (not a sweep results folder; "
                                f"run `mjx-shm sweep FILE.yaml` first)")
    from mjx_shm.plot.report import make_report   # lazy: matplotlib

    print(make_report(out, surfaces=args.surfaces, all_dofs=args.all_dofs))
    return 0
