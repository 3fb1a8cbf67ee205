"""What a simulation run is asked to do (`SimSettings`), as plain frozen data.

This module imports no JAX, so the sweep YAML (`sweep.config`) can be parsed into these
settings by a command line that never simulates; `sim_config` and `signal` build the
simulator's objects when a run needs them.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os

from mjx_shm.model import names
from mjx_shm.simulate.physics import signal as signal_lib

# Each motion gets its own random vibration: `signal_seed` + this offset.
MOTION_SEED_OFFSET: dict[str, int] = {"fore_aft": 0, "lateral": 1, "vertical": 2}
FADE_IN_S = 1.0         # s: the vibration fades in, so the platform starts at rest
# Record k of an ensemble: seed + ENSEMBLE_SEED_STRIDE * k. Far above the motions' offsets
# (0-2) and the identify recovery's hidden sets (stride 10), so no two records share a seed.
ENSEMBLE_SEED_STRIDE = 1000
# Welch segment of the responses (s): 0.1 Hz bins. Defined here, in a module without JAX, so
# that settings can check an ensemble's records; `response.spectra.DEFAULT_SEGMENT_S` is it.
WELCH_SEGMENT_S = 10.0
ENSEMBLE_FIELDS = ("ensemble", "ensemble_transient")
# How a parameter set's gains are obtained (`method`): "time" simulates records (the thesis's
# way); "linear" takes them from the linearised model (`response.linear`) in
# `linear_motions`; "screen" ranks a grid by the linear criterion and simulates the
# `screen_top_k` best (`search.linear`). docs/linear.md says where the linear model holds.
METHODS = ("time", "linear", "screen")
METHOD_FIELDS = ("method", "linear_motions", "screen_top_k")
# Motions the linearised model serves by default: at the sweep's 0.3 m/s^2 rms it equals the
# simulated vertical gains within their noise and the fore-aft ones within a few per cent;
# not lateral motion, where the backrest friction slips (docs/linear.md).
LINEAR_MOTIONS = ("fore_aft", "vertical")
SCREEN_TOP_K = 8
_TOL = 1e-9             # relative: a length within this of a whole number of samples is one


class SettingsError(ValueError):
    """A bad value of the settings key `key` (e.g. "ensemble"); `problem` says why."""

    def __init__(self, key: str, problem: str):
        super().__init__(f"simulation.{key}: {problem}")
        self.key, self.problem = key, problem


@dataclasses.dataclass(frozen=True)
class SimSettings:
    """What the evaluator simulates (the sweep YAML's `simulation` block and `batch` sizes).

    Attributes:
      timestep: physics step (s); the thesis's 1 ms (Sec 3.2).
      duration: excitation length (s) analysed; with an ensemble, the K records' together.
      sample_rate: rate of the recorded responses (Hz); 1/timestep divided by an integer.
      settle_time: cap on the settling phase (s).
      signal_seed: seed of the random vibration (fore-aft; lateral +1, vertical +2).
      backend: `names.BACKENDS` (auto, mjx, fused, mujoco); chosen by
        `simulate.backend.make_backend`.
      chunk_size: parameter sets per compiled batch call (batched backends); an ensemble's
        backend batch holds their K records each (`sim_config`), so a grid that fits one
        chunk as a long record still runs as one chain of steps.
      devices: local devices the batch is sharded over (None: all of them).
      ensemble: K, records per parameter set (docs/signal.md, "Ensembles"): 1 is the
        thesis's single record of `duration`; K > 1 shakes each set K times side by side,
        each record `duration / K` analysed after its own transient, the gains pooled over
        every record's Welch segments.
      ensemble_transient: s simulated and discarded at the start of each record when K > 1:
        the 1 s fade-in (`FADE_IN_S`), whose input is not stationary, and a second for the
        body's response to its still start to die away, so each analysed record is
        stationary like the bulk of a long record. Ignored when K = 1: the long record
        analyses its fade-in, as the thesis's did.
      method: `METHODS`: "time" (records), "linear" (the linearised model's gains in
        `linear_motions`, records elsewhere) or "screen" (grids ranked by the linear
        criterion, the `screen_top_k` best of each simulated).
      linear_motions: motions the linearised model serves under method linear or screen.
      screen_top_k: rows of a grid simulated under method screen.
    """

    timestep: float = 1e-3
    duration: float = 40.0
    sample_rate: float = 100.0
    settle_time: float = 3.0
    signal_seed: int = 0
    backend: str = "auto"
    chunk_size: int = 64
    devices: int | None = None
    ensemble: int = 1
    ensemble_transient: float = 2.0
    method: str = "time"
    linear_motions: tuple[str, ...] = LINEAR_MOTIONS
    screen_top_k: int = SCREEN_TOP_K

    def __post_init__(self):
        problem = (self._range_problem() or self._ensemble_problem()
                   or self._method_problem())
        if problem is not None:
            raise SettingsError(*problem)
        object.__setattr__(self, "linear_motions", tuple(self.linear_motions))
        # plain int and float (a NumPy integer would not go into a JSON cache key)
        object.__setattr__(self, "ensemble", int(self.ensemble))
        object.__setattr__(self, "ensemble_transient", float(self.ensemble_transient))

    def _range_problem(self) -> tuple[str, str] | None:
        """(key, why) of a step, length or rate that is not a finite number > 0 (a settling
        cap: >= 0), or None; before anything divides by them."""
        for key, low, unit in (("timestep", 0.0, "s"), ("duration", 0.0, "s"),
                               ("sample_rate", 0.0, "Hz"), ("settle_time", None, "s")):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) \
                    or (v < 0 if low is None else v <= low):
                return key, (f"expected a finite number {'>= 0' if low is None else '> 0'} "
                             f"({unit}), got {v!r}")
        return None

    def _ensemble_problem(self) -> tuple[str, str] | None:
        """(key, why) of an ensemble that cannot be analysed like the long record, or None."""
        k, tr = self.ensemble, self.ensemble_transient
        if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 1:
            return "ensemble", f"expected an integer >= 1 (records per parameter set), got {k!r}"
        if isinstance(tr, bool) or not isinstance(tr, numbers.Real) or not (
                math.isfinite(tr) and tr >= 0):
            return "ensemble_transient", f"expected a number of seconds >= 0, got {tr!r}"
        if k == 1:
            return None
        fs, record = self.sample_rate, self.duration / k
        if not _whole(record * fs):
            return "ensemble", (f"duration {self.duration:g} s / {k} records = {record:.6g} s "
                                f"is not a whole number of samples at {fs:g} Hz")
        segment = self.welch_segment_s
        if round(record * fs) < round(segment * fs):
            most = int(round(self.duration * fs)) // int(round(segment * fs))
            return "ensemble", (f"{k} records of {record:.6g} s are shorter than the "
                                f"{segment:g} s Welch segment of the {self.duration:g} s "
                                f"record ({1 / segment:g} Hz bins); at most {most} records")
        if tr and not _whole(tr * fs):
            return "ensemble_transient", (f"{tr:g} s is not a whole number of samples at "
                                          f"{fs:g} Hz")
        if record + tr < FADE_IN_S:
            return "ensemble", (f"records of {record:g} s + {tr:g} s transient are shorter "
                                f"than the {FADE_IN_S:g} s fade-in")
        return None

    def _method_problem(self) -> tuple[str, str] | None:
        """(key, why) of bad `METHOD_FIELDS`, or None."""
        if self.method not in METHODS:
            return "method", f"expected one of {', '.join(METHODS)}, got {self.method!r}"
        motions = self.linear_motions
        if isinstance(motions, str) or not all(m in names.MOTIONS for m in motions):
            return "linear_motions", (f"expected a list of motions ({', '.join(names.MOTIONS)}),"
                                      f" got {motions!r}")
        k = self.screen_top_k
        if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 1:
            return "screen_top_k", f"expected an integer >= 1 (rows simulated), got {k!r}"
        return None

    @property
    def welch_segment_s(self) -> float:
        """Welch segment length (s) of the gains: 10 s (0.1 Hz bins), or half the record
        where `duration` is shorter; always the long record's, whatever the ensemble."""
        return min(WELCH_SEGMENT_S, self.duration / 2)

    @property
    def record_duration(self) -> float:
        """Analysed length (s) of each record: `duration / ensemble`."""
        return self.duration / self.ensemble

    @property
    def transient_samples(self) -> int:
        """Recorded samples dropped at the start of each record (0 for the long record)."""
        return 0 if self.ensemble == 1 else int(round(self.ensemble_transient * self.sample_rate))

    def long_record(self) -> SimSettings:
        """These settings with one long record (ensemble 1) simulated in the time domain
        (method "time"): what a synthetic reference, the gradient refinement and the
        identifiability analysis simulate."""
        if self.ensemble == 1 and self.method == "time":
            return self
        return dataclasses.replace(self, ensemble=1, method="time",
                                   linear_motions=LINEAR_MOTIONS, screen_top_k=SCREEN_TOP_K)

    def sim_config(self):
        """The simulator's static settings (`rollout.SimConfig`, which imports JAX). Its chunk
        is `chunk_size` x `ensemble` rows: the records of one parameter set run side by side,
        never one chunk after another (that would lengthen the chain an ensemble shortens)."""
        from mjx_shm.simulate.engines import rollout   # at call time: this module imports no JAX

        return rollout.SimConfig(timestep=self.timestep, sample_rate=self.sample_rate,
                                 settle_time=self.settle_time,
                                 chunk_size=self.chunk_size * self.ensemble,
                                 devices=self.devices)

    def signal(self, motion: str) -> signal_lib.PlatformSignal:
        """The long record of `motion` (`signal.PlatformSignal`), whatever `ensemble` is:
        random vibration of `duration` along the motion's axis, seeded by `signal_seed` +
        `MOTION_SEED_OFFSET[motion]`, faded in over `FADE_IN_S`."""
        return self._vibration(motion, self.duration, 0)

    def record_signals(self, motion: str) -> list[signal_lib.PlatformSignal]:
        """The K records of `motion`: [`signal(motion)`] for K = 1; for K > 1, record k is
        random vibration of `duration / K + ensemble_transient`, seeded by `signal_seed` +
        `MOTION_SEED_OFFSET[motion]` + `ENSEMBLE_SEED_STRIDE` k (record 0: the long
        record's seed), faded in over `FADE_IN_S`."""
        if self.ensemble == 1:
            return [self.signal(motion)]
        return [self._vibration(motion, self.record_duration + self.ensemble_transient,
                                ENSEMBLE_SEED_STRIDE * k) for k in range(self.ensemble)]

    def _vibration(self, motion: str, duration: float, seed_offset: int
                   ) -> signal_lib.PlatformSignal:
        """Random vibration of `duration` s along `motion`'s axis, seeded by `signal_seed` +
        `MOTION_SEED_OFFSET[motion]` + `seed_offset`, faded in over `FADE_IN_S`."""
        return signal_lib.random_vibration(
            duration=duration, dt=self.timestep,
            seed=self.signal_seed + MOTION_SEED_OFFSET[motion] + seed_offset,
            fade_in=FADE_IN_S, axis=names.motion_axis_letter(motion))

    def as_dict(self) -> dict:
        """Every field, without the ensemble's for a long record (K = 1) and the method's for
        method "time": the cache keys and definition hashes of sweeps written before
        ensembles and methods existed stay what they were."""
        d = dataclasses.asdict(self)
        if self.ensemble == 1:
            for k in ENSEMBLE_FIELDS:
                d.pop(k)
        if self.method == "time":
            for k in METHOD_FIELDS:
                d.pop(k)
        else:
            d["linear_motions"] = list(self.linear_motions)
        return d

    def physics(self) -> dict:
        """The fields that change the simulated numbers (not where or how they run: backend,
        chunk size and devices), e.g. for a cache key; `as_dict` leaves out the ensemble of
        a long record."""
        return {k: v for k, v in self.as_dict().items()
                if k not in ("backend", "chunk_size", "devices")}


# What a run holds at the least (`memory_floor`): per motion, its platform signal at the
# physics step (`signal.PlatformSignal`: time, acceleration, velocity, displacement), and per
# parameter set its recorded responses (the platform and 3 segments x 6 dofs), all float64.
SIGNAL_ARRAYS = 4
RESPONSE_CHANNELS = 1 + len(names.RESPONSE_SEGMENTS) * len(names.DOFS)


def memory_floor(settings: SimSettings, batch: int = 1) -> int:
    """Bytes that simulating `batch` parameter sets with `settings` needs at the least: the
    three motions' signals (a `Simulation` builds them all) and the batch's recorded
    responses. A lower bound (the simulators' own state and temporaries come on top), so a
    run it refuses could never have run."""
    signal_s = settings.duration + (settings.ensemble * settings.ensemble_transient
                                    if settings.ensemble > 1 else 0.0)
    steps = signal_s / settings.timestep
    samples = signal_s * settings.sample_rate
    return int(8 * (len(names.MOTIONS) * SIGNAL_ARRAYS * steps
                    + batch * RESPONSE_CHANNELS * samples))


def machine_memory() -> int | None:
    """Bytes of physical memory of this machine (None where the system does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(settings: SimSettings, batch: int = 1) -> None:
    """Refuses, before anything is simulated or allocated, settings whose `memory_floor`
    exceeds the machine's memory (issue 32: `duration: 1.0e9` died allocating 88.7 GiB).

    Raises:
      SettingsError (key "duration"): the bytes needed and the machine's, in GiB.
    """
    total = machine_memory()
    need = memory_floor(settings, batch)
    if total is not None and need > total:
        raise SettingsError("duration", (
            f"{settings.duration:g} s at a {settings.timestep:g} s step needs at least "
            f"{need / 2 ** 30:,.1f} GiB of memory ({batch} parameter set"
            f"{'s' if batch != 1 else ''}), more than this machine's {total / 2 ** 30:,.1f} "
            f"GiB; shorten the record"))


def _whole(x: float) -> bool:
    return abs(x - round(x)) <= _TOL * max(1.0, abs(x)) and round(x) >= 1
