"""The excitation term's draws: the model's residuals with other random vibrations.

The model's gains and a reference's come from different random-vibration records (a
measurement's own, or a synthetic reference's own seed): their Welch estimates differ by a
smooth, frequency-correlated error that the independent-noise intervals ignore. At the analysed
point the model is simulated M more times per motion, each time with another excitation seed
(requests with their own signal seed to the analysis's one `Simulation`, one batch);
d_m = residuals with seed m minus residuals with the model's own seed (the same weighting,
residuals.py) are draws of that error, and `information.analyse` turns them into the
covariance's excitation term (docs/identify.md, "The excitation term").

Seeds. A motion's signal seed is signal_seed + 0, 1, 2 (`settings.MOTION_SEED_OFFSET`);
recovery reference k uses signal_seed + 10 (k + 1) (`recovery.SEED_STRIDE`) and ensemble
record k signal_seed + 1000 k (`settings.ENSEMBLE_SEED_STRIDE`): all of them, with the motion
offsets, are signal_seed + 0, 1 or 2 modulo 10. Draw j uses signal_seed + 5 + 10 j, i.e. 5, 6 or
7 modulo 10 with the motion offsets: no draw ever shares a seed with the model, a reference,
an ensemble record or another draw, however many there are.

How many draws and with which scale (`resolve`, the one place that decides "auto"):
  same      the reference shares the model's excitation (a sweep's own synthetic reference,
            simulated with the sweep's signal seed; a `same_excitation` recovery): no term;
  own       a synthetic reference with its own excitation: scale 1, DEFAULT_DRAWS draws
            (d_m is then distributed as model-minus-reference: both are realisations);
  measured  a measured reference: scale 0.5, DEFAULT_DRAWS draws (only the model's record is a
            realisation; the measurement's own estimation error stays in the residual noise).
"""

from __future__ import annotations

import json
import logging
from typing import NamedTuple

import numpy as np
import pandas as pd

from mjx_shm.criterion import reference as reference_lib
from mjx_shm.criterion import residuals as residuals_lib
from mjx_shm.identify import information
from mjx_shm.search.space import LogSpace
from mjx_shm.search import evaluate
from mjx_shm.simulate.settings import SimSettings
from mjx_shm.simulate.simulation import Simulation

log = logging.getLogger(__name__)

DEFAULT_DRAWS = 8          # M where the reference's excitation differs from the model's
SEED_OFFSET = 5            # draw j: signal_seed + SEED_OFFSET + SEED_STRIDE j
SEED_STRIDE = 10           # the recovery references' stride too (module docstring)
SCALE = {"same": 0.0, "own": 1.0, "measured": 0.5}
RELATIONS = tuple(SCALE)
# What defines a record's random vibration (`SimSettings.signal`).
SIGNAL_FIELDS = ("signal_seed", "duration", "timestep")


class Draws(NamedTuple):
    """One point's excitation draws: `excitation` for `information.analyse` and the signal
    seed of each of its rows."""

    excitation: information.Excitation
    seeds: tuple[int, ...]


def draw_seeds(signal_seed: int, n: int, first: int = 0) -> list[int]:
    """Signal seeds of draws first, ..., first + n - 1 (module docstring)."""
    return [int(signal_seed) + SEED_OFFSET + SEED_STRIDE * (first + j) for j in range(n)]


def reference_relation(reference: reference_lib.Reference, settings: SimSettings) -> str:
    """How the reference's excitation relates to the model's (one of RELATIONS).

    A measured reference is "measured". A synthetic one is "same" when the simulation
    settings recorded in its metadata (a sweep's `reference_synthetic.parquet`, `mjx-shm
    reference synth`) have the model's signal seed, duration and timestep, else "own"; one
    that records no settings is taken as "own" (the wider intervals), with a warning."""
    if not reference.synthetic:
        return "measured"
    recorded = reference.meta.get("settings")
    if recorded is None:
        log.warning("identify: the synthetic reference records no simulation settings; taken "
                    "as simulated with its own excitation")
        return "own"
    given = json.loads(recorded)
    same = all(given.get(k) == getattr(settings, k) for k in SIGNAL_FIELDS)
    return "same" if same else "own"


