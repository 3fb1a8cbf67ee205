"""Recovery study: can the fit find parameters that are known?

N hidden parameter sets are drawn inside the Table 3-5 bounds (uniform in the log coordinates
u of the free parameters, 10 % of each range inside both ends; the other parameters keep the
start set's values). Each becomes a SYNTHETIC reference: the model's gains at the hidden set,
simulated with its own excitation seed (signal seed + 10 (k + 1)) and its own multiplicative
noise draw, all N in one batch of the fits' own simulation (`synthetic_references`); a hidden
set whose simulation diverges is dropped (and logged). Each reference is then fitted from the
same start by Levenberg-Marquardt in u on the criterion's weighted residuals (residuals.py), every
iteration's central-difference Jacobians of all N fits in one simulation batch (on a GPU the N
fits cost about what one does). At each fitted point the Gauss-Newton intervals (information.py)
are the prediction; the study reports, per fit and parameter, hidden and recovered values, the
error in Table 3-5 grid steps and in %, and whether the predicted 95 % interval covers the
hidden value. Coverage near 95 % means the intervals can be trusted for that design.

The intervals include the excitation term (information.py, excitation.py): at each fitted
point the model is simulated with M other excitation seeds (`RecoverySettings.excitation_draws`,
auto: 8, or none with `same_excitation`), all N x M x motions rows in one batch; fit k's draws
use seeds signal_seed + 5 + 10 j for j = (k + 1) M, ..., (k + 2) M - 1 (never a reference's
signal_seed + 10 (k + 1), nor the draws of another fit or of the analysis at the sweep's
result). The table keeps the noise-only intervals of the same fits beside them
(`se_u_noise_only`, `covered_noise_only`).
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np
import pandas as pd

from mjx_shm.criterion import reference as reference_lib
from mjx_shm.identify import excitation as excitation_lib, information, jacobian
from mjx_shm.criterion import residuals as residuals_lib
from mjx_shm.search.space import LogSpace
from mjx_shm.search import evaluate
from mjx_shm.simulate.settings import SimSettings
from mjx_shm.simulate.simulation import Simulation

log = logging.getLogger(__name__)

SEED_STRIDE = excitation_lib.SEED_STRIDE   # hidden set k: signal_seed + SEED_STRIDE (k + 1)
LAMBDA0 = 1e-2            # Levenberg-Marquardt damping at the start (relative to diag J^T J)
CONVERGED_RTOL = 1e-3     # a fit converged if its RSS <= the hidden set's RSS x (1 + this)
MAX_STEP = 0.5            # largest change of any u in one iteration (a factor e^0.5 = 1.65)


@dataclasses.dataclass(frozen=True)
class RecoverySettings:
    """A recovery study.

    Attributes:
      n: hidden sets.
      noise: relative gain noise of the synthetic references.
      seed: draws of the hidden sets and noise seeds (set k: seed + k).
      iterations: Levenberg-Marquardt iterations per fit.
      step: central-difference step in u.
      margin: hidden sets are drawn this fraction of each u range inside the bounds.
      same_excitation: every reference with the fit's own random vibration (noise is then the
        only difference between model and reference: a check of the intervals alone).
      excitation_draws: M draws of the excitation term per fit; None: auto (8, or 0 with
        `same_excitation`, whose excitation term is 0).
    """

    n: int = 8
    noise: float = 0.05
    seed: int = 0
    iterations: int = 6
    step: float = jacobian.STEP
    margin: float = 0.1
    same_excitation: bool = False
    excitation_draws: int | None = None

    def __post_init__(self):
        if (self.n < 1 or self.iterations < 0 or self.noise < 0 or self.step <= 0
                or (self.excitation_draws is not None and self.excitation_draws < 0)):
            raise ValueError(f"RecoverySettings: n >= 1, iterations >= 0, noise >= 0, "
                             f"step > 0 and excitation_draws >= 0 needed, got {self}")

    @property
    def relation(self) -> str:
        """The references' excitation against the fits' (`excitation.RELATIONS`)."""
        return "same" if self.same_excitation else "own"


def hidden_references(sim: Simulation, space: LogSpace, base, rs: RecoverySettings,
                      motions, criterion: str, band=evaluate.BAND, g_ref=None):
    """(u_hidden (N', P), layouts, references) of the hidden sets whose simulations did not
    diverge (N' <= N; a diverged one has no reference and is dropped, and logged); `sim`:
    the fits' simulation (its settings' signal seed is the fits' excitation)."""
    settings = sim.settings
    rng = np.random.default_rng(rs.seed)
    u_hidden = space.draw(rng, rs.n, rs.margin)                         # (N, P)
    thetas = space.embed(u_hidden, base)                                # (N, 32)
    seeds = [settings.signal_seed + (0 if rs.same_excitation else SEED_STRIDE * (k + 1))
             for k in range(rs.n)]
    refs = synthetic_references(sim, thetas, motions, rs.noise,
                                [rs.seed + k for k in range(rs.n)], seeds)
    keep = [k for k, r in enumerate(refs) if r is not None]
    if len(keep) < rs.n:
        log.warning("recovery: %d of %d hidden sets diverged and are dropped", rs.n - len(keep),
                    rs.n)
    freqs = evaluate.welch_for(settings).freqs()
    layouts = [residuals_lib.layout(refs[k], freqs, motions, criterion, band, g_ref) for k in keep]
    return u_hidden[keep], layouts, [refs[k] for k in keep]


def synthetic_references(sim: Simulation, thetas, motions, noise: float, noise_seeds,
                         signal_seeds) -> list:
    """SYNTHETIC references of N sets, all simulated in ONE batch of `sim` (the fits'
    simulation, `jacobian.fixed_settle_simulation`): set k with the random vibration of
    `signal_seeds[k]` (a request with its own seed, `simulation.Request`), its gains times
    (1 + noise N(0, 1)) drawn with `noise_seeds[k]` (`evaluate.noisy_gains_table`).
    None for a set that diverged."""
    thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
    flat = sim.run_many([(m, theta[None], int(seed)) for theta, seed in zip(thetas, signal_seeds)
                         for m in motions])
    per = len(motions)
    responses = [dict(zip(motions, flat[i:i + per])) for i in range(0, len(flat), per)]
    welch = evaluate.welch_for(sim.settings)
    out = []
    for k, resp in enumerate(responses):
        try:
            df = evaluate.noisy_gains_table(resp.__getitem__, motions, welch, noise_seeds[k],
                                            noise, f"hidden set {k}")
        except ValueError as err:
            log.warning("recovery: %s", err)
            out.append(None)
            continue
        table = reference_lib.validate_reference(df.drop(columns=["source"]))
        out.append(reference_lib.Reference(
            table=table, synthetic=True,
            meta={"note": "SYNTHETIC: recovery study (mjx_shm.identify)"}))
    return out


def grouped_residuals(sim: Simulation, layouts, space: LogSpace, base):
    """u rows (N k, P), point-major (row i belongs to fit i // k) -> (residuals, diverged),
    each fit's rows against its own reference; all rows in one simulation batch."""
    motions = layouts[0].motions
    welch = evaluate.welch_for(sim.settings)

    def fn(u):
        u = np.atleast_2d(u)
        k = u.shape[0] // len(layouts)
        thetas = space.embed(u, base)
        resp = sim.run_many([(m, thetas) for m in motions])
        gains = {m: evaluate.responses_to_gains(r, welch).gain for m, r in zip(motions, resp)}
        div = np.any([np.asarray(r.diverged) for r in resp], axis=0)
        out = [lay.residuals({m: g[i * k:(i + 1) * k] for m, g in gains.items()})
               for i, lay in enumerate(layouts)]
        return np.concatenate(out), div

    return fn


def fit_many(fn_points, fn_rows, space: LogSpace, u_start, iterations: int,
             step: float = jacobian.STEP):
    """Levenberg-Marquardt of N fits at once (steps capped at MAX_STEP in u, clipped to the
    bounds; a step is taken only where it lowers the fit's sum of squares).

    Args:
      fn_points: u (N, P) -> (r (N, R), diverged (N,)), one row per fit.
      fn_rows: u rows (N k, P) -> (residuals (N k, R), diverged), for `central_difference`.
      u_start: (N, P) start points.

    Returns:
      (u (N, P), r (N, R), J (N, R, P) at u, history DataFrame: iteration, fit, rss, lambda,
      failed (N,): a fit whose Jacobian simulations diverged at its point (it stops there)).
    """
    u = space.clip_u(np.asarray(u_start, dtype=float))
    lam = np.full(u.shape[0], LAMBDA0)
    rows = []
    r, jac, div = jacobian.central_difference(fn_rows, u, step)
    bad = lambda r, jac, div: (np.asarray(div) | ~np.isfinite(r).all(1)      # noqa: E731
                               | ~np.isfinite(jac).all((1, 2)))
    failed = bad(r, jac, div)
    for it in range(iterations):
        rss = np.sum(np.where(np.isfinite(r), r, 0.0)**2, axis=1)
        rows += [{"iteration": it, "fit": i, "rss": rss[i], "lambda": lam[i]}
                 for i in range(len(u))]
        jtj = np.einsum("nrp,nrq->npq", np.nan_to_num(jac), np.nan_to_num(jac))   # (N, P, P)
        g = np.einsum("nrp,nr->np", np.nan_to_num(jac), np.nan_to_num(r))          # (N, P)
        cand = u.copy()
        for i in np.flatnonzero(~failed):
            a = jtj[i] + lam[i] * np.diag(np.maximum(np.diag(jtj[i]), 1e-12))
            du = -np.linalg.lstsq(a, g[i], rcond=None)[0]
            du *= min(1.0, MAX_STEP / max(float(np.max(np.abs(du))), 1e-300))
            cand[i] = space.clip_u(u[i] + du)
        r_c, div_c = fn_points(cand)
        better = ~failed & ~div_c & np.isfinite(r_c).all(1) & (np.sum(r_c**2, axis=1) < rss)
        u = np.where(better[:, None], cand, u)
        lam = np.where(better, lam / 3.0, lam * 4.0)
        log.info("recovery: iteration %d, %d of %d fits improved, median rss %.4g", it + 1,
                 int(better.sum()), len(u), float(np.median(np.where(better, np.sum(
                     np.nan_to_num(r_c)**2, 1), rss))))
        if better.any():
            r_new, jac_new, div_new = jacobian.central_difference(fn_rows, u, step)
            moved = better[:, None]
            r = np.where(moved, r_new, r)
            jac = np.where(moved[:, :, None], jac_new, jac)
            failed = failed | (better & bad(r_new, jac_new, div_new))
    rows += [{"iteration": iterations, "fit": i, "rss": float(np.sum(np.nan_to_num(r[i])**2)),
              "lambda": lam[i]} for i in range(len(u))]
    return u, r, jac, pd.DataFrame(rows), failed


def recovery_table(space: LogSpace, u_hidden, u_fit, analyses) -> pd.DataFrame:
    """One row per fit and parameter: hidden, recovered, errors, predicted interval, covered;
    the se's parts (`se_u_noise`, `se_u_excitation`) and the noise-only interval's se and
    coverage (`se_u_noise_only`, `covered_noise_only`). A failed fit (analysis None) has its
    rows with failed = True and no interval."""
    rows = []
    for k, (uh, uf, an) in enumerate(zip(u_hidden, u_fit, analyses)):
        th, tf = space.to_theta(uh), space.to_theta(uf)
        if an is None:
            rows += [{"fit": k, "param": name, "hidden": th[i], "recovered": tf[i],
                      "failed": True, "synthetic": True} for i, name in enumerate(space.names)]
            continue
        for i, name in enumerate(space.names):
            half = an.quantile[i] * an.se[i]
            rows.append({
                "fit": k, "param": name, "hidden": th[i], "recovered": tf[i],
                "error_grid_steps": (tf[i] - th[i]) / space.step[i],
                "error_pct": 100.0 * (tf[i] - th[i]) / th[i] if th[i] != 0 else np.nan,
                "error_u": uf[i] - uh[i], "se_u": an.se[i],
                "ci95_lower": an.lower[i], "ci95_upper": an.upper[i],
                "covered": bool(abs(uf[i] - uh[i]) <= half), "label": an.label[i],
                "se_u_noise": an.se_noise[i], "se_u_excitation": an.se_excitation[i],
                "se_u_noise_only": an.se_noise_only[i],
                "shift_u_excitation": an.excitation_shift[i],
                "covered_noise_only": bool(abs(uf[i] - uh[i])
                                           <= information.Z95 * an.se_noise_only[i]),
                "excitation_draws": an.excitation_draws, "failed": False, "synthetic": True})
    return pd.DataFrame(rows)


def coverage(table: pd.DataFrame) -> pd.DataFrame:
    """Per parameter and overall: fraction of fits whose 95 % interval covers the hidden value
    (failed fits left out), the same for the noise-only intervals, and the rms of
    error_u / se_u of both (1 where the intervals are right and the errors normal)."""
    table = table[~table["failed"].astype(bool)]
    groups = [(p, table[table["param"] == p]) for p in dict.fromkeys(table["param"])]
    groups.append(("all", table))
    rms = lambda e, se: float(np.sqrt(np.mean((e / se)**2))) if len(e) else np.nan  # noqa: E731
    rows = []
    for p, sub in groups:
        row = {"param": p, "coverage": sub["covered"].mean(), "fits": len(sub)}
        if "covered_noise_only" in sub:
            row["coverage_noise_only"] = sub["covered_noise_only"].mean()
            row["rms_z"] = rms(sub["error_u"], sub["se_u"])
            row["rms_z_noise_only"] = rms(sub["error_u"], sub["se_u_noise_only"])
        if "converged" in sub:          # the same among the fits that reached the minimum
            conv = sub[sub["converged"].astype(bool)]
            row["coverage_converged"] = conv["covered"].mean()
            row["fits_converged"] = len(conv)
            if "covered_noise_only" in conv:
                row["coverage_noise_only_converged"] = conv["covered_noise_only"].mean()
        rows.append(row)
    return pd.DataFrame(rows)


def recovery_study(settings: SimSettings, space: LogSpace, base, rs: RecoverySettings,
                   motions, criterion: str = "new", band=evaluate.BAND, g_ref=None,
                   simulation: Simulation | None = None) -> dict:
    """The whole study (module docstring). Returns {"table", "coverage", "history", "wall_s",
    "reference_s", "excitation_s", "n_dropped", "n_failed", "excitation" (M, scale, why),
    "draw_seeds" (per fit, those used)}."""
    t0 = time.perf_counter()
    sim = simulation if simulation is not None else jacobian.fixed_settle_simulation(settings)
    try:
        u_hidden, layouts, _ = hidden_references(sim, space, base, rs, motions, criterion,
                                                 band, g_ref)
        t_ref = time.perf_counter() - t0
        fn = grouped_residuals(sim, layouts, space, base)
        n = len(layouts)
        if n == 0:
            raise ValueError("recovery: every hidden set diverged")
        u_start = np.repeat(space.to_u(space.clip_theta(space.free_of(base)))[None], n, 0)
        u_fit, r, jac, history, failed = fit_many(fn, fn, space, u_start, rs.iterations, rs.step)
        r_hidden, _ = fn(u_hidden)                       # (N, R): did a fit find the minimum?
        t1 = time.perf_counter()
        n_draws, scale, why = excitation_lib.resolve(rs.excitation_draws, rs.relation)
        log.info("recovery: excitation term %s", why)
        draws = [None] * n
        ok = np.flatnonzero(~failed)
        if n_draws and len(ok):
            seeds = np.array([excitation_lib.draw_seeds(settings.signal_seed, n_draws,
                                                        first=(k + 1) * n_draws) for k in ok])
            for k, dr in zip(ok, excitation_lib.draw_differences(
                    sim, [layouts[k] for k in ok], space, base, u_fit[ok], seeds, scale)):
                draws[k] = dr
        t_exc = time.perf_counter() - t1
    finally:
        if simulation is None:
            sim.close()
    analyses = [None if failed[k] else information.analyse(
        jac[k], r[k], space, u_fit[k], excitation=None if draws[k] is None
        else draws[k].excitation) for k in range(n)]
    if failed.any():
        log.warning("recovery: %d of %d fits failed (a Jacobian simulation diverged)",
                    int(failed.sum()), n)
    table = recovery_table(space, u_hidden, u_fit, analyses)
    rss_fit, rss_hidden = np.sum(r**2, axis=1), np.sum(r_hidden**2, axis=1)          # (N,)
    table["rss_fit"] = rss_fit[table["fit"].to_numpy()]
    table["rss_hidden"] = rss_hidden[table["fit"].to_numpy()]
    # A fit whose sum of squares is above the hidden set's own stopped short of the minimum
    # (a local minimum, or too few iterations): its interval is not the question there.
    table["converged"] = table["rss_fit"] <= table["rss_hidden"] * (1.0 + CONVERGED_RTOL)
    cov = coverage(table)
    wall = time.perf_counter() - t0
    log.info("recovery: %d fits in %.0f s (references %.0f s, excitation draws %.0f s); "
             "coverage of 95 %% intervals %.2f (noise-only intervals %.2f)", n, wall, t_ref,
             t_exc, float(cov["coverage"].iloc[-1]), float(cov["coverage_noise_only"].iloc[-1]))
    return {"table": table, "coverage": cov, "history": history, "wall_s": wall,
            "reference_s": t_ref, "excitation_s": t_exc, "n_dropped": rs.n - n,
            "n_failed": int(failed.sum()), "excitation": (n_draws, scale, why),
            "draw_seeds": [None if d is None else d.seeds for d in draws]}
