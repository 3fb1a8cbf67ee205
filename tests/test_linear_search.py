"""`simulation.method: linear` and `screen` (search/linear.py): the YAML keys, the evaluators'
routing against the time-domain evaluator and the linearised gains computed directly, and a
screen's rows through the search's cache.

Native backend at tiny settings (4 s records at 50 Hz: 2 s Welch segments); the reference is
synthesised once from thesis_grid (noise 0). The linearised model in worker processes
(`response.linear_pool`) equals this process's to POOL_RTOL / POOL_ATOL.
"""

from __future__ import annotations

import copy
import dataclasses
import logging

import numpy as np
import pandas as pd
import pytest

from mjx_shm.criterion import criteria, reference as reference_lib
from mjx_shm.model import names, params
from mjx_shm.response import linear, spectra
from mjx_shm.search import evaluate, loop
from mjx_shm.search import linear as linear_search
from mjx_shm.search.settings import BAND
from mjx_shm.simulate.engines import native
from mjx_shm.simulate.settings import SimSettings
from mjx_shm.sweep import runner
from mjx_shm.sweep.config import ConfigError, parse_config, with_overrides

THETA = params.get_set("thesis_grid").to_array()
POOL_RTOL, POOL_ATOL = 1e-10, 1e-12     # worker processes against this process (round-off)
SETTINGS = SimSettings(duration=4.0, sample_rate=50.0, settle_time=1.0, backend="native")
SWEEP = {
    "name": "lin",
    "reference": {"synthetic": {"params": "thesis_grid", "seed": 1, "noise": 0.05}},
    "start": "thesis_initial",
    "simulation": {"duration": 12.0, "sample_rate": 50.0, "settle_time": 1.5},
    "pairs": [{"motion": "vertical", "params": ["Sp", "Ds"],
               "grid": {"Sp": {"values": [80000, 95000]}, "Ds": {"values": [0, 750]}}},
              {"motion": "lateral", "params": ["Swx", "Dwx"],
               "grid": {"Swx": {"values": [500, 2000]}, "Dwx": {"values": [0, 10]}}}],
    "loop": {"strategy": "pairwise", "max_passes": 1},
}


def _sweep(**simulation):
    d = copy.deepcopy(SWEEP)
    d["simulation"].update(simulation)
    return d


def test_method_keys_parse_and_leave_old_hashes_alone():
    base = parse_config(_sweep())
    assert base.simulation.method == "time"
    assert parse_config(_sweep(method="time")).definition_hash() == base.definition_hash()
    lin = parse_config(_sweep(method="linear", linear_motions=["vertical"]))
    assert lin.simulation.linear_motions == ("vertical",)
    assert lin.definition_hash() != base.definition_hash()
    screen = parse_config(_sweep(method="screen", screen_top_k=3))
    assert screen.simulation.screen_top_k == 3
    assert screen.definition_hash() != lin.definition_hash()
    # what synthetic references and the identify step simulate: records
    assert lin.simulation.long_record().method == "time"
    assert lin.simulation.long_record().physics() == base.simulation.physics()


@pytest.mark.parametrize("simulation, where, text", [
    ({"method": "lineer"}, "simulation.method", "did you mean 'linear'"),
    ({"method": "linear", "linear_motions": "vertical"}, "simulation.linear_motions",
     "a list of motions"),
    ({"method": "linear", "linear_motions": ["vertikal"]}, "simulation.linear_motions[0]",
     "did you mean 'vertical'"),
    ({"method": "screen", "screen_top_k": 0}, "simulation.screen_top_k", ">= 1"),
])
def test_method_errors_name_the_key(simulation, where, text):
    with pytest.raises(ConfigError) as err:
        parse_config(_sweep(**simulation), source="s.yaml")
    assert str(err.value).startswith(f"s.yaml: {where}: ") and text in str(err.value)


