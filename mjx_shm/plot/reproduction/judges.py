"""The judging functions of `mjx-shm reproduce`: on plain gain/coherence arrays (`Spectrum`
per variant and motion), each returns a `Verdict` (reproduced, not reproduced, not checkable
here) with the measured numbers and why; tested without simulation."""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import numpy as np

from mjx_shm.model import names
from mjx_shm.plot.reproduction.spectra import (
    BAND, MOVES, PEAK_BAND, Results, Spectrum, get_spectrum,
)
from mjx_shm.plot.reproduction.variants import SEC64, variant_label

# --- Verdicts and thresholds ---------------------------------------------------------------

REPRODUCED = "reproduced"
NOT_REPRODUCED = "not reproduced"
NOT_CHECKABLE = "not checkable here"
VERDICTS = (REPRODUCED, NOT_REPRODUCED, NOT_CHECKABLE)

LOW_FREQ = 0.5               # Hz: where gains in the excited axis should be ~1
LOW_FREQ_TOL = 0.10          # |gain(0.5 Hz) - 1| allowed
PEAK_MAX = 3.0               # issue 19: every excited-axis peak <= 3.0
VERTICAL_PEAK_HZ = (3.5, 6.5)       # issue 19: vertical head/trunk peak frequency
# Published seated vertical seat-to-head transmissibility: peak about 1.2-2 at about 4-6 Hz
# (the range issue 19 states; cf. the review of Paddan & Griffin 1998). The frequency is
# judged with issue 19's plausibility band 3.5-6.5 Hz (`VERTICAL_PEAK_HZ`): "about 4-6 Hz"
# with half a hertz either side, so that a 0.1 Hz bin does not decide the verdict.
HEAD_Z_RANGE = (1.2, 2.0)
HEAD_Z_PUBLISHED_HZ = (4.0, 6.0)
HEAD_Z_HZ = VERTICAL_PEAK_HZ
SAME = 0.02                  # normalised difference below which two runs "agree"
LARGE = 0.10                 # normalised difference above which two runs "differ strongly"
TIE_COHERENCE = 0.005        # coherences closer than this are not told apart
TIE_GAIN = 0.01              # nor gains within this fraction of the larger
COHERENCE_HIGH = 0.9         # band-mean coherence counted as "high"


@dataclasses.dataclass(frozen=True)
class Verdict:
    verdict: str
    measured: str
    why: str = ""

    def __post_init__(self):
        if self.verdict not in VERDICTS:
            raise ValueError(f"unknown verdict {self.verdict!r}")


def _missing(results: Results, variants: Sequence[str], motions: Sequence[str]) -> Verdict | None:
    miss = [f"{variant_label(v)} ({mo.replace('_', '-')})" for v in variants for mo in motions
            if get_spectrum(results, v, mo) is None]
    if miss:
        return Verdict(NOT_CHECKABLE, "-", "not simulated in this run or diverged: "
                                           + ", ".join(miss))
    return None


def _metric(s: Spectrum, seg: str, dof: str, what: str, metric: str, band) -> float:
    if metric == "peak":
        return s.peak(seg, dof, band)[0]
    return s.mean(seg, dof, band, what)


