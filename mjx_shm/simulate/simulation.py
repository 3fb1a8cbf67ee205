"""Running parameter vectors through a backend: `Simulation` batches (motion, thetas)
requests for the backend `simulate.backend.make_backend` chose, serves rows it simulated
ahead (`prefetch`) or recently (small requests) from memory, and judges divergence
(`simulate.physics.divergence`) the same way for every backend. A request may name its own
signal seed (`Request.seed`): its rows are shaken by that seed's random vibration in the same
batch as the others, on any backend (an identify analysis's excitation draws, a recovery
study's references). With `SimSettings.ensemble` K > 1 each parameter set is shaken K times
side by side in the same batch, one record each (docs/signal.md, "Ensembles")."""

from __future__ import annotations

import collections
import dataclasses
import logging
import numbers
from typing import NamedTuple

import numpy as np

from mjx_shm.model import names
from mjx_shm.simulate.backend import make_backend
from mjx_shm.simulate.engines import rollout
from mjx_shm.simulate.physics import divergence
from mjx_shm.simulate.physics import signal as signal_lib
from mjx_shm.simulate.settings import SimSettings, check_memory

_log = logging.getLogger(__name__)

SMALL_REQUEST = 3      # rows of a request small enough to remember (`Simulation._remember`)
RECENT_ROWS = 24       # rows remembered: ~7 MB of 40 s responses at 100 Hz in float32
SEEDED_SIGNALS = 24    # (motion, seed) signals kept: ~30 MB of 40 s records at 1 ms


class Request(NamedTuple):
    """One request of `Simulation.run_many`: the rows of `thetas` (N, 32) shaken in `motion`.

    seed: None for the simulation's own signal (its settings' `signal_seed`, or the signal
    it was given for `motion`); an int for the random vibration of that signal seed, i.e.
    `SimSettings.record_signals(motion)` with `signal_seed` = seed (for an ensemble its K
    records). A plain (motion, thetas) pair is a request with seed None.
    """

    motion: str
    thetas: np.ndarray
    seed: int | None = None


def _key(motion: str, row: np.ndarray, seed: int | None) -> tuple[str, bytes, int | None]:
    return motion, row.tobytes(), seed


def _row(resp: rollout.Responses, i: int) -> rollout.Responses:
    return dataclasses.replace(resp, segments=resp.segments[i:i + 1],
                               diverged=resp.diverged[i:i + 1],
                               settle_time=resp.settle_time[i:i + 1],
                               reasons=None if resp.reasons is None else resp.reasons[i:i + 1])


def _own_row(resp: rollout.Responses, i: int) -> rollout.Responses:
    """Row i as a copy, for rows kept in memory: a view would keep its whole batch alive."""
    row = _row(resp, i)
    return dataclasses.replace(row, segments=np.array(row.segments))


def _stack(rows: list[rollout.Responses]) -> rollout.Responses:
    reasons = (None if any(r.reasons is None for r in rows)
               else tuple(why for r in rows for why in r.reasons))
    return dataclasses.replace(rows[0], reasons=reasons,
                               **{f: np.concatenate([getattr(r, f) for r in rows])
                                  for f in ("segments", "diverged", "settle_time")})


def _varying(thetas: np.ndarray, i: int) -> str:
    """Row i's values of the parameters that vary within its request (a grid's two axes),
    to name a diverged node in the log."""
    cols = np.flatnonzero(np.ptp(thetas, axis=0) > 0) if len(thetas) > 1 else []
    return ", ".join(f"{names.PARAM_NAMES[c]}={thetas[i, c]:g}" for c in cols)


