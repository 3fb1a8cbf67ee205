"""The criterion's weighted residuals: one per motion, segment, dof and frequency.

For a motion m with reference gains G_ex and model gains G_md, the residual of channel
(segment s, dof n of Table 3-1, band bin f where the reference is finite) is

  new criterion (Eq 6.1):      r = (G_md - G_ex) / sqrt(max(G_ex, GEX_FLOOR)) / sqrt(N_m)
  original criterion (3.2-3.4): r = (G_md - G_ex) / G_rel / max(f^2, 1) / sqrt(N_m)

with N_m = segments x band bins (the criterion's own normaliser), so that for the new
criterion sum_channels r^2 = criterion_m^2 exactly. The original criterion sums the dofs'
signed errors before squaring (Eq 3.5); a least-squares residual must not cancel, so here each
dof is its own channel (the same weights, not the same sum).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
import pandas as pd

from mjx_shm.criterion import criteria as criteria_lib
from mjx_shm.criterion import reference as reference_lib
from mjx_shm.model import names
from mjx_shm.response import spectra

CRITERIA = ("new", "original")


@dataclasses.dataclass(frozen=True, eq=False)
class ResidualLayout:
    """Which gains enter the residual vector and with which weight.

    Attributes:
      motions: seat motions, in the order their channels are stacked.
      freqs: (F,) Hz, the model's Welch bins.
      ref: motion -> (S, D, F) reference gains on `freqs`.
      mask: motion -> (S, D, F) bool, the channels used.
      weight: motion -> (S, D, F) residual weight (0 where unused).
      coherence: motion -> (S, D, F) reference coherence on `freqs` (nan where not given).
      channels: DataFrame, one row per residual: motion, segment, dof, freq_hz, ref_gain, weight.
    """

    motions: tuple[str, ...]
    freqs: np.ndarray
    ref: dict
    mask: dict
    weight: dict
    coherence: dict
    channels: pd.DataFrame

    @property
    def size(self) -> int:
        return len(self.channels)

    def residuals(self, gains: dict) -> np.ndarray:
        """(B, R) residuals of model gains {motion: (B, S, D, F)}; nan where a gain is not
        finite (a diverged run)."""
        parts = []
        for m in self.motions:
            g = np.asarray(gains[m], dtype=float)                       # (B, S, D, F)
            r = (g - self.ref[m][None]) * self.weight[m][None]          # (B, S, D, F)
            parts.append(r[:, self.mask[m]])                            # (B, R_m)
        return np.concatenate(parts, axis=1)                            # (B, R)


def layout(reference: reference_lib.Reference, freqs, motions: Sequence[str] = names.MOTIONS,
           criterion: str = "new", band=(0.25, 8.0), g_ref: float | None = None
           ) -> ResidualLayout:
    """The residual layout of a reference on the model's bins (module docstring).

    Raises:
      ValueError: unknown criterion or motion, or a reference lacking a required gain.
    """
    if criterion not in CRITERIA:
        raise ValueError(f"unknown criterion {criterion!r}; valid: {', '.join(CRITERIA)}")
    freqs = np.asarray(freqs, dtype=float)                              # (F,)
    in_band = np.asarray(spectra.band_mask(freqs, *band))              # (F,)
    g_ref = 1.0 if g_ref is None else float(g_ref)
    has_coh = "coherence" in reference.table.columns
    refs, masks, weights, cohs, rows = {}, {}, {}, {}, []
    for m in motions:
        ref = np.asarray(reference_lib.reference_arrays(reference, m, freqs, band=band))
        coh = (np.asarray(reference_lib.reference_arrays(reference, m, freqs, band=band,
                                                         column="coherence"))
               if has_coh else np.full_like(ref, np.nan))               # (S, D, F)
        dof = np.isin(np.array(names.DOFS), names.REQUIRED_DOFS[m])      # (D,)
        mask = dof[None, :, None] & in_band[None, None, :] & np.isfinite(ref)   # (S, D, F)
        n_points = len(names.RESPONSE_SEGMENTS) * int(in_band.sum())
        if criterion == "new":
            w = 1.0 / np.sqrt(np.maximum(np.where(mask, ref, 1.0), criteria_lib.GEX_FLOOR))
        else:
            lo, hi = criteria_lib.ANALYSED_RANGE
            ok = ((freqs >= lo) & (freqs <= hi))[None, None, :] & np.isfinite(ref)
            mean_ex = np.where(ok, ref, 0.0).sum(-1) / np.maximum(ok.sum(-1), 1)   # (S, D)
            g_rel = np.maximum(np.abs(np.where(mask, ref, 0.0)) + g_ref * mean_ex[..., None],
                               1e-30)                                             # (S, D, F)
            w = 1.0 / g_rel / np.maximum(freqs**2, 1.0)[None, None, :]
        w = np.where(mask, w / np.sqrt(n_points), 0.0)                   # (S, D, F)
        refs[m], masks[m], weights[m], cohs[m] = np.where(mask, ref, 0.0), mask, w, coh
        s_i, d_i, f_i = np.nonzero(mask)
        rows.append(pd.DataFrame({
            "motion": m, "segment": np.array(names.RESPONSE_SEGMENTS)[s_i],
            "dof": np.array(names.DOFS)[d_i], "freq_hz": freqs[f_i],
            "ref_gain": ref[s_i, d_i, f_i], "weight": w[s_i, d_i, f_i],
            "coherence": coh[s_i, d_i, f_i]}))
    return ResidualLayout(tuple(motions), freqs, refs, masks, weights, cohs,
                          pd.concat(rows, ignore_index=True))


def coherence_sigma(lay: ResidualLayout, n_segments: int) -> np.ndarray | None:
    """(R,) noise standard deviation of each residual from the reference's coherence, or None
    where the reference has no coherence.

    The H1 gain's relative standard error over n_d Welch segments is
    sqrt((1 - gamma^2) / (2 n_d gamma^2)) (Bendat & Piersol, Random Data, Table 9.6);
    times the gain and the residual weight, that is each residual's sigma.
    """
    coh = lay.channels["coherence"].to_numpy(dtype=float)
    if not np.isfinite(coh).any():
        return None
    gam2 = np.clip(coh, 1e-6, 1.0 - 1e-12)
    rel = np.sqrt((1.0 - gam2) / (2.0 * max(int(n_segments), 1) * gam2))
    sigma = rel * lay.channels["ref_gain"].to_numpy() * lay.channels["weight"].to_numpy()
    return np.where(np.isfinite(sigma), sigma, np.nanmedian(sigma))
