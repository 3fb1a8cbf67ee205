"""CLI: `mjx-shm gains TIMESERIES.parquet --out GAINS.parquet` (time series -> tidy gains table)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from mjx_shm import files
from mjx_shm.model import names
from mjx_shm.response import spectra, table
from mjx_shm.simulate import timeseries
from mjx_shm.simulate.physics.divergence import diverged_refusal

PLATFORM = "platform"
_AXIS_MOTION = {names.motion_axis_letter(m): m for m in names.MOTIONS}  # x -> fore_aft
_UNIFORM_RTOL = 1e-6


def register(subparsers) -> None:
    """Add the `gains` subcommand."""
    p = subparsers.add_parser(
        "gains", help="Welch H1 gains, phase and coherence of a simulated time series",
        description="Read a long-format time series (time, segment, dof, value[, sim]) whose "
                    "platform input is segment 'platform', and write the tidy gains table.")
    p.add_argument("timeseries", type=Path,
                   help="long-format time series (.parquet, or .csv as `mjx-shm simulate` "
                        "writes it)")
    p.add_argument("--out", type=Path, required=True, help="output gains parquet")
    p.add_argument("--motion", choices=names.MOTIONS,
                   help="seat motion; default: inferred from the platform's dof (x, y or z)")
    p.add_argument("--nperseg-seconds", type=float, default=spectra.DEFAULT_SEGMENT_S,
                   help="Welch segment length in s (resolution 1/this Hz; default %(default)s)")
    p.add_argument("--keep-diverged", action="store_true",
                   help="write the gains of diverged simulations as NaN rows with diverged = "
                        "true instead of refusing")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    path = Path(args.timeseries)
    files.check_target(args.out, (".parquet",))
    ts, meta = timeseries.read_long_table(path)      # .parquet or .csv
    if not {"segment", "value"} <= set(ts.columns):
        raise ValueError(f"{path}: missing column(s) segment/value; need time, segment, dof, "
                         f"value")
    diverged = timeseries.diverged_sims(ts, meta)
    if diverged and not args.keep_diverged:
        raise ValueError(diverged_refusal(f"{path}: the time series", {
            f"sim {k}": why for k, why in diverged.items()}))
    gains, info = timeseries_to_gains(ts, motion=args.motion, segment_s=args.nperseg_seconds,
                                      source=str(path), diverged=diverged)
    carried = {k: meta[k] for k in ("params", "params_base", "params_from_base") if k in meta}
    table.write_gains(gains, args.out, {"source": "model", "timeseries": path.name, **carried,
                                        **info, "diverged": str(bool(diverged)).lower()})
    n_ch = gains.groupby(["segment", "dof"]).ngroups
    flagged = f", {len(diverged)} diverged (NaN, diverged = true)" if diverged else ""
    print(f"gains: {info['motion']}, {n_ch} channels x {gains['node'].nunique()} sims"
          f"{flagged}, {info['fs_hz']} Hz sampling, {info['resolution_hz']} Hz bins -> "
          f"{args.out}")
    return 0


def _sampling_rate(time: np.ndarray, source: str) -> float:
    """fs from a time column; uniform spacing within `_UNIFORM_RTOL` relative."""
    if time.size < 2:
        raise ValueError(f"{source}: need at least two time samples")
    dt = np.diff(time)
    step = (time[-1] - time[0]) / (time.size - 1)
    if not step > 0 or np.max(np.abs(dt - step)) > _UNIFORM_RTOL * step:
        raise ValueError(f"{source}: time column is not uniformly sampled "
                         f"(steps from {dt.min():g} to {dt.max():g} s)")
    return 1.0 / step


def _motion_of(platform: pd.DataFrame, motion: str | None, source: str) -> str:
    axes = sorted(platform["dof"].unique())
    if motion is not None:
        axis = names.motion_axis_letter(motion)
        if axis not in axes:
            raise ValueError(f"{source}: --motion {motion} needs platform dof {axis!r}; "
                             f"platform rows have dofs {axes}")
        return motion
    if len(axes) != 1 or axes[0] not in _AXIS_MOTION:
        raise ValueError(f"{source}: cannot infer the motion from platform dofs {axes}; "
                         f"expected one of x, y, z, or pass --motion")
    return _AXIS_MOTION[axes[0]]


def _channel_order(pairs) -> list[tuple[str, str]]:
    seg_rank = {s: i for i, s in enumerate(names.RESPONSE_SEGMENTS)}
    return sorted(pairs, key=lambda p: (seg_rank.get(p[0], len(seg_rank)), p[0],
                                        names.DOFS.index(p[1])))


def _wide(sub: pd.DataFrame, source: str) -> pd.DataFrame:
    """(T, channels) frame indexed by time; every channel on the same time grid."""
    if sub.duplicated(["time", "segment", "dof"]).any():
        raise ValueError(f"{source}: duplicate (time, segment, dof) rows")
    wide = sub.pivot(index="time", columns=["segment", "dof"], values="value").sort_index()
    if wide.isna().to_numpy().any():
        raise ValueError(f"{source}: channels are not all sampled at the same times")
    return wide


def timeseries_to_gains(ts: pd.DataFrame, motion: str | None = None,
                        segment_s: float = spectra.DEFAULT_SEGMENT_S,
                        source: str = "time series", diverged=()) -> tuple[pd.DataFrame, dict]:
    """Tidy gains table of every (segment, dof) present in a long-format time series.

    Args:
      ts: columns time, segment, dof, value, optional sim. The input is segment "platform"
        with dof x/y/z, the excited axis; with several platform axes `motion` picks one.
      motion: seat motion; None infers it from the platform dof (x fore_aft, y lateral, z vertical).
      segment_s: Welch segment length (s).
      source: name used in error messages.
      diverged: sim ids that diverged (`simulate.timeseries.diverged_sims`); a sim whose
        body values are not finite is one too. Their gains are NaN, flagged diverged.

    Returns:
      (gains table with node = sim id (0 without a sim column) and its `diverged` flag,
      info dict for file metadata).
    """
    missing = [c for c in ("time", "segment", "dof", "value") if c not in ts.columns]
    if missing:
        raise ValueError(f"{source}: missing column(s) {missing}; need time, segment, dof, value")
    # simulate.timeseries writes categoricals: plain str keeps pivot/unique to observed names
    ts = ts.astype({"segment": str, "dof": str})
    is_plat = (ts["segment"] == PLATFORM).to_numpy()
    if not is_plat.any():
        raise ValueError(f"{source}: no platform input (rows with segment 'platform')")
    motion = _motion_of(ts[is_plat], motion, source)
    axis = names.motion_axis_letter(motion)
    unknown = sorted(set(ts.loc[~is_plat, "dof"]) - set(names.DOFS))
    if unknown:
        raise ValueError(f"{source}: unknown dof name(s) {unknown}; valid: {', '.join(names.DOFS)}")

    has_sim = "sim" in ts.columns
    plat = ts[is_plat & (ts["dof"] == axis).to_numpy()]
    per_sim_platform = has_sim and plat["sim"].nunique(dropna=False) > 1
    sims = sorted(ts.loc[~is_plat, "sim"].unique()) if has_sim else [0]
    frames, fs_all = [], []
    for sim in sims:
        body = ts[~is_plat & (ts["sim"] == sim).to_numpy()] if has_sim else ts[~is_plat]
        p = plat[(plat["sim"] == sim).to_numpy()] if per_sim_platform else plat
        where = f"{source} (sim {sim})" if has_sim else source
        if p.empty:
            raise ValueError(f"{where}: no platform rows for this sim")
        bad = int(sim) in set(diverged) or not np.isfinite(body["value"].to_numpy(float)).all()
        if bad:   # a diverged run's values are no response: the table's layout, NaN gains
            body = body.assign(value=0.0)
        wide = _wide(pd.concat([p, body]), where)
        time = wide.index.to_numpy(dtype=float)
        fs = _sampling_rate(time, where)
        cfg = spectra.WelchConfig.default(fs, segment_s=segment_s)
        if cfg.nperseg > time.size:
            raise ValueError(f"{where}: record of {time[-1] - time[0]:g} s is shorter than one "
                             f"Welch segment of {segment_s:g} s")
        channels = _channel_order([c for c in wide.columns if c[0] != PLATFORM])
        u = wide[(PLATFORM, axis)].to_numpy(dtype=float)
        y = wide[channels].to_numpy(dtype=float).T                  # (C, T)
        freqs, h, coh = spectra.frequency_response(u, y, cfg)
        gain, phase = spectra.gain_phase(h)
        nan = np.nan if bad else 1.0
        frames.append(table.channels_to_table(
            motion, freqs, channels, np.asarray(gain)[None] * nan, np.asarray(phase)[None] * nan,
            np.asarray(coh)[None] * nan, node_ids=np.array([sim]), source="model",
            diverged=[bad]))
        fs_all.append(fs)
    info = {"motion": motion, "fs_hz": f"{np.mean(fs_all):g}", "nperseg_seconds": f"{segment_s:g}",
            "resolution_hz": f"{cfg.resolution_hz:g}", "window": cfg.window,
            "overlap": f"{cfg.noverlap / cfg.nperseg:g}", "detrend": cfg.detrend,
            "estimator": "H1 (Welch)"}
    return pd.concat(frames, ignore_index=True), info
