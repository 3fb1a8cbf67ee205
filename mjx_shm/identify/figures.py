"""Figures of the identifiability analysis (matplotlib, Agg): sensitivity heat map, correlation
matrix, 95 % interval bars on the Table 3-5 bounds, recovered against hidden values.
Every title says SYNTHETIC when the reference is. pyplot is not thread-safe, so one figure
is drawn at a time (fits side by side, `mjx-shm recover --side-by-side`, analyse their
answers in several threads)."""

from __future__ import annotations

import functools
import threading
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from mjx_shm import files  # noqa: E402


_PYPLOT = threading.Lock()


def _one_at_a_time(draw):
    @functools.wraps(draw)
    def drawn(*args, **kwargs):
        with _PYPLOT:
            return draw(*args, **kwargs)
    return drawn


def _tag(synthetic: bool) -> str:
    return " (SYNTHETIC reference)" if synthetic else ""


def _save(fig, path: Path) -> Path:
    files.own_folder(path.parent)
    files.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, bbox_inches="tight",
                                                     format="png"))
    plt.close(fig)
    return path


@_one_at_a_time
def sensitivity_map(sens: pd.DataFrame, path: Path, synthetic: bool) -> Path:
    """Heat map of rms |dr/du| over frequency, parameter (rows) x channel motion/segment/dof."""
    pivot = sens.pivot_table(index="param", columns="channel", values="rms_sensitivity",
                             sort=False)
    data = np.log10(np.maximum(pivot.to_numpy(), 1e-12))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.0 + 0.45 * pivot.shape[1]),
                                    max(3.0, 1.0 + 0.32 * pivot.shape[0])))
    im = ax.imshow(data, aspect="auto", cmap="viridis")
    ax.set_xticks(range(pivot.shape[1]), pivot.columns, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(pivot.shape[0]), pivot.index, fontsize=8)
    fig.colorbar(im, ax=ax, label="log10 rms |d residual / d log(theta + offset)|")
    ax.set_title("Sensitivity of the weighted residuals" + _tag(synthetic), fontsize=9)
    return _save(fig, path)


@_one_at_a_time
def correlation_matrix(names, corr: np.ndarray, path: Path, synthetic: bool) -> Path:
    """Correlation of the fitted log parameters (grey: not determined)."""
    fig, ax = plt.subplots(figsize=(1.5 + 0.35 * len(names), 1.2 + 0.35 * len(names)))
    cmap = plt.get_cmap("RdBu_r").with_extremes(bad="0.8")
    im = ax.imshow(np.ma.masked_invalid(corr), vmin=-1, vmax=1, cmap=cmap)
    ax.set_xticks(range(len(names)), names, rotation=90, fontsize=8)
    ax.set_yticks(range(len(names)), names, fontsize=8)
    fig.colorbar(im, ax=ax, label="correlation")
    ax.set_title("Parameter correlation (Gauss-Newton)" + _tag(synthetic), fontsize=9)
    return _save(fig, path)


@_one_at_a_time
def interval_bars(table: pd.DataFrame, lower, upper, path: Path, synthetic: bool) -> Path:
    """95 % intervals of each parameter as positions in its Table 3-5 range (0 = lower bound,
    1 = upper bound, linear in theta), coloured by label; the tick is the value."""
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    span = hi - lo
    pos = lambda x: (np.asarray(x, float) - lo) / span       # noqa: E731
    y = np.arange(len(table))
    colors = {"determined": "tab:green", "weakly determined": "tab:orange",
              "not determined": "tab:red"}
    fig, ax = plt.subplots(figsize=(7, 1.0 + 0.3 * len(table)))
    a, b, v = (pos(table[c]) for c in ("ci95_lower", "ci95_upper", "value"))   # (P,)
    for i, label in enumerate(table["label"]):
        ax.plot([max(a[i], -0.1), min(b[i], 1.1)], [i, i], lw=4, color=colors[label])
        ax.plot(v[i], i, "k|", ms=10)
    ax.axvspan(0, 1, color="0.93", zorder=-1)
    ax.set_xlim(-0.1, 1.1)
    ax.set_yticks(y, table["param"], fontsize=8)
    ax.set_xlabel("position in the Table 3-5 range (0 lower, 1 upper bound)")
    ax.invert_yaxis()
    handles = [plt.Line2D([], [], color=c, lw=4, label=k) for k, c in colors.items()]
    ax.legend(handles=handles, fontsize=7, loc="lower right")
    ax.set_title("95 % intervals" + _tag(synthetic), fontsize=9)
    return _save(fig, path)


@_one_at_a_time
def recovery_scatter(table: pd.DataFrame, path: Path) -> Path:
    """Recovered against hidden values per parameter (recovery references are SYNTHETIC)."""
    table = table[~table["failed"].astype(bool)]
    params = list(dict.fromkeys(table["param"]))
    n = len(params)
    cols = min(n, 4)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, 2.8 * rows), squeeze=False)
    for ax, p in zip(axes.flat, params):
        t = table[table["param"] == p]
        err = np.vstack([t["recovered"] - t["ci95_lower"], t["ci95_upper"] - t["recovered"]])
        ax.errorbar(t["hidden"], t["recovered"], yerr=np.maximum(err, 0), fmt="o", ms=3,
                    color="tab:blue", ecolor="0.6")
        lim = [min(t["hidden"].min(), t["recovered"].min()),
               max(t["hidden"].max(), t["recovered"].max())]
        ax.plot(lim, lim, "k--", lw=0.8)
        ax.set_title(f"{p}: coverage {t['covered'].mean():.2f}", fontsize=8)
        ax.set_xlabel("hidden", fontsize=7)
        ax.set_ylabel("recovered", fontsize=7)
        ax.tick_params(labelsize=6)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    fig.suptitle("Recovery study, SYNTHETIC references: recovered +- 95 % interval", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)
