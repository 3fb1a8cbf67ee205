"""The simulator-backed evaluator: parameter vectors -> responses -> gains -> criterion.

Backends share the model, the contact function, the signal and the gains code:
- "mjx": one jitted, vmapped MJX program per batch chunk (GPU, or vectorised CPU);
- "mujoco": the MuJoCo C engine, one worker process per core (fastest on CPU-only machines,
  see bench/RESULTS.md);
- "fused": this model's dynamics as one Pallas (Triton) kernel per batch chunk on one GPU;
- "auto": "fused" on one GPU, "mjx" over several GPUs or processes, else "mujoco" (the
  fastest of each on the machines measured, bench/RESULTS.md).
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import multiprocessing
import hashlib
import json
import logging
import os
from pathlib import Path

import jax
import numpy as np
import pandas as pd

from mjx_shm.criterion import criteria as criteria_lib
from mjx_shm.criterion import reference as reference_lib
from mjx_shm.model import builder, names, params as params_lib
from mjx_shm.response import spectra, table as table_lib
from mjx_shm.search.loop import EvalResult
from mjx_shm.simulate import distributed, rollout, signal as signal_lib

# Criterion band. The thesis's criteria use (0, 8] Hz but its sums start at 0.3 Hz (Eqs 6.2-6.4)
# and measured references start there: (0.25, 8] keeps the 0.3 ... 8.0 Hz bins of a 0.1 Hz grid.
BAND = (0.25, 8.0)
_log = logging.getLogger(__name__)
_MOTION_SEED_OFFSET = {"fore_aft": 0, "lateral": 1, "vertical": 2}


@dataclasses.dataclass(frozen=True)
class SimSettings:
    """What the evaluator simulates (the sweep YAML's `simulation` block)."""

    timestep: float = 1e-3
    duration: float = 40.0
    sample_rate: float = 100.0
    settle_time: float = 3.0
    signal_seed: int = 0
    backend: str = "auto"
    chunk_size: int = 64
    devices: int | None = None

    @classmethod
    def from_spec(cls, spec, chunk_size: int = 64, devices: int | None = None) -> "SimSettings":
        return cls(**{f.name: getattr(spec, f.name) for f in dataclasses.fields(spec)},
                   chunk_size=chunk_size, devices=devices)

    def sim_config(self) -> rollout.SimConfig:
        return rollout.SimConfig(timestep=self.timestep, sample_rate=self.sample_rate,
                                 settle_time=self.settle_time, chunk_size=self.chunk_size,
                                 devices=self.devices)

    def signal(self, motion: str) -> signal_lib.PlatformSignal:
        """Each motion gets its own random vibration (seed + 0/1/2 for x/y/z)."""
        axis = "xyz"[names.MOTION_AXIS[motion]]
        return signal_lib.random_vibration(
            duration=self.duration, dt=self.timestep,
            seed=self.signal_seed + _MOTION_SEED_OFFSET[motion], axis=axis)

    def welch(self) -> spectra.WelchConfig:
        return spectra.WelchConfig.default(fs=self.sample_rate,
                                           segment_s=min(spectra.DEFAULT_SEGMENT_S,
                                                         self.duration / 2))


def _row(resp: rollout.Responses, i: int) -> rollout.Responses:
    return dataclasses.replace(resp, segments=resp.segments[i:i + 1],
                               diverged=resp.diverged[i:i + 1],
                               settle_time=resp.settle_time[i:i + 1])


def _stack(rows: list[rollout.Responses]) -> rollout.Responses:
    return dataclasses.replace(rows[0], **{f: np.concatenate([getattr(r, f) for r in rows])
                                           for f in ("segments", "diverged", "settle_time")})


def resolve_backend(name: str, devices: int | None = None) -> str:
    """auto: the fused kernel on one GPU (4.4x MJX's step at batch 128, 8x its throughput at
    65,536 on an H100, bench/RESULTS.md); MJX over several GPUs (`devices`: None = all local
    ones) or under `jax.distributed` (only MJX spans devices and processes); else MuJoCo C."""
    multi = jax.process_count() > 1
    if name == "auto":
        if multi:
            return "mjx"
        if jax.default_backend() != "gpu":
            return "mujoco"
        n = jax.local_device_count() if devices is None else int(devices)
        return "fused" if n == 1 else "mjx"
    if name not in names.BACKENDS[1:]:
        raise ValueError(f"unknown backend {name!r}: use {', '.join(names.BACKENDS)}")
    if multi and name == "mujoco":
        raise ValueError("backend mujoco runs on one host; a multi-process (jax.distributed) "
                         "sweep needs backend mjx or auto")
    return name


# ---- MuJoCo C worker pool ------------------------------------------------------------------
_WORKER = {}


def _worker_init(config: rollout.SimConfig):
    # MuJoCo C workers use JAX only for small host-side helpers: keep them off the GPU (each
    # would otherwise preallocate most of its memory).
    jax.config.update("jax_platforms", "cpu")
    from mjx_shm.simulate import mujoco_c

    _WORKER["sim"] = mujoco_c.CSimulator(config)


def _worker_run(args):
    theta, sig = args
    r = _WORKER["sim"].simulate(theta, sig)
    return r.segments[0], r.platform, bool(r.diverged[0]), float(r.settle_time[0]), r.time


class Simulation:
    """Runs batches of parameter vectors with the chosen backend; returns `Responses`."""

    def __init__(self, settings: SimSettings, workers: int | None = None):
        self.settings = settings
        self.backend = resolve_backend(settings.backend, settings.devices)
        self.config = settings.sim_config()
        self._signals = {m: settings.signal(m) for m in names.MOTIONS}
        self._mjx = None
        self._pool = None
        self._pending, self._kept = [], {}       # `prefetch`: rows to add, rows simulated
        # Only an automatic choice of the fused kernel may fall back (to MJX), and only before
        # its first batch succeeded: an explicit `backend: fused` reports its error.
        self._fallback_ok = settings.backend == "auto" and self.backend == "fused"
        self._workers = workers or os.cpu_count() or 1

    def signal(self, motion: str) -> signal_lib.PlatformSignal:
        return self._signals[motion]

    @property
    def segments_dtype(self) -> np.dtype:
        """dtype of the `Responses.segments` this backend returns (JAX's float for the
        batched backends, float64 from MuJoCo C): what the gains programs compile for."""
        if self.backend == "mujoco":
            return np.dtype(np.float64)
        return np.dtype(jax.numpy.result_type(float))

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
        (3 rows) and its start point (3 rows) then share one batch, saving a whole 43 s
        simulation round (~2.9 s on an H100) from a sweep's start; on a GPU a batch of 6
        rows costs what one of 3 does."""
        for m, t in self._checked(requests):
            self._pending += [(m, row) for row in t]

    def run_many(self, requests) -> list[rollout.Responses]:
        """Responses of several (motion, thetas (N, 32)) requests, simulated together: one
        batch for MJX (each row with its motion's signal), one pool map for MuJoCo C; rows
        kept by `prefetch` come from memory, pending ones join the batch."""
        requests = self._checked(requests)
        if not self._pending and not self._kept:
            return self._simulate(requests)
        key = lambda m, row: (m, row.tobytes())                           # noqa: E731
        todo = [(m, t[[key(m, r) not in self._kept for r in t]]) for m, t in requests]
        asked = {key(m, r) for m, t in todo for r in t}
        pending = {key(m, r): (m, r) for m, r in self._pending if key(m, r) not in self._kept}
        self._pending = []
        batch = ([(m, t) for m, t in todo if len(t)]
                 + [(m, r[None]) for k, (m, r) in pending.items() if k not in asked])
        fresh = {}
        for (m, t), resp in zip(batch, self._simulate(batch) if batch else []):
            for i, r in enumerate(t):
                fresh[key(m, r)] = _row(resp, i)
        self._kept.update({k: fresh[k] for k in pending})
        return [_stack([self._kept.get(key(m, r)) or fresh[key(m, r)] for r in t])
                for m, t in requests]

    def _simulate(self, requests) -> list[rollout.Responses]:
        if not requests:
            return []
        sizes = [t.shape[0] for _, t in requests]
        bounds = np.cumsum([0] + sizes)
        thetas = np.concatenate([t for _, t in requests])
        if self.backend in ("mjx", "fused"):
            motions = list(names.MOTIONS)   # always all three signals: one compiled program
            which = np.concatenate([np.full(n, motions.index(m)) for (m, _), n
                                    in zip(requests, sizes)])
            try:
                t_settle, segs, div = self._run_batched(thetas, which)
            except Exception as err:  # noqa: BLE001 - any compiler failure of the kernel
                if not self._fallback_ok:
                    raise
                # `auto` chose the fused kernel and its first batch failed (a Triton build
                # that cannot compile it, an unknown GPU): MJX gives the same responses.
                _log.warning("fused kernel failed on its first batch (%s: %s); backend auto "
                             "falls back to mjx", type(err).__name__, err)
                self.backend, self._mjx, self._fallback_ok = "mjx", None, False
                t_settle, segs, div = self._run_batched(thetas, which)
            self._fallback_ok = False
            out = []
            for (m, _), lo, hi in zip(requests, bounds[:-1], bounds[1:]):
                time, plat = self._mjx.signal_record(self._signals[m])
                out.append(rollout.Responses(time=time, platform=plat, segments=segs[lo:hi],
                                             diverged=div[lo:hi], settle_time=t_settle[lo:hi]))
            return out
        if self._pool is None:
            # "spawn": forking a process that runs JAX threads can deadlock.
            self._pool = cf.ProcessPoolExecutor(
                self._workers, mp_context=multiprocessing.get_context("spawn"),
                initializer=_worker_init, initargs=(self.config,))
        jobs = [(th, self._signals[m]) for m, ts in requests for th in ts]
        res = list(self._pool.map(_worker_run, jobs))
        out = []
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            part = res[lo:hi]
            out.append(rollout.Responses(
                time=part[0][4], platform=part[0][1], segments=np.stack([o[0] for o in part]),
                diverged=np.array([o[2] for o in part]),
                settle_time=np.array([o[3] for o in part])))
        return out

    def _run_batched(self, thetas, which):
        signals = [self._signals[m] for m in names.MOTIONS]
        if self._mjx is None:
            if self.backend == "fused":
                from mjx_shm.simulate import fused

                self._mjx = fused.FusedSimulator(self.config)
                # both kernels compile side by side while the first batch waits for settling
                self._mjx.precompile(signals)
            else:
                self._mjx = rollout.Simulator(self.config)
        settled, t_settle = self._mjx.settle(thetas)
        segs, div = self._mjx.excite_rows(thetas, settled, signals, which)
        return t_settle, segs, div

    def close(self):
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


def bucket_size(n: int, smallest: int = 64) -> int:
    """Rows of `bucket_rows`' result for `n` rows."""
    return max(smallest, 1 << max(n - 1, 0).bit_length())


def bucket_rows(x: np.ndarray, smallest: int = 64) -> np.ndarray:
    """`x` with its first axis padded (last row repeated) to the next power of two
    >= `smallest`.

    The gains and criteria are jitted per shape; a grid search hands them every grid size
    (21-141 rows for sweeps/thesis.yaml), and on an H100 the rounds that brought new sizes
    took up to 12 s longer than a compiled batch (~2 s per new shape and motion, bench/
    RESULTS.md). Buckets bound that to three shapes (64, 128, 256) for the thesis sweep."""
    n = x.shape[0]
    size = bucket_size(n, smallest)
    return x if size == n else np.concatenate([x, np.repeat(x[-1:], size - n, axis=0)])


def responses_to_gains(resp: rollout.Responses, welch: spectra.WelchConfig) -> spectra.GainsArrays:
    """Gains of a batch; a diverged run's gains are NaN (its criterion becomes +inf)."""
    segs = np.asarray(resp.segments)
    g = spectra.gains_for_responses(np.asarray(resp.platform), bucket_rows(segs), welch)
    n = segs.shape[0]
    bad = np.asarray(resp.diverged)[:, None, None, None]
    nan = np.where(bad, np.nan, 1.0)
    return spectra.GainsArrays(np.asarray(g.freqs), np.asarray(g.gain)[:n] * nan,
                               np.asarray(g.phase_deg)[:n] * nan,
                               np.asarray(g.coherence)[:n] * nan)


def criterion_function(name: str, freqs, band=BAND, g_ref: float | None = None):
    """(gains (B, S, D, F), reference (S, D, F), motion) -> (B,) criteria of the named
    criterion on `freqs` and `band` (g_ref: Eq 3.2's weight, original criterion only)."""
    fn = criteria_lib.get_criterion(name)
    kwargs = {"g_ref": g_ref} if (name == "original" and g_ref is not None) else {}
    band = tuple(band)
    return lambda gain, ref, motion: fn(gain, ref, freqs, motion, band=band, **kwargs)


def _criteria(criterion, resp: rollout.Responses, ref: np.ndarray, motion: str,
              welch: spectra.WelchConfig) -> EvalResult:
    """Gains and criteria of one request's responses (+inf where diverged)."""
    g = responses_to_gains(resp, welch)
    diverged = np.asarray(resp.diverged)
    n = g.gain.shape[0]
    crit = np.asarray(criterion(bucket_rows(g.gain), ref, motion), dtype=float)[:n]
    crit = np.where(diverged | ~np.isfinite(crit), np.inf, crit)
    return EvalResult(criterion=crit, diverged=diverged | ~np.isfinite(crit))


_WARM = cf.ThreadPoolExecutor(1, thread_name_prefix="mjx_shm-warm-up")


def warm_up(sim: Simulation, criterion: str, rows, band=BAND, g_ref: float | None = None,
            largest: int = 1024) -> cf.Future:
    """Compiles the gains and criterion programs for every row bucket that requests of
    `rows` rows will use (`bucket_rows`, each motion; buckets above `largest` rows are left
    to their first use), on a background thread, by running them on zero responses of the
    dtypes `sim` returns. Returns the thread's future (its result: the buckets warmed).

    Why: from empty caches these programs compiled on the critical path, after each new
    bucket's simulation (~8 s of a thesis pass on an H100, bench/RESULTS.md); here they
    compile while the simulation kernels compile."""
    welch = sim.settings.welch()
    freqs = welch.freqs()
    crit = criterion_function(criterion, freqs, band, g_ref)
    buckets = sorted({bucket_size(max(int(n), 1)) for n in rows})
    buckets = [b for b in buckets if b <= largest]
    shape = (len(names.RESPONSE_SEGMENTS), len(names.DOFS))
    ref = np.ones(shape + (len(freqs),))          # only its shape and dtype matter
    records = {m: rollout.signal_record(sim.signal(m), sim.config.substeps)
               for m in names.MOTIONS}

    def run():
        for b in buckets:
            for motion, (time, plat) in records.items():
                resp = rollout.Responses(
                    time=time, platform=plat,
                    segments=np.zeros((b, len(time)) + shape, sim.segments_dtype),
                    diverged=np.zeros(b, bool), settle_time=np.zeros(b))
                _criteria(crit, resp, ref, motion, welch)
        return buckets

    def logged():
        try:
            return run()
        except Exception as err:  # noqa: BLE001 - a warm-up failure must not stop a sweep
            _log.warning("warm-up of the gains programs failed (%s: %s); they compile on first "
                         "use", type(err).__name__, err)
            return []

    return _WARM.submit(logged)


class SimEvaluator:
    """`search.loop.Evaluator` backed by the simulation (see module docstring).

    simulation: a `Simulation` of `settings` to use (e.g. the one that simulated the
    synthetic reference, whose compiled programs it then reuses); default: a new one."""

    def __init__(self, settings: SimSettings, reference: reference_lib.Reference,
                 criterion: str = "new", g_ref: float | None = None, band=BAND,
                 simulation: Simulation | None = None):
        self.settings = settings
        self.sim = simulation if simulation is not None else Simulation(settings)
        self.welch = settings.welch()
        self.freqs = self.welch.freqs()
        self.reference = reference
        self.criterion_name = criterion
        self.band = tuple(band)
        self._criterion = criterion_function(criterion, self.freqs, self.band, g_ref)
        self._ref = {}

    def reference_gains(self, motion: str) -> np.ndarray:
        if motion not in self._ref:
            self._ref[motion] = np.asarray(reference_lib.reference_arrays(
                self.reference, motion, self.freqs, band=self.band))
        return self._ref[motion]

    def gains(self, motion: str, thetas) -> tuple[spectra.GainsArrays, np.ndarray]:
        return self.gains_many([(motion, thetas)])[0]

    def gains_many(self, requests) -> list[tuple[spectra.GainsArrays, np.ndarray]]:
        """(gains, diverged) of several (motion, thetas) requests, simulated together."""
        return [(responses_to_gains(r, self.welch), np.asarray(r.diverged))
                for r in self.sim.run_many(requests)]

    def evaluate(self, motion: str, thetas: np.ndarray) -> EvalResult:
        return self.evaluate_many([(motion, thetas)])[0]

    def evaluate_many(self, requests) -> list[EvalResult]:
        """`evaluate` of several (motion, thetas) requests in one simulation batch."""
        return [_criteria(self._criterion, resp, self.reference_gains(motion), motion, self.welch)
                for (motion, _), resp in zip(requests, self.sim.run_many(requests))]

    def gains_table(self, thetas: np.ndarray, node_ids) -> pd.DataFrame:
        """Tidy gains of `thetas` in all three motions plus the reference (for gains.parquet)."""
        frames = []
        many = self.gains_many([(m, thetas) for m in names.MOTIONS])
        for motion, (g, _) in zip(names.MOTIONS, many):
            frames.append(table_lib.gains_to_table(motion, g.freqs, g.gain, g.phase_deg,
                                                   g.coherence, node_ids=list(node_ids)))
        ref = self.reference.table.copy()
        ref["source"] = "reference_synthetic" if self.reference.synthetic else "reference"
        frames.append(ref)
        return pd.concat(frames, ignore_index=True)

    def fingerprint(self) -> str:
        model_xml = builder.SCENE_XML.read_text() + builder.BODY_XML.read_text()
        ref = self.reference.table.to_csv(index=False)
        payload = json.dumps({
            "settings": {k: v for k, v in dataclasses.asdict(self.settings).items()
                         if k not in ("backend", "chunk_size", "devices")},
            "sim": dataclasses.asdict(self.sim.config) | {"chunk_size": None, "devices": None},
            "criterion": self.criterion_name, "band": self.band, "welch": str(self.welch),
        }, sort_keys=True, default=str)
        h = hashlib.sha256()
        for part in (model_xml, ref, payload):
            h.update(part.encode())
        return h.hexdigest()[:16]


# ---- synthetic references ---------------------------------------------------------------------
def noisy_gains_table(simulate, motions, welch: spectra.WelchConfig, seed: int, noise: float,
                      label: str) -> pd.DataFrame:
    """Gains of one parameter set times (1 + noise * N(0, 1)), clipped at 0.05: the rows of a
    SYNTHETIC reference (source "reference_synthetic").

    Args:
      simulate: motion -> `rollout.Responses` of the parameter set (batch of one).
      motions: motions to simulate, in order (the noise draws follow it).
      welch, seed, noise: spectral settings, noise seed and relative noise level.
      label: the parameter set's name, for the error of a diverged run.
    """
    rng = np.random.default_rng(seed)
    frames = []
    for motion in motions:
        resp = simulate(motion)
        if resp.diverged[0]:
            raise ValueError(f"synthetic reference: parameter set {label!r} diverged "
                             f"in {motion} motion")
        g = responses_to_gains(resp, welch)
        gain = np.asarray(g.gain) * np.clip(1.0 + noise * rng.standard_normal(g.gain.shape),
                                            0.05, None)
        df = table_lib.gains_to_table(motion, g.freqs, gain, g.phase_deg, g.coherence,
                                      source="reference_synthetic")
        # Bins outside the excitation band have no input power (H1 undefined): dropped.
        df = df[np.isfinite(df["gain"].to_numpy())]
        frames.append(df.drop(columns=[c for c in ("node",) if c in df.columns]))
    return pd.concat(frames, ignore_index=True)


def synthesize_table(theta: np.ndarray, settings: SimSettings, seed: int, noise: float,
                     label: str, simulation: Simulation | None = None
                     ) -> tuple[pd.DataFrame, dict]:
    """Gains of the model at `theta` with multiplicative noise: a SYNTHETIC reference.
    simulation: a `Simulation` of `settings` to run it (kept open); default: a new one."""
    sim = simulation if simulation is not None else Simulation(settings)
    try:
        resp = dict(zip(names.MOTIONS, sim.run_many([(m, theta[None]) for m in names.MOTIONS])))
        df = noisy_gains_table(resp.__getitem__, names.MOTIONS,
                               settings.welch(), seed, noise, label)
    finally:
        if simulation is None:
            sim.close()
    meta = {"params": label, "seed": str(seed), "noise": str(noise),
            "settings": json.dumps(dataclasses.asdict(settings)),
            "note": "SYNTHETIC reference generated by mjx_shm from its own model; not measured data"}
    return df, meta


def synthesize_reference(params_name: str, seed: int, noise: float, out: Path, sim_spec) -> Path:
    """CLI `mjx-shm reference synth`: writes a synthetic reference file (parquet or CSV)."""
    settings = SimSettings.from_spec(sim_spec)
    theta = params_lib.get_set(params_name).to_array()
    df, meta = synthesize_table(theta, settings, seed, noise, params_name)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    reference_lib.write_reference(df, out, synthetic=True, meta=meta)
    return out


def build_evaluator(config, warm: bool | None = None) -> SimEvaluator:
    """The evaluator of a sweep definition (`sweep.config.SweepConfig`). One `Simulation`
    serves the synthetic reference and the search, so its programs compile once.

    warm: compile the gains and criterion programs of the sweep's grid sizes in the
    background (`warm_up`); default: on a GPU with a batched backend, where compilation,
    not simulation, decides a short sweep's start (CPU cores are busy simulating)."""
    settings = SimSettings.from_spec(config.simulation, chunk_size=config.batch.chunk_size,
                                     devices=config.batch.devices)
    sim = Simulation(settings)
    # the search starts by evaluating its start point: simulated with the reference's batch
    sim.prefetch([(m, config.start_theta()[None]) for m in names.MOTIONS])
    if warm is None:
        warm = sim.backend in ("fused", "mjx") and jax.default_backend() == "gpu"
    if warm:
        warm_up(sim, config.criterion.name, [1] + [g.size + 1 for g in config.pairs],
                g_ref=config.criterion.g_ref)
    # Each process of a jax.distributed run caches a synthetic one in its own folder.
    ref = sweep_reference(config, settings, distributed.output_folder(Path(config.output)),
                          simulation=sim)
    return SimEvaluator(settings, ref, criterion=config.criterion.name,
                        g_ref=config.criterion.g_ref, simulation=sim)


def sweep_reference(config, settings: SimSettings, folder: Path,
                    simulation: Simulation | None = None) -> reference_lib.Reference:
    """The reference of a sweep definition: its file, or its synthetic spec simulated once
    (by `simulation` if given) and cached in `folder` (reference_synthetic.parquet)."""
    if config.reference.file is not None:
        return reference_lib.load_reference(config.reference.file)
    return _cached_synthetic(config.reference.synthetic, settings,
                             Path(folder) / "reference_synthetic.parquet", simulation)


def _cached_synthetic(spec, settings: SimSettings, path: Path,
                      simulation: Simulation | None = None) -> reference_lib.Reference:
    """A synthetic reference is simulated once per output folder and reused on resume."""
    key = json.dumps({"spec": dataclasses.asdict(spec), "settings": {
        k: v for k, v in dataclasses.asdict(settings).items()
        if k not in ("backend", "chunk_size", "devices")}},
        sort_keys=True)
    if path.is_file():
        ref = reference_lib.load_reference(path)
        if ref.meta.get("key") == key:
            return ref
    theta = params_lib.get_set(spec.params).to_array()
    df, meta = synthesize_table(theta, settings, spec.seed, spec.noise, spec.params,
                                simulation)
    meta["key"] = key
    path.parent.mkdir(parents=True, exist_ok=True)
    reference_lib.write_reference(df, path, synthetic=True, meta=meta)
    return reference_lib.load_reference(path)
