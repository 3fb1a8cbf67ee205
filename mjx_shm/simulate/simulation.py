"""Running parameter vectors through a backend: `Simulation` batches (motion, thetas)
requests for the backend `simulate.backend.make_backend` chose, serves rows it simulated
ahead (`prefetch`) or recently (small requests) from memory, and judges divergence
(`simulate.physics.divergence`) the same way for every backend. With `SimSettings.ensemble` K > 1
each parameter set is shaken K times side by side in the same batch, one record each
(docs/signal.md, "Ensembles")."""

from __future__ import annotations

import collections
import dataclasses
import logging

import numpy as np

from mjx_shm.model import names
from mjx_shm.simulate.backend import make_backend
from mjx_shm.simulate.engines import rollout
from mjx_shm.simulate.physics import divergence
from mjx_shm.simulate.physics import signal as signal_lib
from mjx_shm.simulate.settings import SimSettings

_log = logging.getLogger(__name__)

SMALL_REQUEST = 3      # rows of a request small enough to remember (`Simulation._remember`)
RECENT_ROWS = 24       # rows remembered: ~7 MB of 40 s responses at 100 Hz in float32


def _key(motion: str, row: np.ndarray) -> tuple[str, bytes]:
    return motion, row.tobytes()


def _row(resp: rollout.Responses, i: int) -> rollout.Responses:
    return dataclasses.replace(resp, segments=resp.segments[i:i + 1],
                               diverged=resp.diverged[i:i + 1],
                               settle_time=resp.settle_time[i:i + 1])


def _own_row(resp: rollout.Responses, i: int) -> rollout.Responses:
    """Row i as a copy, for rows kept in memory: a view would keep its whole batch alive."""
    row = _row(resp, i)
    return dataclasses.replace(row, segments=np.array(row.segments))


def _stack(rows: list[rollout.Responses]) -> rollout.Responses:
    return dataclasses.replace(rows[0], **{f: np.concatenate([getattr(r, f) for r in rows])
                                           for f in ("segments", "diverged", "settle_time")})


def _varying(thetas: np.ndarray, i: int) -> str:
    """Row i's values of the parameters that vary within its request (a grid's two axes),
    to name a diverged node in the log."""
    cols = np.flatnonzero(np.ptp(thetas, axis=0) > 0) if len(thetas) > 1 else []
    return ", ".join(f"{names.PARAM_NAMES[c]}={thetas[i, c]:g}" for c in cols)


def judged(motion: str, thetas: np.ndarray, resp: rollout.Responses,
           warnings=None) -> rollout.Responses:
    """`resp` with `divergence.judge`'s flags; each newly flagged run is named in the log
    (the backend's own flags are logged too: a diverged row never passes silently).

    An ensemble's rows (segments (N, K, T, 3, 6)) are judged record by record: then
    `resp.diverged` holds the backend's N K flags and `warnings` N K dicts, in row-major
    order, and a row diverged where any of its records did."""
    dt = float(resp.time[1] - resp.time[0]) if len(resp.time) > 1 else 1.0
    segs = resp.segments
    n, k = segs.shape[0], segs.shape[1] if np.ndim(segs) == 5 else 1
    if k > 1:
        segs = np.reshape(np.asarray(segs), (n * k,) + segs.shape[2:])   # (N K, T, 3, 6)
    flags, reasons = divergence.judge(resp.diverged, segs, resp.platform, dt, warnings)
    if k > 1:
        reasons = [next((f"record {j + 1} of {k}: {why}" for j, why in
                         enumerate(reasons[i * k:(i + 1) * k]) if why), None)
                   for i in range(n)]
        flags = flags.reshape(n, k).any(axis=1)
    bad = np.flatnonzero(flags)
    for i in bad[:_LOGGED_DIVERGED]:
        where = _varying(thetas, i)
        _log.warning("diverged: %s run %d of %d%s: %s; scored +inf", motion, i + 1,
                     len(flags), f" ({where})" if where else "", reasons[i])
    if len(bad) > _LOGGED_DIVERGED:
        _log.warning("diverged: %d more %s runs of this batch", len(bad) - _LOGGED_DIVERGED,
                     motion)
    return dataclasses.replace(resp, diverged=flags)


