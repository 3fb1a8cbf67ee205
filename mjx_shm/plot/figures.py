"""Figures of a sweep: gains and coherence (thesis Figs 4.4-4.6, 5.1-5.6), criterion
surfaces of one grid (Appendix B) and the criterion against pass.

Every function returns a `matplotlib.figure.Figure` with an Agg canvas attached; nothing
goes through pyplot, so no display is needed and no global figure state is kept. Save
with ``fig.savefig(path)``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import pandas as pd
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import FixedLocator, FormatStrFormatter, NullFormatter

from mjx_shm.model import names
from mjx_shm.model.params import PARAM_UNITS

FREQ_RANGE: tuple[float, float] = (0.3, 8.0)   # Hz, the thesis's plotted band
REFERENCE_SOURCES = ("reference", "reference_synthetic")
SYNTHETIC_LABEL = "SYNTHETIC reference"
DOF_WORDS = {"x": "x displacement", "y": "y displacement", "z": "z displacement",
              "roll": "roll motion", "pitch": "pitch motion", "yaw": "yaw motion"}
_FREQ_TICKS = (0.1, 0.2, 0.3, 0.5, 1, 2, 3, 5, 8, 10, 20, 50)
_DECADES = 10.0     # max/min ratio from which an axis is drawn logarithmic


def log_frequency_axes(axes, freq_range, labelsize: float = 8) -> None:
    """Log frequency axes over `freq_range` (Hz) with plain-number ticks and a grid: the
    gain and coherence figures' x axes."""
    ticks = [t for t in _FREQ_TICKS if freq_range[0] <= t <= freq_range[1]]
    for ax in np.ravel(axes):
        ax.set_xscale("log")
        ax.set_xlim(*freq_range)
        ax.xaxis.set_major_locator(FixedLocator(ticks))
        ax.xaxis.set_major_formatter(FormatStrFormatter("%g"))
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.grid(True, which="both", alpha=0.3)
        ax.tick_params(labelsize=labelsize)


def gain_unit(dof: str) -> str:
    """Gain unit of a dof: "m/m" (x, y, z) or "rad/m" (roll, pitch, yaw)."""
    if dof not in names.DOFS:
        raise ValueError(f"unknown dof {dof!r}; valid: {', '.join(names.DOFS)}")
    return "m/m" if dof in ("x", "y", "z") else "rad/m"


def param_unit(name: str) -> str:
    """``[N/m]``-style unit of a Table 2-4 parameter for an axis label; "" if unknown."""
    unit = PARAM_UNITS.get(name)
    return f"[{unit}]" if unit else ""


def surface_criterion_label(criterion_name: str = "") -> str:
    """Colour-bar label of a criterion surface, e.g. "criterion new (lower is better)"."""
    return f"criterion {criterion_name} (lower is better)" if criterion_name \
        else "criterion (lower is better)"


def _new_figure(**kwargs) -> Figure:
    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def _log_axis(values: np.ndarray) -> bool:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return v.size > 1 and v.min() > 0 and v.max() / v.min() >= _DECADES


# --- Gains and coherence. -----------------------------------------------------------

def _model_passes(model: pd.DataFrame) -> list[int]:
    if "node" not in model or model["node"].isna().all():
        return []
    return sorted({int(round(n)) for n in model["node"].dropna()})


