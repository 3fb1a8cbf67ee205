"""Recovery study: can the fit find parameters that are known?

N hidden parameter sets are drawn inside the Table 3-5 bounds (uniform in the log coordinates
u of the free parameters, 10 % of each range inside both ends; the other parameters keep the
start set's values). Each becomes a SYNTHETIC reference: the model's gains at the hidden set,
simulated with its own excitation seed (signal seed + 10 (k + 1)) and its own multiplicative
noise draw, all N in one batch of a batched backend (`synthetic_references`); a hidden set whose
simulation diverges is dropped (and logged). Each reference is then fitted from the same
start by Levenberg-Marquardt in u on the criterion's weighted residuals (residuals.py), every
iteration's central-difference Jacobians of all N fits in one simulation batch (on a GPU the N
fits cost about what one does). At each fitted point the Gauss-Newton intervals (information.py)
are the prediction; the study reports, per fit and parameter, hidden and recovered values, the
error in Table 3-5 grid steps and in %, and whether the predicted 95 % interval covers the
hidden value. Coverage near 95 % means the intervals can be trusted for that design.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np
import pandas as pd

from mjx_shm.criterion import reference as reference_lib
from mjx_shm.identify import information, jacobian, residuals as residuals_lib
from mjx_shm.identify.space import LogSpace
from mjx_shm.search import evaluate, objective
from mjx_shm.simulate.backend import resolve_backend
from mjx_shm.simulate.settings import SimSettings
from mjx_shm.simulate.simulation import Simulation, judged
from mjx_shm.simulate import rollout
from mjx_shm.simulate.backend import make_backend

log = logging.getLogger(__name__)

SEED_STRIDE = 10          # hidden set k's excitation: signal_seed + SEED_STRIDE * (k + 1)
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
    """

    n: int = 8
    noise: float = 0.05
    seed: int = 0
    iterations: int = 6
    step: float = jacobian.STEP
    margin: float = 0.1
    same_excitation: bool = False

    def __post_init__(self):
        if self.n < 1 or self.iterations < 0 or self.noise < 0 or self.step <= 0:
            raise ValueError(f"RecoverySettings: n >= 1, iterations >= 0, noise >= 0 and "
                             f"step > 0 needed, got {self}")


def hidden_references(settings: SimSettings, space: LogSpace, base, rs: RecoverySettings,
                      motions, criterion: str, band=evaluate.BAND, g_ref=None):
    """(u_hidden (N', P), layouts, references) of the hidden sets whose simulations did not
    diverge (N' <= N; a diverged one has no reference and is dropped, and logged)."""
    rng = np.random.default_rng(rs.seed)
    u_hidden = space.draw(rng, rs.n, rs.margin)                         # (N, P)
    thetas = space.embed(u_hidden, base)                                # (N, 32)
    seeds = [settings.signal_seed + (0 if rs.same_excitation else SEED_STRIDE * (k + 1))
             for k in range(rs.n)]
    refs = synthetic_references(settings, thetas, motions, rs.noise,
                                [rs.seed + k for k in range(rs.n)], seeds)
    keep = [k for k, r in enumerate(refs) if r is not None]
    if len(keep) < rs.n:
        log.warning("recovery: %d of %d hidden sets diverged and are dropped", rs.n - len(keep),
                    rs.n)
    freqs = evaluate.welch_for(settings).freqs()
    layouts = [residuals_lib.layout(refs[k], freqs, motions, criterion, band, g_ref) for k in keep]
    return u_hidden[keep], layouts, [refs[k] for k in keep]


def synthetic_references(settings: SimSettings, thetas, motions, noise: float, noise_seeds,
                         signal_seeds) -> list:
    """SYNTHETIC references of N sets, all simulated in ONE backend batch: set k with the
    random vibration of `signal_seeds[k]` (fixed-length settle), its gains times
    (1 + noise N(0, 1)) drawn with `noise_seeds[k]` (`evaluate.noisy_gains_table`).
    None for a set that diverged. With the MuJoCo C backend: in this process, one after
    another (`objective.synthetic_reference`, the same engine and settle)."""
    if resolve_backend(settings.backend, settings.devices) == "mujoco":
        # MuJoCo C in this process, one set after another: no worker pool to start (the
        # pool's start-up costs more than a few short references on a CPU).
        return [_in_process_reference(dataclasses.replace(settings, signal_seed=s), theta,
                                      motions, noise, n) for theta, n, s
                in zip(thetas, noise_seeds, signal_seeds)]
    fixed = jacobian.FixedSettleSettings(**dataclasses.asdict(settings))
    backend = make_backend(settings.backend, fixed.sim_config())
    signals, rows, which = [], [], []
    for theta, seed in zip(thetas, signal_seeds):
        s_k = dataclasses.replace(settings, signal_seed=seed)
        for m in motions:
            rows.append(theta)
            which.append(len(signals))
            signals.append(s_k.signal(m))
    try:
        batch = backend.simulate(np.stack(rows), signals, np.asarray(which))
    finally:
        backend.close()
    substeps = fixed.sim_config().substeps
    welch = evaluate.welch_for(settings)
    out = []
    for k, theta in enumerate(thetas):
        resp = {}
        for j, m in enumerate(motions):
            i = k * len(motions) + j
            t_rec, plat = rollout.signal_record(signals[i], substeps)
            resp[m] = judged(m, theta[None], rollout.Responses(
                time=t_rec, platform=plat, segments=batch.segments[i:i + 1],
                diverged=batch.diverged[i:i + 1], settle_time=batch.settle_time[i:i + 1]),
                None if batch.warnings is None else batch.warnings[i:i + 1])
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


