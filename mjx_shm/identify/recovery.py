"""Recovery study: can the fit find parameters that are known?

N hidden parameter sets are drawn inside the Table 3-5 bounds (uniform in the log coordinates
u of the free parameters, 10 % of each range inside both ends; the other parameters keep the
start set's values). Each becomes a SYNTHETIC reference: the model's gains at the hidden set,
simulated with its own excitation seed (signal seed + 10 (k + 1)) and its own multiplicative
noise draw (`search.refine.synthetic_reference`). Each reference is then fitted from the same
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
from mjx_shm.search import evaluate, refine
from mjx_shm.search.simulation import SimSettings, Simulation, resolve_backend

log = logging.getLogger(__name__)

SEED_STRIDE = 10          # hidden set k's excitation: signal_seed + SEED_STRIDE * (k + 1)
LAMBDA0 = 1e-2            # Levenberg-Marquardt damping at the start (relative to diag J^T J)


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
    """

    n: int = 8
    noise: float = 0.05
    seed: int = 0
    iterations: int = 6
    step: float = jacobian.STEP
    margin: float = 0.1

    def __post_init__(self):
        if self.n < 1 or self.iterations < 0 or self.noise < 0 or self.step <= 0:
            raise ValueError(f"RecoverySettings: n >= 1, iterations >= 0, noise >= 0 and "
                             f"step > 0 needed, got {self}")


def hidden_references(settings: SimSettings, space: LogSpace, base, rs: RecoverySettings,
                      motions, criterion: str, band=evaluate.BAND, g_ref=None):
    """(u_hidden (N, P), layouts, references): the SYNTHETIC references of N hidden sets."""
    rng = np.random.default_rng(rs.seed)
    u_hidden = space.draw(rng, rs.n, rs.margin)                         # (N, P)
    thetas = space.embed(u_hidden, base)                                # (N, 32)
    freqs = evaluate.welch_for(settings).freqs()
    layouts, refs = [], []
    for k, theta in enumerate(thetas):
        s_k = dataclasses.replace(settings, signal_seed=settings.signal_seed + SEED_STRIDE * (k + 1))
        ref = synthetic_reference(s_k, theta, motions, rs.noise, rs.seed + k)
        refs.append(ref)
        layouts.append(residuals_lib.layout(ref, freqs, motions, criterion, band, g_ref))
    return u_hidden, layouts, refs