def test_screen_needs_the_pairwise_search():
    d = _sweep(method="screen")
    d["loop"] = {"strategy": "least_squares"}
    with pytest.raises(ConfigError, match="simulation.method: screen ranks the grids"):
        parse_config(d, source="s.yaml")
    config = parse_config(_sweep(method="screen"))
    with pytest.raises(ValueError, match="screen ranks the grids"):
        with_overrides(config, strategy="least_squares")


def test_linear_lateral_is_warned_about(tmp_path, caplog):
    config = parse_config(_sweep(method="linear", linear_motions=["vertical", "lateral"]))
    with caplog.at_level(logging.WARNING):
        runner.preflight(config, tmp_path / "out")
    assert "linear_motions includes lateral" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        runner.preflight(parse_config(_sweep(method="linear")), tmp_path / "out2")
    assert "lateral" not in caplog.text


needs_cc = pytest.mark.skipif(native.compiler() is None, reason="no C compiler")


@pytest.fixture(scope="module")
def time_eval(tmp_path_factory):
    df, _ = evaluate.synthesize_table(THETA, SETTINGS, 0, 0.0, "thesis_grid")
    path = tmp_path_factory.mktemp("ref") / "ref.parquet"
    reference_lib.write_reference(df, path, synthetic=True, meta={})
    ev = evaluate.SimEvaluator(SETTINGS, reference_lib.load_reference(path))
    yield ev
    ev.close()


@pytest.fixture(scope="module")
def linearizer():
    out = linear.Linearizer(SETTINGS.sim_config(), threads=2)
    yield out
    out.close()


def _thetas():
    t = np.repeat(THETA[None], 5, axis=0)
    t[:, names.PARAM_INDEX["Sp"]] = [60000, 80000, 95000, 110000, 130000]
    return t


@needs_cc
def test_linear_evaluator_routes_motions(time_eval, linearizer):
    """Linear motions score the linear gains (computed here directly), others exactly what
    the time-domain evaluator scores; the gains table labels the linear rows; a set beyond
    the explicit step's stability limit counts as diverged."""
    settings = dataclasses.replace(SETTINGS, method="linear")
    ev = linear_search.LinearEvaluator(settings, time_eval.reference, simulation=time_eval.sim,
                                       linearizer=linearizer)
    thetas = _thetas()
    unstable = THETA.copy()
    unstable[names.PARAM_INDEX["Sp"]] = 1e9
    got = ev.evaluate_many([("vertical", np.vstack([thetas, unstable])), ("lateral", thetas)])
    freqs = time_eval.freqs
    mask = np.asarray(spectra.band_mask(freqs, *BAND))
    g = linear.gains(linearizer.state_space(thetas), freqs, ("vertical",), mask)["vertical"]
    want = criteria.new_criterion(g.gain, time_eval.reference_gains("vertical"), freqs,
                                  "vertical", band=BAND)
    np.testing.assert_allclose(got[0].criterion[:5], np.asarray(want), rtol=1e-12)
    assert got[0].diverged.tolist() == [False] * 5 + [True] and got[0].criterion[5] == np.inf
    assert np.argmin(got[0].criterion) == 2                  # the reference's own Sp
    lateral = time_eval.evaluate("lateral", thetas)
    np.testing.assert_array_equal(got[1].criterion, lateral.criterion)
    df = ev.gains_table(THETA[None], [0])
    sources = df.groupby("motion")["source"].agg(lambda s: sorted(set(s)))
    assert sources["vertical"] == ["model_linear", "reference_synthetic"]
    assert sources["lateral"] == ["model", "reference_synthetic"]
    lin_rows = df[df["source"] == "model_linear"]
    assert np.all(lin_rows["coherence"] == 1.0)
    assert ev.fingerprint() != time_eval.fingerprint()


