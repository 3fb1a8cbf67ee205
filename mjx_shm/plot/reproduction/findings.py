"""The thesis's findings (Secs 4.3-4.4, 5.3, 6.3-6.6), each with its judge (`FINDINGS`,
`evaluate_findings`), the band-mean coherence range, issue 19's plausibility table and the
backrest load summary."""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

from mjx_shm.model import names
from mjx_shm.plot.reproduction.judges import (
    LARGE, LOW_FREQ, LOW_FREQ_TOL, PEAK_MAX, SAME, VERTICAL_PEAK_HZ, Verdict, judge_agree,
    judge_asymmetry, judge_extreme, judge_geometry_difference, judge_head_z_range,
    judge_high_coherence, judge_low_frequency, judge_not_checkable, judge_timestep_accuracy,
    judge_trunk_y_drop, judge_valley, required_channels,
)
from mjx_shm.plot.reproduction.spectra import BAND, Results, get_spectrum
from mjx_shm.plot.reproduction.variants import SEC43, SEC64, TIMESTEPS, variant_label


@dataclasses.dataclass(frozen=True)
class Finding:
    """A finding of the thesis: its section, its words (paraphrased), a judge on results."""

    key: str
    section: str
    claim: str
    judge: Callable[[Results], Verdict]


def _ts_yaw(results: Results) -> Verdict:
    return judge_extreme(results, "default", TIMESTEPS,
                         [("vertical", seg, "yaw") for seg in ("head", "pelvis")],
                         what="coherence", highest=False)


EXPERIMENT = "the experimental gains (Mirakhorlo et al. 2022) are not available here"