def gains_figure(gains_df: pd.DataFrame, motion: str, passes: Sequence[int] | None = None, *,
                 all_dofs: bool = False, freq_range: tuple[float, float] = FREQ_RANGE,
                 synthetic: bool | None = None) -> Figure:
    """Gains (upper 3 rows) and coherence (lower 3 rows) of head, trunk and pelvis.

    One column per dof required by the motion's criterion (`names.REQUIRED_DOFS`, thesis
    Table 3-1), or all six with `all_dofs`; frequency on a log axis. The reference is
    drawn in black, the model after each chosen pass in colour.

    Args:
      gains_df: tidy gains table (DESIGN.md): `motion, segment, dof, freq_hz, gain,
        coherence, source` and `node` (the pass index for source "model"). Reference rows
        have source "reference" or "reference_synthetic".
      motion: seat motion ("fore_aft", "lateral", "vertical").
      passes: model passes to draw; None draws the first (the start set) and the last.
      all_dofs: one column per dof of `names.DOFS` instead of the required ones.
      freq_range: frequency axis limits, Hz.
      synthetic: label the reference as synthetic; None infers it from the source
        "reference_synthetic".

    Returns:
      The figure (title and legend say "SYNTHETIC reference" when synthetic; a pass whose
      rows are flagged `diverged` says "DIVERGED, no gains" in the legend).

    Raises:
      ValueError: unknown motion or no rows for it.
    """
    if motion not in names.MOTIONS:
        raise ValueError(f"unknown motion {motion!r}; valid: {', '.join(names.MOTIONS)}")
    df = gains_df[gains_df["motion"] == motion]
    if df.empty:
        raise ValueError(f"gains table has no rows for motion {motion!r}")
    source = df["source"] if "source" in df else pd.Series("model", index=df.index)
    ref = df[source.isin(REFERENCE_SOURCES)]
    model = df[~source.isin(REFERENCE_SOURCES)]
    if synthetic is None:
        synthetic = bool((source == "reference_synthetic").any())
    available = _model_passes(model)
    if passes is None:
        passes = sorted({available[0], available[-1]}) if available else []
    missing = sorted(set(passes) - set(available))
    if missing:
        raise ValueError(f"no model gains for pass(es) {missing} in motion {motion!r} "
                         f"(available: {available})")
    dofs = names.DOFS if all_dofs else names.REQUIRED_DOFS[motion]
    segs = names.RESPONSE_SEGMENTS

    ref_label = f"{SYNTHETIC_LABEL} (not measured)" if synthetic else "reference"
    curves = [(ref, ref_label, dict(color="black", lw=1.8, marker=".", ms=4))] if len(ref) else []
    colours = ["tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:olive"]
    diverged = (model["diverged"].eq(True) if "diverged" in model
                else pd.Series(False, index=model.index))
    if passes:
        for i, p in enumerate(passes):
            label = "model, start set (pass 0)" if p == 0 else f"model, pass {p}"
            if diverged[np.isclose(model["node"], p)].any():      # its gains are NaN
                label += ": DIVERGED, no gains"
            style = dict(color="tab:gray", lw=1.3, ls="--") if p == 0 else \
                dict(color=colours[i % len(colours)] if p != passes[-1] else "tab:red", lw=1.5)
            curves.append((model[np.isclose(model["node"], p)], label, style))
    elif not model.empty:
        curves.append((model, "model", dict(color="tab:red", lw=1.5)))

    width = max(3.4 * len(dofs) + 0.8, 7.0)
    fig = _new_figure(figsize=(width, 12.0), layout="constrained")
    axes = fig.subplots(6, len(dofs), sharex=True, squeeze=False)
    for col, dof in enumerate(dofs):
        for r, seg in enumerate(segs):
            ax_g, ax_c = axes[r, col], axes[r + 3, col]
            for data, _, style in curves:
                # Only the plotted band: outside the excitation band H1 is meaningless and
                # would otherwise set the y-limits.
                d = data[(data["segment"] == seg) & (data["dof"] == dof)
                         & data["freq_hz"].between(*freq_range)].sort_values("freq_hz")
                if d.empty:
                    continue
                ax_g.plot(d["freq_hz"], d["gain"], **style)
                if "coherence" in d and d["coherence"].notna().any():
                    ax_c.plot(d["freq_hz"], d["coherence"], **style)
            ax_g.set_ylabel(f"{seg} gain ({gain_unit(dof)})", fontsize=9)
            ax_c.set_ylabel(f"{seg} coherence (-)", fontsize=9)
            ax_c.set_ylim(0.0, 1.05)
            ax_g.set_ylim(bottom=0.0)
        axes[0, col].set_title(DOF_WORDS[dof], fontsize=10)
        axes[-1, col].set_xlabel("frequency (Hz)")
    log_frequency_axes(axes, freq_range, labelsize=8)
    title = f"{motion.replace('_', '-')} seat motion:\ngains (rows 1-3), coherence (rows 4-6)" \
        if len(dofs) == 1 else \
        f"{motion.replace('_', '-')} seat motion: gains (rows 1-3) and coherence (rows 4-6)"
    if synthetic:
        title += f"\nfitted to a {SYNTHETIC_LABEL} (simulated, not measured data)"
    fig.suptitle(title, fontsize=12, color="darkred" if synthetic else "black")
    handles = [Line2D([], [], **style) for _, _, style in curves]
    fig.legend(handles, [c[1] for c in curves], loc="outside lower center",
               ncol=max(1, min(len(curves), int(width / 2.8))), fontsize=9, frameon=False)
    return fig


# --- Criterion surface of one grid (Appendix B). ------------------------------------

def _edges(values: np.ndarray, log: bool) -> np.ndarray:
    """Cell edges around sorted node values (midpoints; geometric on a log axis)."""
    t = np.log10(values) if log else np.asarray(values, float)
    if t.size == 1:
        half = 0.05 if log else max(0.1 * abs(t[0]), 0.5)
        e = np.array([t[0] - half, t[0] + half])
    else:
        mid = 0.5 * (t[1:] + t[:-1])
        e = np.concatenate([[2 * t[0] - mid[0]], mid, [2 * t[-1] - mid[-1]]])
    return 10.0 ** e if log else e


