"""The identifiability analysis at one parameter set, written to a folder.

`identify_at` simulates the residuals and their Jacobian at theta (central differences, and
autodiff when asked), runs the Gauss-Newton analysis and writes:

  identify.parquet              one row per free parameter: value, se in u (and its noise and
                                excitation parts, the noise-only se), 95 % interval, label
  identify_excitation.parquet   the excitation term's draws: signal seed, sums of squares
  identify_eigen.parquet        eigenvalues and eigenvectors of J^T J / sigma^2
  identify_correlation.parquet  correlation matrix (long: param, other, correlation)
  identify_sensitivity.parquet  rms |dr/du| per parameter and channel (motion/segment/dof)
  identify_jacobians.parquet    autodiff against central differences per parameter (if run)
  recovery.parquet, recovery_coverage.parquet   a recovery study (if run)
  identify_report.md            the report section; plots/identify_*.png

Every table carries parquet metadata `synthetic` (true when the reference is) and a
`reference` column saying SYNTHETIC or measured.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import numpy as np
import pandas as pd

from mjx_shm import files
from mjx_shm.criterion import reference as reference_lib
from mjx_shm.identify import excitation as excitation_lib, figures, information
from mjx_shm.identify import jacobian as jacobian_lib, recovery as recovery_lib
from mjx_shm.criterion import residuals as residuals_lib
from mjx_shm.search.space import LogSpace
from mjx_shm.model import names
from mjx_shm.response import table as table_lib
from mjx_shm.search import evaluate
from mjx_shm.simulate.settings import SimSettings

log = logging.getLogger(__name__)

SUMMARY = "identify.parquet"
REPORT = "identify_report.md"
PLOTS = "plots"
JACOBIAN_MODES = ("central", "autodiff", "both")
SIGMA_SOURCES = ("residuals", "coherence")


@dataclasses.dataclass(frozen=True)
class IdentifySettings:
    """What `identify_at` computes.

    Attributes:
      params: free parameters (thesis names).
      motions: seat motions whose residuals enter.
      criterion: "new" or "original" (the residual weighting, residuals.py); g_ref: Eq 3.2.
      jacobian: "central", "autodiff" (forward mode through MJX) or "both" (and compare).
      step: central-difference step in u.
      sigma: "residuals" (RSS / (R - P)) or "coherence" (from the reference's coherence).
      excitation_draws: M draws of the excitation term (excitation.py); None: auto (8 where
        the reference's excitation differs from the model's, 0 where it is the same).
      recovery: a `RecoverySettings`, or None for no recovery study.
      interval_scale: calibration factor (>= 1) on the intervals' half widths and labels
        (`information.analyse`; a recovery study's calibration.json), 1: uncalibrated.
    """

    params: tuple[str, ...]
    motions: tuple[str, ...] = names.MOTIONS
    criterion: str = "new"
    g_ref: float | None = None
    jacobian: str = "central"
    step: float = jacobian_lib.STEP
    sigma: str = "residuals"
    excitation_draws: int | None = None
    recovery: recovery_lib.RecoverySettings | None = None
    interval_scale: float = 1.0

    def __post_init__(self):
        if not (np.isfinite(self.interval_scale) and self.interval_scale >= 1.0):
            raise ValueError(f"interval_scale must be a finite number >= 1, got "
                             f"{self.interval_scale!r}")
        if self.jacobian not in JACOBIAN_MODES:
            raise ValueError(f"jacobian must be one of {', '.join(JACOBIAN_MODES)}, "
                             f"got {self.jacobian!r}")
        if self.sigma not in SIGMA_SOURCES:
            raise ValueError(f"sigma must be one of {', '.join(SIGMA_SOURCES)}, got {self.sigma!r}")
        if not self.params:
            raise ValueError("identify: no free parameters")
        if self.excitation_draws is not None and self.excitation_draws < 0:
            raise ValueError(f"excitation_draws must be >= 0 or None (auto), got "
                             f"{self.excitation_draws}")
        bad = [m for m in self.motions if m not in names.MOTIONS]
        if bad or not self.motions:
            raise ValueError(f"unknown motion(s) {bad}; valid: {', '.join(names.MOTIONS)}")


def n_welch_segments(settings: SimSettings) -> int:
    """Welch segments of one record (for the coherence-based noise level)."""
    w = evaluate.welch_for(settings)
    n = int(round(settings.duration * settings.sample_rate))
    return max(1, 1 + (n - w.nperseg) // (w.nperseg - w.noverlap))


def sensitivity_table(lay: residuals_lib.ResidualLayout, jac: np.ndarray,
                      space: LogSpace) -> pd.DataFrame:
    """rms over frequency of dr/du per parameter and channel motion/segment/dof."""
    ch = lay.channels
    key = ch["motion"] + "/" + ch["segment"] + "/" + ch["dof"]
    rows = []
    for name, col in zip(space.names, jac.T):
        df = pd.DataFrame({"channel": key, "j": col})
        agg = df.groupby("channel", sort=False)["j"].apply(lambda x: float(np.sqrt(np.mean(x**2))))
        rows += [{"param": name, "channel": c, "rms_sensitivity": v} for c, v in agg.items()]
    return pd.DataFrame(rows)


def _write(df: pd.DataFrame, path: Path, synthetic: bool, meta: dict | None = None) -> Path:
    df = df.copy()
    df["reference"] = "SYNTHETIC" if synthetic else "measured"
    table_lib.write_table(df, path, {"synthetic": str(synthetic).lower(), **(meta or {})})
    return path


def check_set(sim, theta, motions, label: str = "this parameter set", space=None) -> None:
    """Refuses a parameter set that itself diverges in any of `motions` (one row per motion
    on `sim`, the analysis's simulation; the rows are remembered, so the Jacobian's batch
    reuses them): a diverged set has no Jacobian, whatever the step.

    Args:
      sim: a `Simulation` (`jacobian.fixed_settle_simulation`).
      theta: (32,); with `space`, the set as the analysis's log coordinates give it back
        (`LogSpace.embed` of its own free values: the same bytes as the Jacobian's centre).
      label: how the message names the set.

    Raises:
      ValueError: naming the set, the motion and the reason.
    """
    theta = np.asarray(theta, dtype=float)
    centre = (space.embed(space.to_u(space.free_of(theta))[None], theta) if space is not None
              else theta[None])
    for m, r in zip(motions, sim.run_many([(m, centre) for m in motions])):
        if r.diverged[0]:
            why = (r.reasons or (None,))[0] or "flagged by the simulation"
            raise ValueError(f"identify: {label} itself diverges ({m} motion: {why}); a "
                             f"diverged set has no Jacobian: analyse another set (--params)")


def identify_at(settings: SimSettings, reference: reference_lib.Reference, theta,
                ids: IdentifySettings, out: str | Path, band=evaluate.BAND,
                base_recovery=None, label: str = "this parameter set",
                simulation=None) -> dict:
    """The analysis at `theta` (32,) against `reference`, written to `out` (module docstring).

    base_recovery: (32,) start and fixed values of the recovery fits (default: theta).
    label: how messages name `theta` (e.g. "params.yaml").
    simulation: the analysis's `jacobian.fixed_settle_simulation(settings)`, kept open (None:
      one of its own, closed at the end).
    Raises ValueError, before anything is written, where `theta` itself diverges (no
    Jacobian exists there), and apart from that where a perturbed simulation of the
    central differences diverged (a smaller `step` may do).
    Returns {"analysis": Identifiability, "summary": DataFrame, "compare": DataFrame or None,
    "recovery": dict or None, "excitation": {"draws", "scale", "why", "relation", "seeds",
    "table"}, "wall_s": {...}}.
    """
    out = Path(out)
    if settings.ensemble > 1:      # autodiff runs one MJX rollout per motion: long records
        log.info("identify: long records of %g s, not the sweep's ensemble of %d records "
                 "(docs/identify.md)", settings.duration, settings.ensemble)
    settings = settings.long_record()
    theta = np.asarray(theta, dtype=float)
    space = LogSpace.of(ids.params)
    synthetic = bool(reference.synthetic)
    freqs = evaluate.welch_for(settings).freqs()
    lay = residuals_lib.layout(reference, freqs, ids.motions, ids.criterion, band, ids.g_ref)
    u0 = space.to_u(space.free_of(theta))
    wall, cmp = {}, None
    t0 = time.perf_counter()
    sim = simulation or jacobian_lib.fixed_settle_simulation(settings)
    log.info("identify: simulation backend %s, %d residuals, %d free parameters", sim.backend,
             lay.size, space.size)
    try:
        check_set(sim, theta, lay.motions, label, space)
        fn = jacobian_lib.simulated_residuals(sim, lay, space, theta)
        j_ad = None
        if ids.jacobian in ("central", "both"):
            r0, jac, div = jacobian_lib.central_difference(fn, u0, ids.step)
            if div:
                raise ValueError(f"identify: a perturbed simulation (u +- {ids.step:g} in log "
                                 f"space) diverged although {label} itself does not; try a "
                                 f"smaller step (--step, identify.step)")
            wall["central_s"] = time.perf_counter() - t0
        if ids.jacobian in ("autodiff", "both"):
            t1 = time.perf_counter()
            r_ad, j_ad = jacobian_lib.autodiff_jacobian(settings, lay, space, theta, u0)
            wall["autodiff_s"] = time.perf_counter() - t1
            if ids.jacobian == "autodiff":
                r0, jac = r_ad, j_ad
        if j_ad is not None and ids.jacobian == "both":
            cmp = jacobian_lib.compare(j_ad, jac, space)
            bad = cmp[~cmp["agree"]]
            if len(bad):
                log.warning("identify: autodiff and central differences disagree by more than "
                            "%g (relative) for %s", jacobian_lib.AGREE_RTOL,
                            ", ".join(f"{p} ({d:.2g})" for p, d in zip(bad["param"],
                                                                        bad["rel_diff"])))
        t1 = time.perf_counter()
        relation = excitation_lib.reference_relation(reference, settings)
        n_draws, scale, why = excitation_lib.resolve(ids.excitation_draws, relation)
        log.info("identify: excitation term %s", why)
        draws = None
        if n_draws:
            draws = excitation_lib.draw_differences(
                sim, [lay], space, theta, u0[None],
                [excitation_lib.draw_seeds(settings.signal_seed, n_draws)], scale)[0]
            if draws is None:
                raise ValueError("identify: the model diverged at this parameter set")
            wall["excitation_s"] = time.perf_counter() - t1
        rec = None
        if ids.recovery is not None:
            base = theta if base_recovery is None else np.asarray(base_recovery, dtype=float)
            rec = recovery_lib.recovery_study(settings, space, base, ids.recovery, ids.motions,
                                              ids.criterion, band, ids.g_ref, simulation=sim)
    finally:
        if simulation is None:
            sim.close()
    sigma = (residuals_lib.coherence_sigma(lay, n_welch_segments(settings))
             if ids.sigma == "coherence" else None)
    if ids.sigma == "coherence" and sigma is None:
        log.warning("identify: the reference has no coherence; noise from the residuals")
    an = information.analyse(jac, r0, space, u0, sigma,
                             excitation=None if draws is None else draws.excitation,
                             interval_scale=ids.interval_scale)
    summary = an.table()
    summary["criterion"] = ids.criterion
    summary["sigma"] = an.sigma
    summary["sigma_noise"] = an.sigma_noise
    summary["residuals"] = lay.size
    summary["excitation_scale"] = an.excitation_scale
    out.mkdir(parents=True, exist_ok=True)
    _write(summary, out / SUMMARY, synthetic, {"params": label})
    exc_table = None
    if draws is not None:
        exc_table = excitation_lib.excitation_table(draws, jac)
        _write(exc_table, out / "identify_excitation.parquet", synthetic)
    _write(an.eigen_table(), out / "identify_eigen.parquet", synthetic)
    corr = pd.DataFrame([{"param": a, "other": b, "correlation": an.correlation[i, j]}
                         for i, a in enumerate(space.names) for j, b in enumerate(space.names)])
    _write(corr, out / "identify_correlation.parquet", synthetic)
    sens = sensitivity_table(lay, jac, space)
    _write(sens, out / "identify_sensitivity.parquet", synthetic)
    plots = out / PLOTS
    figures.sensitivity_map(sens, plots / "identify_sensitivity.png", synthetic)
    figures.correlation_matrix(space.names, an.correlation, plots / "identify_correlation.png",
                               synthetic)
    figures.interval_bars(summary, space.lower, space.upper, plots / "identify_intervals.png",
                          synthetic)
    if cmp is not None:
        _write(cmp, out / "identify_jacobians.parquet", synthetic)
    if rec is not None:
        _write(rec["table"], out / "recovery.parquet", True)
        _write(rec["coverage"], out / "recovery_coverage.parquet", True)
        _write(rec["history"], out / "recovery_history.parquet", True)
        figures.recovery_scatter(rec["table"], plots / "identify_recovery.png")
        wall["recovery_s"] = rec["wall_s"]
    wall["total_s"] = time.perf_counter() - t0
    exc = {"draws": n_draws, "scale": scale, "why": why, "relation": relation,
           "seeds": () if draws is None else draws.seeds, "table": exc_table}
    text = "\n".join(report_lines(an, summary, cmp, rec, synthetic, ids, wall, exc,
                                  label)) + "\n"
    files.atomic_write(out / REPORT, lambda tmp: tmp.write_text(text))
    log.info("identify: %d parameters, %d residuals, sigma %.3g: %s -> %s", space.size, lay.size,
             an.sigma, ", ".join(f"{lab}: {list(summary['label']).count(lab)}"
                                 for lab in information.LABELS), out)
    return {"analysis": an, "summary": summary, "compare": cmp, "recovery": rec,
            "excitation": exc, "wall_s": wall}


def _g(x) -> str:
    return f"{x:.4g}" if np.isfinite(x) else "inf"


def _share(an) -> float:
    """The excitation term's part of the total variance, tr(C_exc) / tr(C) over the
    parameters with a finite se (nan where there are none)."""
    ok = np.isfinite(an.se)
    total = float(np.sum(an.se[ok]**2))
    return float(np.sum(an.se_excitation[ok]**2)) / total if total > 0 else np.nan


def excitation_line(an, exc: dict | None) -> str:
    """One sentence: the excitation term's draws and how much of the variance it is."""
    if exc is None or not an.excitation_draws:
        why = "off" if exc is None else exc["why"]
        return f"Excitation term: {why}; the intervals are the noise-only ones."
    share = an.excitation_share
    per = ", ".join(f"{n} {v:.0%}" for n, v in zip(an.names, share) if np.isfinite(v))
    return (f"Excitation term: {exc['why']} (signal seeds {', '.join(map(str, exc['seeds']))})"
            f"; it is {_share(an):.0%} of the variance ({per}); the noise left beside it, "
            f"sigma_n, is {an.sigma_noise:.4g} (sigma of the whole RSS {an.sigma:.4g}).")


def calibration_line(an) -> str:
    """Whether the intervals are calibrated (information.py, "Calibration")."""
    if an.interval_scale == 1.0:
        return ("Intervals: linearised and uncalibrated; a recovery study of this sweep "
                "(`mjx-shm recover`) measures their coverage and the factor that calibrates "
                "them (`identify: {calibration: .../calibration.json}`).")
    return (f"Intervals: calibrated, every half width times {an.interval_scale:.3g} (a recovery "
            f"study's calibration.json), and the labels follow the scaled widths.")


def report_lines(an, summary, cmp, rec, synthetic: bool, ids: IdentifySettings, wall,
                 exc: dict | None = None, label: str | None = None) -> list[str]:
    """The markdown section (also embedded in a sweep's report.md); `label` names the set."""
    tag = " (SYNTHETIC reference)" if synthetic else ""
    named = f" ({label})" if label else ""
    md = [f"## Identifiability{tag}", "",
          f"Gauss-Newton analysis at the parameter set below{named}, {ids.criterion} criterion's "
          f"weighted residuals ({int(summary['residuals'].iloc[0])} of them over "
          f"{', '.join(ids.motions)}), Jacobian by {ids.jacobian} in u = log(theta + offset) "
          f"(docs/identify.md); noise sigma {an.sigma:.4g} from the {ids.sigma}. The intervals "
          f"include the excitation term where it is on. Labels: "
          f"determined if the 95 % interval is within a factor 2 (1.96 se_u < log 2), weakly "
          f"if within a factor 10, else not determined.", "", excitation_line(an, exc), "",
          calibration_line(an), "",
          "| parameter | value | se (log) | se, noise only | 95 % interval | label |",
          "|---|---|---|---|---|---|"]
    md += [f"| {r.param} | {r.value:.4g} | {_g(r.se_u)} | {_g(r.se_u_noise_only)} | "
           f"{r.ci95_lower:.4g} - {r.ci95_upper:.4g} | {r.label} |"
           for r in summary.itertuples()]
    md += ["", "Eigenvalues of the information matrix (largest first; noise only): "
           + ", ".join(f"{v:.3g}" for v in an.eigvals) + ".", "",
           f"![sensitivity]({PLOTS}/identify_sensitivity.png)",
           f"![correlation]({PLOTS}/identify_correlation.png)",
           f"![intervals]({PLOTS}/identify_intervals.png)", ""]
    if cmp is not None:
        md += [f"Autodiff (forward mode, MJX) against central differences (step {ids.step:g}): "
               f"agreement within {jacobian_lib.AGREE_RTOL:g} relative for "
               f"{int(cmp['agree'].sum())} of {len(cmp)} parameters.", "",
               "| parameter | relative difference | agree |", "|---|---|---|"]
        md += [f"| {r.param} | {r.rel_diff:.3g} | {'yes' if r.agree else 'NO'} |"
               for r in cmp.itertuples()]
        md.append("")
    if rec is not None:
        cov = rec["coverage"]
        excitation = ("all with the fit's own excitation" if ids.recovery.same_excitation
                      else "each with its own excitation")
        md += ["### Recovery study (SYNTHETIC references)", "",
               f"{ids.recovery.n} hidden sets, noise {ids.recovery.noise:g}, "
               f"{excitation}, "
               f"{ids.recovery.iterations} Levenberg-Marquardt iterations each, "
               f"{rec['wall_s']:.0f} s; {rec['n_dropped']} hidden sets dropped (their "
               f"simulation diverged), {rec['n_failed']} fits failed (a Jacobian simulation "
               f"diverged). Excitation term at each fitted point: {rec['excitation'][2]}. "
               f"Coverage of the predicted 95 % intervals (a fit's interval covers the hidden "
               f"value), with the excitation term and, for the same fits, without it (noise "
               f"only); rms of error / se (1 for right intervals):", "",
               "| parameter | coverage | noise only | fits | rms error/se | noise only | "
               "coverage, converged fits | converged fits | median abs error (grid steps) |",
               "|---|---|---|---|---|---|---|---|---|"]
        t = rec["table"]
        for r in cov.itertuples():
            sub = t[~t["failed"].astype(bool)]
            sub = sub if r.param == "all" else sub[sub["param"] == r.param]
            md.append(f"| {r.param} | {r.coverage:.2f} | {r.coverage_noise_only:.2f} | "
                      f"{r.fits} | {r.rms_z:.2f} | {r.rms_z_noise_only:.2f} | "
                      f"{r.coverage_converged:.2f} | {r.fits_converged} | "
                      f"{np.nanmedian(np.abs(sub['error_grid_steps'])):.3g} |")
        md += ["", "A fit counts as converged when its sum of squares is at most the hidden "
               "set's own (x 1.001): short of that it stopped in a local minimum or ran out of "
               "iterations, and its interval describes a point that is not the fit's answer."]
        md += ["", f"![recovery]({PLOTS}/identify_recovery.png)", ""]
    md += ["Wall time: " + ", ".join(f"{k} {v:.0f} s" for k, v in wall.items()) + ".", ""]
    return md
