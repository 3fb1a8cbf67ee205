"""The tidy ISO 2631-1 comfort table: metric rows per measuring location, from seat
acceleration files, simulated time series or any acceleration record, and its file, summary
and markdown forms.

One row per (source, sim, location, axis, weighting, metric) (`TABLE_COLUMNS`). The command
(`comfort.commands`), the model driven by a ride (`comfort.run`) and the comfort sweep
(`comfort.sweep`) all build their tables here.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from mjx_shm.comfort import metrics, ride
from mjx_shm.model.names import DOFS, RESPONSE_SEGMENTS
from mjx_shm.simulate import timeseries
from mjx_shm.simulate.physics.divergence import diverged_refusal

TABLE_COLUMNS = ("source", "sim", "location", "axis", "weighting", "k", "metric", "value",
                 "unit", "text", "synthetic", "diverged")
DIVERGED_TEXT = "diverged: no value"       # a diverged run's rows (value NaN)
TRANSLATIONS = ("x", "y", "z")
ROTATIONS = ("roll", "pitch", "yaw")


def location_rows(location: str, acc: dict[str, np.ndarray], fs: float, *, method: str = "fft",
                  tau: float = 1.0, source: str = "", sim: int = 0,
                  synthetic: bool = False, diverged: bool = False) -> list[dict]:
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
    A diverged run (`diverged`) gets the same rows with every value NaN and the text
    `DIVERGED_TEXT`: never 0 m/s^2, "not uncomfortable".
    """
    factors = metrics.COMFORT_FACTORS["seat"]
    rows: list[dict] = []
    if diverged:       # the table's rows, from a still record, then every value NaN
        acc = {ax: np.zeros(np.shape(a)) for ax, a in acc.items()}

    def row(axis, weighting, k, metric, value, unit, text=""):
        if diverged and metric != "duration":
            value, text = math.nan, DIVERGED_TEXT
        rows.append(dict(source=source, sim=int(sim), location=location, axis=axis,
                         weighting=weighting, k=float(k), metric=metric, value=float(value),
                         unit=unit, text=text, synthetic=bool(synthetic),
                         diverged=bool(diverged)))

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
                    include_platform: bool = True, keep_diverged: bool = False) -> list[dict]:
    """Rows for head, trunk, pelvis (and the platform as "seat") of a simulated time series.

    A diverged simulation (`simulate.timeseries.diverged_sims`) is refused, or with
    `keep_diverged` given NaN rows flagged diverged."""
    df, meta = timeseries.read_timeseries(path)
    diverged = timeseries.diverged_sims(df, meta)
    if diverged and not keep_diverged:
        raise ValueError(diverged_refusal(f"{path}: the time series", {
            f"sim {k}": why for k, why in diverged.items()}))
    time, platform, axis, segments, sims = timeseries.from_long_table(df)
    step = np.diff(time)
    if time.size < 3 or np.ptp(step) > 1e-6 * np.median(step):
        raise ValueError(f"{path}: time column must be uniformly sampled with >= 3 samples")
    fs = 1.0 / float(np.median(step))
    synthetic = meta.get("synthetic", "true").lower() == "true"   # model output by default
    ids = list(sims) if sims is not None else [0]
    rows: list[dict] = []
    present = {(str(s), str(d)) for s, d in df[["segment", "dof"]].drop_duplicates()
               .itertuples(index=False)}
    for b, sim in enumerate(ids):
        bad = int(sim) in diverged
        if include_platform:
            rows += location_rows("seat", {axis: second_difference(platform[b], fs)}, fs,
                                  method=method, tau=tau, source=f"{path.name} (platform)",
                                  sim=sim, synthetic=synthetic)
        for s, seg in enumerate(RESPONSE_SEGMENTS):
            acc = {dof: second_difference(segments[b, :, s, d], fs) for d, dof in enumerate(DOFS)
                   if (seg, dof) in present}
            rows += location_rows(seg, acc, fs, method=method, tau=tau, source=path.name,
                                  sim=sim, synthetic=synthetic, diverged=bad)
    return rows


