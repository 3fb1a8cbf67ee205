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
import math
from pathlib import Path

import numpy as np
import pandas as pd

TABLE_COLUMNS = ("source", "sim", "location", "axis", "weighting", "k", "metric", "value",
                 "unit", "text", "synthetic")
TRANSLATIONS = ("x", "y", "z")
ROTATIONS = ("roll", "pitch", "yaw")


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
    p.add_argument("--params", help="simulate the model (bundled set name or params YAML) "
                   "driven by --ride or --road; --out is then a folder")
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
    p.set_defaults(func=_run)


# ---- metric rows -----------------------------------------------------------------------------

def location_rows(location: str, acc: dict[str, np.ndarray], fs: float, *, method: str = "fft",
                  tau: float = 1.0, source: str = "", sim: int = 0,
                  synthetic: bool = False) -> list[dict]:
    """Tidy rows of every metric for one measuring location.

    Args:
      location: "seat", "head", "trunk", "pelvis", ...
      acc: axis ("x", "y", "z", "roll", "pitch", "yaw") -> (T,) acceleration, m/s^2 or
        rad/s^2, sampled at fs.
    Per axis: weighted rms, peak, crest factor, MTVV, VDV and the basic-method ratios, with the
    seat-surface comfort weighting and k of ISO 2631-1 8.2.2 (x, y Wd; z Wk; rotations We);
    MSDV (Wf) for z. Per location: the comfort vibration total value of the translations
    ("xyz"), of the rotations and of all six (where given), the health total (7.2.3, x/y
    k = 1.4), and the Annex C comfort band(s) of the totals.
    """
    from mjx_shm.comfort import metrics

    factors = metrics.COMFORT_FACTORS["seat"]
    rows: list[dict] = []

    def row(axis, weighting, k, metric, value, unit, text=""):
        rows.append(dict(source=source, sim=int(sim), location=location, axis=axis,
                         weighting=weighting, k=float(k), metric=metric, value=float(value),
                         unit=unit, text=text, synthetic=bool(synthetic)))

    aw: dict[str, float] = {}
    for axis, a in acc.items():
        weighting, k = factors[axis]
        rot = axis in ROTATIONS
        u = "rad/s^2" if rot else "m/s^2"
        m = metrics.axis_metrics(a, fs, weighting, method=method, tau=tau)
        aw[axis] = m["rms"]
        row(axis, weighting, k, "rms", m["rms"], u)
        row(axis, weighting, k, "peak", m["peak"], u)
        row(axis, weighting, k, "crest_factor", m["crest_factor"], "-")
        row(axis, weighting, k, "mtvv", m["mtvv"], u, f"running rms, linear, tau = {tau:g} s")
        row(axis, weighting, k, "vdv", m["vdv"], "rad/s^1.75" if rot else "m/s^1.75")
        row(axis, weighting, k, "mtvv_ratio", m["mtvv_ratio"], "-",
            "basic method insufficient" if m["mtvv_ratio"] > metrics.MTVV_RATIO_LIMIT else "")
        row(axis, weighting, k, "vdv_ratio", m["vdv_ratio"], "-",
            "basic method insufficient" if m["vdv_ratio"] > metrics.VDV_RATIO_LIMIT else "")
        if axis == "z":
            a_f = metrics.weighted(np.asarray(a) - np.mean(a), fs, "Wf", method)
            row(axis, "Wf", 1.0, "msdv", float(metrics.msdv(a_f, fs)), "m/s^1.5",
                f"over {m['duration']:g} s")
    if not aw:
        return rows
    row("-", "-", 1.0, "duration", len(next(iter(acc.values()))) / fs, "s")
    k_all = {ax: factors[ax][1] for ax in aw}
    groups = [("xyz", [a for a in TRANSLATIONS if a in aw]),
              ("rotations", [a for a in ROTATIONS if a in aw])]
    if groups[0][1] and groups[1][1]:
        groups.append(("all", list(aw)))
    for name, axes in groups:
        if not axes:
            continue
        a_v = metrics.vibration_total_value({a: aw[a] for a in axes}, k_all)
        row(name, "-", math.nan, "vtv_comfort", a_v, "m/s^2", "+".join(axes))
        if name in ("xyz", "all"):
            row(name, "-", math.nan, "comfort_band", a_v, "m/s^2",
                "; ".join(metrics.comfort_bands(a_v)))
    trans = {a: aw[a] for a in TRANSLATIONS if a in aw}
    if trans:
        health = {a: k for a, (_, k) in metrics.HEALTH_FACTORS.items()}
        row("xyz", "-", math.nan, "vtv_health", metrics.vibration_total_value(trans, health),
            "m/s^2", "k = 1.4, 1.4, 1 (7.2.3)")
    return rows


