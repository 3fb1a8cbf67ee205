"""Ensembles (`simulation.ensemble: K`, issue 24; docs/signal.md, "Ensembles").

(a) K = 1 is the long record exactly: same signal, responses, gains, and the definition hashes
    and cache keys of sweeps written before ensembles existed.
(b) K > 1: responses (N, K, T_k, 3, 6), each record an independent long-record simulation of
    that record's signal with its transient dropped.
(c) an ensemble's gains are SciPy's H1 over every segment of every record, pooled.
(d) bad values raise errors naming the key; (e) a diverged record makes its row diverged.

Simulations run on the CPU backend `auto` picks (native, or MuJoCo C without a compiler) at
4 s, 0.5 s settle, 50 Hz: the whole file takes seconds.
"""

import dataclasses
import hashlib
import json
import logging
import re

import numpy as np
import pytest
import scipy.signal as ss
import yaml

from mjx_shm import cli
from mjx_shm.criterion import reference as reference_lib
from mjx_shm.model import names, params
from mjx_shm.response import spectra
from mjx_shm.search import evaluate
from mjx_shm.simulate import backend as backend_lib, simulation
from mjx_shm.simulate.engines import rollout
from mjx_shm.simulate.physics import signal as signal_lib
from mjx_shm.simulate.settings import (
    ENSEMBLE_SEED_STRIDE, FADE_IN_S, MOTION_SEED_OFFSET, WELCH_SEGMENT_S, SettingsError,
    SimSettings,
)
from mjx_shm.sweep.blocks import ReferenceSpec, SyntheticSpec
from mjx_shm.sweep.config import ConfigError, load_config, parse_config

# A record of an ensemble against the same record simulated alone, by the same backend: each
# row is computed on its own (a thread or worker per row), so they agree bit for bit.
RECORD_ATOL = 0.0
# Our JAX Welch/CSD against SciPy's on the same float64 data, or against itself on another
# batch shape (XLA's sums in another order), relative.
SCIPY_RTOL = 1e-10

THETA = params.get_set("thesis_grid").to_array()
BASE = SimSettings(duration=4.0, settle_time=0.5, sample_rate=50.0, chunk_size=4)
K2 = dataclasses.replace(BASE, ensemble=2, ensemble_transient=1.0)
SWEEPS = ("sweeps/demo.yaml", "sweeps/thesis.yaml", "sweeps/thesis_fine.yaml")
# SimSettings' fields before ensembles existed: what the stored hashes were computed from
LEGACY_FIELDS = ("timestep", "duration", "sample_rate", "settle_time", "signal_seed", "backend",
                 "chunk_size", "devices")


@pytest.fixture(scope="module")
def long_sim():
    sim = simulation.Simulation(BASE, workers=2)
    yield sim
    sim.close()


@pytest.fixture(scope="module")
def ensemble_sim():
    sim = simulation.Simulation(K2, workers=2)
    yield sim
    sim.close()


# ---- (a) K = 1 is the long record ------------------------------------------------------------

def test_long_record_signal_is_the_thesis_random_vibration():
    for m in names.MOTIONS:
        want = signal_lib.random_vibration(duration=BASE.duration, dt=BASE.timestep,
                                           seed=BASE.signal_seed + MOTION_SEED_OFFSET[m],
                                           fade_in=FADE_IN_S,
                                           axis=names.motion_axis_letter(m))
        [got] = dataclasses.replace(BASE, ensemble_transient=5.0).record_signals(m)
        for field in ("time", "acceleration", "velocity", "displacement"):
            np.testing.assert_array_equal(getattr(got, field), getattr(want, field))
            np.testing.assert_array_equal(getattr(BASE.signal(m), field), getattr(want, field))
        assert got.meta == want.meta
    assert BASE.transient_samples == 0 and BASE.record_duration == BASE.duration
    assert WELCH_SEGMENT_S == spectra.DEFAULT_SEGMENT_S


