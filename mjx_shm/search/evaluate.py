"""The simulator-backed evaluator: parameter vectors -> responses -> gains -> criterion.

The simulation itself (backends, batching, the row cache) is `mjx_shm.simulate.simulation`;
this module turns its responses into gains and criterion values,
warms the gains programs up, and builds the synthetic references.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import hashlib
import json
import logging
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pandas as pd

from mjx_shm.criterion import criteria as criteria_lib
from mjx_shm.criterion import reference as reference_lib
from mjx_shm.model import builder, names, params as params_lib
from mjx_shm.response import spectra, table as table_lib
from mjx_shm.search.loop import EvalResult
from mjx_shm.search.settings import BAND
from mjx_shm.simulate.engines import distributed, rollout
from mjx_shm.simulate.physics import contact
from mjx_shm.simulate.settings import SimSettings
from mjx_shm.simulate.simulation import Simulation

_log = logging.getLogger(__name__)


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


def welch_for(settings: SimSettings) -> spectra.WelchConfig:
    """The Welch settings of `settings`' records: 10 s segments (0.1 Hz resolution), or half
    the record where it is shorter (`SimSettings.welch_segment_s`: the long record's, so
    an ensemble's gains have the bins of the long record's)."""
    return spectra.WelchConfig.default(fs=settings.sample_rate,
                                       segment_s=settings.welch_segment_s)


def responses_to_gains(resp: rollout.Responses, welch: spectra.WelchConfig) -> spectra.GainsArrays:
    """Gains of a batch (a long record's or an ensemble's, `spectra.gains_for_responses`);
    a diverged run's gains are NaN (its criterion becomes +inf)."""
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
    welch = welch_for(sim.settings)
    freqs = welch.freqs()
    crit = criterion_function(criterion, freqs, band, g_ref)
    buckets = sorted({bucket_size(max(int(n), 1)) for n in rows})
    buckets = [b for b in buckets if b <= largest]
    shape = (len(names.RESPONSE_SEGMENTS), len(names.DOFS))
    ref = np.ones(shape + (len(freqs),))          # only its shape and dtype matter
    records = {m: sim.record(m) for m in names.MOTIONS}

    def run():
        for b in buckets:
            for motion, (t_rec, plat) in records.items():
                resp = rollout.Responses(
                    time=t_rec, platform=plat,
                    segments=np.zeros((b,) + plat.shape + shape, sim.segments_dtype),
                    diverged=np.zeros(b, bool), settle_time=np.zeros(b))
                _criteria(crit, resp, ref, motion, welch)
        return buckets

    def logged():
        t0 = time.perf_counter()
        try:
            done = run()
            _log.info("gains programs compiled for row buckets %s in %.1f s (background)",
                      done, time.perf_counter() - t0)
            return done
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
        self.welch = welch_for(settings)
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
        """(gains, diverged) of several (motion, thetas[, signal seed]) requests
        (`simulation.Request`), simulated together."""
        return [(responses_to_gains(r, self.welch), np.asarray(r.diverged))
                for r in self.sim.run_many(requests)]

    def evaluate(self, motion: str, thetas: np.ndarray) -> EvalResult:
        return self.evaluate_many([(motion, thetas)])[0]

    def evaluate_many(self, requests) -> list[EvalResult]:
        """`evaluate` of several (motion, thetas[, signal seed]) requests in one simulation
        batch."""
        return [_criteria(self._criterion, resp, self.reference_gains(req[0]), req[0], self.welch)
                for req, resp in zip(requests, self.sim.run_many(requests))]

    def gains_table(self, thetas: np.ndarray, node_ids) -> pd.DataFrame:
        """Tidy gains of `thetas` in all three motions plus the reference (for gains.parquet)."""
        frames = []
        many = self.gains_many([(m, thetas) for m in names.MOTIONS])
        for motion, (g, div) in zip(names.MOTIONS, many):
            frames.append(table_lib.gains_to_table(motion, g.freqs, g.gain, g.phase_deg,
                                                   g.coherence, node_ids=list(node_ids),
                                                   diverged=div))
        ref = self.reference.table.copy()
        ref["source"] = "reference_synthetic" if self.reference.synthetic else "reference"
        ref["diverged"] = False
        frames.append(ref)
        return pd.concat(frames, ignore_index=True)

    def close(self, kill: bool = False) -> None:
        """Ends the simulation's worker processes (`Simulation.close`)."""
        self.sim.close(kill=kill)

    def fingerprint(self) -> str:
        model_xml = builder.SCENE_XML.read_text() + builder.BODY_XML.read_text()
        ref = self.reference.table.to_csv(index=False)
        payload = json.dumps({
            "settings": self.settings.physics(),
            "sim": dataclasses.asdict(self.sim.config) | {"chunk_size": None, "devices": None},
            "criterion": self.criterion_name, "band": self.band, "welch": str(self.welch),
            "contact_law": contact.LAW_VERSION,
        }, sort_keys=True, default=str)
        h = hashlib.sha256()
        for part in (model_xml, ref, payload):
            h.update(part.encode())
        return h.hexdigest()[:16]