def judged(motion: str, thetas: np.ndarray, resp: rollout.Responses,
           warnings=None) -> rollout.Responses:
    """`resp` with `divergence.judge`'s flags and reasons and a diverged run's segments NaN
    (`divergence.blank`); each newly flagged run is named in the log (the backend's own
    flags are logged too: a diverged row never passes silently).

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
    # a diverged run's responses are NaN from here on, for every backend (issue 32)
    return dataclasses.replace(resp, diverged=flags, reasons=tuple(reasons),
                               segments=divergence.blank(resp.segments, flags))


_LOGGED_DIVERGED = 5           # diverged runs named per request; the rest are counted


class Simulation:
    """Runs batches of parameter vectors with the chosen backend; returns `Responses`
    (with `settings.ensemble` K > 1, K records per row: `rollout.Responses`' ensemble layout).

    signals: motion -> `signal.PlatformSignal` replacing that motion's random vibration
    (e.g. a measured platform record; long records only: an ensemble needs the K generated
    records of `SimSettings.record_signals`); a request with a seed still gets that seed's
    random vibration; workers: processes of a process-pool backend."""

    def __init__(self, settings: SimSettings, workers: int | None = None,
                 signals: dict | None = None):
        if signals and settings.ensemble > 1:
            raise ValueError(f"simulation.ensemble {settings.ensemble}: an ensemble shakes "
                             f"each set with {settings.ensemble} generated random vibrations; "
                             f"a given signal ({', '.join(signals)}) needs ensemble 1")
        check_memory(settings)                   # before a signal is allocated (issue 32)
        self.settings = settings
        self.config = settings.sim_config()
        self._backend = make_backend(settings.backend, self.config, workers)
        self._signals = ({m: settings.record_signals(m) for m in names.MOTIONS}
                         | {m: [sig] for m, sig in (signals or {}).items()})
        self._pending, self._kept = [], {}       # `prefetch`: rows to add, rows simulated
        self._recent = collections.OrderedDict()  # `_remember`: rows of small requests
        self._seeded = collections.OrderedDict()  # (motion, seed) -> its records' signals
        self._given = set(signals or {})          # motions whose signal was given

    def signal(self, motion: str) -> signal_lib.PlatformSignal:
        """`motion`'s platform signal (record 0 of an ensemble; `signals` has them all)."""
        return self._signals[motion][0]

    def signals(self, motion: str) -> list[signal_lib.PlatformSignal]:
        """`motion`'s K records' signals, transients included (one for a long record)."""
        return list(self._signals[motion])

    def record(self, motion: str, seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(time, platform displacement) of `motion`'s recorded samples (with `seed`: of that
        seed's random vibration, `Request`): `time (T,)` and `platform` (T,) for a long
        record; an ensemble's K records after their transients: `time (T_k,)` s from each
        record's start and `platform (K, T_k)`."""
        sigs = self._signals_of(motion, seed)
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

    def _signals_of(self, motion: str, seed: int | None) -> list[signal_lib.PlatformSignal]:
        """The K records' signals of `motion` with `seed` (None: the simulation's own); the
        last SEEDED_SIGNALS seeds' are kept (a strategy's noise draws ask the same seeds
        every iteration, and a 40 s record takes ~0.1 s to generate)."""
        if seed is None:
            return self._signals[motion]
        key = (motion, seed)
        if key not in self._seeded:
            settings = dataclasses.replace(self.settings, signal_seed=seed)
            self._seeded[key] = settings.record_signals(motion)
            while len(self._seeded) > SEEDED_SIGNALS:
                self._seeded.popitem(last=False)
        self._seeded.move_to_end(key)
        return self._seeded[key]

    def checked(self, requests) -> list[Request]:
        """`requests` as `Request`s with (N, 32) float thetas; a seed equal to the settings'
        own (where no signal was given for the motion) is the simulation's own signal.

        Raises:
          ValueError: an unknown motion or a seed that is no integer (one line).
        """
        out = []
        for req in requests:
            m, t, seed = Request(*req)
            if m not in self._signals:
                raise ValueError(f"unknown motion {m!r} (known: {', '.join(names.MOTIONS)})")
            if seed is not None:
                if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
                    raise ValueError(f"signal seed of a {m} request: expected an integer, "
                                     f"got {seed!r}")
                seed = int(seed)
                if seed == self.settings.signal_seed and m not in self._given:
                    seed = None
            out.append(Request(m, np.atleast_2d(np.asarray(t, dtype=float)), seed))
        return out

    def prefetch(self, requests) -> None:
        """(motion, thetas[, seed]) rows to simulate along with the next batch, whatever it
        is, and keep: a later `run_many` takes them from memory. Why: a sweep's synthetic
        reference (3 rows) and its start point (3 rows) then share one batch, saving a whole
        simulation round from a sweep's start; on a GPU a batch of 6 rows costs what one of
        3 does (bench/FINDINGS.md, "A sweep's start from empty caches")."""
        for m, t, seed in self.checked(requests):
            self._pending += [(m, row, seed) for row in t]

    def run_many(self, requests) -> list[rollout.Responses]:
        """Responses of several requests (`Request`s or (motion, thetas (N, 32)) pairs),
        simulated together in one backend batch, each row with its request's signal; rows
        kept by `prefetch` or remembered from a recent small request come from memory,
        pending ones join the batch."""
        requests = self.checked(requests)
        known = lambda k: k in self._kept or k in self._recent               # noqa: E731
        if not self._pending and not any(known(_key(m, r, s)) for m, t, s in requests
                                         for r in t):
            out = self._simulate(requests)
            self._remember(requests, out)
            return out
        todo = [Request(m, t[[not known(_key(m, r, s)) for r in t]], s) for m, t, s in requests]
        asked = {_key(m, r, s) for m, t, s in todo for r in t}
        pending = {_key(m, r, s): (m, r, s) for m, r, s in self._pending
                   if not known(_key(m, r, s))}
        self._pending = []
        batch = ([q for q in todo if len(q.thetas)]
                 + [Request(m, r[None], s) for k, (m, r, s) in pending.items()
                    if k not in asked])
        fresh = {}
        for (m, t, s), resp in zip(batch, self._simulate(batch) if batch else []):
            for i, r in enumerate(t):
                fresh[_key(m, r, s)] = _row(resp, i)
        self._kept.update({k: _own_row(fresh[k], 0) for k in pending})
        get = lambda k: self._kept.get(k) or self._recent.get(k) or fresh[k]  # noqa: E731
        out = [_stack([get(_key(m, r, s)) for r in t]) for m, t, s in requests]
        self._remember(requests, out)
        return out

    def _remember(self, requests, responses) -> None:
        """Keeps the rows of small requests with the simulation's own signal (at most
        SMALL_REQUEST rows), the last RECENT_ROWS of them. Why: a sweep's last pass-end
        check (one row per motion) is asked again at once by the gains table; from memory
        that saves a whole simulation round (bench/FINDINGS.md, "A sweep's start from empty
        caches"). Seeded rows (excitation draws) are not asked twice, and would push those
        out."""
        for (m, t, s), resp in zip(requests, responses):
            if len(t) <= SMALL_REQUEST and s is None:
                for i, r in enumerate(t):
                    self._recent[_key(m, r, s)] = _own_row(resp, i)
                    self._recent.move_to_end(_key(m, r, s))
        while len(self._recent) > RECENT_ROWS:
            self._recent.popitem(last=False)

    def _simulate(self, requests: list[Request]) -> list[rollout.Responses]:
        """One backend batch of every request's rows, each row with its request's signal.
        The signals are the three motions' own (always all three: one compiled program for
        any mix of motions), then those of each (motion, seed) of a seeded request, in the
        order they first appear. With an ensemble of K records, row i of the batch is K
        rows, i's records side by side (row-major: record k of row i is batch row K i + k,
        with record k of its signal's K; the own signals: signal K motion + k), and each
        record's first `transient_samples` are dropped."""
        if not requests:
            return []
        k = self.settings.ensemble
        sizes = [q.thetas.shape[0] for q in requests]
        bounds = k * np.cumsum([0] + sizes)                    # batch rows of each request
        thetas = np.concatenate([q.thetas for q in requests])
        motions = list(names.MOTIONS)
        signals = [sig for m in motions for sig in self._signals[m]]
        first = {}                               # (motion, seed) -> index of its record 0
        for m, _, seed in requests:
            if seed is None:
                first.setdefault((m, None), k * motions.index(m))
            elif (m, seed) not in first:
                first[(m, seed)] = len(signals)
                signals = signals + self._signals_of(m, seed)
        which = np.concatenate([np.full(n, first[(m, seed)]) for (m, _, seed), n
                                in zip(requests, sizes)])
        if k > 1:
            thetas = np.repeat(thetas, k, axis=0)                             # (N K, 32)
            which = np.repeat(which, k) + np.tile(np.arange(k), len(which))
        batch = self._backend.simulate(thetas, signals, which)
        drop = self.settings.transient_samples
        out = []
        for (m, t, seed), lo, hi in zip(requests, bounds[:-1], bounds[1:]):
            t_rec, plat = self.record(m, seed)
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