def test_long_record_responses_and_gains_are_the_backends_own(long_sim):
    """K = 1: what Simulation returns is the backend's batch of the three long signals, and the
    gains are `frequency_response` of those arrays: the path before ensembles existed."""
    thetas = np.stack([THETA, THETA * 1.05])
    resp = long_sim.run("lateral", thetas)
    raw = backend_lib.make_backend(BASE.backend, BASE.sim_config(), workers=2)
    try:
        batch = raw.simulate(thetas, [BASE.signal(m) for m in names.MOTIONS],
                             np.full(2, names.MOTIONS.index("lateral")))
    finally:
        raw.close()
    assert resp.segments.shape == batch.segments.shape == (2, 200, 3, 6)
    np.testing.assert_array_equal(resp.segments, batch.segments)
    np.testing.assert_array_equal(resp.settle_time, batch.settle_time)
    t_rec, plat = rollout.signal_record(BASE.signal("lateral"), BASE.sim_config().substeps)
    np.testing.assert_array_equal(resp.time, t_rec)
    np.testing.assert_array_equal(resp.platform, plat)
    assert not resp.diverged.any()
    welch = evaluate.welch_for(BASE)
    g = evaluate.responses_to_gains(resp, welch)
    # the gains program of a long record, on the rows padded to their bucket, as before
    old = spectra.gains_for_responses(plat, evaluate.bucket_rows(batch.segments), welch)
    np.testing.assert_array_equal(g.gain, np.asarray(old.gain)[:2])
    np.testing.assert_array_equal(g.coherence, np.asarray(old.coherence)[:2])
    _, h, coh = spectra.frequency_response(plat, np.moveaxis(batch.segments, 1, -1), welch)
    np.testing.assert_allclose(g.gain, np.abs(h), rtol=SCIPY_RTOL)    # unpadded: round-off


@pytest.mark.parametrize("path", SWEEPS)
def test_definition_hashes_of_existing_sweeps_are_unchanged(path):
    config = load_config(path)
    legacy = {k: getattr(config.simulation, k) for k in LEGACY_FIELDS}
    definition = config.definition()
    assert set(definition["simulation"]) == set(LEGACY_FIELDS) - {"chunk_size", "devices"}
    definition["simulation"] = {k: v for k, v in legacy.items()
                                if k not in ("chunk_size", "devices")}
    want = hashlib.sha256(json.dumps(definition, sort_keys=True).encode()).hexdigest()[:16]
    assert config.definition_hash() == want
    assert set(config.simulation.physics()) == set(LEGACY_FIELDS) - {"backend", "chunk_size",
                                                                      "devices"}
    # ensemble: 1 written out, with any transient, is the same definition; 2 is another
    data = yaml.safe_load(open(path))
    sim = data.setdefault("simulation", {})
    for extra, same in (({"ensemble": 1}, True), ({"ensemble": 1, "ensemble_transient": 3}, True),
                        ({"ensemble": 2}, False)):
        edited = dict(data, simulation=dict(sim, **extra))
        assert (parse_config(edited, source=path).definition_hash() == want) is same


# ---- (b) K > 1: K records side by side ----------------------------------------------------------

def test_records_are_independent_long_records_after_their_transient(ensemble_sim):
    thetas = np.stack([THETA, THETA * 0.9])
    resp = ensemble_sim.run("vertical", thetas)
    k, drop = K2.ensemble, K2.transient_samples
    t_k = int(round(K2.record_duration * K2.sample_rate))
    assert resp.segments.shape == (2, k, t_k, 3, 6) and drop == 50
    assert resp.platform.shape == (k, t_k) and resp.time.shape == (t_k,)
    assert resp.diverged.shape == (2,) and not resp.diverged.any()
    for j, sig in enumerate(ensemble_sim.signals("vertical")):
        assert sig.meta["seed"] == MOTION_SEED_OFFSET["vertical"] + ENSEMBLE_SEED_STRIDE * j
        assert sig.n_samples * sig.dt == pytest.approx(K2.record_duration + 1.0)
        alone = simulation.Simulation(
            dataclasses.replace(BASE, duration=K2.record_duration + K2.ensemble_transient),
            workers=2, signals={"vertical": sig})
        try:
            want = alone.run("vertical", thetas)
        finally:
            alone.close()
        np.testing.assert_allclose(resp.segments[:, j], want.segments[:, drop:], rtol=0,
                                   atol=RECORD_ATOL)
        np.testing.assert_array_equal(resp.platform[j], want.platform[drop:])
        np.testing.assert_array_equal(resp.time, want.time[drop:])
        np.testing.assert_array_equal(resp.settle_time, want.settle_time)
    assert np.abs(resp.segments).max() > 1e-3              # the body really moved