def criterion_surface(nodes_df: pd.DataFrame, pass_index: int, step: int) -> Figure:
    """Criterion over one pair's grid: a heat map with the nodes marked and a 3-D surface.

    Axes are logarithmic where the node values span a decade or more (the 3-D panel
    shows log10 of them); the colour scale is logarithmic where the criterion does.
    The chosen node (star) and the incumbent (square) are marked; diverged nodes are
    grey cells with x markers (and gaps in the surface). Axes carry the parameters' units
    (`params.PARAM_UNITS`: N/m, N s/m, N m/rad, N m s/rad); the colour bar and the z axis
    say that a lower criterion is better.

    Args:
      nodes_df: nodes table (`mjx_shm.sweep.store.NODE_COLUMNS`).
      pass_index: pass (>= 1).
      step: pair index within the pass (>= 0).

    Returns:
      The figure.

    Raises:
      ValueError: no grid rows for that pass and step.
    """
    rows = nodes_df[(nodes_df["pass"] == pass_index) & (nodes_df["step"] == step)]
    if rows.empty or step < 0:
        raise ValueError(f"nodes table has no grid rows for pass {pass_index}, step {step}")
    pair, motion = str(rows["pair"].iloc[0]), str(rows["motion"].iloc[0])
    p_s, p_d = pair.split("/")
    u_s, u_d = param_unit(p_s), param_unit(p_d)
    crit_name = str(rows["criterion_name"].iloc[0]) if "criterion_name" in rows else ""
    grid = rows[rows["node"] >= 0]
    inc = rows[rows["is_incumbent"].astype(bool)]
    chosen = rows[rows["chosen"].astype(bool)]
    div = rows[rows["diverged"].astype(bool) | ~np.isfinite(rows["criterion"])]
    sv, dv = np.unique(grid[p_s].to_numpy(float)), np.unique(grid[p_d].to_numpy(float))
    z = np.full((sv.size, dv.size), np.nan)
    ok = grid[np.isfinite(grid["criterion"])]
    z[np.searchsorted(sv, ok[p_s]), np.searchsorted(dv, ok[p_d])] = ok["criterion"]
    log_s, log_d = _log_axis(sv), _log_axis(dv)
    finite = z[np.isfinite(z)]
    log_c = finite.size > 1 and finite.min() > 0 and finite.max() / finite.min() >= _DECADES
    norm = (LogNorm if log_c else Normalize)(*(
        (finite.min(), finite.max()) if finite.size else (0.0, 1.0)))

    fig = _new_figure(figsize=(13.0, 5.6), layout="constrained")
    ax = fig.add_subplot(1, 2, 1)
    cmap = colormaps["viridis"].with_extremes(bad="0.8")
    mesh = ax.pcolormesh(_edges(dv, log_d), _edges(sv, log_s), np.ma.masked_invalid(z),
                         cmap=cmap, norm=norm, shading="flat")
    ax.set_facecolor("0.8")
    ax.scatter(grid[p_d], grid[p_s], s=8, c="k", label="grid nodes", zorder=3)
    if len(div):
        ax.scatter(div[p_d], div[p_s], marker="x", s=60, c="red", lw=1.6,
                   label=f"diverged ({len(div)})", zorder=4)
    ax.scatter(inc[p_d], inc[p_s], marker="s", s=110, facecolors="none", edgecolors="magenta",
               lw=2.0, label="incumbent (before the step)", zorder=5)
    ax.scatter(chosen[p_d], chosen[p_s], marker="*", s=260, c="orangered", edgecolors="k",
               lw=0.8, label="chosen", zorder=6)
    ax.set_xscale("log" if log_d else "linear")
    ax.set_yscale("log" if log_s else "linear")
    ax.set_xlabel(f"{p_d} {u_d} (damping axis)")
    ax.set_ylabel(f"{p_s} {u_s} (stiffness axis)")
    fig.colorbar(mesh, ax=ax, label=surface_criterion_label(crit_name))
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, fontsize=8,
              frameon=False)
    ax.set_title("nodes of grid search", fontsize=10)

    ax3 = fig.add_subplot(1, 2, 2, projection="3d", computed_zorder=False)   # marks on top
    tx = np.log10(dv) if log_d else dv
    ty = np.log10(sv) if log_s else sv
    tz = np.log10(z) if log_c else z
    X, Y = np.meshgrid(tx, ty)
    if min(z.shape) >= 2 and np.isfinite(tz).any():
        ax3.plot_surface(X, Y, np.ma.masked_invalid(tz), cmap=cmap, alpha=0.85, lw=0.3,
                         edgecolor="k", vmin=np.nanmin(tz), vmax=np.nanmax(tz))
    else:
        ax3.text2D(0.5, 0.5, "no finite criterion\n(every node diverged)" if not finite.size
                   else "grid has one row or column", transform=ax3.transAxes, ha="center")
    ax3.scatter(X[np.isfinite(tz)], Y[np.isfinite(tz)], tz[np.isfinite(tz)], s=6, c="k")
    ch = chosen.iloc[0] if len(chosen) else None
    if ch is not None and np.isfinite(ch["criterion"]):
        cz = np.log10(ch["criterion"]) if log_c else ch["criterion"]
        ax3.scatter([np.log10(ch[p_d]) if log_d else ch[p_d]],
                    [np.log10(ch[p_s]) if log_s else ch[p_s]], [cz], marker="*", s=200,
                    c="orangered", edgecolors="k", depthshade=False)
    ax3.set_xlabel(f"log10 {p_d} {u_d}" if log_d else f"{p_d} {u_d}", fontsize=9)
    ax3.set_ylabel(f"log10 {p_s} {u_s}" if log_s else f"{p_s} {u_s}", fontsize=9)
    ax3.set_zlabel(("log10 " if log_c else "") + "criterion (lower is better)", fontsize=9)
    ax3.tick_params(labelsize=7)
    ax3.set_title("criterion surface", fontsize=10)
    best = f"{ch['criterion']:.4g}" if ch is not None else "n/a"
    fig.suptitle(f"pass {pass_index}, step {step}: {p_s} and {p_d} in "
                 f"{motion.replace('_', '-')} seat motion (chosen criterion {best})",
                 fontsize=12)
    return fig


