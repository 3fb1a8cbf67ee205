"""Simulated time series as a long table, parquet or CSV: one row per (sim, segment, dof, time).

Columns (docs/DESIGN.md, "Time-series parquet"):
  time     float64  s
  segment  category "platform", "head", "trunk", "pelvis"
  dof      category "x", "y", "z", "roll", "pitch", "yaw"
  value    float64  m for translations and the platform, rad for rotations
  sim      int32    simulation id (only for batches)
  diverged bool     the simulation diverged: its body values are NaN (written by
                    `mjx-shm simulate --keep-diverged`; absent: none diverged)
The platform input is segment "platform" with dof the excited axis ("x", "y" or "z"), its
displacement in m. Rows are grouped by sim, then channel, then time, so that every channel is
a contiguous block and `df[df.sim == k]` is one complete simulation, platform included.

File metadata (parquet schema metadata, or a CSV's ``<file>.meta.json`` sidecar) holds
strings only, as the reference table's `synthetic` key does: `units` ("m, rad" unless
given), `motion`, `params`, `synthetic` ("true"/"false"), `diverged` ("true" where a
simulation diverged), and whatever else the writer passes. `diverged_sims` reads the flag
back, whichever way a file says it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from mjx_shm import files
from mjx_shm.model.names import DOFS, RESPONSE_SEGMENTS

PLATFORM = "platform"
SEGMENT_NAMES: tuple[str, ...] = (PLATFORM, *RESPONSE_SEGMENTS)
AXES: tuple[str, ...] = ("x", "y", "z")
COLUMNS: tuple[str, ...] = ("time", "segment", "dof", "value")
DEFAULT_META: dict[str, str] = {"units": "m, rad"}
SUFFIXES: tuple[str, ...] = (".parquet", ".csv")     # the formats `write_timeseries` writes

_SEGMENT_TYPE = pd.CategoricalDtype(SEGMENT_NAMES)
_DOF_TYPE = pd.CategoricalDtype(DOFS)


def to_long_table(time, platform, axis: str, segments, sim_ids=None,
                  diverged=None) -> pd.DataFrame:
    """Flattens simulated responses into the long table.

    Args:
      time: (T,) s.
      platform: (T,) or (B, T) platform displacement along `axis` (m); one (T,) record is
        repeated for every simulation of a batch.
      axis: excited axis, "x", "y" or "z".
      segments: (B, T, 3, 6) or (T, 3, 6) responses, segments `RESPONSE_SEGMENTS` x dofs
        `DOFS` (m, rad).
      sim_ids: (B,) integer ids of the simulations (default 0..B-1 for a batch). For a single
        (T, 3, 6) record, pass one id to get a `sim` column; none gives no `sim` column.
      diverged: (B,) bool, or None: a `diverged` column (each simulation's flag on its
        rows) only where given.

    Returns:
      DataFrame with columns time, segment, dof, value[, sim][, diverged] and B * T * 19
      rows.
    """
    if axis not in AXES:
        raise ValueError(f"axis must be one of {AXES}, got {axis!r}")
    time = np.asarray(time, dtype=np.float64)
    seg = np.asarray(segments, dtype=np.float64)
    n_t = time.shape[0]
    batched = seg.ndim == 4
    if time.ndim != 1:
        raise ValueError(f"time must have shape (T,), got {time.shape}")
    if seg.shape[-3:] != (n_t, len(RESPONSE_SEGMENTS), len(DOFS)) or seg.ndim not in (3, 4):
        raise ValueError(f"segments must have shape (B, {n_t}, 3, 6) or ({n_t}, 3, 6), "
                         f"got {seg.shape}")
    seg = seg if batched else seg[None]
    n_b = seg.shape[0]
    plat = np.asarray(platform, dtype=np.float64)
    if plat.shape == (n_t,):
        plat = np.broadcast_to(plat, (n_b, n_t))
    if plat.shape != (n_b, n_t):
        raise ValueError(f"platform must have shape ({n_t},) or ({n_b}, {n_t}), got {plat.shape}")
    if sim_ids is None:
        ids = np.arange(n_b) if batched else None
    else:
        ids = np.asarray(sim_ids).reshape(-1)
        if ids.shape[0] != n_b:
            raise ValueError(f"sim_ids must have {n_b} entries, got {ids.shape[0]}")
        if not np.issubdtype(ids.dtype, np.integer):
            raise ValueError(f"sim_ids must be integers, got dtype {ids.dtype}")

    # (B, C, T): channel 0 is the platform, then segment-major, dof-minor like `segments`.
    n_ch = 1 + len(RESPONSE_SEGMENTS) * len(DOFS)
    values = np.concatenate(
        [plat[:, None, :], seg.reshape(n_b, n_t, -1).transpose(0, 2, 1)], axis=1)
    seg_code = np.concatenate([[0], np.repeat(np.arange(1, len(SEGMENT_NAMES)), len(DOFS))])
    dof_code = np.concatenate([[DOFS.index(axis)], np.tile(np.arange(len(DOFS)), 3)])
    reps = n_b * n_ch * n_t
    data = {
        "time": np.tile(time, n_b * n_ch),
        "segment": pd.Categorical.from_codes(
            np.tile(np.repeat(seg_code, n_t), n_b).astype(np.int8), dtype=_SEGMENT_TYPE),
        "dof": pd.Categorical.from_codes(
            np.tile(np.repeat(dof_code, n_t), n_b).astype(np.int8), dtype=_DOF_TYPE),
        "value": values.reshape(reps),
    }
    if ids is not None:
        data["sim"] = np.repeat(ids.astype(np.int32), n_ch * n_t)
    if diverged is not None:
        flags = np.asarray(diverged, dtype=bool).reshape(-1)
        if flags.shape != (n_b,):
            raise ValueError(f"diverged must have {n_b} entries, got {flags.shape[0]}")
        data["diverged"] = np.repeat(flags, n_ch * n_t)
    return pd.DataFrame(data)


def diverged_sims(df: pd.DataFrame, meta: dict | None = None) -> dict:
    """Which simulations of a long table diverged: sim id (0 without a `sim` column) -> the
    reason, for each one that did.

    A simulation diverged where its `diverged` column is true on any row, where the file's
    metadata says `diverged: true` (files written before the column: one simulation per
    file, whose diverged rows were stored as zeros), or where any of its body values is
    not finite (NaN is what a diverged run's responses are, `simulate.physics.divergence.blank`).
    """
    sims = (df["sim"].to_numpy() if "sim" in df.columns
            else np.zeros(len(df), dtype=np.int64))
    out: dict = {}
    if str((meta or {}).get("diverged", "false")).strip().lower() == "true":
        out.update({int(k): "the file's metadata says diverged=true" for k in np.unique(sims)})
    if "diverged" in df.columns:
        flagged = df["diverged"].eq(True).to_numpy()
        out.update({int(k): "its rows have diverged = true" for k in np.unique(sims[flagged])
                    if int(k) not in out})
    body = (df["segment"].astype(str) != PLATFORM).to_numpy()
    bad = body & ~np.isfinite(df["value"].to_numpy(dtype=np.float64))
    out.update({int(k): "its responses are not finite" for k in np.unique(sims[bad])
                if int(k) not in out})
    return dict(sorted(out.items()))


def from_long_table(df: pd.DataFrame):
    """Inverse of `to_long_table` for a table holding one excited axis.

    Returns:
      (time (T,), platform (B, T), axis, segments (B, T, 3, 6), sim_ids (B,) or None), sims
      in ascending id order; without a `sim` column B = 1 and sim_ids is None.
    """
    _check_columns(df, "table")
    axes = df.loc[df["segment"] == PLATFORM, "dof"].astype(str).unique()
    if len(axes) != 1:
        raise ValueError(f"table must hold one platform axis, found {sorted(axes)}")
    has_sim = "sim" in df.columns
    sims = np.sort(df["sim"].unique()) if has_sim else np.zeros(1, dtype=np.int64)
    sim = df["sim"].to_numpy() if has_sim else np.zeros(len(df), dtype=np.int64)
    time = np.sort(df["time"].unique())
    b = np.searchsorted(sims, sim)
    t = np.searchsorted(time, df["time"].to_numpy())
    seg = df["segment"].astype(_SEGMENT_TYPE).cat.codes.to_numpy()
    dof = df["dof"].astype(_DOF_TYPE).cat.codes.to_numpy()
    value = df["value"].to_numpy(dtype=np.float64)
    is_plat = seg == 0
    platform = np.full((sims.shape[0], time.shape[0]), np.nan)
    platform[b[is_plat], t[is_plat]] = value[is_plat]
    segments = np.full((sims.shape[0], time.shape[0], len(RESPONSE_SEGMENTS), len(DOFS)), np.nan)
    body = ~is_plat
    segments[b[body], t[body], seg[body] - 1, dof[body]] = value[body]
    return time, platform, str(axes[0]), segments, (sims if has_sim else None)


def write_timeseries(df: pd.DataFrame, path: str | os.PathLike, meta: dict | None = None) -> None:
    """Writes the long table atomically (a temporary file, then a rename), as its suffix says:
    `.parquet` with the metadata in the schema, or `.csv` with the metadata in a
    ``<file>.meta.json`` sidecar (as reference tables keep theirs), written first.

    Args:
      df: table from `to_long_table` (columns time, segment, dof, value[, sim]).
      path: output file, .parquet or .csv.
      meta: file metadata, e.g. {"motion": "fore_aft", "params": "table_4_1",
        "synthetic": True}. Values are stored as strings (booleans as "true"/"false");
        `units` defaults to "m, rad".

    Raises:
      ValueError: another suffix, or an unknown segment/dof name.
    """
    path = Path(path)
    if path.suffix.lower() not in SUFFIXES:
        raise ValueError(f"{path}: unknown time-series format {path.suffix or '(none)'!r}; "
                         f"use {' or '.join(SUFFIXES)}")
    _check_columns(df, os.fspath(path))
    df = df.astype({"segment": _SEGMENT_TYPE, "dof": _DOF_TYPE})
    merged = {**DEFAULT_META, **{str(k): _meta_str(v) for k, v in (meta or {}).items()}}
    if path.suffix.lower() == ".csv":
        files.atomic_write(sidecar(path), lambda tmp: tmp.write_text(
            json.dumps(merged, indent=1, sort_keys=True) + "\n"))
        files.atomic_write(path, lambda tmp: df.to_csv(tmp, index=False))
        return
    table = pa.Table.from_pandas(df, preserve_index=False)
    table = table.replace_schema_metadata(
        {**(table.schema.metadata or {}), **{k.encode(): v.encode() for k, v in merged.items()}})
    files.atomic_write(path, lambda tmp: pq.write_table(table, tmp))


def sidecar(path: str | os.PathLike) -> Path:
    """The metadata file of a CSV time series: ``<file>.meta.json``."""
    path = Path(path)
    return path.with_name(path.name + ".meta.json")


def read_long_table(path: str | os.PathLike) -> tuple[pd.DataFrame, dict[str, str]]:
    """The table of a .csv (metadata from its sidecar, if any) or parquet time series as
    stored, without checking its names (`read_timeseries` checks them).

    Raises:
      FileNotFoundError: the file does not exist.
      ValueError: the file is not readable CSV or parquet.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such file")
    if path.lower().endswith(".csv"):
        try:
            df = pd.read_csv(path)
            extra = sidecar(path)
            meta = ({str(k): str(v) for k, v in json.loads(extra.read_text()).items()}
                    if extra.is_file() else {})
        except (ValueError, UnicodeDecodeError, AttributeError) as err:
            raise ValueError(f"{path}: not a readable CSV time series ({err})") from None
        return df, meta
    try:
        table = pq.read_table(path)
    except pa.ArrowInvalid as err:
        raise ValueError(f"{path}: not a readable parquet file ({err})") from err
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()
            if k != b"pandas"}
    return table.to_pandas(), meta


def read_timeseries(path: str | os.PathLike) -> tuple[pd.DataFrame, dict[str, str]]:
    """Reads a file written by `write_timeseries`.

    Returns:
      (df, meta): the long table (segment and dof as categoricals) and the file metadata as
      a dict of strings.

    Raises:
      FileNotFoundError: the file does not exist.
      ValueError: the file is not CSV or parquet, or lacks a required column.
    """
    df, meta = read_long_table(path)
    _check_columns(df, os.fspath(path))
    df = df.astype({"segment": _SEGMENT_TYPE, "dof": _DOF_TYPE})
    return df, meta


def _check_columns(df: pd.DataFrame, where: str) -> None:
    missing = [c for c in COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"{where}: missing column(s) {missing}; found {list(df.columns)}")
    for name, allowed in (("segment", SEGMENT_NAMES), ("dof", DOFS)):
        unknown = {str(v) for v in pd.unique(df[name])} - set(allowed)
        if unknown:
            raise ValueError(f"{where}: unknown {name} value(s) {sorted(unknown)}")


def _meta_str(value) -> str:
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    return str(value)
