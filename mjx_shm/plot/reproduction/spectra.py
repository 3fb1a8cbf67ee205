"""Gains and coherence of one variant in one seat motion (`Spectrum`), from SciPy Welch/CSD
on simulated records (`spectrum_from_records`); the bands every judge and figure uses."""

from __future__ import annotations

import dataclasses
from typing import Mapping

import numpy as np

from mjx_shm.model import names

BAND = (0.3, 8.0)            # Hz: the thesis's plotted and fitted band (Sec 3.1, Figs 4.4-4.6)
PEAK_BAND = (0.3, 10.0)      # Hz: where peaks are searched (the excitation runs to 12 Hz)
MOVES = 1e-6                 # m/m or rad/m: a channel whose gain never exceeds this is at rest


@dataclasses.dataclass(frozen=True)
class Spectrum:
    """Gains and coherence of one variant in one seat motion.

    Attributes:
      freqs: (F,) Hz, without DC.
      gain: (3, 6, F) |H1| of head/trunk/pelvis x (x, y, z, roll, pitch, yaw): m/m, rad/m.
      coherence: (3, 6, F) magnitude-squared coherence.
      diverged: the run was flagged diverged (gains are then nan).
    """

    freqs: np.ndarray
    gain: np.ndarray
    coherence: np.ndarray
    diverged: bool = False

    def channel(self, segment: str, dof: str, what: str = "gain") -> np.ndarray:
        arr = self.gain if what == "gain" else self.coherence
        return arr[names.RESPONSE_SEGMENTS.index(segment), names.DOFS.index(dof)]

    def band(self, lo: float, hi: float) -> np.ndarray:
        return (self.freqs > lo * (1 - 1e-9)) & (self.freqs <= hi * (1 + 1e-9))

    def at(self, segment: str, dof: str, freq: float, what: str = "gain") -> float:
        return float(self.channel(segment, dof, what)[int(np.argmin(np.abs(self.freqs - freq)))])

    def mean(self, segment: str, dof: str, band=BAND, what: str = "gain") -> float:
        return float(np.mean(self.channel(segment, dof, what)[self.band(*band)]))

    def peak(self, segment: str, dof: str, band=PEAK_BAND) -> tuple[float, float]:
        """(peak gain, its frequency) in the band."""
        mask = self.band(*band)
        g = self.channel(segment, dof)[mask]
        i = int(np.nanargmax(g)) if np.any(np.isfinite(g)) else 0
        return float(g[i]), float(self.freqs[mask][i])

    def moves(self, segment: str, dof: str) -> bool:
        g = self.channel(segment, dof)[self.band(*BAND)]
        return bool(np.nanmax(g) > MOVES) if np.any(np.isfinite(g)) else False


Results = Mapping[str, Mapping[str, Spectrum]]   # variant -> motion -> Spectrum


def get_spectrum(results: Results, variant: str, motion: str) -> Spectrum | None:
    """The spectrum of `variant` in `motion`; None if not simulated or diverged."""
    s = results.get(variant, {}).get(motion)
    return None if s is None or s.diverged else s


def segment_seconds(duration: float) -> float:
    """Welch segment: 10 s (the project's default) for records of 30 s or more, else a third
    of the record (so a short quick run still averages several segments)."""
    return 10.0 if duration >= 30.0 else duration / 3.0


def spectrum_from_records(platform_disp: np.ndarray, segments: np.ndarray, fs: float,
                          segment_s: float = 10.0, diverged: bool = False) -> Spectrum:
    """H1 gain and coherence (SciPy Welch/CSD, Hann, 50 % overlap, constant detrend: the
    settings of `mjx_shm.response.spectra.WelchConfig.default`).

    Args:
      platform_disp: (T,) platform displacement along the excited axis (m).
      segments: (T, 3, 6) responses.
    """
    from scipy import signal as ss

    nper = int(round(segment_s * fs))
    kw = dict(fs=fs, nperseg=nper, noverlap=nper // 2, window="hann", detrend="constant")
    u = np.asarray(platform_disp, float)
    y = np.moveaxis(np.asarray(segments, float), 0, -1)          # (3, 6, T)
    f, puu = ss.welch(u, **kw)
    _, pyy = ss.welch(y, axis=-1, **kw)
    _, puy = ss.csd(u, y, axis=-1, **kw)
    f, puu, pyy, puy = f[1:], puu[1:], pyy[..., 1:], puy[..., 1:]
    with np.errstate(divide="ignore", invalid="ignore"):
        gain = np.abs(puy) / puu
        denom = puu * pyy
        coh = np.where(denom > 0, np.abs(puy) ** 2 / np.where(denom > 0, denom, 1.0), 0.0)
    if diverged:
        gain = np.full_like(gain, np.nan)
        coh = np.full_like(coh, np.nan)
    return Spectrum(freqs=f, gain=gain, coherence=coh, diverged=diverged)