# A fit's point (a 12 s twin of sweeps/thesis.yaml, hidden set 3 of the H100 study) where
# five dampings sit at 0 and the linearised model has a mode growing ~1.4 e-folds per second
GROWING = {"Swx": 274.626, "Dwx": 0.0, "Swy": 100000.0, "Dwy": 50.2071, "Swz": 1000.0,
           "Dwz": 14.8676, "Strx": 1281.43, "Dtrx": 0.0, "Stry": 6968.76, "Dtry": 111.143,
           "Strz": 76.564, "Dtrz": 98.457, "Shx": 1417.65, "Dhx": 0.0, "Shy": 9941.23,
           "Dhy": 75.0, "Shz": 2250.43, "Dhz": 0.0, "Snx": 136.332, "Dnx": 0.0,
           "Sny": 1583.62, "Dny": 9.87026, "Snz": 38.2013, "Dnz": 59.5696, "Swt": 34735.8,
           "Dwt": 200.0, "Sp": 73212.4, "Ds": 56.9524, "Sto": 96165.1, "Dsb": 0.0,
           "Sth": 76091.6, "Dss": 27.0478}


@needs_cc
def test_a_growing_linear_mode_is_refused_unless_the_surrogate_only_needs_its_shape(
        time_eval, linearizer):
    """`max_growth`: the evaluator of the linear method refuses a set whose linear mode grows
    by more than e over the record; the steps' surrogate (infinite `max_growth`) keeps its
    finite gains, those the same frequency response computed directly."""
    theta = np.array([GROWING[n] for n in names.PARAM_NAMES])[None]
    ss = linearizer.state_space(theta)
    assert ss.at_rest[0] and ss.finite()[0]
    assert ss.growth_rate()[0] * SETTINGS.duration > linear_search.MAX_GROWTH   # the premise
    settings = dataclasses.replace(SETTINGS, method="linear")
    strict, steady = (linear_search.LinearEvaluator(settings, time_eval.reference,
                                                    simulation=time_eval.sim,
                                                    linearizer=linearizer, max_growth=g)
                      for g in (linear_search.MAX_GROWTH, float("inf")))
    [(g_strict, bad_strict)] = strict.linear_gains([("vertical", theta)])
    [(g_steady, bad_steady)] = steady.linear_gains([("vertical", theta)])
    assert bad_strict.tolist() == [True] and np.isnan(g_strict.gain).all()
    assert bad_steady.tolist() == [False]
    want = linear.gains(ss, time_eval.freqs, ("vertical",))["vertical"]
    np.testing.assert_allclose(g_steady.gain, want.gain, rtol=1e-12)


@needs_cc
def test_worker_processes_give_the_in_process_gains_and_band_only_its_bins(time_eval,
                                                                            linearizer):
    """The pool's linearisations (2 worker processes) are the same program as this process's:
    equal gains to round-off (POOL_RTOL, POOL_ATOL: the batches' chunks differ, and with them
    LAPACK's eigen-decompositions in the last bits); `band_only` leaves the band's bins and
    nan elsewhere."""
    from mjx_shm.response import linear_pool

    settings = dataclasses.replace(SETTINGS, method="linear", linear_motions=names.MOTIONS)
    here = linear_search.LinearEvaluator(settings, time_eval.reference,
                                         simulation=time_eval.sim, linearizer=linearizer)
    pool = linear_pool.LinearPool(settings.sim_config(), workers=2)
    try:
        there = linear_search.LinearEvaluator(settings, time_eval.reference,
                                              simulation=time_eval.sim, linearizer=linearizer,
                                              pool=pool, band_only=True)
        requests = [(m, _thetas()) for m in names.MOTIONS]
        for (g_here, d_here), (g_there, d_there) in zip(here.gains_many(requests),
                                                        there.gains_many(requests)):
            band = np.asarray(spectra.band_mask(g_here.freqs, *BAND))
            np.testing.assert_allclose(g_there.gain[..., band], g_here.gain[..., band],
                                       rtol=POOL_RTOL, atol=POOL_ATOL)
            assert np.isnan(g_there.gain[..., ~band]).all()
            np.testing.assert_array_equal(d_there, d_here)
    finally:
        pool.close()


