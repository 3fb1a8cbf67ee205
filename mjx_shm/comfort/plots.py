"""Figures of a comfort run: weighted spectra seat vs head, running rms, comfort bands, and
the metric map of a seat-parameter sweep. Each function returns a `matplotlib.figure.Figure`
with an Agg canvas; nothing is shown."""

from __future__ import annotations

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mjx_shm.comfort import metrics
from mjx_shm.plot.figures import param_unit

AXIS_WEIGHTING = {"x": "Wd", "y": "Wd", "z": "Wk"}


def _figure(**kwargs) -> Figure:
    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def welch_psd(a, fs: float, segment_s: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """One-sided PSD ((m/s^2)^2/Hz) by Welch's method: Hann segments of `segment_s` (at most
    the record), 50 % overlap, mean removed per segment."""
    a = np.asarray(a, dtype=np.float64)
    n = min(len(a), max(8, int(round(segment_s * fs))))
    step = max(1, n // 2)
    win = np.hanning(n)
    segs = np.stack([a[i:i + n] for i in range(0, len(a) - n + 1, step)])
    segs = (segs - segs.mean(axis=1, keepdims=True)) * win
    p = np.mean(np.abs(np.fft.rfft(segs, axis=1)) ** 2, axis=0) / (fs * np.sum(win ** 2))
    p[1:-1] *= 2.0
    return np.fft.rfftfreq(n, 1.0 / fs), p


def spectra_figure(acc: dict[str, dict[str, np.ndarray]], fs: float, *, title: str = "",
                   method: str = "fft") -> Figure:
    """Weighted acceleration PSD per translation axis, seat against head."""
    fig = _figure(figsize=(10, 3.4), layout="constrained")
    axes = fig.subplots(1, 3)
    for ax, axis in zip(axes, "xyz"):
        for loc, style in (("seat", "k-"), ("head", "C3-")):
            a_w = metrics.weighted(acc[loc][axis] - np.mean(acc[loc][axis]), fs,
                                   AXIS_WEIGHTING[axis], method)
            f, p = welch_psd(a_w, fs)
            keep = (f >= 0.1) & (f <= 20.0)
            ax.semilogy(f[keep], p[keep], style, lw=1, label=loc)
        ax.set_xlabel("frequency (Hz)")
        ax.set_title(f"{axis} ({AXIS_WEIGHTING[axis]})", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("weighted PSD ((m/s²)²/Hz)")
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def running_rms_figure(acc: dict[str, dict[str, np.ndarray]], fs: float, *, tau: float = 1.0,
                       title: str = "", method: str = "fft") -> Figure:
    """Weighted vertical acceleration and its running rms (tau) at the seat and at the head."""
    fig = _figure(figsize=(10, 4.2), layout="constrained")
    axes = fig.subplots(2, 1, sharex=True)
    for ax, loc in zip(axes, ("seat", "head")):
        a = acc[loc]["z"]
        a_w = metrics.weighted(a - np.mean(a), fs, "Wk", method)
        t = np.arange(len(a_w)) / fs
        ax.plot(t, a_w, color="0.6", lw=0.5, label="a_w (Wk)")
        ax.plot(t, metrics.running_rms(a_w, fs, tau), "C0", lw=1.2,
                label=f"running rms, τ = {tau:g} s")
        ax.axhline(metrics.rms(a_w), color="C3", lw=1, ls="--", label="rms")
        ax.set_ylabel(f"{loc} z (m/s²)")
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right", ncol=3)
    axes[-1].set_xlabel("time (s)")
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def comfort_band_figure(table: pd.DataFrame, *, title: str = "") -> Figure:
    """Comfort vibration total value (x, y, z) per location against the Annex C bands."""
    vtv = table[(table.metric == "vtv_comfort") & (table.axis == "xyz")]
    fig = _figure(figsize=(6, 3.6), layout="constrained")
    ax = fig.subplots()
    ax.bar(vtv.location, vtv.value, color="C0")
    top = max(float(vtv.value.max()) if len(vtv) else 0.0, 0.4) * 1.3
    for lo, _, label in metrics.COMFORT_BANDS:
        if 0 < lo < top:              # each band's lower edge (the bands overlap)
            ax.axhline(lo, color="0.5", lw=0.8, ls=":")
            ax.text(1.01, lo, f"{lo:g} {label}", transform=ax.get_yaxis_transform(),
                    fontsize=6, va="center")
    ax.set_ylim(0, top)
    ax.set_ylabel("a_v, comfort (m/s²)")
    if title:
        ax.set_title(title, fontsize=9)
    return fig


def _axis_label(name: str) -> str:
    return "speed [km/h]" if name == "speed" else f"{name} {param_unit(name)}".strip()


def sweep_figure(grid: pd.DataFrame, axes_names: list[str], value: str, label: str, *,
                 title: str = "") -> Figure:
    """The swept metric over a 1-D (line) or 2-D (colour map with values) grid; points
    whose simulation diverged (a true `diverged` column; their value is NaN) are marked
    with a red cross and "diverged"."""
    fig = _figure(figsize=(6.4, 4.6), layout="constrained")
    ax = fig.subplots()
    div = (grid["diverged"].astype(bool) if "diverged" in grid
           else pd.Series(False, index=grid.index))
    if len(axes_names) == 1:
        g = grid.sort_values(axes_names[0])
        ax.plot(g[axes_names[0]], g[value], "o-")
        bad = grid[div]
        if len(bad):
            ax.plot(bad[axes_names[0]], np.zeros(len(bad)), "x", color="tab:red", ms=9,
                    mew=2, transform=ax.get_xaxis_transform(), clip_on=False,
                    label=f"diverged ({len(bad)}): no value")
            ax.legend(fontsize=8)
        ax.set_xlabel(_axis_label(axes_names[0]))
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    else:
        a, b = axes_names
        table = grid.pivot_table(index=b, columns=a, values=value, dropna=False)
        flags = grid.assign(_div=div.astype(float)).pivot_table(index=b, columns=a,
                                                                 values="_div")
        im = ax.imshow(table.to_numpy(), origin="lower", aspect="auto", cmap="viridis")
        ax.set_xticks(range(table.shape[1]), [f"{v:g}" for v in table.columns])
        ax.set_yticks(range(table.shape[0]), [f"{v:g}" for v in table.index])
        ax.set_xlabel(_axis_label(a))
        ax.set_ylabel(_axis_label(b))
        for i in range(table.shape[0]):
            for j in range(table.shape[1]):
                if flags.iat[i, j] > 0:
                    ax.plot(j, i, "x", color="tab:red", ms=14, mew=2)
                    ax.text(j, i - 0.3, "diverged", ha="center", va="center", fontsize=7,
                            color="tab:red")
                else:
                    ax.text(j, i, f"{table.iat[i, j]:.3g}", ha="center", va="center",
                            fontsize=8, color="w")
        fig.colorbar(im, ax=ax, label=label)
    if title:
        ax.set_title(title, fontsize=9)
    return fig
