"""Reference (measured or synthetic) gains: load, validate, write, and put on the model's grid.

Schema (DESIGN.md): columns `motion, segment, dof, freq_hz, gain` (+ optional `phase_deg,
coherence`). Whether a reference is synthetic (made by the model itself, e.g. to test the
search) travels with the file:
  * parquet: schema metadata key `synthetic` = "true"/"false" (+ any other metadata);
  * CSV: a `synthetic` column (same value on every row); other metadata goes to a sidecar
    `<file>.meta.json`, since CSV has no place for it.
A file without either is taken as measured data (synthetic = False).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pandas as pd

from mjx_shm import files
from mjx_shm.model import names
from mjx_shm.response import table as gtable
from mjx_shm.response.spectra import band_mask

REQUIRED_COLUMNS: tuple[str, ...] = ("motion", "segment", "dof", "freq_hz", "gain")
OPTIONAL_COLUMNS: tuple[str, ...] = ("phase_deg", "coherence")
_RANGE_RTOL = 1e-9   # a model bin this close to the reference's end counts as inside


@dataclasses.dataclass(frozen=True, eq=False)
class Reference:
    """A validated reference table.

    Attributes:
      table: DataFrame with the schema columns (no `synthetic` column).
      synthetic: True if the gains were generated, not measured.
      path: file it was read from (None if built in memory).
      meta: other file metadata (str -> str).
    """

    table: pd.DataFrame
    synthetic: bool
    path: Path | None = None
    meta: dict = dataclasses.field(default_factory=dict)


def _parse_bool(value, where: str) -> bool:
    text = str(value).strip().lower()
    if text in ("true", "1", "yes"):
        return True
    if text in ("false", "0", "no"):
        return False
    raise ValueError(f"{where}: synthetic must be true/false, got {value!r}")


def validate_reference(df: pd.DataFrame, where: str = "reference") -> pd.DataFrame:
    """Check a reference table against the schema; return a cleaned copy.

    Args:
      df: the table.
      where: name (file path) used in error messages.

    Returns:
      Copy with float numeric columns and str name columns, sorted by motion, segment, dof, freq.

    Raises:
      ValueError: missing column, non-numeric / non-finite / negative values, unknown names,
        duplicate rows, or an empty table.
    """
    missing = [c for c in REQUIRED_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(
            f"{where}: missing column(s) {missing}; required: {', '.join(REQUIRED_COLUMNS)}")
    if df.empty:
        raise ValueError(f"{where}: no rows")
    df = df.copy()
    for col in ("freq_hz", "gain") + tuple(c for c in OPTIONAL_COLUMNS if c in df.columns):
        num = pd.to_numeric(df[col], errors="coerce")
        bad = num.isna() & df[col].notna()
        if bad.any():
            raise ValueError(f"{where}: column {col!r} has non-numeric values, e.g. "
                             f"{df.loc[bad, col].iloc[0]!r} (row {bad.to_numpy().argmax()})")
        df[col] = num.astype(float)
    for col in ("freq_hz", "gain"):
        if not np.isfinite(df[col].to_numpy()).all():
            raise ValueError(f"{where}: column {col!r} has missing or non-finite values")
    if (df["freq_hz"] < 0).any():
        raise ValueError(f"{where}: negative frequencies in freq_hz")
    if (df["gain"] < 0).any():
        row = df.index[(df["gain"] < 0).to_numpy()][0]
        raise ValueError(f"{where}: negative gain {df.at[row, 'gain']:g} "
                         f"({df.at[row, 'motion']}/{df.at[row, 'segment']}/{df.at[row, 'dof']} "
                         f"at {df.at[row, 'freq_hz']:g} Hz); gains are magnitudes")
    for col, valid in (("motion", names.MOTIONS), ("segment", names.RESPONSE_SEGMENTS),
                       ("dof", names.DOFS)):
        df[col] = df[col].astype(str)
        unknown = sorted(set(df[col]) - set(valid))
        if unknown:
            raise ValueError(f"{where}: unknown {col} name(s) {unknown}; valid: {', '.join(valid)}")
    key = ["motion", "segment", "dof", "freq_hz"]
    dup = df.duplicated(key)
    if dup.any():
        r = df[dup].iloc[0]
        raise ValueError(
            f"{where}: duplicate rows for {r.motion}/{r.segment}/{r.dof} at {r.freq_hz:g} Hz")
    return df.sort_values(key, ignore_index=True)


def _sidecar(path: Path) -> Path:
    return path.with_name(path.name + ".meta.json")


def load_reference(path: str | os.PathLike) -> Reference:
    """Load and validate a reference from .csv or .parquet.

    Args:
      path: file path.

    Returns:
      Reference (synthetic flag from parquet metadata or the CSV `synthetic` column).

    Raises:
      FileNotFoundError: no such file.
      ValueError: unsupported suffix or invalid content (the message names the file).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"reference file {path} does not exist")
    where = f"reference file {path}"
    meta: dict[str, str] = {}
    if path.suffix.lower() == ".parquet":
        try:
            df, meta = gtable.read_table(path)
        except Exception as err:  # pyarrow raises several types for a corrupt file
            raise ValueError(f"{where}: cannot read parquet ({err})") from err
    elif path.suffix.lower() == ".csv":
        try:
            df = pd.read_csv(path)
        except Exception as err:
            raise ValueError(f"{where}: cannot read CSV ({err})") from err
        if _sidecar(path).exists():
            meta = {str(k): str(v) for k, v in json.loads(_sidecar(path).read_text()).items()}
    else:
        raise ValueError(f"{where}: unsupported format {path.suffix!r}; use .csv or .parquet")

    flags = set()
    if "synthetic" in meta:
        flags.add(_parse_bool(meta.pop("synthetic"), where))
    if "synthetic" in df.columns:
        flags |= {_parse_bool(v, where) for v in df["synthetic"].unique()}
        df = df.drop(columns="synthetic")
    if len(flags) > 1:
        raise ValueError(f"{where}: conflicting synthetic flags (metadata/column disagree)")
    synthetic = flags.pop() if flags else False
    return Reference(validate_reference(df, where), synthetic, path, meta)