def second_difference(x: np.ndarray, fs: float) -> np.ndarray:
    """Acceleration from positions sampled at fs: (x[i+1] - 2 x[i] + x[i-1]) fs^2 along the
    last axis, for i = 1..T-2 (the end samples are dropped). Its gain is
    (sin(pi f/fs) / (pi f/fs))^2 of the exact second derivative: -4.7 % at 12 Hz, -1.2 % at
    6 Hz from 100 Hz records."""
    x = np.asarray(x, dtype=np.float64)
    return (x[..., 2:] - 2.0 * x[..., 1:-1] + x[..., :-2]) * fs * fs


def timeseries_rows(path: Path, *, method: str = "fft", tau: float = 1.0,
                    include_platform: bool = True) -> list[dict]:
    """Rows for head, trunk, pelvis (and the platform as "seat") of a simulated time series."""
    from mjx_shm.model.names import DOFS, RESPONSE_SEGMENTS
    from mjx_shm.simulate import timeseries

    df, meta = timeseries.read_timeseries(path)
    time, platform, axis, segments, sims = timeseries.from_long_table(df)
    step = np.diff(time)
    if time.size < 3 or np.ptp(step) > 1e-6 * np.median(step):
        raise ValueError(f"{path}: time column must be uniformly sampled with >= 3 samples")
    fs = 1.0 / float(np.median(step))
    synthetic = meta.get("synthetic", "true").lower() == "true"   # model output by default
    ids = list(sims) if sims is not None else [0]
    rows: list[dict] = []
    for b, sim in enumerate(ids):
        if include_platform:
            rows += location_rows("seat", {axis: second_difference(platform[b], fs)}, fs,
                                  method=method, tau=tau, source=f"{path.name} (platform)",
                                  sim=sim, synthetic=synthetic)
        for s, seg in enumerate(RESPONSE_SEGMENTS):
            acc = {dof: second_difference(segments[b, :, s, d], fs) for d, dof in enumerate(DOFS)
                   if np.all(np.isfinite(segments[b, :, s, d]))}
            rows += location_rows(seg, acc, fs, method=method, tau=tau, source=path.name,
                                  sim=sim, synthetic=synthetic)
    return rows


def seat_file_rows(path: Path, *, method: str = "fft", tau: float = 1.0) -> list[dict]:
    """Rows for a measured seat-acceleration file, on its own samples (resampled linearly onto
    its median spacing if the time stamps are uneven)."""
    from mjx_shm.comfort import ride

    rec = ride.read_acceleration_file(path)
    acc = rec.acceleration
    if not rec.uniform:
        t = rec.time[0] + np.arange(int((rec.time[-1] - rec.time[0]) * rec.fs) + 1) / rec.fs
        acc = {ax: np.interp(t, rec.time, a) for ax, a in acc.items()}
    return location_rows("seat", acc, rec.fs, method=method, tau=tau, source=path.name,
                         synthetic=rec.synthetic)


def write_ride(r, path: Path) -> None:
    """The ride's seat acceleration as time, ax, ay, az (+ a synthetic label)."""
    df = pd.DataFrame({"time": r.time, "ax": r.acceleration[:, 0], "ay": r.acceleration[:, 1],
                       "az": r.acceleration[:, 2]})
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_pandas(df, preserve_index=False)
        meta = {**(table.schema.metadata or {}),
                b"synthetic": b"true" if r.synthetic else b"false",
                b"generator": str(r.meta.get("generator", "")).encode(),
                b"units": b"time s, ax ay az m/s^2"}
        pq.write_table(table.replace_schema_metadata(meta), path)
    else:
        df["synthetic"] = "true" if r.synthetic else "false"
        df.to_csv(path, index=False)