def resolve(draws: int | None, relation: str) -> tuple[int, float, str]:
    """(M, scale, why) of the excitation term: `draws` None is "auto" (DEFAULT_DRAWS, or 0
    where the reference shares the model's excitation, whose term is 0 whatever M is)."""
    if relation not in SCALE:
        raise ValueError(f"unknown excitation relation {relation!r}; valid: {', '.join(SCALE)}")
    if draws is not None and draws < 0:
        raise ValueError(f"excitation_draws must be >= 0 or auto, got {draws}")
    if relation == "same":
        asked = "" if not draws else f" (excitation_draws {draws} not simulated)"
        return 0, 0.0, f"off: the reference shares the model's excitation{asked}"
    m = DEFAULT_DRAWS if draws is None else int(draws)
    what = {"own": "a synthetic reference with its own excitation",
            "measured": "a measured reference"}[relation]
    if m == 0:
        return 0, SCALE[relation], f"off (excitation_draws 0) although {what}"
    return m, SCALE[relation], (f"{m} draws{' (auto)' if draws is None else ''}, scale "
                                f"{SCALE[relation]:g}: {what}")


def draw_differences(sim: Simulation, layouts: list[residuals_lib.ResidualLayout],
                     space: LogSpace, base, u, seeds, scale: float) -> list:
    """The excitation draws of N points, all in one batch of `sim`.

    Args:
      sim: the model's simulation (its settings' `signal_seed` is the model's own
        excitation; the identify simulations': `jacobian.fixed_settle_simulation`).
      layouts: N residual layouts (point k's reference).
      space, base: the free parameters and the (32,) values of the others.
      u: (N, P) the points (fitted or analysed).
      seeds: (N, M) signal seeds of each point's draws (`draw_seeds`).
      scale: `Excitation.scale`.

    Returns:
      N `Draws` (draws whose run diverged are left out, and logged), or None for a point whose
      run with the model's own seed diverged.
    """
    u = np.atleast_2d(np.asarray(u, dtype=float))
    seeds = np.atleast_2d(np.asarray(seeds, dtype=int))                 # (N, M)
    n, m = seeds.shape
    thetas = space.embed(u, base)                                       # (N, 32)
    motions = layouts[0].motions
    # point k's rows: its own record (seed None), then its M draws; one request per row
    row_seeds = [[None, *(int(x) for x in seeds[k])] for k in range(n)]
    per = len(motions)
    flat = sim.run_many([(mo, theta[None], s) for theta, row in zip(thetas, row_seeds)
                         for s in row for mo in motions])              # (N (M+1) motions,)
    resp = [dict(zip(motions, flat[i:i + per])) for i in range(0, len(flat), per)]
    welch = evaluate.welch_for(sim.settings)
    gains = {mo: np.concatenate([evaluate.responses_to_gains(r[mo], welch).gain for r in resp])
             for mo in motions}                                         # (N (M+1), S, D, F)
    diverged = np.array([any(bool(r[mo].diverged[0]) for mo in motions) for r in resp])
    out = []
    for k, lay in enumerate(layouts):
        sl = slice(k * (m + 1), (k + 1) * (m + 1))
        r = lay.residuals({mo: g[sl] for mo, g in gains.items()})      # (M+1, R)
        div = diverged[sl]
        if div[0]:
            log.warning("excitation draws: point %d diverged with the model's own excitation; "
                        "no excitation term there", k)
            out.append(None)
            continue
        if div[1:].any():
            log.warning("excitation draws: %d of %d draws of point %d diverged and are left "
                        "out", int(div[1:].sum()), m, k)
        both = np.isfinite(r[1:]) & np.isfinite(r[:1])                # (M, R)
        d = np.where(both, np.nan_to_num(r[1:]) - np.nan_to_num(r[:1]), 0.0)
        out.append(Draws(information.Excitation(d[~div[1:]], scale),
                         tuple(int(x) for x in seeds[k][~div[1:]])))
    return out


def excitation_table(draws: Draws, jac: np.ndarray) -> pd.DataFrame:
    """One row per draw: its signal seed, ||d_m||^2 and ||(I - J J^+) d_m||^2, the part no
    parameter change absorbs (both in the criterion's residual weighting, not whitened)."""
    d = draws.excitation.d                                             # (M, R)
    left = d - (d @ np.linalg.pinv(jac).T) @ jac.T                     # (M, R)
    return pd.DataFrame({"draw": np.arange(len(d)), "signal_seed": list(draws.seeds),
                         "sum_sq": np.sum(d**2, axis=1), "sum_sq_unexplained":
                         np.sum(left**2, axis=1), "scale": draws.excitation.scale})