def judge_extreme(results: Results, target: str, among: Sequence[str],
                  channels: Sequence[tuple[str, str, str]], what: str = "gain",
                  metric: str = "mean", highest: bool = True, band=BAND,
                  need: str = "all") -> Verdict:
    """Is `target` the highest (lowest) of `among` in every channel (motion, segment, dof)?

    what: "gain" or "coherence"; metric: "mean" over `band` or "peak" (gain only).
    need: "all" channels or "any" channel. Channels that do not move in any variant are
    left out (their coherence is noise); if none is left the finding is not checkable.
    """
    motions = sorted({c[0] for c in channels})
    miss = _missing(results, list(among), motions)
    if miss:
        return miss
    wins, ties, parts, lost, idle = 0, 0, [], [], []
    used = 0
    for motion, seg, dof in channels:
        specs = {v: get_spectrum(results, v, motion) for v in among}
        if not any(s.moves(seg, dof) for s in specs.values()):
            idle.append(f"{motion.replace('_', '-')} {seg} {dof}")
            continue
        used += 1
        vals = {v: _metric(s, seg, dof, what, metric, band) for v, s in specs.items()}
        others = {v: x for v, x in vals.items() if v != target}
        best_other = (max if highest else min)(others, key=others.get)
        a, b = vals[target], others[best_other]
        tol = TIE_COHERENCE if what == "coherence" else TIE_GAIN * max(abs(a), abs(b))
        won = (a > b + tol) if highest else (a < b - tol)
        tie = abs(a - b) <= tol
        wins += won
        ties += tie
        text = (f"{motion.replace('_', '-')} {seg} {dof}: {a:.3g} vs {b:.3g} "
                f"({variant_label(best_other)}{', tie' if tie else ''})")
        parts.append(text)
        if not won:
            lost.append(text)
    word = "highest" if highest else "lowest"
    kind = f"{'peak' if metric == 'peak' else 'mean'} {what}"
    if used == 0:
        return Verdict(NOT_CHECKABLE, "no moving channel: " + ", ".join(idle),
                       "the channels do not move in this model (symmetric model)")
    measured = (f"{variant_label(target)} {word} {kind} ({band[0]:g}-{band[1]:g} Hz) in {wins} of "
                f"{used}" + (f" ({ties} ties)" if ties else ""))
    if len(parts) <= 6:
        measured += ": " + "; ".join(parts)
    elif lost:
        measured += "; not in: " + "; ".join(lost[:5]) + (
            f"; and {len(lost) - 5} more" if len(lost) > 5 else "")
    if idle:
        measured += "; at rest, left out: " + ", ".join(idle)
    ok = wins == used if need == "all" else wins > 0
    tie_txt = (f"differences within {TIE_COHERENCE} coherence are ties" if what == "coherence"
               else f"differences within {TIE_GAIN:.0%} are ties")
    return Verdict(REPRODUCED if ok else NOT_REPRODUCED, measured,
                   f"{word} in {'every' if need == 'all' else 'at least one'} channel "
                   f"required; {tie_txt}")


def normalised_difference(a: Spectrum, b: Spectrum, seg: str, dof: str, band=BAND) -> float:
    """max over the band of |G_a - G_b| / max G_b (the reference b's largest gain)."""
    m = a.band(*band)
    ga, gb = a.channel(seg, dof)[m], b.channel(seg, dof)[m]
    scale = float(np.nanmax(gb))
    return float(np.nanmax(np.abs(ga - gb)) / scale) if scale > MOVES else 0.0


def required_channels(motions: Sequence[str]) -> list[tuple[str, str, str]]:
    return [(mo, seg, dof) for mo in motions for dof in names.REQUIRED_DOFS[mo]
            for seg in names.RESPONSE_SEGMENTS]


def _differences(results, a: str, b: str, channels, band=BAND) -> dict:
    return {c: normalised_difference(get_spectrum(results, a, c[0]), get_spectrum(results, b, c[0]),
                                     c[1], c[2], band) for c in channels}


def _fmt_diffs(d: dict) -> str:
    worst = max(d, key=d.get)
    return (f"max {d[worst]:.1%} ({worst[0].replace('_', '-')} {worst[1]} {worst[2]}), "
            f"median {np.median(list(d.values())):.1%} over {len(d)} gains")


def judge_agree(results: Results, a: str, b: str, motions: Sequence[str], tol: float,
                expect_same: bool, channels=None) -> Verdict:
    """Do `a` and `b` agree (every normalised difference < tol) on the required gains?"""
    miss = _missing(results, [a, b], motions)
    if miss:
        return miss
    channels = channels or required_channels(motions)
    d = _differences(results, a, b, channels)
    same = max(d.values()) < tol
    measured = f"{variant_label(a)} vs {variant_label(b)}: {_fmt_diffs(d)}"
    if expect_same:
        return Verdict(REPRODUCED if same else NOT_REPRODUCED, measured,
                       f"agree if every gain differs by < {tol:.0%} of its maximum")
    return Verdict(NOT_REPRODUCED if same else REPRODUCED, measured,
                   f"differ strongly if some gain differs by >= {tol:.0%} of its maximum")


