"""Requests with their own signal seeds (`simulation.Request`), native backend, float64.

  * a request's seed gives exactly the responses (segments, platform record, time axis,
    settle time, flags) of a `Simulation` whose settings have that signal seed, whatever
    shares the batch: rows of the own signal, other seeds, other motions; for a long record
    and for a 2-record ensemble; from memory (`prefetch`) as from a batch;
  * a seed equal to the settings' own is the own signal; a bad seed is refused in one line;
  * identify at a small case (its excitation draws, a 2-set recovery study with its draws, and
    the least-squares strategy's noise draws) gives the numbers of the implementation before
    per-request seeds: tests/data/identify_before_seeds.json, written by commit 8212344,
    which simulated them through a second path of its own (`excitation.seeded_responses`).

Tolerances: seeds EXACT (each row is the same float64 C code whatever its batch); the
identify numbers GOLDEN_RTOL relative (the same arithmetic, so only another compiler's
round-off may differ; the recovery study's one-iteration fits amplify it: the suite's XLA
back end at optimisation level 0 (tests/conftest.py) moves one recovered value by 1.2e-9
relative, a behaviour change moves them by per cent).
"""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from mjx_shm.criterion import reference as reference_lib
from mjx_shm.identify import recovery, study
from mjx_shm.model import params as params_lib
from mjx_shm.search import evaluate
from mjx_shm.search.space import LogSpace
from mjx_shm.simulate.engines import native
from mjx_shm.simulate.settings import SimSettings
from mjx_shm.simulate.simulation import Request, Simulation
from mjx_shm.sweep.fitting import GainsProblem

GOLDEN_RTOL = 1e-8
GOLDEN = Path(__file__).parent / "data" / "identify_before_seeds.json"
TINY = SimSettings(timestep=0.001, duration=2.0, sample_rate=50.0, settle_time=0.3,
                   signal_seed=0, backend="native")
THETA = params_lib.get_set("thesis_grid").to_array()

pytestmark = pytest.mark.skipif(native.compiler() is None,
                                reason="no C compiler for the native backend")


def _assert_same(got, want):
    for field in ("time", "platform", "segments", "settle_time", "diverged"):
        np.testing.assert_array_equal(getattr(got, field), getattr(want, field), err_msg=field)


@pytest.mark.parametrize("ensemble", [1, 2])
def test_seeded_requests_equal_simulations_of_that_seed(ensemble):
    settings = dataclasses.replace(TINY, ensemble=ensemble, ensemble_transient=0.2)
    thetas = np.stack([THETA, THETA * 1.05])
    asked = [Request("vertical", thetas), Request("vertical", thetas, 7),
             Request("fore_aft", thetas[:1], 7), Request("lateral", thetas[1:], 12),
             ("vertical", thetas[1:], np.int64(12))]
    sims = {seed: Simulation(dataclasses.replace(settings, signal_seed=seed))
            for seed in (0, 7, 12)}
    try:
        sim = sims[0]
        got = sim.run_many(asked)                                    # one batch
        sim.prefetch([("lateral", thetas[:1], 12)])                  # with the next batch,
        sim.run_many([("fore_aft", thetas[1:])])
        kept = sim.run_many([("lateral", thetas[:1], 12)])[0]        # then from memory
        for req, resp in zip(asked, got):
            motion, rows, seed = Request(*req)
            _assert_same(resp, sims[0 if seed is None else int(seed)].run(motion, rows))
        _assert_same(kept, sims[12].run("lateral", thetas[:1]))
        np.testing.assert_array_equal(sim.record("lateral", 12)[1], kept.platform)
    finally:
        for s in sims.values():
            s.close()
    assert not np.allclose(got[0].segments, got[1].segments)     # another record indeed


def test_own_seed_is_the_own_signal_and_bad_seeds_are_refused():
    sim = Simulation(TINY)
    try:
        own, same = sim.run_many([("vertical", THETA[None]),
                                  ("vertical", THETA[None], TINY.signal_seed)])
        _assert_same(same, own)
        for bad in (1.5, True, "3"):
            with pytest.raises(ValueError, match="signal seed of a vertical request"):
                sim.run_many([("vertical", THETA[None], bad)])
    finally:
        sim.close()


def _identify_case(tmp_path) -> dict:
    """The case of GOLDEN (its numbers, in its layout)."""
    motions = ("vertical",)
    df, meta = evaluate.synthesize_table(THETA, dataclasses.replace(TINY, signal_seed=10), 0,
                                         0.05, "thesis_grid")
    ref = reference_lib.Reference(table=reference_lib.validate_reference(df), synthetic=True,
                                  meta=meta)
    ids = study.IdentifySettings(params=("Sp", "Ds"), motions=motions, excitation_draws=3,
                                 recovery=recovery.RecoverySettings(n=2, iterations=1,
                                                                    excitation_draws=2))
    res = study.identify_at(TINY, ref, THETA, ids, tmp_path)
    s, t = res["summary"], res["recovery"]["table"]
    out = {"summary": {c: s[c].tolist() for c in ("se_u", "se_u_noise", "se_u_excitation",
                                                   "ci95_lower", "ci95_upper", "sigma_noise")},
           "excitation_sum_sq": res["excitation"]["table"]["sum_sq"].tolist(),
           "recovery": {c: t[c].tolist() for c in ("hidden", "recovered", "se_u", "rss_fit",
                                                    "rss_hidden")},
           "recovery_draw_seeds": [list(d) for d in res["recovery"]["draw_seeds"]]}
    sim = Simulation(TINY)
    try:
        space = LogSpace.of(("Sp", "Ds"))
        problem = GainsProblem(evaluate.SimEvaluator(TINY, ref, simulation=sim), space, THETA,
                               [ref], [0, 0], motions, "new", noise_draws=3)
        u = space.to_u(space.free_of(THETA))
        out["gains_problem_noise"] = problem.noise(np.stack([u, u + 0.1])).tolist()
    finally:
        sim.close()
    return out


def test_identify_results_are_those_before_per_request_seeds(tmp_path, monkeypatch):
    for plot in ("sensitivity_map", "correlation_matrix", "interval_bars", "recovery_scatter"):
        monkeypatch.setattr(study.figures, plot, lambda *a, **k: None)    # not compared
    got, want = _identify_case(tmp_path), json.loads(GOLDEN.read_text())
    assert got["recovery_draw_seeds"] == want["recovery_draw_seeds"]
    for key in ("summary", "recovery"):
        for col, values in want[key].items():
            np.testing.assert_allclose(got[key][col], values, rtol=GOLDEN_RTOL, err_msg=col)
    for key in ("excitation_sum_sq", "gains_problem_noise"):
        np.testing.assert_allclose(got[key], want[key], rtol=GOLDEN_RTOL, err_msg=key)
