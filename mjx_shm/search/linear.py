"""Evaluators on the linearised model (`simulation.method: linear` and `screen`, issue 33).

`LinearEvaluator` is `evaluate.SimEvaluator` with the gains of `settings.linear_motions`
taken from the linearised model (`response.linear`: settle, exact Jacobians of the step,
frequency response on the gains' bins) instead of simulated records; other motions are
simulated as before. Its gains are the small-amplitude limit of the model; at the sweep's
0.3 m/s^2 rms they equal the simulated vertical gains within their seed-to-seed noise, the
fore-aft x gains about at that noise, the fore-aft pitch gains within a few per cent, and
not the lateral ones, where the backrest friction slips (docs/linear.md).

`ScreenEvaluator` keeps the simulated answer and uses the linear model to choose what to
simulate: each request of a screened motion is ranked by its linear criterion, the
`settings.screen_top_k` best rows and the last row (a grid step's incumbent, when it was not
evaluated before) are simulated and scored as `SimEvaluator` scores them, and the other
rows score +inf, marked `screened` (not simulated, not diverged:
nodes.parquet holds them with criterion inf and diverged false), so a grid search chooses
among simulated rows only. docs/linear.md has the linear ranks the simulated best nodes
took in the thesis sweep's grids.

A parameter set that is not at rest when settling stops (`settle_time`), or whose linear
model is not finite or has a mode growing by more than e over the record
(`settings.duration`), counts as diverged: there is no rest state, or no steady state, for
the linear gains to describe.
"""

from __future__ import annotations

import hashlib
import logging

import numpy as np

from mjx_shm.model import names
from mjx_shm.response import linear, spectra
from mjx_shm.response.linear_pool import LinearPool, PoolUnavailable, sets_gains
from mjx_shm.search.evaluate import SimEvaluator, bucket_rows
from mjx_shm.search.loop import EvalResult
from mjx_shm.search.settings import BAND

_log = logging.getLogger(__name__)

MAX_GROWTH = 1.0     # e-folds over the record: a faster-growing linear mode counts as diverged
LINEAR_SOURCE = "model_linear"   # gains.parquet `source` of rows from the linearised model


class LinearEvaluator(SimEvaluator):
    """`SimEvaluator` whose `settings.linear_motions` come from the linearised model.

    linearizer: a `linear.Linearizer` to use (default: one for `settings`, a thread per core).
    band_only: `gains_many` gives the linear motions' gains on the criterion's band only (nan
      elsewhere: what a criterion or its residuals read, at a fraction of the frequency
      response's cost; 78 of 500 bins for sweeps/thesis.yaml).
    pool: a `linear_pool.LinearPool` that linearises the sets in worker processes (default:
      this process, on the linearizer's threads).
    max_growth: e-folds over the record above which a linear mode counts as diverged
      (`MAX_GROWTH`). Infinite for a surrogate whose values are corrected to the records
      (`search.surrogate.Corrected`): there the frequency response of a slowly growing mode
      is still a smooth function of the parameters, and only its curvature is used.
    """

    def __init__(self, settings, reference, criterion: str = "new", g_ref: float | None = None,
                 band=BAND, simulation=None, linearizer: linear.Linearizer | None = None,
                 band_only: bool = False, pool: LinearPool | None = None,
                 max_growth: float = MAX_GROWTH):
        super().__init__(settings, reference, criterion=criterion, g_ref=g_ref, band=band,
                         simulation=simulation)
        self.band_only = bool(band_only)
        self.pool = pool
        self.max_growth = float(max_growth)
        self.linear_motions = tuple(settings.linear_motions)
        self.linearizer = linearizer or linear.Linearizer(settings.sim_config())
        self._band_mask = np.asarray(spectra.band_mask(self.freqs, *self.band))

    def is_linear(self, motion: str) -> bool:
        """Whether `motion`'s gains come from the linearised model."""
        return motion in self.linear_motions

    def linear_gains(self, requests, mask=None) -> list[tuple[spectra.GainsArrays, np.ndarray]]:
        """(gains, diverged) of (motion, thetas) requests from the linearised model; each
        distinct parameter set is linearised once for all its motions; bins outside `mask`
        (default: all) are nan; a diverged set's gains are nan."""
        requests = [(m, np.atleast_2d(np.asarray(t, dtype=float))) for m, t in requests]
        if not requests:
            return []
        rows = np.concatenate([t for _, t in requests])
        unique, inverse = np.unique(rows, axis=0, return_inverse=True)
        inverse = np.reshape(inverse, -1)
        motions = [m for m in names.MOTIONS if any(m == r for r, _ in requests)]
        by_motion = None
        if self.pool is not None:
            try:
                by_motion, bad = self.pool.gains(unique, self.freqs, motions, mask,
                                                 self.settings.duration, self.max_growth)
            except PoolUnavailable as err:
                _log.warning("linear model: %s; linearising in this process from now on", err)
                self.pool = None
        if by_motion is None:
            by_motion, bad = sets_gains(self.linearizer, unique, self.freqs, motions, mask,
                                        self.settings.duration, self.max_growth)
        if bad.any():
            _log.warning("linear model: %d of %d parameter sets not at rest after settling, "
                         "not finite, or unstable (a mode grows by more than e over %g s); "
                         "scored +inf", int(bad.sum()), len(unique), self.settings.duration)
        out, start = [], 0
        for motion, thetas in requests:
            idx = inverse[start:start + len(thetas)]
            start += len(thetas)
            g = by_motion[motion]
            nan = np.where(bad[idx], np.nan, 1.0)[:, None, None, None]
            out.append((spectra.GainsArrays(g.freqs, g.gain[idx] * nan, g.phase_deg[idx] * nan,
                                            g.coherence[idx] * nan), bad[idx]))
        return out

    def _routed(self, requests, linear_fn, time_fn) -> list:
        """`linear_fn` on the requests of linear motions, `time_fn` on the others (each
        group in one call), the results in request order."""
        linear_rows = [i for i, (m, _) in enumerate(requests) if self.is_linear(m)]
        time_rows = [i for i, (m, _) in enumerate(requests) if not self.is_linear(m)]
        out = [None] * len(requests)
        for rows, fn in ((linear_rows, linear_fn), (time_rows, time_fn)):
            if rows:
                for i, result in zip(rows, fn([requests[i] for i in rows])):
                    out[i] = result
        return out

    def gains_many(self, requests):
        """(gains, diverged) of several (motion, thetas) requests: linear motions from the
        linearised model (every bin, or the band's with `band_only`), the others simulated
        together."""
        mask = self._band_mask if self.band_only else None
        return self._routed(requests, lambda r: self.linear_gains(r, mask), super().gains_many)

    def linear_criteria(self, requests) -> list[EvalResult]:
        """Criteria of (motion, thetas) requests from the linearised model (band bins only)."""
        out = []
        for (motion, _), (g, bad) in zip(requests, self.linear_gains(requests, self._band_mask)):
            n = len(bad)
            crit = np.asarray(self._criterion(bucket_rows(g.gain), self.reference_gains(motion),
                                              motion), dtype=float)[:n]
            crit = np.where(bad | ~np.isfinite(crit), np.inf, crit)
            out.append(EvalResult(criterion=crit, diverged=bad | ~np.isfinite(crit)))
        return out

    def evaluate_many(self, requests) -> list[EvalResult]:
        return self._routed(requests, self.linear_criteria, super().evaluate_many)

    def fingerprint(self) -> str:
        return _versioned(super().fingerprint())

    def gains_table(self, thetas, node_ids):
        """`SimEvaluator.gains_table`, the linear motions' rows labelled `LINEAR_SOURCE`."""
        df = super().gains_table(thetas, node_ids)
        linear_rows = (df["source"] == "model") & df["motion"].isin(self.linear_motions)
        df.loc[linear_rows, "source"] = LINEAR_SOURCE
        return df

    def close(self, kill: bool = False) -> None:
        self.linearizer.close()
        super().close(kill=kill)