# ---- synthetic references ---------------------------------------------------------------------
SYNTHETIC_REFERENCE = "reference_synthetic.parquet"     # a sweep's cached one, in its folder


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
                     label: str, simulation: Simulation | None = None,
                     signal_seed: int | None = None) -> tuple[pd.DataFrame, dict]:
    """Gains of the model at `theta` with multiplicative noise: a SYNTHETIC reference.

    It stands in for a measurement, so it is always the long record of `settings`
    (`SimSettings.long_record`): a sweep of any `ensemble` fits the same reference.
    simulation: a `Simulation` of `settings` to run it (kept open) where it simulates long
    records; default, or for an ensemble's: a new one. signal_seed: the random vibration's
    seed (`simulation.Request`; default `settings.signal_seed`), recorded in the metadata's
    settings."""
    settings = settings.long_record()
    own = simulation is None or simulation.settings.ensemble != 1
    sim = Simulation(settings) if own else simulation
    try:
        resp = dict(zip(names.MOTIONS, sim.run_many([(m, theta[None], signal_seed)
                                                     for m in names.MOTIONS])))
        df = noisy_gains_table(resp.__getitem__, names.MOTIONS,
                               welch_for(settings), seed, noise, label)
    finally:
        if own:
            sim.close()
    if signal_seed is not None:
        settings = dataclasses.replace(settings, signal_seed=int(signal_seed))
    meta = {"params": label, "seed": str(seed), "noise": str(noise),
            "settings": json.dumps(settings.as_dict()),
            "note": "SYNTHETIC reference generated by mjx_shm from its own model; not measured data"}
    return df, meta


def synthesize_reference(params_name: str, seed: int, noise: float, out: Path,
                         settings: SimSettings) -> Path:
    """CLI `mjx-shm reference synth`: writes a synthetic reference file (parquet or CSV)."""
    theta = params_lib.get_set(params_name).to_array()
    df, meta = synthesize_table(theta, settings, seed, noise, params_name)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    reference_lib.write_reference(df, out, synthetic=True, meta=meta)
    return out


def check_reference(file: Path, settings: SimSettings, motions) -> None:
    """A reference file holds every gain the criterion needs, over the criterion band, for
    every one of `motions` (a sweep's: the pass-end checks evaluate all its pairs' motions).

    Why first: a reference lacking one motion used to fail only at that motion's first grid,
    after 9-38 s of simulation and with the output folder already written (issue 25).
    Synthetic references are made from the model and cover everything.

    Raises:
      ValueError naming the file, motion, segment and dof (`reference.reference_arrays`).
    """
    ref = reference_lib.load_reference(file)
    freqs = welch_for(settings).freqs()
    for motion in sorted(set(motions)):
        reference_lib.reference_arrays(ref, motion, freqs, band=BAND)


def build_evaluator(settings: SimSettings, reference, criterion, start: np.ndarray,
                    grid_rows, folder: Path, warm: bool | None = None,
                    evaluator: type | None = None) -> SimEvaluator:
    """The evaluator of a sweep. One `Simulation` serves the synthetic reference and the
    search, so its programs compile once (an ensemble's reference, a long record, runs in a
    `Simulation` of its own, `synthesize_table`).

    Args:
      settings: what to simulate.
      reference: where the reference comes from (`file` or `synthetic`, `sweep_reference`).
      criterion: `name` and `g_ref` of the criterion.
      start: (32,) the search's start point, simulated along with the reference.
      grid_rows: rows of the requests the search will make (a grid and its incumbent).
      folder: output folder (a synthetic reference is cached there).
      warm: compile the gains and criterion programs of `grid_rows` in the background
        (`warm_up`); default: where the backend is accelerated, where compilation, not
        simulation, decides a short sweep's start (CPU cores are busy simulating).
      evaluator: `SimEvaluator` (default) or a subclass with its constructor
        (`search.linear.EVALUATORS` for `settings.method`).
    """
    sim = Simulation(settings)
    _log.info("simulation: backend %s on %s", sim.backend, sim.device_summary())
    # the search starts by evaluating its start point: simulated with the reference's batch
    sim.prefetch([(m, np.asarray(start)[None]) for m in names.MOTIONS])
    if warm is None:
        warm = sim.accelerated
    if warm:
        warm_up(sim, criterion.name, [1] + list(grid_rows), g_ref=criterion.g_ref)
    # Each process of a jax.distributed run caches a synthetic one in its own folder.
    ref = sweep_reference(reference, settings, distributed.output_folder(Path(folder)),
                          simulation=sim)
    return (evaluator or SimEvaluator)(settings, ref, criterion=criterion.name,
                                       g_ref=criterion.g_ref, simulation=sim)


def sweep_reference(reference, settings: SimSettings, folder: Path,
                    simulation: Simulation | None = None) -> reference_lib.Reference:
    """A sweep's reference: `reference.file`, or `reference.synthetic` (a bundled set, seed
    and noise) simulated once, as a long record (by `simulation` if given and it simulates
    long records), and cached in `folder` (reference_synthetic.parquet)."""
    if reference.file is not None:
        return reference_lib.load_reference(reference.file)
    return _cached_synthetic(reference.synthetic, settings,
                             Path(folder) / SYNTHETIC_REFERENCE, simulation)


def _cached_synthetic(spec, settings: SimSettings, path: Path,
                      simulation: Simulation | None = None) -> reference_lib.Reference:
    """A synthetic reference is simulated once per output folder and reused on resume; a
    long record whatever `settings.ensemble` (`synthesize_table`), so its key ignores it."""
    key = json.dumps({"spec": dataclasses.asdict(spec),
                      "settings": settings.long_record().physics(),
                      # the gains' precision: a float32 reference is not a float64 run's
                      "float": np.dtype(jnp.result_type(float)).name,
        "model": hashlib.sha256((builder.SCENE_XML.read_text() + builder.BODY_XML.read_text())
                                .encode()).hexdigest(),
        "contact_law": contact.LAW_VERSION}, sort_keys=True)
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