FINDINGS: tuple[Finding, ...] = (
    # Sec 4.3.1, fore-aft
    Finding("x_head_trunk_peak", "4.3.1",
            "fore-aft: x gains of head and trunk capture the peak and match well below 6 Hz",
            judge_not_checkable([("fore_aft", "head", "x"), ("fore_aft", "trunk", "x")],
                                EXPERIMENT)),
    Finding("x_pelvis", "4.3.1, 4.4",
            "fore-aft: pelvis x gain matches below 2 Hz, its peak is not captured, bad fit "
            "above 3 Hz",
            judge_not_checkable([("fore_aft", "pelvis", "x")], EXPERIMENT)),
    Finding("x_coherence_two_blocks", "4.3.1",
            "fore-aft: the two-block backrest has the highest x coherence",
            lambda r: judge_extreme(r, "default", SEC43,
                                    [("fore_aft", s, "x") for s in names.RESPONSE_SEGMENTS],
                                    what="coherence")),
    Finding("pitch_low", "4.3.1, 6.6",
            "fore-aft: pitch gains of head and trunk are too low below 6 Hz",
            judge_not_checkable([("fore_aft", s, "pitch") for s in names.RESPONSE_SEGMENTS],
                                EXPERIMENT, band=(0.3, 6.0))),
    Finding("pitch_coherence_two_blocks", "4.3.1",
            "fore-aft: the two-block backrest has the highest pitch coherence",
            lambda r: judge_extreme(r, "default", SEC43,
                                    [("fore_aft", s, "pitch") for s in names.RESPONSE_SEGMENTS],
                                    what="coherence")),
    # Sec 4.3.2, lateral
    Finding("y_head_no_friction", "4.3.2",
            "lateral: the no-friction model's head y peak is a bit higher than the others'",
            lambda r: judge_extreme(r, "no_friction", SEC43, [("lateral", "head", "y")],
                                    metric="peak")),
    Finding("roll_low", "4.3.2, 6.6",
            "lateral: roll gains are lower than the experiment's, the pelvis's much lower",
            judge_not_checkable([("lateral", s, "roll") for s in names.RESPONSE_SEGMENTS],
                                EXPERIMENT)),
    Finding("yaw_two_blocks_lower", "4.3.2",
            "lateral: yaw gains of head and trunk of the two-block model are lower than the "
            "other models'",
            lambda r: judge_extreme(r, "default", SEC43,
                                    [("lateral", "head", "yaw"), ("lateral", "trunk", "yaw")],
                                    highest=False)),
    # Sec 4.3 (vertical)
    Finding("z_no_friction_higher", "4.3 (vertical)",
            "vertical: the no-friction model's z gains are a bit higher",
            lambda r: judge_extreme(r, "no_friction", SEC43,
                                    [("vertical", s, "z") for s in names.RESPONSE_SEGMENTS],
                                    metric="peak")),
    Finding("z_coherence_valley", "4.3 (vertical)",
            "vertical: all models have a small valley in z coherence at about 5 Hz",
            lambda r: judge_valley(r, SEC43)),
    # Sec 4.4
    Finding("low_freq_in_axis", "4.4",
            "below 2 Hz the SHM predicts the gains in the direction of the vibration",
            judge_low_frequency),
    Finding("z_above_2hz", "4.4",
            "z gains in vertical motion match the experiment well above 2 Hz",
            lambda r: judge_head_z_range(r, ["default"])),
    Finding("no_friction_translation", "4.4",
            "without backrest friction the translational gains in lateral and vertical motion "
            "are the highest",
            lambda r: judge_extreme(r, "no_friction", SEC43,
                                    [("lateral", s, "y") for s in names.RESPONSE_SEGMENTS]
                                    + [("vertical", s, d) for d in ("x", "z")
                                       for s in names.RESPONSE_SEGMENTS])),
    Finding("no_friction_rotation", "4.4",
            "without backrest friction roll and yaw gains in lateral motion are high (the "
            "highest)",
            lambda r: judge_extreme(r, "no_friction", SEC43,
                                    [("lateral", s, d) for d in ("roll", "yaw")
                                     for s in names.RESPONSE_SEGMENTS])),
    Finding("no_friction_coherence", "4.4",
            "the no-friction model has relatively low coherence (friction is not the main "
            "nonlinearity): below the model with friction",
            lambda r: judge_extreme(r, "no_friction", ("no_friction", "default"),
                                    required_channels(names.MOTIONS), what="coherence",
                                    highest=False)),
    Finding("two_blocks_coherence", "4.4",
            "the two-block backrest has the highest coherences of all SHM, for all responses",
            lambda r: judge_extreme(r, "default", SEC43, required_channels(names.MOTIONS),
                                    what="coherence")),
    Finding("short_ts_x_coherence", "4.4",
            "the shorter-Ts model sometimes has higher coherence, such as in x",
            lambda r: judge_extreme(r, "dt_0.5ms", ("dt_0.5ms", "default"),
                                    [("fore_aft", s, "x") for s in names.RESPONSE_SEGMENTS],
                                    what="coherence", need="any")),
    # Sec 5.3
    Finding("ts_z_gains", "5.3",
            "vertical: models of all time steps fit the experiment well in z gains",
            lambda r: judge_head_z_range(r, list(TIMESTEPS))),
    Finding("ts_z_coherence", "5.3",
            "vertical: z coherences are high for all time steps",
            lambda r: judge_high_coherence(r, TIMESTEPS)),
    Finding("ts_yaw_coherence", "5.3",
            "vertical: the 1 ms model has the lowest yaw coherences (head, pelvis)", _ts_yaw),
    # Sec 6.3
    Finding("ts_lateral_difference", "5.2, 6.3",
            "lateral: the 1 ms model differs strongly from the 0.2 ms one",
            lambda r: judge_agree(r, "default", "dt_0.2ms", ["lateral"], LARGE,
                                  expect_same=False)),
    Finding("ts_converged", "6.3",
            "time steps of 0.2 ms and shorter converge to the same result (lateral)",
            lambda r: judge_agree(r, "dt_0.2ms", "dt_0.1ms", ["lateral"], SAME,
                                  expect_same=True)),
    Finding("ts_not_more_accurate", "6.3, 7.1",
            "a shorter time step is not more accurate", judge_timestep_accuracy),
    # Sec 6.4
    Finding("geometry_small_difference", "6.4",
            "new geometry, old geometry (single backrest) and no-waist do not differ much in "
            "gains (no-waist z aside)",
            lambda r: judge_geometry_difference(r)),
    Finding("no_waist_z", "6.4",
            "the no-waist model fits the z gains badly (differs from the default, which fits)",
            lambda r: judge_agree(r, "no_waist", "default", ["vertical"], LARGE,
                                  expect_same=False)),
    Finding("single_lowest_coherence", "6.4",
            "the old geometry (single backrest) has the lowest coherence",
            lambda r: judge_extreme(r, "single", SEC64, required_channels(names.MOTIONS),
                                    what="coherence", highest=False)),
    Finding("no_waist_coherence", "6.4",
            "the no-waist model has the highest coherences of all segments in vertical motion",
            lambda r: judge_extreme(r, "no_waist", SEC64,
                                    [("vertical", s, "z") for s in names.RESPONSE_SEGMENTS],
                                    what="coherence")),
    # Sec 6.5
    Finding("asymmetry", "6.5",
            "lateral, roll and yaw motion occur in fore-aft seat motion (asymmetry)",
            judge_asymmetry),
    # Sec 6.6
    Finding("trunk_y_drop", "6.6",
            "lateral: the trunk y gain starts to drop at 1.5 Hz (the experiment's rises)",
            judge_trunk_y_drop),
    Finding("pelvis_roll_yaw_low", "6.6",
            "lateral: roll and yaw gains of the pelvis are lower than the experiment's",
            judge_not_checkable([("lateral", "pelvis", "roll"), ("lateral", "pelvis", "yaw")],
                                EXPERIMENT)),
)