def _in_process_reference(settings, theta, motions, noise, seed):
    try:
        return objective.synthetic_reference(settings, theta, motions, noise=noise, seed=seed)
    except ValueError as err:                  # the hidden set diverged
        log.warning("recovery: %s", err)
        return None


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
    """One row per fit and parameter: hidden, recovered, errors, predicted interval, covered.
    A failed fit (analysis None) has its rows with failed = True and no interval."""
    rows = []
    for k, (uh, uf, an) in enumerate(zip(u_hidden, u_fit, analyses)):
        th, tf = space.to_theta(uh), space.to_theta(uf)
        if an is None:
            rows += [{"fit": k, "param": name, "hidden": th[i], "recovered": tf[i],
                      "failed": True, "synthetic": True} for i, name in enumerate(space.names)]
            continue
        for i, name in enumerate(space.names):
            half = information.Z95 * an.se[i]
            rows.append({
                "fit": k, "param": name, "hidden": th[i], "recovered": tf[i],
                "error_grid_steps": (tf[i] - th[i]) / space.step[i],
                "error_pct": 100.0 * (tf[i] - th[i]) / th[i] if th[i] != 0 else np.nan,
                "error_u": uf[i] - uh[i], "se_u": an.se[i],
                "ci95_lower": an.lower[i], "ci95_upper": an.upper[i],
                "covered": bool(abs(uf[i] - uh[i]) <= half), "label": an.label[i],
                "failed": False, "synthetic": True})
    return pd.DataFrame(rows)


def coverage(table: pd.DataFrame) -> pd.DataFrame:
    """Per parameter and overall: fraction of fits whose 95 % interval covers the hidden value
    (failed fits left out)."""
    table = table[~table["failed"].astype(bool)]
    per = table.groupby("param", sort=False)["covered"].agg(["mean", "size"]).reset_index()
    per.columns = ["param", "coverage", "fits"]
    total = pd.DataFrame({"param": ["all"], "coverage": [table["covered"].mean()],
                          "fits": [len(table)]})
    out = pd.concat([per, total], ignore_index=True)
    if "converged" in table:           # the same among the fits that reached the minimum
        conv = table[table["converged"].astype(bool)]
        out["coverage_converged"] = [conv[conv["param"] == p]["covered"].mean() if p != "all"
                                     else conv["covered"].mean() for p in out["param"]]
        out["fits_converged"] = [int((conv["param"] == p).sum()) if p != "all" else len(conv)
                                 for p in out["param"]]
    return out


def recovery_study(settings: SimSettings, space: LogSpace, base, rs: RecoverySettings,
                   motions, criterion: str = "new", band=evaluate.BAND, g_ref=None,
                   simulation: Simulation | None = None) -> dict:
    """The whole study (module docstring). Returns {"table", "coverage", "history", "wall_s"}."""
    t0 = time.perf_counter()
    u_hidden, layouts, _ = hidden_references(settings, space, base, rs, motions, criterion,
                                             band, g_ref)
    t_ref = time.perf_counter() - t0
    sim = simulation if simulation is not None else jacobian.fixed_settle_simulation(settings)
    try:
        fn = grouped_residuals(sim, layouts, space, base)
        n = len(layouts)
        if n == 0:
            raise ValueError("recovery: every hidden set diverged")
        u_start = np.repeat(space.to_u(space.clip_theta(space.free_of(base)))[None], n, 0)
        u_fit, r, jac, history, failed = fit_many(fn, fn, space, u_start, rs.iterations, rs.step)
        r_hidden, _ = fn(u_hidden)                       # (N, R): did a fit find the minimum?
    finally:
        if simulation is None:
            sim.close()
    analyses = [None if failed[k] else information.analyse(jac[k], r[k], space, u_fit[k])
                for k in range(n)]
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
    log.info("recovery: %d fits in %.0f s (references %.0f s); coverage of 95 %% intervals %.2f",
             n, wall, t_ref, float(cov["coverage"].iloc[-1]))
    return {"table": table, "coverage": cov, "history": history, "wall_s": wall,
            "reference_s": t_ref, "n_dropped": rs.n - n, "n_failed": int(failed.sum())}