class ScreenEvaluator(SimEvaluator):
    """`SimEvaluator` that simulates, of each request in `settings.linear_motions`, only the
    `settings.screen_top_k` rows with the lowest linear criterion (module docstring).

    linearizer: as `LinearEvaluator`'s.
    """

    def __init__(self, settings, reference, criterion: str = "new", g_ref: float | None = None,
                 band=BAND, simulation=None, linearizer: linear.Linearizer | None = None):
        super().__init__(settings, reference, criterion=criterion, g_ref=g_ref, band=band,
                         simulation=simulation)
        self.linear = LinearEvaluator(settings, reference, criterion=criterion, g_ref=g_ref,
                                      band=band, simulation=self.sim, linearizer=linearizer)
        self.top_k = int(settings.screen_top_k)

    def evaluate_many(self, requests) -> list[EvalResult]:
        requests = [(m, np.atleast_2d(np.asarray(t, dtype=float))) for m, t in requests]
        screened = [i for i, (m, t) in enumerate(requests)
                    if self.linear.is_linear(m) and len(t) > self.top_k]
        ranked = dict(zip(screened, self.linear.linear_criteria(
            [requests[i] for i in screened])))
        # the top k, and the last row: a grid step's incumbent (`loop.grid_thetas` puts it
        # last), which must be simulated for the step never to move to a worse node
        picks = {i: np.union1d(np.argsort(ranked[i].criterion, kind="stable")[:self.top_k],
                               [len(requests[i][1]) - 1]) for i in screened}
        asked = [(m, t[picks[i]] if i in picks else t) for i, (m, t) in enumerate(requests)]
        results = super().evaluate_many(asked)
        out = []
        for i, ((motion, thetas), res) in enumerate(zip(requests, results)):
            if i not in picks:
                out.append(res)
                continue
            crit, div = np.full(len(thetas), np.inf), np.zeros(len(thetas), bool)
            crit[picks[i]], div[picks[i]] = res.criterion, res.diverged
            screened = np.ones(len(thetas), bool)
            screened[picks[i]] = False                       # not simulated, not diverged
            best = picks[i][int(np.argmin(res.criterion))]
            _log.info("screen: %s, %d rows, %d simulated (the linear criterion's best and the "
                      "last row); the simulated best is linear rank %d", motion, len(thetas),
                      len(picks[i]),
                      int(np.flatnonzero(np.argsort(ranked[i].criterion, kind="stable")
                                         == best)[0]) + 1)
            out.append(EvalResult(criterion=crit, diverged=div, screened=screened))
        return out

    def fingerprint(self) -> str:
        return _versioned(super().fingerprint())

    def close(self, kill: bool = False) -> None:
        self.linear.linearizer.close()
        super().close(kill=kill)


def _versioned(fingerprint: str) -> str:
    """`fingerprint` with `linear.LINEAR_VERSION` in it."""
    return hashlib.sha256(f"{fingerprint}|{linear.LINEAR_VERSION}".encode()).hexdigest()[:16]


EVALUATORS = {"time": SimEvaluator, "linear": LinearEvaluator, "screen": ScreenEvaluator}
