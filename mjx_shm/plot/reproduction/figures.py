"""Figures of `mjx-shm reproduce` in the style of the thesis's Figs 4.4-4.6: gains and
coherence of head, trunk and pelvis, variants overlaid, one PNG per figure group and motion."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mjx_shm.model import names
from mjx_shm.plot.figures import DOF_WORDS, gain_unit, log_frequency_axes
from mjx_shm.plot.reproduction.spectra import BAND, Results, get_spectrum
from mjx_shm.plot.reproduction.variants import FIGURE_DOFS, FIGURE_GROUPS, variant_label

_COLOURS = ("black", "tab:red", "tab:blue", "tab:green", "tab:purple", "tab:orange")
_STYLES = ("-", "--", "-.", ":", "-", "--")


def gains_coherence_figure(results: Results, motion: str, variants: Sequence[str],
                           title: str, dofs: Sequence[str] | None = None):
    """Gains (rows 1-3) and coherence (rows 4-6) of head, trunk, pelvis; one column per dof;
    variants overlaid; log frequency 0.3-8 Hz (the style of the thesis's Figs 4.4-4.6)."""
    dofs = dofs or FIGURE_DOFS[motion]
    fig = Figure(figsize=(2.9 * len(dofs) + 0.6, 9.0), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(6, len(dofs), sharex=True, squeeze=False)
    for i, v in enumerate(variants):
        s = get_spectrum(results, v, motion)
        if s is None:
            continue
        mask = s.band(*BAND)
        for col, dof in enumerate(dofs):
            for r, seg in enumerate(names.RESPONSE_SEGMENTS):
                style = dict(color=_COLOURS[i % 6], ls=_STYLES[i % 6], lw=1.2)
                axes[r, col].plot(s.freqs[mask], s.channel(seg, dof)[mask], label=variant_label(v),
                                  **style)
                axes[r + 3, col].plot(s.freqs[mask], s.channel(seg, dof, "coherence")[mask],
                                      **style)
    for col, dof in enumerate(dofs):
        axes[0, col].set_title(DOF_WORDS[dof], fontsize=9)
        axes[-1, col].set_xlabel("frequency (Hz)", fontsize=8)
        for r, seg in enumerate(names.RESPONSE_SEGMENTS):
            axes[r, col].set_ylabel(f"{seg} gain ({gain_unit(dof)})", fontsize=7)
            axes[r, col].set_ylim(bottom=0.0)
            axes[r + 3, col].set_ylabel(f"{seg} coherence", fontsize=7)
            axes[r + 3, col].set_ylim(0.0, 1.05)
    log_frequency_axes(axes, BAND, labelsize=7)
    fig.suptitle(f"{motion.replace('_', '-')} seat motion: {title}", fontsize=9)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=min(4, len(labels)),
               fontsize=7, frameon=False)
    return fig


def make_figures(results: Results, img_dir: Path, dpi: int = 90) -> list[dict]:
    """One PNG per figure group and motion with at least two of its variants simulated."""
    img_dir.mkdir(parents=True, exist_ok=True)
    made = []
    for group, (title, variants) in FIGURE_GROUPS.items():
        for mo in names.MOTIONS:
            present = [v for v in variants if get_spectrum(results, v, mo) is not None]
            if len(present) < 2:
                continue
            fig = gains_coherence_figure(results, mo, present, title)
            path = img_dir / f"{group}_{mo}.png"
            _save_small_png(fig, path, dpi)
            made.append(dict(group=group, motion=mo, path=path, title=title,
                             variants=present))
    return made


def _save_small_png(fig, path: Path, dpi: int) -> None:
    """PNG with an adaptive 64-colour palette (a few lines on white need no more): about a
    third of the size of the RGBA file."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, format="png")
    buf.seek(0)
    img = Image.open(buf).convert("RGB").quantize(colors=64, method=Image.Quantize.MEDIANCUT)
    img.save(path, format="PNG", optimize=True)
