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
# Round-off of a computed coherence beyond [0, 1] that is accepted: a float32 simulation's
# (GPU) coherence of a noise-free channel reaches 1 + 1.5e-8.
_COHERENCE_TOL = 1e-6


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
      ValueError: missing column, non-numeric / non-finite / negative values, coherence
        outside [0, 1], rows of a diverged simulation (a `diverged` column), gains 0
        everywhere or over a whole required channel, unknown names, duplicate rows, or an
        empty table; the message names the file, the column and the row.
    """
    missing = [c for c in REQUIRED_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(
            f"{where}: missing column(s) {missing}; required: {', '.join(REQUIRED_COLUMNS)}")
    if df.empty:
        raise ValueError(f"{where}: no rows")
    df = df.reset_index(drop=True)
    if "diverged" in df.columns:
        # a table of model gains (`mjx-shm gains`, a sweep's gains.parquet) flags the rows of
        # a diverged simulation: their NaN (or, in older files, zero) gains are no reference
        flags = df["diverged"].map(lambda v: str(v).strip().lower() in ("true", "1", "1.0"))
        if flags.any():
            raise ValueError(f"{where}: {int(flags.sum())} rows come from a diverged simulation "
                             f"(column diverged is true, {_rows(flags.to_numpy())}); a diverged "
                             f"run is no reference")
        df = df.drop(columns="diverged")
    df = df.copy()
    for col in ("freq_hz", "gain") + tuple(c for c in OPTIONAL_COLUMNS if c in df.columns):
        num = pd.to_numeric(df[col], errors="coerce")
        bad = num.isna() & df[col].notna()
        if bad.any():
            raise ValueError(f"{where}: column {col!r} has non-numeric values, e.g. "
                             f"{df.loc[bad, col].iloc[0]!r} (row {bad.to_numpy().argmax()})")
        df[col] = num.astype(float)
    for col in ("freq_hz", "gain"):
        bad = ~np.isfinite(df[col].to_numpy())
        if bad.any():
            raise ValueError(f"{where}: column {col!r} has a missing or non-finite value "
                             f"{_at(df, bad)}")
    if (df["freq_hz"] < 0).any():
        raise ValueError(f"{where}: negative frequency in freq_hz {_at(df, df['freq_hz'] < 0)}")
    if (df["gain"] < 0).any():
        row = df.index[(df["gain"] < 0).to_numpy()][0]
        raise ValueError(f"{where}: negative gain {df.at[row, 'gain']:g} "
                         f"({df.at[row, 'motion']}/{df.at[row, 'segment']}/{df.at[row, 'dof']} "
                         f"at {df.at[row, 'freq_hz']:g} Hz); gains are magnitudes")
    if "coherence" in df.columns:
        coh = df["coherence"].to_numpy()
        bad = np.isfinite(coh) & ((coh < -_COHERENCE_TOL) | (coh > 1 + _COHERENCE_TOL))
        if bad.any():
            raise ValueError(f"{where}: coherence {coh[bad][0]:g} outside [0, 1] "
                             f"{_at(df, bad)}; a magnitude-squared coherence lies in [0, 1]")
    for col, valid in (("motion", names.MOTIONS), ("segment", names.RESPONSE_SEGMENTS),
                       ("dof", names.DOFS)):
        df[col] = df[col].astype(str)
        unknown = sorted(set(df[col]) - set(valid))
        if unknown:
            raise ValueError(f"{where}: unknown {col} name(s) {unknown}; valid: {', '.join(valid)}")
    _check_not_degenerate(df, where)
    key = ["motion", "segment", "dof", "freq_hz"]
    dup = df.duplicated(key)
    if dup.any():
        r = df[dup].iloc[0]
        raise ValueError(
            f"{where}: duplicate rows for {r.motion}/{r.segment}/{r.dof} at {r.freq_hz:g} Hz")
    return df.sort_values(key, ignore_index=True)


def _rows(mask: np.ndarray) -> str:
    """The rows of a boolean mask, e.g. "rows 0-8999" or "rows 3, 7, 12 and 40 more"."""
    idx = np.flatnonzero(mask)
    if idx.size == 1:
        return f"row {idx[0]}"
    if idx[-1] - idx[0] + 1 == idx.size:
        return f"rows {idx[0]}-{idx[-1]}"
    more = f" and {idx.size - 3} more" if idx.size > 3 else ""
    return "rows " + ", ".join(str(i) for i in idx[:3]) + more


def _at(df: pd.DataFrame, mask) -> str:
    """Where the first row of `mask` is: "(row 12: lateral/head/y at 0.3 Hz)"."""
    i = int(np.flatnonzero(np.asarray(mask))[0])
    r = df.iloc[i]
    return f"(row {i}: {r['motion']}/{r['segment']}/{r['dof']} at {r['freq_hz']} Hz)"


def _check_not_degenerate(df: pd.DataFrame, where: str) -> None:
    """Refuses a table whose gains are 0 everywhere, or 0 at every frequency of a channel the
    criterion needs (`names.REQUIRED_DOFS`): no body responds so, and the criterion would
    take it as data (an all-zero table of a diverged run once scored 174004, issue 32)."""
    if not (df["gain"] > 0).any():
        raise ValueError(f"{where}: every gain is 0 ({_rows(np.ones(len(df), bool))}); a "
                         f"reference of a body that does not move is no reference")
    for (motion, seg, dof), g in df.groupby(["motion", "segment", "dof"], sort=False):
        if dof in names.REQUIRED_DOFS[motion] and not (g["gain"] > 0).any():
            raise ValueError(f"{where}: gain {motion}/{seg}/{dof} is 0 at every frequency "
                             f"({_rows(df.index.isin(g.index))}); the criterion needs it")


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