def judge_head_z_range(results: Results, variants: Sequence[str]) -> Verdict:
    """Vertical head z peak inside the published range (HEAD_Z_RANGE at HEAD_Z_HZ)?"""
    miss = _missing(results, variants, ["vertical"])
    if miss:
        return miss
    parts, ok = [], True
    for v in variants:
        s = get_spectrum(results, v, "vertical")
        g, f = s.peak("head", "z")
        tg, ft = s.peak("trunk", "z")
        inside = HEAD_Z_RANGE[0] <= g <= HEAD_Z_RANGE[1] and HEAD_Z_HZ[0] <= f <= HEAD_Z_HZ[1]
        ok &= inside
        parts.append(f"{variant_label(v)}: head {g:.2f} at {f:.1f} Hz, trunk {tg:.2f} at "
                     f"{ft:.1f} Hz" + ("" if inside else " (outside)"))
    return Verdict(REPRODUCED if ok else NOT_REPRODUCED, "; ".join(parts),
                   f"experiment not available; judged against published seated seat-to-head "
                   f"transmissibility, head peak {HEAD_Z_RANGE[0]}-{HEAD_Z_RANGE[1]} at about "
                   f"{HEAD_Z_PUBLISHED_HZ[0]:g}-{HEAD_Z_PUBLISHED_HZ[1]:g} Hz (frequency "
                   f"accepted in {HEAD_Z_HZ[0]:g}-{HEAD_Z_HZ[1]:g} Hz, issue 19's band)")


def judge_low_frequency(results: Results, variant: str = "default") -> Verdict:
    """Excited-axis gains at 0.5 Hz within LOW_FREQ_TOL of 1."""
    miss = _missing(results, [variant], names.MOTIONS)
    if miss:
        return miss
    parts, ok = [], True
    for mo in names.MOTIONS:
        s, dof = get_spectrum(results, variant, mo), names.motion_axis_letter(mo)
        vals = [s.at(seg, dof, LOW_FREQ) for seg in names.RESPONSE_SEGMENTS]
        ok &= all(abs(x - 1) <= LOW_FREQ_TOL for x in vals)
        parts.append(f"{mo.replace('_', '-')} {dof}: " + " / ".join(f"{x:.2f}" for x in vals))
    return Verdict(REPRODUCED if ok else NOT_REPRODUCED,
                   f"gain at {LOW_FREQ} Hz head / trunk / pelvis: " + "; ".join(parts),
                   f"experiment not available; judged on shape: seat-to-body transmissibility "
                   f"tends to 1 at low frequency (within {LOW_FREQ_TOL:.0%})")


def judge_not_checkable(channels: Sequence[tuple[str, str, str]], why: str,
                        band=BAND, variant: str = "default") -> Callable[[Results], Verdict]:
    """A finding against the experiment without a shape to check: report the numbers."""
    def judge(results: Results) -> Verdict:
        parts = []
        for mo, seg, dof in channels:
            s = get_spectrum(results, variant, mo)
            if s is None:
                continue
            g, f = s.peak(seg, dof, band)
            parts.append(f"{mo.replace('_', '-')} {seg} {dof}: mean {s.mean(seg, dof, band):.3g}"
                         f", peak {g:.3g} at {f:.1f} Hz")
        band_txt = f" ({variant_label(variant)}, {band[0]:g}-{band[1]:g} Hz)"
        return Verdict(NOT_CHECKABLE, ("; ".join(parts) + band_txt) if parts else "-", why)
    return judge


def judge_valley(results: Results, variants: Sequence[str], segment: str = "head") -> Verdict:
    """A dip of the vertical z coherence around 5 Hz: min over 4-6 Hz below the maxima over
    2.5-4 Hz and 6-7.5 Hz by at least 0.01."""
    miss = _missing(results, variants, ["vertical"])
    if miss:
        return miss
    parts, n = [], 0
    for v in variants:
        s = get_spectrum(results, v, "vertical")
        c = s.channel(segment, "z", "coherence")
        lo, mid, hi = (c[s.band(2.5, 4.0)].max(), c[s.band(4.0, 6.0)].min(),
                       c[s.band(6.0, 7.5)].max())
        dip = mid < min(lo, hi) - 0.01
        n += dip
        parts.append(f"{variant_label(v)}: min {mid:.3f} (4-6 Hz) vs {lo:.3f} / {hi:.3f}"
                     + (" dip" if dip else " no dip"))
    return Verdict(REPRODUCED if n == len(variants) else NOT_REPRODUCED,
                   f"{segment} z coherence: " + "; ".join(parts),
                   "a dip in every model required")


def judge_high_coherence(results: Results, variants: Sequence[str]) -> Verdict:
    miss = _missing(results, variants, ["vertical"])
    if miss:
        return miss
    parts, ok = [], True
    for v in variants:
        s = get_spectrum(results, v, "vertical")
        vals = [s.mean(seg, "z", BAND, "coherence") for seg in names.RESPONSE_SEGMENTS]
        ok &= min(vals) >= COHERENCE_HIGH
        parts.append(f"{variant_label(v)}: " + " / ".join(f"{x:.3f}" for x in vals))
    return Verdict(REPRODUCED if ok else NOT_REPRODUCED,
                   f"mean z coherence {BAND[0]:g}-{BAND[1]:g} Hz head / trunk / pelvis: "
                   + "; ".join(parts), f"high: >= {COHERENCE_HIGH} in every segment")