_LOGGED_DIVERGED = 5           # diverged runs named per request; the rest are counted


class Simulation:
    """Runs batches of parameter vectors with the chosen backend; returns `Responses`
    (with `settings.ensemble` K > 1, K records per row: `rollout.Responses`' ensemble layout).

    signals: motion -> `signal.PlatformSignal` replacing that motion's random vibration
    (e.g. a measured platform record; long records only: an ensemble needs the K generated
    records of `SimSettings.record_signals`); workers: processes of a process-pool backend."""

    def __init__(self, settings: SimSettings, workers: int | None = None,
                 signals: dict | None = None):
        if signals and settings.ensemble > 1:
            raise ValueError(f"simulation.ensemble {settings.ensemble}: an ensemble shakes "
                             f"each set with {settings.ensemble} generated random vibrations; "
                             f"a given signal ({', '.join(signals)}) needs ensemble 1")
        self.settings = settings
        self.config = settings.sim_config()
        self._backend = make_backend(settings.backend, self.config, workers)
        self._signals = ({m: settings.record_signals(m) for m in names.MOTIONS}
                         | {m: [sig] for m, sig in (signals or {}).items()})
        self._pending, self._kept = [], {}       # `prefetch`: rows to add, rows simulated
        self._recent = collections.OrderedDict()  # `_remember`: rows of small requests

    def signal(self, motion: str) -> signal_lib.PlatformSignal:
        """`motion`'s platform signal (record 0 of an ensemble; `signals` has them all)."""
        return self._signals[motion][0]

    def signals(self, motion: str) -> list[signal_lib.PlatformSignal]:
        """`motion`'s K records' signals, transients included (one for a long record)."""
        return list(self._signals[motion])

    def record(self, motion: str) -> tuple[np.ndarray, np.ndarray]:
        """(time, platform displacement) of `motion`'s recorded samples: `time (T,)` and
        `platform` (T,) for a long record; an ensemble's K records after their transients:
        `time (T_k,)` s from each record's start and `platform (K, T_k)`."""
        sigs = self._signals[motion]
        if len(sigs) == 1:
            return rollout.signal_record(sigs[0], self.config.substeps)
        drop = self.settings.transient_samples
        recs = [rollout.signal_record(sig, self.config.substeps) for sig in sigs]
        return recs[0][0][drop:], np.stack([plat[drop:] for _, plat in recs])

    @property
    def backend(self) -> str:
        """The backend's name (after `auto`'s choice, and its fall-back if it took one)."""
        return self._backend.name

    @property
    def accelerated(self) -> bool:
        """`backend.Backend.accelerated`: compiled programs on a GPU."""
        return self._backend.accelerated

    @property
    def segments_dtype(self) -> np.dtype:
        """dtype of the `Responses.segments` this backend returns (JAX's float for the
        batched backends, float64 from MuJoCo C): what the gains programs compile for."""
        return self._backend.segments_dtype

    def device_summary(self) -> str:
        """Where this simulation runs, for the log (`Backend.describe`)."""
        return self._backend.describe()

    def run(self, motion: str, thetas: np.ndarray) -> rollout.Responses:
        return self.run_many([(motion, thetas)])[0]

    def _checked(self, requests):
        requests = [(m, np.atleast_2d(np.asarray(t, dtype=float))) for m, t in requests]
        for m, _ in requests:
            if m not in self._signals:
                raise ValueError(f"unknown motion {m!r} (known: {', '.join(names.MOTIONS)})")
        return requests

    def prefetch(self, requests) -> None:
        """(motion, thetas) rows to simulate along with the next batch, whatever it is, and
        keep: a later `run_many` takes them from memory. Why: a sweep's synthetic reference
        (3 rows) and its start point (3 rows) then share one batch, saving a whole
        simulation round from a sweep's start; on a GPU a batch of 6 rows costs what one of
        3 does (bench/FINDINGS.md, "A sweep's start from empty caches")."""
        for m, t in self._checked(requests):
            self._pending += [(m, row) for row in t]

    def run_many(self, requests) -> list[rollout.Responses]:
        """Responses of several (motion, thetas (N, 32)) requests, simulated together in
        one backend batch (each row with its motion's signal); rows
        kept by `prefetch` or remembered from a recent small request come from memory,
        pending ones join the batch."""
        requests = self._checked(requests)
        known = lambda k: k in self._kept or k in self._recent               # noqa: E731
        if not self._pending and not any(known(_key(m, r)) for m, t in requests for r in t):
            out = self._simulate(requests)
            self._remember(requests, out)
            return out
        todo = [(m, t[[not known(_key(m, r)) for r in t]]) for m, t in requests]
        asked = {_key(m, r) for m, t in todo for r in t}
        pending = {_key(m, r): (m, r) for m, r in self._pending if not known(_key(m, r))}
        self._pending = []
        batch = ([(m, t) for m, t in todo if len(t)]
                 + [(m, r[None]) for k, (m, r) in pending.items() if k not in asked])
        fresh = {}
        for (m, t), resp in zip(batch, self._simulate(batch) if batch else []):
            for i, r in enumerate(t):
                fresh[_key(m, r)] = _row(resp, i)
        self._kept.update({k: _own_row(fresh[k], 0) for k in pending})
        get = lambda k: self._kept.get(k) or self._recent.get(k) or fresh[k]  # noqa: E731
        out = [_stack([get(_key(m, r)) for r in t]) for m, t in requests]
        self._remember(requests, out)
        return out

    def _remember(self, requests, responses) -> None:
        """Keeps the rows of small requests (at most SMALL_REQUEST rows), the last
        RECENT_ROWS of them. Why: a sweep's last pass-end check (one row per motion) is
        asked again at once by the gains table; from memory that saves a whole simulation
        round (bench/FINDINGS.md, "A sweep's start from empty caches")."""
        for (m, t), resp in zip(requests, responses):
            if len(t) <= SMALL_REQUEST:
                for i, r in enumerate(t):
                    self._recent[_key(m, r)] = _own_row(resp, i)
                    self._recent.move_to_end(_key(m, r))
        while len(self._recent) > RECENT_ROWS:
            self._recent.popitem(last=False)

    def _simulate(self, requests) -> list[rollout.Responses]:
        """One backend batch of every request's rows, each row with its motion's signal
        (always all three signals: one compiled program for any mix of motions). With an
        ensemble of K records, row i of the batch is K rows, i's records side by side
        (row-major: record k of row i is batch row K i + k, with signal K motion + k of
        3 K), and each record's first `transient_samples` are dropped."""
        if not requests:
            return []
        k = self.settings.ensemble
        sizes = [t.shape[0] for _, t in requests]
        bounds = k * np.cumsum([0] + sizes)                    # batch rows of each request
        thetas = np.concatenate([t for _, t in requests])
        motions = list(names.MOTIONS)
        which = np.concatenate([np.full(n, motions.index(m)) for (m, _), n
                                in zip(requests, sizes)])
        signals = [sig for m in motions for sig in self._signals[m]]
        if k > 1:
            thetas = np.repeat(thetas, k, axis=0)                             # (N K, 32)
            which = (k * np.repeat(which, k) + np.tile(np.arange(k), len(which)))
        batch = self._backend.simulate(thetas, signals, which)
        drop = self.settings.transient_samples
        out = []
        for (m, t), lo, hi in zip(requests, bounds[:-1], bounds[1:]):
            t_rec, plat = self.record(m)
            segs, settle = batch.segments[lo:hi], batch.settle_time[lo:hi]
            if k > 1:            # (N K, T, 3, 6) -> (N, K, T_k, 3, 6); same settle per record
                segs = np.asarray(segs)[:, drop:]
                segs = np.reshape(segs, (len(t), k) + segs.shape[1:])
                settle = np.asarray(settle).reshape(len(t), k).max(axis=1)
            out.append(judged(m, t, rollout.Responses(
                time=t_rec, platform=plat, segments=segs, diverged=batch.diverged[lo:hi],
                settle_time=settle),
                None if batch.warnings is None else batch.warnings[lo:hi]))
        return out

    def close(self, kill: bool = False):
        """Ends the backend's workers: after their current job (kill=False), or at once
        (kill=True: Ctrl-C, SIGTERM, an error; a 40 s job would otherwise run to its end)."""
        self._backend.close(kill=kill)