def test_ensemble_rows_are_cached_per_parameter_set(monkeypatch):
    fake = _FakeBackend()
    monkeypatch.setattr(simulation, "make_backend", lambda *a, **k: fake)
    sim = simulation.Simulation(K2)
    a, b = THETA, THETA * 1.1
    first = sim.run_many([("lateral", a[None]), ("fore_aft", b[None])])
    assert len(fake.calls) == 1
    signals, which = fake.calls[0]
    assert len(signals) == 3 * 2                         # fixed: 3 motions x K records
    np.testing.assert_array_equal(which, [2, 3, 0, 1])   # record k of motion m: 2 m + k
    again = sim.run_many([("lateral", np.stack([a, a]))])
    assert len(fake.calls) == 1                          # from memory
    np.testing.assert_array_equal(again[0].segments[1], first[0].segments[0])


def test_warm_up_compiles_the_ensembles_gains(monkeypatch):
    monkeypatch.setattr(simulation, "make_backend", lambda *a, **k: _FakeBackend())
    sim = simulation.Simulation(K2)
    t_rec, plat = sim.record("lateral")
    assert plat.shape == (2, t_rec.shape[0]) == (2, 100)
    assert evaluate.warm_up(sim, "new", [1]).result() == [64]     # [] if it failed


# ---- (c) the pooled estimate is SciPy's over every segment -----------------------------------

def _scipy_pooled_gains(platform, segments, welch):
    """|H1| and coherence from SciPy's one-segment periodograms of every segment of every
    record, averaged together; platform (K, T), segments (B, K, T, 3, 6)."""
    kw = dict(fs=welch.fs, window=welch.window, nperseg=welch.nperseg, noverlap=0,
              detrend=welch.detrend)
    step = welch.nperseg - welch.noverlap
    starts = range(0, platform.shape[1] - welch.nperseg + 1, step)
    y = np.moveaxis(segments, (1, 2), (-2, -1))                       # (B, 3, 6, K, T)
    cuts = [(platform[r, s:s + welch.nperseg], y[..., r, s:s + welch.nperseg])
            for r in range(platform.shape[0]) for s in starts]
    p_uy = np.mean([ss.csd(u, v, **kw)[1] for u, v in cuts], axis=0)[..., 1:]
    p_uu = np.mean([ss.welch(u, **kw)[1] for u, _ in cuts], axis=0)[1:]
    p_yy = np.mean([ss.welch(v, **kw)[1] for _, v in cuts], axis=0)[..., 1:]
    return np.abs(p_uy / p_uu), np.abs(p_uy) ** 2 / (p_uu * p_yy), len(cuts)


def test_simulated_ensemble_gains_equal_scipy_pooled(ensemble_sim):
    resp = ensemble_sim.run("fore_aft", THETA[None])
    welch = evaluate.welch_for(K2)
    assert welch.nperseg == 100                        # the long record's 2 s: 0.5 Hz bins
    g = evaluate.responses_to_gains(resp, welch)
    gain, coh, n_seg = _scipy_pooled_gains(resp.platform, resp.segments, welch)
    assert n_seg == K2.ensemble * welch.n_segments(resp.platform.shape[1])
    band = np.asarray(spectra.band_mask(g.freqs, 0.25, 8.0))
    np.testing.assert_allclose(g.gain[0][..., band], gain[0][..., band], rtol=SCIPY_RTOL)
    np.testing.assert_allclose(g.coherence[0][..., band], coh[0][..., band], rtol=SCIPY_RTOL,
                               atol=1e-12)


def test_responses_to_gains_pools_segments_like_scipy():
    """Several overlapping segments per record, rows padded to a bucket: every row is SciPy's
    pooled H1 over its K records; a diverged row's gains are NaN."""
    rng = np.random.default_rng(5)
    b, k, t = 3, 3, 430
    plat = rng.standard_normal((k, t))
    segs = (0.5 * np.roll(plat, 3, axis=-1)[None, :, :, None, None]
            + 0.2 * rng.standard_normal((b, k, t, 3, 6)))
    welch = spectra.WelchConfig(fs=20.0, nperseg=128, noverlap=64)
    resp = rollout.Responses(time=np.arange(t) / 20.0, platform=plat, segments=segs,
                             diverged=np.array([False, True, False]), settle_time=np.zeros(b))
    g = evaluate.responses_to_gains(resp, welch)
    gain, coh, n_seg = _scipy_pooled_gains(plat, segs, welch)
    assert n_seg == k * welch.n_segments(t) == 15
    for i in (0, 2):
        np.testing.assert_allclose(g.gain[i], gain[i], rtol=SCIPY_RTOL)
        np.testing.assert_allclose(g.coherence[i], coh[i], rtol=SCIPY_RTOL)
    assert np.isnan(g.gain[1]).all()