def write_reference(df: pd.DataFrame, path: str | os.PathLike, synthetic: bool,
                    meta: dict | None = None) -> None:
    """Validate and write a reference table.

    Args:
      df: schema columns (a `synthetic` column, if any, is replaced).
      path: .parquet (flag and meta in schema metadata) or .csv (a `synthetic` column;
        meta in a `<file>.meta.json` sidecar when non-empty).
      synthetic: whether the gains were generated rather than measured.
      meta: extra metadata (str values), e.g. {"params": "...", "seed": "0"}.
    """
    path = Path(path)
    meta = {str(k): str(v) for k, v in (meta or {}).items()}
    if "synthetic" in meta:
        raise ValueError("write_reference: pass the synthetic flag as the argument, not in meta")
    df = validate_reference(df.drop(columns="synthetic", errors="ignore"), f"reference for {path}")
    flag = "true" if synthetic else "false"
    if path.suffix.lower() == ".parquet":
        gtable.write_table(df, path, {"synthetic": flag, "units": gtable.UNITS_TEXT, **meta})
    elif path.suffix.lower() == ".csv":
        path.parent.mkdir(parents=True, exist_ok=True)
        if meta:                  # first: a reader never sees the table without its metadata
            files.atomic_write(_sidecar(path), lambda tmp: tmp.write_text(
                json.dumps(meta, indent=1, sort_keys=True)))
        files.atomic_write(path, lambda tmp: df.assign(synthetic=flag).to_csv(tmp, index=False))
    else:
        raise ValueError(
            f"write_reference: unsupported format {path.suffix!r}; use .csv or .parquet")


def reference_arrays(ref: Reference | pd.DataFrame, motion: str, freqs,
                     band: tuple[float, float] = (0.0, 8.0), column: str = "gain") -> np.ndarray:
    """Reference values of one motion on the model's frequency grid, layout (S, D, F).

    Linear interpolation in frequency (exact where the grids coincide); bins outside the
    reference's measured range are nan. Entries of absent (segment, dof) pairs are nan.

    Args:
      ref: Reference or validated-able DataFrame.
      motion: seat motion.
      freqs: (F,) model bin frequencies (Hz).
      band: (lo, hi] Hz that the criterion uses; required gains must cover it.
      column: "gain" (default), "phase_deg" or "coherence".

    Returns:
      (3, 6, F) float array, S over names.RESPONSE_SEGMENTS, D over names.DOFS.

    Raises:
      ValueError: a required gain (names.REQUIRED_DOFS[motion], every segment) is absent,
        or band bins fall outside its measured frequency range.
    """
    where = f"reference file {ref.path}" if isinstance(ref, Reference) and ref.path else "reference"
    df = ref.table if isinstance(ref, Reference) else validate_reference(ref, where)
    if motion not in names.MOTIONS:
        raise ValueError(f"unknown motion {motion!r}; valid: {', '.join(names.MOTIONS)}")
    if column not in df.columns:
        raise ValueError(f"{where}: no column {column!r}")
    freqs = np.asarray(freqs, dtype=float)
    in_band = np.asarray(band_mask(freqs, *band))
    sub = df[df["motion"] == motion]
    groups = {k: g for k, g in sub.groupby(["segment", "dof"])}
    out = np.full((len(names.RESPONSE_SEGMENTS), len(names.DOFS), freqs.size), np.nan)
    for i, seg in enumerate(names.RESPONSE_SEGMENTS):
        for j, dof in enumerate(names.DOFS):
            required = dof in names.REQUIRED_DOFS[motion]
            g = groups.get((seg, dof))
            if g is None:
                if required:
                    raise ValueError(f"{where}: missing required gain motion={motion} "
                                     f"segment={seg} dof={dof} (Table 3-1)")
                continue
            f_ref = g["freq_hz"].to_numpy()
            v_ref = g[column].to_numpy(dtype=float)
            lo, hi = f_ref[0], f_ref[-1]
            tol = _RANGE_RTOL * max(hi, 1.0)
            inside = (freqs >= lo - tol) & (freqs <= hi + tol)
            if required and (in_band & ~inside).any():
                bad = ", ".join(f"{f:g}" for f in freqs[in_band & ~inside])
                raise ValueError(
                    f"{where}: {motion}/{seg}/{dof} is measured on [{lo:g}, {hi:g}] Hz but the "
                    f"band ({band[0]:g}, {band[1]:g}] Hz needs model frequencies outside it: "
                    f"{bad} Hz; narrow the band or extend the reference")
            # np.interp clamps; clip first so edge bins within tol take the end values.
            vals = np.interp(np.clip(freqs, lo, hi), f_ref, v_ref)
            out[i, j] = np.where(inside, vals, np.nan)
    return out