def write_table(df: pd.DataFrame, path: Path, meta: dict[str, str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".csv":
        df.to_csv(path, index=False)
        return
    if path.suffix != ".parquet":
        raise ValueError(f"{path}: output must be .parquet or .csv")
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    table = table.replace_schema_metadata(
        {**(table.schema.metadata or {}), **{k.encode(): v.encode() for k, v in meta.items()}})
    pq.write_table(table, path)


def summary(df: pd.DataFrame) -> str:
    """A few lines: per source/sim/location the weighted rms per axis, totals, band, VDV z."""
    lines = []
    for (source, sim, loc), g in df.groupby(["source", "sim", "location"], sort=False):
        tag = " SYNTHETIC" if g["synthetic"].any() else ""
        rms = g[g.metric == "rms"]
        parts = [f"{r.axis} {r.value:.3g}" for r in rms.itertuples()]
        band = g[g.metric == "comfort_band"]
        vtv = g[(g.metric == "vtv_comfort") & (g.axis == "xyz")]
        vdv = g[(g.metric == "vdv") & (g.axis == "z")]
        msdv = g[g.metric == "msdv"]
        extra = []
        if len(vtv):
            extra.append(f"a_v {vtv.value.iloc[0]:.3g} m/s^2")
        if len(band):
            extra.append(f"({band.text.iloc[0]})")
        if len(vdv):
            extra.append(f"VDV z {vdv.value.iloc[0]:.3g} m/s^1.75")
        if len(msdv):
            extra.append(f"MSDV z {msdv.value.iloc[0]:.3g} m/s^1.5")
        lines.append(f"{loc:>6} [{source}, sim {sim}]{tag}: weighted rms "
                     + ", ".join(parts) + ("; " + " ".join(extra) if extra else ""))
    return "\n".join(lines)


def model_ride(*, road: str | None = None, speed: float = 80.0, duration: float = 40.0,
               seed: int = 0, file: Path | None = None, dt: float = 1e-3):
    """The ride that moves the model's platform: the seat frame under the cushion.

    A synthetic road ride is taken without the seat transmissibility (`seat=None`): the
    model's own seat contact (Sp, Ds, ...) is the cushion. A file is integrated as
    `ride.ride_from_file` does, ramped in over 1 s so that the platform starts at rest.
    """
    from mjx_shm.comfort import ride

    if file is not None:
        return ride.ride_from_file(file, dt, fade_in=1.0)
    return ride.synthetic_ride(road, speed, duration, dt, seed, seat=None)


def _run_model(args: argparse.Namespace) -> int:
    """--params with --ride/--road: simulate, then the table, figures and report in --out."""
    from mjx_shm.comfort import plots, run as run_lib
    from mjx_shm.simulate.commands import load_params
    from mjx_shm.simulate.engines import rollout

    if (args.ride is None) == (args.road is None):
        raise ValueError("--params needs one of --ride FILE or --road CLASS (with --speed)")
    if args.seat is not None or args.timeseries is not None:
        raise ValueError("--params simulates the model; --seat/--timeseries are for given "
                         "signals (run them separately)")
    out = args.out or Path("results/comfort")
    r = model_ride(road=args.road, speed=args.speed, duration=args.duration, seed=args.seed,
                   file=args.ride)
    if args.road is not None:
        source = f"SYNTHETIC road {args.road} {args.speed:g} km/h seed {args.seed}"
    else:
        source = args.ride.name
    theta = load_params(args.params).to_array()
    record = run_lib.simulate_rides(theta[None], [r], None, args.backend or "auto",
                                    rollout.SimConfig(chunk_size=1))
    if record.diverged[0]:
        print("warning: the simulation diverged; its metrics are not a valid model output")
    rows = run_lib.response_rows(record, 0, source=source, skip=args.skip, method=args.method,
                                 tau=args.tau, synthetic=True)
    df = pd.DataFrame(rows, columns=list(TABLE_COLUMNS))
    meta = {"standard": "ISO 2631-1:1997", "method": args.method, "tau_s": f"{args.tau:g}",
            "synthetic": "true", "params": str(args.params), "ride": source,
            "backend": record.backend, "skip_s": f"{args.skip:g}",
            "diverged": str(bool(record.diverged[0])).lower()}
    out.mkdir(parents=True, exist_ok=True)
    write_table(df, out / "comfort.parquet", meta)
    df.to_csv(out / "comfort.csv", index=False)
    write_ride(r, out / "ride.csv")
    fs = run_lib.sample_rate(record)
    first = int(round(args.skip * fs))
    acc = {loc: {ax: a[first:] for ax, a in d.items()}
           for loc, d in run_lib.response_accelerations(record, 0).items()}
    title = f"{args.params}, {source}"
    figures = {"spectra.png": plots.spectra_figure(acc, fs, title=title, method=args.method),
               "running_rms.png": plots.running_rms_figure(acc, fs, tau=args.tau, title=title,
                                                           method=args.method),
               "comfort_bands.png": plots.comfort_band_figure(df, title=title)}
    for name, fig in figures.items():
        fig.savefig(out / name, dpi=120)
    (out / "report.md").write_text(model_report(df, meta, list(figures)))
    print(summary(df))
    print(f"{len(df)} rows, figures and report.md -> {out} (backend {record.backend}; "
          f"SYNTHETIC model output)")
    return 0


def model_report(df: pd.DataFrame, meta: dict[str, str], figures: list[str]) -> str:
    """A short markdown report: inputs, per-location key metrics, the figures."""
    from mjx_shm.comfort.sweep import markdown_table

    rows = []
    for loc, g in df.groupby("location", sort=False):
        get = lambda ax, m: g[(g.axis == ax) & (g.metric == m)]  # noqa: E731
        row = {"location": loc}
        for ax in TRANSLATIONS:
            v = get(ax, "rms")
            row[f"a_w {ax} (m/s^2)"] = float(v.value.iloc[0]) if len(v) else math.nan
        vtv, vdv, band = get("xyz", "vtv_comfort"), get("z", "vdv"), get("xyz", "comfort_band")
        row["a_v (m/s^2)"] = float(vtv.value.iloc[0]) if len(vtv) else math.nan
        row["VDV z (m/s^1.75)"] = float(vdv.value.iloc[0]) if len(vdv) else math.nan
        row["Annex C"] = band.text.iloc[0] if len(band) else ""
        rows.append(row)
    lines = ["# Motion comfort (SYNTHETIC model output)", "",
             f"Parameters `{meta['params']}`; ride: {meta['ride']}; backend "
             f"{meta['backend']}; the first {meta['skip_s']} s left out; weighting by "
             f"{meta['method']}. The seat is the platform (the seat frame under the model's "
             "cushion contact); head, trunk and pelvis take the seat-surface weightings and "
             "k-factors, an index beyond the standard (docs/comfort.md).", "",
             markdown_table(pd.DataFrame(rows)), "",
             "Every metric per axis and location: `comfort.csv` / `comfort.parquet`.", ""]
    if meta.get("diverged") == "true":
        lines += ["**The simulation diverged: these numbers are not a valid model output.**",
                  ""]
    lines += [f"![{f}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


def _run_sweep(args: argparse.Namespace) -> int:
    from mjx_shm.comfort import sweep

    spec = sweep.load(args.sweep)
    if args.backend is not None:
        spec["simulation"]["backend"] = args.backend
    out = args.out or Path("results") / spec["name"]
    r = spec["ride"]
    dt = float(spec["simulation"].get("timestep", 1e-3))

    def ride_for(speed):
        if "file" in r:
            return model_ride(file=Path(r["file"]), dt=dt)
        return model_ride(road=r["road"], speed=float(speed if speed is not None
                                                      else r.get("speed", 80.0)),
                          duration=float(r.get("duration", 12.0)), seed=int(r.get("seed", 0)),
                          dt=dt)

    grid, _, record = sweep.run(spec, out, ride_for)
    print(sweep.markdown_table(grid.drop(columns=["metric"])))
    print(f"{grid.metric.iloc[0]} over {len(grid)} grid points in one batch (backend "
          f"{record.backend}) -> {out}")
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
    rows: list[dict] = []
    meta = {"standard": "ISO 2631-1:1997", "method": args.method, "tau_s": f"{args.tau:g}"}
    if args.seat is not None:
        rows += seat_file_rows(args.seat, method=args.method, tau=args.tau)
        meta["seat"] = str(args.seat)
    if args.road is not None:
        from mjx_shm.comfort import ride

        r = ride.synthetic_ride(args.road, args.speed, args.duration, seed=args.seed)
        name = f"SYNTHETIC road {args.road} {args.speed:g} km/h seed {args.seed}"
        rows += location_rows("seat", {ax: r.acceleration[:, i] for i, ax in enumerate("xyz")},
                              1.0 / r.dt, method=args.method, tau=args.tau, source=name,
                              synthetic=True)
        meta.update(road=args.road, speed_kmh=f"{args.speed:g}", seed=str(args.seed))
        if args.write_ride is not None:
            write_ride(r, args.write_ride)
            print(f"wrote the SYNTHETIC ride to {args.write_ride}")
    if args.timeseries is not None:
        rows += timeseries_rows(args.timeseries, method=args.method, tau=args.tau,
                                include_platform=args.seat is None and args.road is None)
        meta["timeseries"] = str(args.timeseries)
    df = pd.DataFrame(rows, columns=list(TABLE_COLUMNS))
    meta["synthetic"] = "true" if df["synthetic"].any() else "false"
    write_table(df, args.out, meta)
    print(summary(df))
    print(f"{len(df)} rows -> {args.out}")
    return 0