@pytest.mark.parametrize("k, segments", [(1, 7), (2, 6), (4, 4)])
def test_segment_counts_of_docs_signal_md(k, segments):
    """40 s at 100 Hz, 10 s segments with 50 % overlap: one record 7 segments; K = 2: 2 x 3;
    K = 4: 4 x 1 (docs/signal.md)."""
    s = SimSettings(ensemble=k)
    welch = evaluate.welch_for(s)
    assert welch.nperseg == 1000
    assert k * welch.n_segments(int(round(s.record_duration * s.sample_rate))) == segments


# ---- synthetic references are long records -----------------------------------------------------

def test_synthetic_reference_is_the_long_record_whatever_the_ensemble(tmp_path, monkeypatch,
                                                                     ensemble_sim):
    ref_long, meta = evaluate.synthesize_table(THETA, BASE, 0, 0.05, "thesis_grid")
    ref_k2, meta_k2 = evaluate.synthesize_table(THETA, K2, 0, 0.05, "thesis_grid",
                                                simulation=ensemble_sim)
    assert ref_k2.equals(ref_long) and meta_k2 == meta
    assert "ensemble" not in json.loads(meta["settings"])
    spec = ReferenceSpec(synthetic=SyntheticSpec(params="thesis_grid", seed=0, noise=0.05))
    first = evaluate.sweep_reference(spec, BASE, tmp_path)

    def no_simulation(*a, **k):
        raise AssertionError("the cached long-record reference should have been reused")

    monkeypatch.setattr(evaluate, "synthesize_table", no_simulation)
    again = evaluate.sweep_reference(spec, K2, tmp_path)      # same cache key
    assert again.table.equals(first.table)
    ev = evaluate.SimEvaluator(K2, again, simulation=ensemble_sim)
    res = ev.evaluate("vertical", THETA[None])
    assert np.isfinite(res.criterion).all() and not res.diverged.any()


# ---- (d) bad values ----------------------------------------------------------------------------

def test_reference_synth_from_an_ensemble_sweep_is_the_long_record(tmp_path):
    """`mjx-shm reference synth --sweep` of a K = 2 sweep writes the long record's gains."""
    sweep = yaml.safe_load(open("sweeps/demo.yaml"))
    sweep["simulation"] = {"duration": BASE.duration, "sample_rate": BASE.sample_rate,
                           "settle_time": BASE.settle_time, "ensemble": 2,
                           "ensemble_transient": 1.0}
    (tmp_path / "k2.yaml").write_text(yaml.safe_dump(sweep))
    out = tmp_path / "ref.parquet"
    assert cli.main(["reference", "synth", "--sweep", str(tmp_path / "k2.yaml"),
                     "--out", str(out)]) == 0
    long = tmp_path / "long.parquet"
    reference_lib.write_reference(evaluate.synthesize_table(THETA, BASE, 0, 0.05, "thesis_grid")[0],
                                  long, synthetic=True)
    assert reference_lib.load_reference(out).table.equals(reference_lib.load_reference(long).table)


@pytest.mark.parametrize("values, key, words", [
    ({"ensemble": 0}, "ensemble", "integer >= 1"),
    ({"ensemble": 2.0}, "ensemble", "integer >= 1"),
    ({"ensemble": True}, "ensemble", "integer >= 1"),
    ({"ensemble": 2, "ensemble_transient": -1.0}, "ensemble_transient", ">= 0"),
    ({"ensemble": 2, "ensemble_transient": float("nan")}, "ensemble_transient", ">= 0"),
    ({"ensemble": 3, "duration": 40.0, "sample_rate": 100.0}, "ensemble",
     "13.3333 s is not a whole number of samples at 100 Hz"),
    ({"ensemble": 5, "duration": 40.0}, "ensemble",
     "5 records of 8 s are shorter than the 10 s Welch segment of the 40 s record "
     "(0.1 Hz bins); at most 4 records"),
    ({"ensemble": 2, "ensemble_transient": 0.015}, "ensemble_transient",
     "0.015 s is not a whole number of samples at 100 Hz"),
])
def test_bad_settings_name_the_key(values, key, words):
    with pytest.raises(SettingsError, match=rf"^simulation\.{key}: .*{re.escape(words)}"):
        SimSettings(**values)