def seat_file_rows(path: Path, *, method: str = "fft", tau: float = 1.0) -> list[dict]:
    """Rows for a measured seat-acceleration file, on its own samples (resampled linearly onto
    its median spacing if the time stamps are uneven)."""
    rec = ride.read_acceleration_file(path)
    acc = rec.acceleration
    if not rec.uniform:
        t = rec.time[0] + np.arange(int((rec.time[-1] - rec.time[0]) * rec.fs) + 1) / rec.fs
        acc = {ax: np.interp(t, rec.time, a) for ax, a in acc.items()}
    return location_rows("seat", acc, rec.fs, method=method, tau=tau, source=path.name,
                         synthetic=rec.synthetic)


def signals_table(out: Path, *, seat: Path | None = None, road: str | None = None,
                  speed: float = 80.0, duration: float = 40.0, seed: int = 0,
                  series: Path | None = None, write_ride_to: Path | None = None,
                  method: str = "fft", tau: float = 1.0,
                  keep_diverged: bool = False) -> pd.DataFrame:
    """`mjx-shm comfort` on given signals: the rows of a measured seat file (`seat`), of a
    SYNTHETIC road ride at the seat (`road`, `speed`, `duration`, `seed`; also written to
    `write_ride_to` if given) and of a simulated time series (`series`; its platform as the
    seat when neither of the others is given; a diverged one refused unless `keep_diverged`,
    `timeseries_rows`), written to `out` (.parquet with the settings as metadata, or .csv).
    Returns the table."""
    rows: list[dict] = []
    meta = {"standard": "ISO 2631-1:1997", "method": method, "tau_s": f"{tau:g}"}
    if seat is not None:
        rows += seat_file_rows(seat, method=method, tau=tau)
        meta["seat"] = str(seat)
    if road is not None:
        r = ride.synthetic_ride(road, speed, duration, seed=seed)
        name = f"SYNTHETIC road {road} {speed:g} km/h seed {seed}"
        rows += location_rows("seat", {ax: r.acceleration[:, i] for i, ax in enumerate("xyz")},
                              1.0 / r.dt, method=method, tau=tau, source=name, synthetic=True)
        meta.update(road=road, speed_kmh=f"{speed:g}", seed=str(seed))
        if write_ride_to is not None:
            write_ride(r, write_ride_to)
    if series is not None:
        rows += timeseries_rows(series, method=method, tau=tau,
                                include_platform=seat is None and road is None,
                                keep_diverged=keep_diverged)
        meta["timeseries"] = str(series)
    df = pd.DataFrame(rows, columns=list(TABLE_COLUMNS))
    meta["synthetic"] = "true" if df["synthetic"].any() else "false"
    meta["diverged"] = "true" if df["diverged"].any() else "false"
    write_table(df, out, meta)
    return df


def write_ride(r, path: Path) -> None:
    """The ride's seat acceleration as time, ax, ay, az (+ a synthetic label)."""
    df = pd.DataFrame({"time": r.time, "ax": r.acceleration[:, 0], "ay": r.acceleration[:, 1],
                       "az": r.acceleration[:, 2]})
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".parquet":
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
    table = pa.Table.from_pandas(df, preserve_index=False)
    table = table.replace_schema_metadata(
        {**(table.schema.metadata or {}), **{k.encode(): v.encode() for k, v in meta.items()}})
    pq.write_table(table, path)


def summary(df: pd.DataFrame) -> str:
    """A few lines: per source/sim/location the weighted rms per axis, totals, band, VDV z."""
    lines = []
    for (source, sim, loc), g in df.groupby(["source", "sim", "location"], sort=False):
        tag = " SYNTHETIC" if g["synthetic"].any() else ""
        if "diverged" in g and g["diverged"].any():
            lines.append(f"{loc:>6} [{source}, sim {sim}]{tag}: DIVERGED, no values")
            continue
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


def markdown_table(df: pd.DataFrame) -> str:
    """A pipe table of `df`, numbers to 5 significant digits."""
    cell = lambda v: f"{v:.5g}" if isinstance(v, (float, np.floating)) else str(v)  # noqa: E731
    rows = ["| " + " | ".join(map(str, df.columns)) + " |",
            "|" + "---|" * len(df.columns)]
    rows += ["| " + " | ".join(cell(v) for v in r) + " |" for r in df.itertuples(index=False)]
    return "\n".join(rows)
