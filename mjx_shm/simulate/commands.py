"""CLI: `mjx-shm simulate` writes the responses of one parameter set as a long time series."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="settle and shake one parameter set; write its time series",
        description="Settle the model on the seat, shake the platform along one axis and write "
                    "the head/trunk/pelvis responses (m, rad) and the platform displacement as a "
                    "long-format parquet table (time, segment, dof, value).")
    p.add_argument("--params", default="thesis_grid",
                   help="bundled set name (see `mjx-shm params`) or a YAML file of values")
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
    p.add_argument("--backend", help="simulation backend (default: auto; the names are in "
                                     "docs/simulation.md, \"Backends\")")
    p.add_argument("--out", type=Path, required=True,
                   help="output time series (.parquet, long format)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    # at call time: this module stays free of JAX and MuJoCo until a simulation runs
    from mjx_shm.model import names, params as params_lib
    from mjx_shm.simulate import timeseries
    from mjx_shm.simulate.physics import signal as signal_lib
    from mjx_shm.simulate.settings import SimSettings
    from mjx_shm.simulate.simulation import Simulation

    theta = params_lib.load_params(args.params).to_array()
    given = {"timestep": args.timestep, "duration": args.duration,
             "sample_rate": args.sample_rate, "settle_time": args.settle_time,
             "signal_seed": args.seed, "backend": args.backend}
    settings = SimSettings(**{k: v for k, v in given.items() if v is not None}, chunk_size=1)
    axis = names.motion_axis_letter(args.motion)
    signals = {}
    if args.signal_csv is not None:
        signals[args.motion] = signal_lib.from_csv(args.signal_csv, dt=settings.timestep,
                                                   axis=axis)
    sim = Simulation(settings, workers=1, signals=signals)
    try:
        resp = sim.run(args.motion, theta[None])
    finally:
        sim.close()
    if resp.diverged[0]:
        # the reason is in the log (simulate.simulation.judged); the file is kept, flagged
        print(f"warning: the simulation of {args.params!r} diverged (the reason is logged); "
              f"its responses are not a valid model output (metadata diverged=true)")
    df = timeseries.to_long_table(resp.time, resp.platform, axis, resp.segments)
    # Model output: labelled synthetic, so gains made from it are never mistaken for data.
    meta = {"motion": args.motion, "params": str(args.params), "synthetic": "true",
            "diverged": str(bool(resp.diverged[0])).lower(), "backend": sim.backend,
            "timestep": str(settings.timestep), "settle_time_s": str(float(resp.settle_time[0]))}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    timeseries.write_timeseries(df, args.out, meta)
    print(f"wrote {args.out} ({len(resp.time)} samples at {settings.sample_rate:g} Hz, "
          f"backend {sim.backend})")
    return 0