@pytest.mark.parametrize("block, message", [
    ({"ensemble": 0}, "simulation.ensemble: must be >= 1, got 0"),
    ({"ensemble": 1.5}, "simulation.ensemble: expected an integer, got 1.5"),
    ({"ensemble": "four"}, "simulation.ensemble: expected an integer, got 'four'"),
    ({"ensemble_transient": -2}, "simulation.ensemble_transient: must be >= 0, got -2"),
    ({"ensemble": 3}, "simulation.ensemble: 3 records of 4 s are shorter than the 6 s Welch "
                      "segment of the 12 s record"),
    ({"ensmble": 2}, "simulation.ensmble: unknown key; did you mean 'ensemble'?"),
])
def test_yaml_errors_name_file_and_key(block, message):
    data = yaml.safe_load(open("sweeps/demo.yaml"))
    data["simulation"] = dict(data.get("simulation", {}), **block)
    with pytest.raises(ConfigError) as err:
        parse_config(data, source="sweeps/demo.yaml")
    assert str(err.value).startswith(f"sweeps/demo.yaml: {message}")


def test_an_ensemble_refuses_a_given_signal(monkeypatch):
    monkeypatch.setattr(simulation, "make_backend", lambda *a, **k: _FakeBackend())
    with pytest.raises(ValueError, match="simulation.ensemble 2: .* needs ensemble 1"):
        simulation.Simulation(K2, signals={"vertical": K2.signal("vertical")})


# ---- (e) a diverged record ---------------------------------------------------------------------

class _FakeBackend(backend_lib.CpuBackend):
    """Rows move with their platform signal at half its amplitude; `bad` rows of the batch
    turn non-finite, `flagged` rows carry the backend's own flag."""

    name = "fake"

    def __init__(self, bad=(), flagged=()):
        self.bad, self.flagged, self.calls = set(bad), set(flagged), []

    def simulate(self, thetas, signals, which):
        self.calls.append((signals, np.asarray(which)))
        substeps = K2.sim_config().substeps
        plats = [signal_lib.translation(s)[0][substeps - 1::substeps] for s in signals]
        segs = np.zeros((len(thetas), plats[0].shape[0], 3, 6))
        for i, w in enumerate(which):
            segs[i, :, :, :3] = 0.5 * plats[w][:, None, :]
            if i in self.bad:
                segs[i, -5:] = np.nan
        flags = np.array([i in self.flagged for i in range(len(thetas))])
        return backend_lib.Batch(segs, flags, np.full(len(thetas), 0.25))


def test_a_diverged_record_makes_its_row_diverged(monkeypatch, caplog):
    # batch rows 2 k + j: row 0's record 1 goes non-finite, row 2's record 0 is flagged
    fake = _FakeBackend(bad={1}, flagged={4})
    monkeypatch.setattr(simulation, "make_backend", lambda *a, **k: fake)
    sim = simulation.Simulation(K2)
    thetas = np.stack([THETA, THETA, THETA])
    with caplog.at_level(logging.WARNING, logger=simulation.__name__):
        resp = sim.run("vertical", thetas)
    np.testing.assert_array_equal(resp.diverged, [True, False, True])
    assert "record 2 of 2: non-finite response" in caplog.text
    assert "record 1 of 2: the simulator flagged it" in caplog.text
    np.testing.assert_array_equal(resp.settle_time, 0.25)
    g = evaluate.responses_to_gains(resp, evaluate.welch_for(K2))
    assert np.isnan(g.gain[[0, 2]]).all() and np.isnan(g.coherence[[0, 2]]).all()
    band = np.asarray(spectra.band_mask(g.freqs, 0.25, 8.0))
    z = names.DOFS.index("z")
    assert np.isfinite(g.gain[1][..., band]).all()
    np.testing.assert_allclose(g.gain[1, :, z][:, band], 0.5, rtol=1e-12)


def test_a_backend_chunk_holds_every_record_of_its_parameter_sets():
    # chunk_size counts parameter sets: an ensemble's K records of a chunk run in the same
    # compiled batch, side by side (one chain of steps), not in K chunks one after another
    assert BASE.sim_config().chunk_size == BASE.chunk_size
    assert K2.sim_config().chunk_size == 2 * BASE.chunk_size
    k4 = SimSettings(chunk_size=256, ensemble=4)
    assert k4.sim_config().chunk_size == 1024