def synthetic_reference(settings: SimSettings, theta, motions, noise: float, seed: int
                        ) -> reference_lib.Reference:
    """SYNTHETIC reference of one set: the model's gains at `theta` (fixed-length settle) times
    (1 + noise N(0, 1)). MuJoCo C in this process where the backend is MuJoCo C
    (`refine.synthetic_reference`: no worker pool per reference); else the batched backend."""
    if resolve_backend(settings.backend, settings.devices) == "mujoco":
        return refine.synthetic_reference(settings, theta, motions, noise=noise, seed=seed)
    sim = jacobian.fixed_settle_simulation(settings)
    try:
        resp = dict(zip(motions, sim.run_many([(m, np.asarray(theta)[None]) for m in motions])))
    finally:
        sim.close()
    df = evaluate.noisy_gains_table(resp.__getitem__, motions, evaluate.welch_for(settings),
                                    seed, noise, "hidden")
    table = reference_lib.validate_reference(df.drop(columns=["source"]))
    return reference_lib.Reference(table=table, synthetic=True,
                                   meta={"note": "SYNTHETIC: recovery study (mjx_shm.identify)"})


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
    """Levenberg-Marquardt of N fits at once.

    Args:
      fn_points: u (N, P) -> (r (N, R), diverged (N,)), one row per fit.
      fn_rows: u rows (N k, P) -> (residuals (N k, R), diverged), for `central_difference`.
      u_start: (N, P) start points.

    Returns:
      (u (N, P), r (N, R), J (N, R, P) at u, history DataFrame: iteration, fit, rss, lambda).
    """
    u = space.clip_u(np.asarray(u_start, dtype=float))
    lam = np.full(u.shape[0], LAMBDA0)
    rows = []
    r, jac, div = jacobian.central_difference(fn_rows, u, step)
    for it in range(iterations):
        rss = np.nansum(r**2, axis=1)
        rows += [{"iteration": it, "fit": i, "rss": rss[i], "lambda": lam[i]}
                 for i in range(len(u))]
        jtj = np.einsum("nrp,nrq->npq", jac, jac)                       # (N, P, P)
        g = np.einsum("nrp,nr->np", jac, r)                             # (N, P)
        cand = np.empty_like(u)
        for i in range(len(u)):
            a = jtj[i] + lam[i] * np.diag(np.maximum(np.diag(jtj[i]), 1e-12))
            cand[i] = space.clip_u(u[i] - np.linalg.lstsq(a, g[i], rcond=None)[0])
        r_c, div_c = fn_points(cand)
        better = ~div_c & (np.sum(r_c**2, axis=1) < rss)
        u = np.where(better[:, None], cand, u)
        lam = np.where(better, lam / 3.0, lam * 4.0)
        log.info("recovery: iteration %d, %d of %d fits improved, median rss %.4g", it + 1,
                 int(better.sum()), len(u), float(np.median(np.where(better, np.sum(r_c**2, 1),
                                                                      rss))))
        if better.any():
            r, jac, div = jacobian.central_difference(fn_rows, u, step)
    rows += [{"iteration": iterations, "fit": i, "rss": float(np.sum(r[i]**2)),
              "lambda": lam[i]} for i in range(len(u))]
    return u, r, jac, pd.DataFrame(rows)


def recovery_table(space: LogSpace, u_hidden, u_fit, analyses) -> pd.DataFrame:
    """One row per fit and parameter: hidden, recovered, errors, predicted interval, covered."""
    rows = []
    for k, (uh, uf, an) in enumerate(zip(u_hidden, u_fit, analyses)):
        th, tf = space.to_theta(uh), space.to_theta(uf)
        for i, name in enumerate(space.names):
            half = information.Z95 * an.se[i]
            rows.append({
                "fit": k, "param": name, "hidden": th[i], "recovered": tf[i],
                "error_grid_steps": (tf[i] - th[i]) / space.step[i],
                "error_pct": 100.0 * (tf[i] - th[i]) / th[i] if th[i] != 0 else np.nan,
                "error_u": uf[i] - uh[i], "se_u": an.se[i],
                "ci95_lower": an.lower[i], "ci95_upper": an.upper[i],
                "covered": bool(abs(uf[i] - uh[i]) <= half), "label": an.label[i],
                "synthetic": True})
    return pd.DataFrame(rows)


def coverage(table: pd.DataFrame) -> pd.DataFrame:
    """Per parameter and overall: fraction of fits whose 95 % interval covers the hidden value."""
    per = table.groupby("param", sort=False)["covered"].agg(["mean", "size"]).reset_index()
    per.columns = ["param", "coverage", "fits"]
    total = pd.DataFrame({"param": ["all"], "coverage": [table["covered"].mean()],
                          "fits": [len(table)]})
    return pd.concat([per, total], ignore_index=True)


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
        u_start = np.repeat(space.to_u(space.clip_theta(space.free_of(base)))[None], rs.n, 0)
        u_fit, r, jac, history = fit_many(fn, fn, space, u_start, rs.iterations, rs.step)
    finally:
        if simulation is None:
            sim.close()
    analyses = [information.analyse(jac[k], r[k], space, u_fit[k]) for k in range(rs.n)]
    table = recovery_table(space, u_hidden, u_fit, analyses)
    wall = time.perf_counter() - t0
    log.info("recovery: %d fits in %.0f s (references %.0f s); coverage of 95 %% intervals %.2f",
             rs.n, wall, t_ref, table["covered"].mean())
    return {"table": table, "coverage": coverage(table), "history": history, "wall_s": wall,
            "reference_s": t_ref}
