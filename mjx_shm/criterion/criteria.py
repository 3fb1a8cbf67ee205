"""Fit criteria of model gains against reference gains (Wu 2022, Eqs 3.2-3.7 and 6.1-6.4).

Both criteria take
  model_gain (B, S, D, F): S over names.RESPONSE_SEGMENTS (head, trunk, pelvis), D over
                           names.DOFS, B grid nodes;
  ref_gain   (S, D, F):    the reference on the same frequencies (criterion.reference
                           interpolates it onto the model grid);
  freqs      (F,) Hz,
and return (B,) criteria, +inf for a node whose gains are not finite where the criterion
uses them (a diverged run). Only the gains of names.REQUIRED_DOFS[motion] (Table 3-1) enter.
The functions are jitted inside (motion, band, mean_range static); inside your own jit pass
those as Python values, e.g. `jax.jit(functools.partial(new_criterion, motion="lateral"))`.

Choices where the thesis is silent (see docs/response.md):
  * Segments pool: the rms / mean runs over all band frequencies AND the three segments.
  * Original: g_ref = 1.0 by default; the mean gain in G_rel (Eq 3.2) is over the bins of
    `freqs` inside the analysed range [0.3, 100] Hz where the reference is finite.
  * Original: the signed errors of a motion's gains are summed at each frequency before
    squaring (Eq 3.5: rms(e1 + e5)), so errors of opposite sign cancel. That is the thesis's
    formula and it is kept; the new criterion does not have the flaw.
  * New: a reference gain of 0 makes Eq 6.1 undefined; the denominator is
    max(G_ex, gex_floor), so a model that moves where the reference does not is penalised hard.
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from mjx_shm.model import names
from mjx_shm.response.spectra import band_mask

DEFAULT_BAND = (0.0, 8.0)        # Hz, (lo, hi]: Sec 3.1 "(0, 8] Hz"
ANALYSED_RANGE = (0.3, 100.0)    # Hz, [lo, hi]: Sec 3.1, range of G_ex for the mean in Eq 3.2
GEX_FLOOR = 1e-9                 # smallest reference gain divided by in Eq 6.1
_TINY = 1e-30                    # > 0 in float32 too: G_rel = 0 only if G_ex = 0 everywhere


def _dof_index(motion: str) -> np.ndarray:
    if motion not in names.REQUIRED_DOFS:
        raise ValueError(f"unknown motion {motion!r}; valid: {', '.join(names.MOTIONS)}")
    return np.array([names.DOFS.index(d) for d in names.REQUIRED_DOFS[motion]])


def _check(model_gain, ref_gain, freqs, band) -> None:
    """Static shape checks, and a non-empty band when freqs are concrete."""
    s, d = len(names.RESPONSE_SEGMENTS), len(names.DOFS)
    f = freqs.shape[0] if freqs.ndim == 1 else -1
    if model_gain.ndim != 4 or model_gain.shape[1:] != (s, d, f) or ref_gain.shape != (s, d, f):
        raise ValueError(
            f"criterion: expected model_gain (B, {s}, {d}, F), ref_gain ({s}, {d}, F), freqs (F,); "
            f"got {model_gain.shape}, {ref_gain.shape}, {freqs.shape}")
    try:
        concrete = np.asarray(freqs)
    except jax.errors.TracerArrayConversionError:
        return
    if not np.asarray(band_mask(concrete, *band)).any():
        raise ValueError(f"criterion: no frequency bins in the band ({band[0]}, {band[1]}] Hz")


def _select(model_gain, ref_gain, freqs, motion, band):
    idx = _dof_index(motion)
    g_md = model_gain[:, :, idx, :]                  # (B, S, n, F)
    g_ex = ref_gain[:, idx, :]                       # (S, n, F)
    mask = band_mask(freqs, *band)                   # (F,)
    # A node is diverged if any gain the criterion reads (required dofs, band) is not finite.
    used_ok = jnp.isfinite(g_md) | ~mask[None, None, None, :]
    diverged = ~jnp.all(used_ok, axis=(1, 2, 3))     # (B,)
    n_points = g_md.shape[1] * jnp.sum(mask)         # segments x band bins
    return g_md, g_ex, mask, diverged, n_points


@functools.partial(jax.jit, static_argnames=("motion", "band", "mean_range"))
def _original(model_gain, ref_gain, freqs, g_ref, motion, band, mean_range):
    g_md, g_ex, mask, diverged, n_points = _select(model_gain, ref_gain, freqs, motion, band)
    in_mean = (freqs >= mean_range[0]) & (freqs <= mean_range[1])           # (F,)
    ok = in_mean[None, None, :] & jnp.isfinite(g_ex)                         # (S, n, F)
    mean_ex = jnp.sum(jnp.where(ok, g_ex, 0.0), -1) / jnp.maximum(jnp.sum(ok, -1), 1)  # (S, n)
    g_rel = jnp.maximum(jnp.abs(g_ex) + g_ref * mean_ex[:, :, None], _TINY)  # (S, n, F)
    e_prime = (g_ex[None] - g_md) / g_rel[None]                              # (B, S, n, F)
    e = e_prime / jnp.maximum(freqs**2, 1.0)[None, None, None, :]
    summed = jnp.sum(e, axis=2)                      # (B, S, F): signed sum, errors may cancel
    sq = jnp.where(mask[None, None, :], summed**2, 0.0)
    crit = jnp.sqrt(jnp.sum(sq, axis=(1, 2)) / n_points)
    return jnp.where(diverged, jnp.inf, crit)


@functools.partial(jax.jit, static_argnames=("motion", "band"))
def _new(model_gain, ref_gain, freqs, gex_floor, motion, band):
    g_md, g_ex, mask, diverged, n_points = _select(model_gain, ref_gain, freqs, motion, band)
    den = jnp.maximum(g_ex, gex_floor)                                       # (S, n, F)
    e = (g_ex[None] - g_md) ** 2 / den[None]                                 # (B, S, n, F)
    total = jnp.sum(jnp.where(mask[None, None, None, :], e, 0.0), axis=(1, 2, 3))
    crit = jnp.sqrt(total / n_points)
    return jnp.where(diverged, jnp.inf, crit)


def _prepare(model_gain, ref_gain, freqs, motion, band):
    model_gain, ref_gain, freqs = jnp.asarray(model_gain), jnp.asarray(ref_gain), jnp.asarray(freqs)
    _check(model_gain, ref_gain, freqs, band)
    _dof_index(motion)
    return model_gain, ref_gain, freqs, tuple(float(b) for b in band)


def original_criterion(model_gain, ref_gain, freqs, motion: str, g_ref: float = 1.0,
                       band: tuple[float, float] = DEFAULT_BAND,
                       mean_range: tuple[float, float] = ANALYSED_RANGE) -> jax.Array:
    """The thesis's original criterion, Eqs 3.2-3.7, as written.

    G_rel(f) = |G_ex(f)| + g_ref * mean(G_ex)                          (3.2)
    e'_n(f)  = (G_ex(f) - G_md(f)) / G_rel(f)                          (3.3)
    e_n(f)   = e'_n(f) / max(f^2, 1)                                   (3.4)
    e        = sqrt(mean over s, f in band of (sum_n e_n(s, f))^2)     (3.5-3.7)

    Args:
      model_gain: (B, S, D, F) model gains.
      ref_gain: (S, D, F) reference gains on `freqs`; nan allowed outside the band.
      freqs: (F,) Hz.
      motion: "fore_aft" (n = 1, 5), "lateral" (n = 2, 4, 6) or "vertical" (n = 3).
      g_ref: weighting factor of Eq 3.2 (not given in the thesis; larger favours low f).
      band: (lo, hi] Hz, the frequencies kept in the rms.
      mean_range: [lo, hi] Hz over which mean(G_ex) is taken (per segment and gain).

    Returns:
      (B,) criteria; +inf for non-finite model gains.
    """
    model_gain, ref_gain, freqs, band = _prepare(model_gain, ref_gain, freqs, motion, band)
    mean_range = tuple(float(m) for m in mean_range)
    return _original(model_gain, ref_gain, freqs, g_ref, motion, band, mean_range)


def new_criterion(model_gain, ref_gain, freqs, motion: str,
                  band: tuple[float, float] = DEFAULT_BAND,
                  gex_floor: float = GEX_FLOOR) -> jax.Array:
    """The thesis's new criterion, Eqs 6.1-6.4.

    e_n(f) = (G_ex(f) - G_md(f))^2 / G_ex(f)                           (6.1)
    e      = sqrt(sum_n sum_s sum_{f in band} e_n(s, f) / N)           (6.2-6.4)
    with N = (bins in band) x (segments): the gains n are summed, not averaged, as written.

    Args:
      model_gain: (B, S, D, F) model gains.
      ref_gain: (S, D, F) reference gains on `freqs`; nan allowed outside the band.
      freqs: (F,) Hz.
      motion: "fore_aft", "lateral" or "vertical".
      band: (lo, hi] Hz.
      gex_floor: G_ex is divided as max(G_ex, gex_floor) (guards G_ex = 0).

    Returns:
      (B,) criteria; +inf for non-finite model gains.
    """
    model_gain, ref_gain, freqs, band = _prepare(model_gain, ref_gain, freqs, motion, band)
    return _new(model_gain, ref_gain, freqs, gex_floor, motion, band)


CRITERIA: dict[str, Callable[..., jax.Array]] = {
    "original": original_criterion,
    "new": new_criterion,
}


def get_criterion(name: str) -> Callable[..., jax.Array]:
    """The criterion function called `name` ("original" or "new")."""
    try:
        return CRITERIA[name]
    except KeyError:
        raise ValueError(f"unknown criterion {name!r}; valid: {', '.join(CRITERIA)}") from None