def judge_asymmetry(results: Results, variant: str = "default") -> Verdict:
    s = get_spectrum(results, variant, "fore_aft")
    if s is None:
        return Verdict(NOT_CHECKABLE, "-", "fore-aft not simulated in this run")
    vals = {(seg, dof): float(np.nanmax(s.channel(seg, dof)[s.band(*BAND)]))
            for seg in names.RESPONSE_SEGMENTS for dof in ("y", "roll", "yaw")}
    worst = max(vals, key=vals.get)
    x_head = s.peak("head", "x")[0]
    occurs = vals[worst] > 0.01 * max(x_head, MOVES)
    return Verdict(REPRODUCED if occurs else NOT_REPRODUCED,
                   f"largest y/roll/yaw gain in fore-aft motion: {vals[worst]:.2e} "
                   f"({worst[0]} {worst[1]}; head x peak {x_head:.2f})",
                   "the thesis's out-of-plane motion came from an off-centre body on curved "
                   "seat surfaces; this model and its seat are mirror-symmetric and centred"
                   if not occurs else "out-of-plane motion > 1 % of the head x peak")


def judge_trunk_y_drop(results: Results, variant: str = "default") -> Verdict:
    """Lateral trunk y gain falling after about 1.5 Hz: the peak below 3 Hz lies in 1-2 Hz and
    the gain at 3 Hz is below the gain at 1.5 Hz."""
    s = get_spectrum(results, variant, "lateral")
    if s is None:
        return Verdict(NOT_CHECKABLE, "-", "lateral not simulated in this run")
    g15, g3 = s.at("trunk", "y", 1.5), s.at("trunk", "y", 3.0)
    gp, fp = s.peak("trunk", "y", (0.3, 3.0))
    ga, fa = s.peak("trunk", "y")
    ok = g3 < g15 and 1.0 <= fp <= 2.0
    return Verdict(REPRODUCED if ok else NOT_REPRODUCED,
                   f"trunk y: {g15:.2f} at 1.5 Hz, {g3:.2f} at 3 Hz, largest below 3 Hz "
                   f"{gp:.2f} at {fp:.1f} Hz, peak {ga:.2f} at {fa:.1f} Hz "
                   f"({PEAK_BAND[0]:g}-{PEAK_BAND[1]:g} Hz)",
                   "model part judged on shape (peak in 1-2 Hz, falling to 3 Hz); that the "
                   "experiment rises instead is not checkable here")


def judge_timestep_accuracy(results: Results) -> Verdict:
    """Numerical sense of "a shorter time step is not more accurate": the 1 ms gains already
    agree with the 0.2 ms ones (every required gain within SAME of its maximum)."""
    miss = _missing(results, ["default", "dt_0.5ms", "dt_0.2ms"], names.MOTIONS)
    if miss:
        return miss
    ch = required_channels(names.MOTIONS)
    d1 = _differences(results, "default", "dt_0.2ms", ch)
    d5 = _differences(results, "dt_0.5ms", "dt_0.2ms", ch)
    ok = max(d1.values()) < SAME
    return Verdict(REPRODUCED if ok else NOT_REPRODUCED,
                   f"against Ts = 0.2 ms: 1 ms {_fmt_diffs(d1)}; 0.5 ms {_fmt_diffs(d5)}",
                   "against the experiment not checkable here; numerically, reproduced if "
                   f"1 ms is already within {SAME:.0%} of 0.2 ms in every required gain (a "
                   "shorter step then changes nothing), not reproduced if the shorter steps "
                   "move the gains")


def judge_geometry_difference(results: Results) -> Verdict:
    miss = _missing(results, list(SEC64), names.MOTIONS)
    if miss:
        return miss
    ch = required_channels(names.MOTIONS)
    d_single = _differences(results, "single", "default", ch)
    d_waist = _differences(results, "no_waist", "default",
                           [c for c in ch if c[0] != "vertical"])
    ok = max(d_single.values()) < LARGE and max(d_waist.values()) < LARGE
    return Verdict(REPRODUCED if ok else NOT_REPRODUCED,
                   f"single vs default: {_fmt_diffs(d_single)}; no-waist vs default (vertical "
                   f"left out): {_fmt_diffs(d_waist)}",
                   f"small: every required gain within {LARGE:.0%} of its maximum")
