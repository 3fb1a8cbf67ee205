"""Tidy gains table <-> arrays, and parquet I/O with file metadata.

One row per (node, segment, dof, frequency); columns (DESIGN.md):
`motion, segment, dof, freq_hz, gain, phase_deg, coherence, node, source, diverged`
(`diverged`: the node's simulation diverged, its gain, phase and coherence are NaN).
Translational gains are m/m of platform displacement, rotational gains rad/m.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from mjx_shm import files
from mjx_shm.model import names

COLUMNS: tuple[str, ...] = (
    "motion", "segment", "dof", "freq_hz", "gain", "phase_deg", "coherence", "node", "source",
    "diverged")
UNITS_TEXT = "translational m/m, rotational rad/m"
_TRANSLATIONS = ("x", "y", "z")


def units_for_dof(dof: str) -> str:
    """Gain units for a dof: "m/m" for x, y, z; "rad/m" for roll, pitch, yaw."""
    if dof not in names.DOFS:
        raise ValueError(f"unknown dof {dof!r}; valid: {', '.join(names.DOFS)}")
    return "m/m" if dof in _TRANSLATIONS else "rad/m"


def channels_to_table(motion: str, freqs, channels: Sequence[tuple[str, str]], gain, phase_deg,
                      coherence, node_ids=None, source: str = "model",
                      diverged=None) -> pd.DataFrame:
    """Tidy table from per-channel arrays.

    Args:
      motion: seat motion, one of names.MOTIONS.
      freqs: (F,) Hz.
      channels: C (segment, dof) pairs, the order of axis 1 of the arrays.
      gain, phase_deg, coherence: (B, C, F).
      node_ids: (B,) node / simulation ids; default 0..B-1.
      source: "model" or "reference".
      diverged: (B,) bool, each node's simulation diverged (default: none did).

    Returns:
      DataFrame with `COLUMNS`, ordered node, channel, frequency.
    """
    if motion not in names.MOTIONS:
        raise ValueError(f"unknown motion {motion!r}; valid: {', '.join(names.MOTIONS)}")
    freqs = np.asarray(freqs, dtype=float)
    arrays = [np.asarray(a, dtype=float) for a in (gain, phase_deg, coherence)]
    b, c, f = arrays[0].shape
    if any(a.shape != (b, c, f) for a in arrays) or c != len(channels) or f != freqs.shape[0]:
        raise ValueError(
            f"channels_to_table: gain/phase/coherence must be (B, {len(channels)}, "
            f"{freqs.shape[0]}); got {[a.shape for a in arrays]}")
    node_ids = np.arange(b) if node_ids is None else np.asarray(node_ids)
    if node_ids.shape != (b,):
        raise ValueError(
            f"channels_to_table: node_ids must have shape ({b},), got {node_ids.shape}")
    flags = np.zeros(b, bool) if diverged is None else np.asarray(diverged, bool).reshape(-1)
    if flags.shape != (b,):
        raise ValueError(f"channels_to_table: diverged must have shape ({b},), got {flags.shape}")
    seg = np.array([s for s, _ in channels], dtype=object)
    dof = np.array([d for _, d in channels], dtype=object)
    return pd.DataFrame({
        "motion": motion,
        "segment": np.tile(np.repeat(seg, f), b),
        "dof": np.tile(np.repeat(dof, f), b),
        "freq_hz": np.tile(freqs, b * c),
        "gain": arrays[0].reshape(-1),
        "phase_deg": arrays[1].reshape(-1),
        "coherence": arrays[2].reshape(-1),
        "node": np.repeat(node_ids, c * f),
        "source": source,
        "diverged": np.repeat(flags, c * f),
    }, columns=list(COLUMNS))


def gains_to_table(motion: str, freqs, gain, phase_deg, coherence, node_ids=None,
                   source: str = "model", segments: Sequence[str] = names.RESPONSE_SEGMENTS,
                   dofs: Sequence[str] = names.DOFS, diverged=None) -> pd.DataFrame:
    """Tidy table from gains arrays in the DESIGN.md layout.

    Args:
      motion: seat motion, one of names.MOTIONS.
      freqs: (F,) Hz.
      gain, phase_deg, coherence: (B, S, D, F), or (S, D, F) for a single node.
      node_ids: (B,) node / simulation ids; default 0..B-1.
      source: "model" or "reference".
      segments, dofs: names of the S and D axes.
      diverged: (B,) bool (default: none diverged).

    Returns:
      DataFrame with `COLUMNS`.
    """
    arrays = [np.asarray(a, dtype=float) for a in (gain, phase_deg, coherence)]
    if arrays[0].ndim == 3:
        arrays = [a[None] for a in arrays]
    b, s, d, f = arrays[0].shape
    if (s, d) != (len(segments), len(dofs)):
        raise ValueError(f"gains_to_table: arrays are (B, {s}, {d}, F) but {len(segments)} "
                         f"segments and {len(dofs)} dofs were named")
    channels = [(seg, dof) for seg in segments for dof in dofs]
    flat = [a.reshape(b, s * d, f) for a in arrays]
    return channels_to_table(motion, freqs, channels, *flat, node_ids=node_ids, source=source,
                             diverged=diverged)


class TableArrays(NamedTuple):
    """Arrays recovered from a tidy table; missing (node, segment, dof, freq) entries are nan."""

    freqs: np.ndarray      # (F,) Hz
    gain: np.ndarray       # (B, S, D, F)
    phase_deg: np.ndarray  # (B, S, D, F)
    coherence: np.ndarray  # (B, S, D, F)
    node: np.ndarray       # (B,) node ids, sorted


def table_to_arrays(df: pd.DataFrame, motion: str,
                    segments: Sequence[str] = names.RESPONSE_SEGMENTS,
                    dofs: Sequence[str] = names.DOFS) -> TableArrays:
    """Arrays (B, S, D, F) from the rows of one motion of a tidy table.

    Frequencies are the sorted union over the motion's rows; a table without a `node`
    column is one node (id 0). Absent phase/coherence columns give nan.

    Args:
      df: tidy gains table.
      motion: which motion's rows to take.
      segments, dofs: names for the S and D axes, in order.

    Returns:
      TableArrays.
    """
    for col in ("motion", "segment", "dof", "freq_hz", "gain"):
        if col not in df.columns:
            raise ValueError(f"table_to_arrays: missing column {col!r}")
    sub = df[df["motion"] == motion]
    if sub.empty:
        raise ValueError(f"table_to_arrays: no rows for motion {motion!r}; "
                         f"motions present: {sorted(df['motion'].unique())}")
    freqs = np.sort(sub["freq_hz"].unique().astype(float))
    node_col = sub["node"].to_numpy() if "node" in sub.columns else np.zeros(len(sub), dtype=int)
    nodes = np.unique(node_col)
    seg_idx = {s: i for i, s in enumerate(segments)}
    dof_idx = {d: i for i, d in enumerate(dofs)}
    keep = sub["segment"].isin(seg_idx).to_numpy() & sub["dof"].isin(dof_idx).to_numpy()
    sub, node_col = sub[keep], node_col[keep]
    ib = np.searchsorted(nodes, node_col)
    i_s = sub["segment"].map(seg_idx).to_numpy()
    i_d = sub["dof"].map(dof_idx).to_numpy()
    i_f = np.searchsorted(freqs, sub["freq_hz"].to_numpy(dtype=float))
    shape = (len(nodes), len(segments), len(dofs), len(freqs))
    out = []
    for col in ("gain", "phase_deg", "coherence"):
        a = np.full(shape, np.nan)
        if col in sub.columns:
            a[ib, i_s, i_d, i_f] = sub[col].to_numpy(dtype=float)
        out.append(a)
    return TableArrays(freqs, *out, nodes)


def write_table(df: pd.DataFrame, path: str | os.PathLike, metadata: dict | None = None) -> None:
    """Write a DataFrame to parquet with string key/values in the schema metadata.

    Written to a temporary file and renamed, so a reader never sees a half-written file.

    Args:
      df: the table.
      path: output .parquet path.
      metadata: extra schema metadata; values are stored as str.
    """
    path = Path(path)
    table = pa.Table.from_pandas(df, preserve_index=False)
    meta = dict(table.schema.metadata or {})
    meta.update({str(k).encode(): str(v).encode() for k, v in (metadata or {}).items()})
    table = table.replace_schema_metadata(meta)
    path.parent.mkdir(parents=True, exist_ok=True)
    files.atomic_write(path, lambda tmp: pq.write_table(table, tmp))


def read_table(path: str | os.PathLike) -> tuple[pd.DataFrame, dict[str, str]]:
    """Read a parquet table and its schema metadata (pandas' own key left out).

    Args:
      path: .parquet path.

    Returns:
      (DataFrame, metadata dict of str).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    table = pq.read_table(path)
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()
            if k != b"pandas"}
    return table.to_pandas(), meta


def write_gains(df: pd.DataFrame, path: str | os.PathLike, metadata: dict | None = None) -> None:
    """Write a tidy gains table to parquet; metadata always carries `units`."""
    write_table(df, path, {"units": UNITS_TEXT, **(metadata or {})})


def read_gains(path: str | os.PathLike) -> tuple[pd.DataFrame, dict[str, str]]:
    """Read a tidy gains table and its metadata (see `read_table`)."""
    return read_table(path)
