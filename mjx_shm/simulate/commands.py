"""CLI: `mjx-shm simulate` writes the responses of one parameter set as a long time series."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from mjx_shm.model import names


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="settle and shake one parameter set; write its time series",
        description="Settle the model on the seat, shake the platform along one axis and write "
                    "the head/trunk/pelvis responses (m, rad) and the platform displacement as a "
                    "long-format parquet table (time, segment, dof, value).")
    add_params_arguments(p)
    p.add_argument("--motion", required=True, choices=("fore_aft", "lateral", "vertical"),
                   help="seat motion: the platform shakes along x, y or z")
    # Unset settings take `simulate.settings.SimSettings`' defaults (the sweep's, docs/sweeps.md).
    p.add_argument("--duration", type=float, help="excitation length (s)")
    p.add_argument("--timestep", type=float,
                   help="physics step (s); the thesis's 0.001 is the longest the model tolerates")
    p.add_argument("--sample-rate", type=float,
                   help="rate of the recorded responses (Hz); 1/timestep divided by an integer")
    p.add_argument("--settle-time", type=float,
                   help="cap on the settling on the seat before the shaking (s)")
    p.add_argument("--seed", type=int, help="signal seed (random vibration)")
    p.add_argument("--signal-csv", type=Path, default=None,
                   help="measured platform acceleration (columns time, acceleration) instead")
    p.add_argument("--backend", choices=names.BACKENDS,
                   help="simulation backend (default: auto; docs/simulation.md, \"Backends\")")
    p.add_argument("--out", required=True,
                   help="output time series, long format: .parquet, or .csv (its metadata in "
                        "a .meta.json file beside it)")
    add_keep_diverged_argument(p, "write a diverged run's rows (values NaN, diverged = true) "
                                  "instead of refusing")
    p.set_defaults(func=_run)


def add_params_arguments(p, default: str | None = "thesis_grid") -> None:
    """--params and --base: a parameter set by the one rule of every command
    (`model.params.load_params`)."""
    p.add_argument("--params", default=default,
                   help="bundled set name (see `mjx-shm params`) or a YAML file of all 32 "
                        "values" + (f" (default {default})" if default else ""))
    p.add_argument("--base", metavar="SET",
                   help="bundled set that completes a --params file lacking some names "
                        "(default: such a file is refused); outputs name it")


def add_keep_diverged_argument(p, what: str) -> None:
    """--keep-diverged: without it a command refuses to turn a diverged run into output."""
    p.add_argument("--keep-diverged", action="store_true", help=what)


def _run(args: argparse.Namespace) -> int:
    # at call time: this module stays free of JAX and MuJoCo until a simulation runs
    from mjx_shm import files
    from mjx_shm.model import params as params_lib
    from mjx_shm.simulate import timeseries
    from mjx_shm.simulate.physics import divergence, signal as signal_lib, stability
    from mjx_shm.simulate.settings import SimSettings
    from mjx_shm.simulate.simulation import Simulation

    out = files.check_target(args.out, timeseries.SUFFIXES)   # before anything is simulated
    source = params_lib.load_params(args.params, args.base)
    theta = source.params.to_array()
    given = {"timestep": args.timestep, "duration": args.duration,
             "sample_rate": args.sample_rate, "settle_time": args.settle_time,
             "signal_seed": args.seed, "backend": args.backend}
    settings = SimSettings(**{k: v for k, v in given.items() if v is not None}, chunk_size=1)
    # the step's stability limit first, before a simulator is built (issue 32); a run the
    # user keeps though it diverge is only warned of
    warning = stability.step_warning(
        settings.timestep, theta, repr(source.label()), args.keep_diverged,
        key="--timestep" if args.timestep is not None else "the default timestep")
    if warning:
        print(warning)
    axis = names.motion_axis_letter(args.motion)
    signals = {}
    if args.signal_csv is not None:
        signals[args.motion] = signal_lib.from_csv(args.signal_csv, dt=settings.timestep,
                                                   axis=axis)
    # the one run's divergence is told in this command's own line, not also logged
    logging.getLogger("mjx_shm.simulate.simulation").setLevel(logging.ERROR)
    sim = Simulation(settings, workers=1, signals=signals)
    try:
        resp = sim.run(args.motion, theta[None])
    finally:
        sim.close()
    diverged = bool(resp.diverged[0])
    why = (resp.reasons or (None,))[0] or "flagged by the simulation"
    if diverged and not args.keep_diverged:
        raise ValueError(divergence.diverged_refusal(
            f"the {args.motion} simulation of {source.label()!r}", {"": why}))
    if diverged:
        print(f"warning: the simulation of {source.label()!r} diverged ({why}); its responses "
              f"are written as NaN (diverged = true)")
    df = timeseries.to_long_table(resp.time, resp.platform, axis, resp.segments,
                                  diverged=resp.diverged)
    # Model output: labelled synthetic, so gains made from it are never mistaken for data.
    meta = {"motion": args.motion, **source.meta(), "synthetic": "true",
            "diverged": str(diverged).lower(), "backend": sim.backend,
            "timestep": str(settings.timestep), "settle_time_s": str(float(resp.settle_time[0]))}
    out.parent.mkdir(parents=True, exist_ok=True)
    timeseries.write_timeseries(df, out, meta)
    print(f"wrote {out} ({len(resp.time)} samples at {settings.sample_rate:g} Hz, "
          f"backend {sim.backend}, parameters {source.label()})")
    return 0