GUARDLESS_SCRIPT = """
import dataclasses, logging, sys
import numpy as np
from mjx_shm.model import params
from mjx_shm.response import linear_pool
from mjx_shm.search.linear import LinearEvaluator
from mjx_shm.simulate.settings import SimSettings
logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
settings = SimSettings(duration=4.0, sample_rate=50.0, settle_time=1.0, backend="native",
                       method="linear")
ev = LinearEvaluator(settings, None, pool=linear_pool.LinearPool(settings.sim_config(), 2))
theta = params.get_set("thesis_grid").to_array()[None]
(g, bad), = ev.linear_gains([("vertical", theta)])
print("gain", float(np.nanmax(g.gain)), bool(bad[0]))
"""


@needs_cc
def test_a_script_without_a_main_guard_falls_back_to_this_process(tmp_path):
    """Spawned workers import the main script again, which a script without
    `if __name__ == "__main__":` forbids: the evaluator says so once and linearises in its
    own process, with the same answer."""
    import subprocess
    import sys

    script = tmp_path / "guardless.py"
    script.write_text(GUARDLESS_SCRIPT)
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         timeout=300, stdin=subprocess.DEVNULL, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "__name__" in out.stderr and "linearising in this process" in out.stderr
    value = float(out.stdout.split()[1])
    settings = dataclasses.replace(SETTINGS, method="linear")
    ev = linear_search.LinearEvaluator(settings, None)
    (g, _), = ev.linear_gains([("vertical", THETA[None])])
    assert value == pytest.approx(float(np.nanmax(g.gain)), rel=POOL_RTOL)
    ev.linearizer.close()


@needs_cc
def test_screen_simulates_the_best_rows_by_the_linear_criterion(time_eval, linearizer):
    """Of 5 vertical rows, the 2 with the lowest linear criterion and the last (a step's
    incumbent) are simulated and score as the time-domain evaluator scores them; the others
    score +inf, screened and not diverged, also through the search's cache; requests of at
    most top_k rows are all simulated."""
    settings = dataclasses.replace(SETTINGS, method="screen", screen_top_k=2)
    ev = linear_search.ScreenEvaluator(settings, time_eval.reference, simulation=time_eval.sim,
                                       linearizer=linearizer)
    thetas = _thetas()
    lin = ev.linear.linear_criteria([("vertical", thetas)])[0].criterion
    best = np.union1d(np.argsort(lin)[:2], [4])
    assert len(best) == 3                        # the last row is not among the linear best
    crit, div, _, _ = loop._evaluate_many(ev, "fp", [("vertical", thetas)], loop.NodeCache())[0]
    want = time_eval.evaluate("vertical", thetas[best]).criterion
    np.testing.assert_array_equal(crit[best], want)
    others = np.setdiff1d(np.arange(5), best)
    assert len(others) == 2
    assert np.all(np.isinf(crit[others])) and not div.any()
    small = ev.evaluate("vertical", thetas[:2])
    np.testing.assert_array_equal(small.criterion, time_eval.evaluate("vertical",
                                                                     thetas[:2]).criterion)


@needs_cc
def test_a_linear_sweep_runs_end_to_end(tmp_path):
    """`run_sweep` builds the linear evaluator for `simulation.method: linear`: a 2 x 2
    vertical grid scored from the linear model, the gains table's vertical rows labelled
    linear, lateral simulated."""
    d = _sweep(method="linear", duration=4.0, settle_time=1.0, backend="native")
    d["pairs"] = d["pairs"][:1]
    d["identify"] = False
    d["output"] = str(tmp_path / "out")
    result = runner.run_sweep(parse_config(d), progress=False)
    nodes = pd.read_parquet(tmp_path / "out" / "nodes.parquet")
    assert len(nodes[nodes["step"] == 0]) == 5 and np.isfinite(nodes["criterion"]).all()
    gains = pd.read_parquet(tmp_path / "out" / "gains.parquet")
    assert set(gains[gains["motion"] == "vertical"]["source"]) == {"model_linear",
                                                                   "reference_synthetic"}
    assert result.passes[-1].criteria.keys() == {"vertical"}
