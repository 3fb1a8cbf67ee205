"""CLI: `mjx-shm comfort` -> ISO 2631-1 metrics at the seat and at head, trunk and pelvis.

Metrics of given signals (any combination, at least one; `--out` is the table file):
  --seat FILE          measured seat acceleration (CSV/parquet: time + any of ax, ay, az)
  --road C --speed 80  a SYNTHETIC ride (comfort.ride.synthetic_ride) at the seat
  --timeseries FILE    a `mjx-shm simulate` parquet: segment accelerations by double
                       differentiation of the recorded positions (and the platform's, as the
                       seat, when no --seat/--road is given)
The model driven by a combined three-axis ride (`--out` is a folder: table, plots, report):
  --params SET (--ride FILE | --road C --speed 80)
  --sweep FILE.yaml    a grid over seat parameters or the speed as one batch (comfort.sweep)
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from mjx_shm.comfort import table


def register(subparsers) -> None:
    """Add the `comfort` subcommand."""
    p = subparsers.add_parser(
        "comfort", help="ISO 2631-1 comfort metrics of seat vibration and body responses",
        description="Frequency-weighted rms per axis, vibration total value (comfort and "
                    "health k-factors), running rms/MTVV, crest factor, VDV, MSDV and the "
                    "Annex C comfort band, at the seat and, from a simulated time series, at "
                    "head, trunk and pelvis (docs/comfort.md).")
    p.add_argument("--seat", type=Path, help="seat acceleration file (.csv/.parquet): time "
                   "(s) and any of ax, ay, az (m/s^2); its metrics only")
    p.add_argument("--params", help="simulate the model (bundled set name or a YAML file of "
                   "all 32 values) driven by --ride or --road; --out is then a folder")
    p.add_argument("--base", metavar="SET",
                   help="bundled set that completes a --params file (or a --sweep's params "
                        "file) lacking some names (default: such a file is refused); outputs "
                        "name it")
    p.add_argument("--ride", type=Path, help="with --params: measured seat-frame acceleration "
                   "file (time, ax, ay, az) moving the platform along x, y, z at once")
    p.add_argument("--sweep", type=Path, help="comfort sweep definition (YAML, see "
                   "sweeps/comfort_seat.yaml); --out is a folder (default results/NAME)")
    p.add_argument("--backend", choices=("auto", "native", "mujoco", "mjx", "fused"),
                   default=None, help="simulator for --params/--sweep (default auto: fused "
                   "kernel on one GPU, native C on a CPU)")
    p.add_argument("--skip", type=float, default=2.0,
                   help="with --params: seconds left out of the metrics (ramp-in, transient)")
    p.add_argument("--road", choices=tuple("ABCDEFGH"),
                   help="SYNTHETIC ride: ISO 8608 road class (with --speed)")
    p.add_argument("--speed", type=float, default=80.0, help="vehicle speed, km/h (--road)")
    p.add_argument("--duration", type=float, default=40.0,
                   help="synthetic ride length, s (with --params: the simulated length)")
    p.add_argument("--seed", type=int, default=0, help="synthetic ride seed")
    p.add_argument("--write-ride", type=Path,
                   help="also write the synthetic ride's seat acceleration (time, ax, ay, az) "
                        "to this .csv/.parquet, labelled synthetic")
    p.add_argument("--timeseries", type=Path,
                   help="long-format time series from `mjx-shm simulate`")
    p.add_argument("--method", choices=("fft", "filter"), default="fft",
                   help="weighting: analog H per FFT bin (default) or the causal bilinear filter")
    p.add_argument("--tau", type=float, default=1.0, help="running rms time constant, s")
    p.add_argument("--out", type=Path, help="output table (.parquet or .csv); a folder with "
                   "--params or --sweep")
    p.add_argument("--keep-diverged", action="store_true",
                   help="write the rows of a diverged simulation (--params, --timeseries) as "
                        "NaN with diverged = true instead of refusing")
    p.set_defaults(func=_run)


def _run_model(args: argparse.Namespace) -> int:
    """--params with --ride/--road: simulate, then the table, figures and report in --out."""
    # at call time: the simulation (JAX) and the figures (matplotlib) load only for --params
    from mjx_shm.comfort import run

    if (args.ride is None) == (args.road is None):
        raise ValueError("--params needs one of --ride FILE or --road CLASS (with --speed)")
    if args.seat is not None or args.timeseries is not None:
        raise ValueError("--params simulates the model; --seat/--timeseries are for given "
                         "signals (run them separately)")
    out = args.out or Path("results/comfort")
    # the one ride's divergence is told in this command's own line, not also logged
    logging.getLogger("mjx_shm.comfort.run").setLevel(logging.ERROR)
    df, record, warning = run.ride_comfort(
        args.params, out, road=args.road, speed=args.speed, duration=args.duration,
        seed=args.seed, file=args.ride, backend=args.backend or "auto", skip=args.skip,
        method=args.method, tau=args.tau, base=args.base, keep_diverged=args.keep_diverged)
    if warning:
        print(warning)
    if record.diverged[0]:
        print(f"warning: the simulation diverged ({record.reasons[0]}); its rows are NaN "
              f"(diverged = true)")
    print(table.summary(df))
    print(f"{len(df)} rows, figures and report.md -> {out} (backend {record.backend}; "
          f"SYNTHETIC model output)")
    return 0


def _run_sweep(args: argparse.Namespace) -> int:
    # at call time: the simulation (JAX) and the figures (matplotlib) load only for --sweep
    from mjx_shm.comfort import sweep

    spec = sweep.load(args.sweep)
    if args.backend is not None:
        spec["simulation"]["backend"] = args.backend
    out = args.out or Path("results") / spec["name"]
    grid, _, record = sweep.run(spec, out, base=args.base)
    print(table.markdown_table(grid.drop(columns=["metric"])))
    print(f"{grid.metric.iloc[0]} over {len(grid)} grid points in one batch (backend "
          f"{record.backend}) -> {out}")
    if grid.diverged.any():      # the others are valid: kept, the diverged marked
        print(f"warning: {int(grid.diverged.sum())} of {len(grid)} grid points diverged; their "
              f"values are NaN (diverged = true) in {out / 'sweep.csv'} and marked in the figure")
    return 0


def _run(args: argparse.Namespace) -> int:
    if args.sweep is not None:
        return _run_sweep(args)
    if args.params is not None:
        return _run_model(args)
    if args.ride is not None:
        raise ValueError("--ride drives the model: give --params (for a file's own metrics "
                         "use --seat FILE)")
    if args.out is None:
        raise ValueError("--out TABLE is required")
    if args.seat is None and args.road is None and args.timeseries is None:
        raise ValueError("give at least one of --seat FILE, --road CLASS, --timeseries FILE")
    if args.seat is not None and args.road is not None:
        raise ValueError("--seat and --road both describe the seat; give one")
    if args.write_ride is not None and args.road is None:
        raise ValueError("--write-ride writes the synthetic ride of --road; give --road")
    df = table.signals_table(args.out, seat=args.seat, road=args.road, speed=args.speed,
                             duration=args.duration, seed=args.seed,
                             series=args.timeseries, write_ride_to=args.write_ride,
                             method=args.method, tau=args.tau,
                             keep_diverged=args.keep_diverged)
    if args.write_ride is not None:
        print(f"wrote the SYNTHETIC ride to {args.write_ride}")
    print(table.summary(df))
    print(f"{len(df)} rows -> {args.out}")
    return 0
