"""Seat-to-body frequency response by Welch's method: H1 gain, phase and coherence in JAX.

The thesis defines the gain as the ratio of Fourier transforms of body response and seat
input (Eq 3.1). With random or multisine records we estimate it as the H1 transfer function
of averaged spectra (Bendat & Piersol):

    H(f) = P_uy(f) / P_uu(f),      gamma^2(f) = |P_uy(f)|^2 / (P_uu(f) P_yy(f)),

where u is the platform displacement along the excited axis and y a segment's displacement
(m) or rotation (rad), so translational gains are m/m and rotational gains rad/m.
P_uy = E[conj(U) Y] is `jax.scipy.signal.csd(u, y)` (SciPy's convention), which makes
H = Y/U for y = H u: the phase is that of y relative to u.

Default segmentation (`WelchConfig.default`): 10 s Hann segments, 50% overlap, constant
detrend. A 10 s segment gives 0.1 Hz resolution, so the thesis's lower band edge of
0.3 Hz (Sec 3.1) is a bin of its own and the (0, 8] Hz band has 80 bins; a 40 s record
gives 7 overlapping segments, enough averages for a usable coherence. 50% overlap is
where the Hann window's averages are nearly independent (Welch 1967).

The DC bin is dropped: after constant detrending P_uu(0) = 0, so H(0) is 0/0.
All sizes (nperseg, noverlap, number of bins) are Python ints fixed by the config, so the
functions jit and vmap; pass the config as a static argument.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.signal as jsig
import numpy as np

from mjx_shm.simulate.settings import WELCH_SEGMENT_S

DEFAULT_SEGMENT_S = WELCH_SEGMENT_S   # s: 0.1 Hz resolution (one value with SimSettings')
DEFAULT_OVERLAP = 0.5      # fraction of a segment
_DETRENDS = ("constant", "linear", "none")


@dataclasses.dataclass(frozen=True)
class WelchConfig:
    """Static Welch settings (hashable, so it can be a jit static argument).

    Attributes:
      fs: sampling rate (Hz).
      nperseg: samples per segment.
      noverlap: samples shared by consecutive segments; None means nperseg // 2.
      window: window name understood by `jax.scipy.signal` (e.g. "hann").
      detrend: "constant", "linear" or "none", applied per segment.
    """

    fs: float
    nperseg: int
    noverlap: int | None = None
    window: str = "hann"
    detrend: str = "constant"

    def __post_init__(self):
        object.__setattr__(self, "fs", float(self.fs))
        if not self.fs > 0:
            raise ValueError(f"WelchConfig: fs must be > 0 Hz, got {self.fs}")
        if isinstance(self.nperseg, bool) or int(self.nperseg) != self.nperseg or self.nperseg < 2:
            raise ValueError(f"WelchConfig: nperseg must be an int >= 2, got {self.nperseg!r}")
        object.__setattr__(self, "nperseg", int(self.nperseg))
        if self.noverlap is None:
            object.__setattr__(self, "noverlap", self.nperseg // 2)
        if int(self.noverlap) != self.noverlap or not 0 <= self.noverlap < self.nperseg:
            raise ValueError(
                f"WelchConfig: noverlap must be an int in [0, nperseg={self.nperseg}), "
                f"got {self.noverlap!r}")
        object.__setattr__(self, "noverlap", int(self.noverlap))
        if self.detrend not in _DETRENDS:
            raise ValueError(
                f"WelchConfig: detrend must be one of {_DETRENDS}, got {self.detrend!r}")

    @classmethod
    def default(cls, fs: float, segment_s: float = DEFAULT_SEGMENT_S,
                overlap: float = DEFAULT_OVERLAP) -> WelchConfig:
        """The project default: `segment_s` Hann segments with `overlap` fraction, constant detrend.

        Args:
          fs: sampling rate (Hz).
          segment_s: segment length (s); resolution is 1 / segment_s Hz.
          overlap: fraction of a segment shared by its neighbour, in [0, 1).

        Returns:
          The config.
        """
        nperseg = int(round(segment_s * fs))
        return cls(fs=fs, nperseg=nperseg, noverlap=int(round(overlap * nperseg)))

    @property
    def resolution_hz(self) -> float:
        """Bin spacing fs / nperseg (Hz)."""
        return self.fs / self.nperseg

    @property
    def n_freqs(self) -> int:
        """Number of frequency bins returned (one-sided, DC dropped)."""
        return self.nperseg // 2

    def freqs(self) -> np.ndarray:
        """Bin frequencies (F,) in Hz as NumPy: static, e.g. to interpolate a reference onto."""
        return np.fft.rfftfreq(self.nperseg, 1.0 / self.fs)[1:]

    def n_segments(self, n_samples: int) -> int:
        """Number of Welch segments in a record of `n_samples` samples."""
        if n_samples < self.nperseg:
            return 0
        return 1 + (n_samples - self.nperseg) // (self.nperseg - self.noverlap)


class GainsArrays(NamedTuple):
    """Gains in the DESIGN.md layout (a pytree, so it comes out of jit/vmap)."""

    freqs: jax.Array       # (F,) Hz
    gain: jax.Array        # (B, 3, 6, F) m/m (x, y, z) or rad/m (roll, pitch, yaw)
    phase_deg: jax.Array   # (B, 3, 6, F) degrees, output relative to platform input
    coherence: jax.Array   # (B, 3, 6, F) in [0, 1]


def _welch_kwargs(cfg: WelchConfig) -> dict:
    return dict(fs=cfg.fs, window=cfg.window, nperseg=cfg.nperseg, noverlap=cfg.noverlap,
                detrend=False if cfg.detrend == "none" else cfg.detrend)


@functools.partial(jax.jit, static_argnames="cfg")
def frequency_response(u: jax.Array, y: jax.Array, cfg: WelchConfig
                       ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """H1 frequency response of outputs `y` to input `u`.

    Args:
      u: (T,) input, the platform displacement along the excited axis.
      y: (..., T) outputs, any leading batch shape.
      cfg: Welch settings (static).

    Returns:
      freqs (F,) Hz, H (..., F) complex H1 estimate, coherence (..., F). Gain is |H|,
      phase angle(H). Where P_uu = 0, H is nan; where P_uu P_yy = 0 (a channel that does
      not move) coherence is 0.
    """
    if u.ndim != 1 or y.shape[-1] != u.shape[0]:
        raise ValueError(
            f"frequency_response: u must be (T,) and y (..., T); got {u.shape}, {y.shape}")
    if u.shape[0] < cfg.nperseg:
        raise ValueError(
            f"frequency_response: record of {u.shape[0]} samples is shorter than one segment "
            f"({cfg.nperseg} samples = {cfg.nperseg / cfg.fs:g} s)")
    kw = _welch_kwargs(cfg)
    # jax csd needs equal ranks: give u size-1 batch axes rather than relying on rank promotion.
    u_b = jnp.reshape(u, (1,) * (y.ndim - 1) + u.shape)      # (1..., T)
    freqs, p_uy = jsig.csd(u_b, y, **kw)                      # (F+1,), (..., F+1) conj(U) Y
    _, p_uu = jsig.welch(u_b, **kw)                           # (1..., F+1)
    _, p_yy = jsig.welch(y, **kw)                             # (..., F+1)
    freqs, p_uy, p_uu, p_yy = freqs[1:], p_uy[..., 1:], p_uu[..., 1:], p_yy[..., 1:]  # drop DC
    return (freqs,) + _h1(p_uy, p_uu, p_yy)


def _h1(p_uy, p_uu, p_yy):
    """H1 = P_uy / P_uu (nan where P_uu = 0) and coherence (0 where P_uu P_yy = 0)."""
    uu_ok = p_uu > 0
    h = jnp.where(uu_ok, p_uy / jnp.where(uu_ok, p_uu, 1.0), jnp.nan)
    den = p_uu * p_yy
    den_ok = den > 0
    coh = jnp.where(den_ok, jnp.abs(p_uy) ** 2 / jnp.where(den_ok, den, 1.0), 0.0)
    # |P_uy|^2 <= P_uu P_yy (Cauchy-Schwarz); a noise-free channel's ratio exceeds 1 only by
    # round-off (1 + 1.5e-8 in float32), which would make a written reference invalid
    return h, jnp.minimum(coh, 1.0)


@functools.partial(jax.jit, static_argnames="cfg")
def ensemble_frequency_response(u: jax.Array, y: jax.Array, cfg: WelchConfig
                                ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """H1 frequency response from an ensemble of K records of one length.

    Each record's Welch spectra are averages over its segments; all records have the same
    number of segments, so the mean over records is the Welch average over every segment of
    every record: K records of length T/K-plus-a-transient estimate H1 and coherence like one
    record holding the same number of segments (issue 24's ensembles, docs/signal.md).
    K = 1 is `frequency_response`.

    Args:
      u: (K, T) input of each record.
      y: (..., K, T) outputs, record axis second to last.
      cfg: Welch settings (static).

    Returns:
      freqs (F,), H (..., F), coherence (..., F), as `frequency_response`.
    """
    if u.ndim != 2 or y.shape[-2:] != u.shape:
        raise ValueError("ensemble_frequency_response: u must be (K, T) and y (..., K, T); "
                         f"got {u.shape}, {y.shape}")
    if u.shape[1] < cfg.nperseg:
        raise ValueError(
            f"ensemble_frequency_response: records of {u.shape[1]} samples are shorter than "
            f"one segment ({cfg.nperseg} samples = {cfg.nperseg / cfg.fs:g} s)")
    kw = _welch_kwargs(cfg)
    u_b = jnp.reshape(u, (1,) * (y.ndim - 2) + u.shape)      # (1..., K, T)
    freqs, p_uy = jsig.csd(u_b, y, **kw)                      # (..., K, F+1)
    _, p_uu = jsig.welch(u_b, **kw)
    _, p_yy = jsig.welch(y, **kw)
    p_uy, p_uu, p_yy = (jnp.mean(p[..., 1:], axis=-2) for p in (p_uy, p_uu, p_yy))
    return (freqs[1:],) + _h1(p_uy, p_uu, p_yy)


def gain_phase(h: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Gain |H| and phase angle(H) in degrees."""
    return jnp.abs(h), jnp.degrees(jnp.angle(h))


@functools.partial(jax.jit, static_argnames="cfg")
def gains_for_responses(platform: jax.Array, segments: jax.Array, cfg: WelchConfig) -> GainsArrays:
    """Gains of every response segment and dof to the platform input.

    Args:
      platform: (T,) platform displacement along the excited axis (m), or (K, T): the K
        records of an ensemble.
      segments: (B, T, 3, 6) responses, `Responses.segments` layout (DESIGN.md), or
        (B, K, T, 3, 6) for an ensemble (`rollout.Responses`): then the spectra are
        pooled over every record's segments (`ensemble_frequency_response`).
      cfg: Welch settings (static).

    Returns:
      GainsArrays with freqs (F,) and gain, phase_deg, coherence (B, 3, 6, F).
    """
    if segments.ndim == 5:                                    # an ensemble of K records
        y = jnp.moveaxis(segments, (1, 2), (-2, -1))          # (B, 3, 6, K, T)
        freqs, h, coh = ensemble_frequency_response(platform, y, cfg)
    else:
        y = jnp.moveaxis(segments, 1, -1)                     # (B, 3, 6, T)
        freqs, h, coh = frequency_response(platform, y, cfg)
    gain, phase = gain_phase(h)
    return GainsArrays(freqs=freqs, gain=gain, phase_deg=phase, coherence=coh)


def band_mask(freqs: jax.Array, lo: float, hi: float) -> jax.Array:
    """Boolean mask of bins in the half-open band (lo, hi], as the thesis's (0, 8] Hz.

    A relative tolerance of 1e-9 on both edges keeps bins such as 8.0 Hz computed as
    k * fs / nperseg (possibly 7.999999999) on the intended side.

    Args:
      freqs: (F,) Hz.
      lo: lower edge (excluded), Hz.
      hi: upper edge (included), Hz.

    Returns:
      (F,) bool.
    """
    tol_lo = 1e-9 * max(abs(lo), 1e-3)
    tol_hi = 1e-9 * max(abs(hi), 1e-3)
    return (freqs > lo + tol_lo) & (freqs <= hi + tol_hi)