# --- Criterion against pass. --------------------------------------------------------

def criterion_history(passes_df: pd.DataFrame, criterion_name: str = "") -> Figure:
    """Each motion's criterion and their total against pass (0 = start set).

    Args:
      passes_df: passes table (`pass, criterion_<motion>..., total, ...`).
      criterion_name: shown in the y label (e.g. "new").

    Returns:
      The figure (log y axis where the values span a decade or more).

    Raises:
      ValueError: an empty table.
    """
    if passes_df is None or passes_df.empty:
        raise ValueError("passes table is empty")
    df = passes_df.sort_values("pass")
    cols = [c for c in df.columns if c.startswith("criterion_")]
    fig = _new_figure(figsize=(7.5, 4.5), layout="constrained")
    ax = fig.add_subplot()
    values = []
    for c in cols + ["total"]:
        if c not in df:
            continue
        y = df[c].to_numpy(float)
        y = np.where(np.isfinite(y), y, np.nan)
        values.append(y)
        total = c == "total"
        ax.plot(df["pass"], y, marker="o", lw=2.4 if total else 1.5,
                color="black" if total else None,
                label="total" if total else c.removeprefix("criterion_").replace("_", "-"))
    if values and _log_axis(np.concatenate(values)):
        ax.set_yscale("log")
    ax.set_xticks(df["pass"].astype(int).tolist())
    ax.set_xlabel("pass (0 = start set)")
    ax.set_ylabel(f"criterion ({criterion_name})" if criterion_name else "criterion")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=9)
    ax.set_title("criterion per seat motion after each pass")
    return fig


def refine_history(history_df: pd.DataFrame, criterion_name: str = "") -> Figure:
    """Gradient refinement: criterion and gradient norm against iteration, one line per start.

    Args:
      history_df: refine.parquet (`iteration, start, criterion, grad_norm, accepted, ...`).
      criterion_name: shown in the y label.

    Raises:
      ValueError: an empty table.
    """
    if history_df is None or history_df.empty:
        raise ValueError("refinement history is empty")
    fig = _new_figure(figsize=(10, 4.2), layout="constrained")
    ax_c, ax_g = fig.subplots(1, 2)
    for start, rows in history_df.sort_values("iteration").groupby("start"):
        ok = rows["accepted"].astype(bool).to_numpy()
        crit = np.where(ok, rows["criterion"].to_numpy(float), np.nan)
        line, = ax_c.plot(rows["iteration"], crit, marker="o", ms=3, label=f"start {start}")
        ax_g.plot(rows["iteration"], rows["grad_norm"], marker="o", ms=3, color=line.get_color())
        if (~ok).any():      # steps that diverged (undone)
            ax_c.plot(rows["iteration"][~ok], np.full((~ok).sum(), np.nanmax(crit)), "x",
                      color=line.get_color())
    for ax, label in ((ax_c, f"criterion ({criterion_name})" if criterion_name else "criterion"),
                      (ax_g, "|d criterion / d z| (bounded coordinates)")):
        ax.set_yscale("log")
        ax.set_xlabel("Adam iteration")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    ax_c.set_title("gradient refinement: criterion (summed motions)")
    ax_g.set_title("gradient norm")
    if history_df["start"].nunique() > 1:
        ax_c.legend(fontsize=8)
    return fig