def coherence_range(results: Results):
    """((lowest, where), (highest, where)) band-mean coherence of the required gains over all
    simulated variants; None without results."""
    vals = []
    for v, by_motion in results.items():
        for mo, s in by_motion.items():
            if s.diverged:
                continue
            for dof in names.REQUIRED_DOFS[mo]:
                for seg in names.RESPONSE_SEGMENTS:
                    where = f"{variant_label(v)}, {mo.replace('_', '-')} {seg} {dof}"
                    vals.append((s.mean(seg, dof, BAND, "coherence"), where))
    if not vals:
        return None
    return min(vals), max(vals)


def evaluate_findings(results: Results, findings: Sequence[Finding] = FINDINGS) -> list[dict]:
    """One row per finding: key, section, claim, verdict, measured, why."""
    rows = []
    for f in findings:
        v = f.judge(results)
        rows.append(dict(key=f.key, section=f.section, claim=f.claim, verdict=v.verdict,
                         measured=v.measured, why=v.why))
    return rows


# --- Issue 19's plausibility table ---------------------------------------------------------

def plausibility(results: Results, variant: str = "default") -> dict:
    """Issue 19's table at the variant: per motion the excited-axis gain at 0.5 Hz and the
    peak (gain, Hz) of pelvis/trunk/head, and the three checks."""
    rows, checks = [], []
    for mo in names.MOTIONS:
        s = get_spectrum(results, variant, mo)
        if s is None:
            continue
        dof = names.motion_axis_letter(mo)
        low = {seg: s.at(seg, dof, LOW_FREQ) for seg in names.RESPONSE_SEGMENTS}
        peaks = {seg: s.peak(seg, dof) for seg in names.RESPONSE_SEGMENTS}
        rows.append(dict(motion=mo, dof=dof, low=low, peaks=peaks))
        checks.append((f"{mo.replace('_', '-')}: every {dof} peak <= {PEAK_MAX}",
                       all(p[0] <= PEAK_MAX for p in peaks.values())))
        checks.append((f"{mo.replace('_', '-')}: {dof} gains at {LOW_FREQ} Hz within "
                       f"{LOW_FREQ_TOL:.0%} of 1", all(abs(x - 1) <= LOW_FREQ_TOL
                                                       for x in low.values())))
        if mo == "vertical":
            checks.append((f"vertical: head and trunk z peaks in {VERTICAL_PEAK_HZ[0]}-"
                           f"{VERTICAL_PEAK_HZ[1]} Hz",
                           all(VERTICAL_PEAK_HZ[0] <= peaks[seg][1] <= VERTICAL_PEAK_HZ[1]
                               for seg in ("head", "trunk"))))
    return dict(rows=rows, checks=checks)


def backrest_summary(outputs: Sequence[dict]) -> list[dict]:
    rows = []
    for o in outputs:
        f = o.get("forces")
        row = dict(params=o["params"], motion=o.get("motion", "fore_aft"),
                   settled_lower=float(o["settled_force"][0]),
                   settled_upper=float(o["settled_force"][1]), settle_time=o["settle_time"])
        if f is None or len(f) == 0:
            row.update(diverged=True)
        else:
            row.update(diverged=False, mean=f.mean(axis=0), min=f.min(axis=0),
                       fraction=(f > 0).mean(axis=0), samples=len(f))
        rows.append(row)
    return rows
