"""Gradient refinement: derivatives of the criterion through the MJX rollout, the bounded
transform, and a small Adam run on a synthetic reference.

One `Objective` (vertical motion, 1 s of shaking after 0.2 s of settling, float64) is built per
module; its compiled stages are shared by every test, since compilation dominates the run time.
"""

import re

import numpy as np
import pandas as pd
import pytest

from mjx_shm.model import names, params
from mjx_shm.search import refine
from mjx_shm.search import bounds as bounds_lib
from mjx_shm.search import objective as objective_lib
from mjx_shm.search import settings as refine_settings
from mjx_shm.simulate.settings import SimSettings
from mjx_shm.sweep import refine_step, store

# Central differences in z with step H. The criterion is smooth only piecewise: at set_b the
# Swy difference quotient reaches the exact derivative only for H <= 1e-4 (its error is 4 %
# at H = 1e-3, 6e-5 at 1e-4, 3e-6 at 3e-5, 2e-8 at 1e-5: a kink lies within ~3e-4 of the
# point; round-off takes over below 1e-5). Measured in docs/refine.md. H = 3e-5 keeps both
# errors near 3e-6; the tolerance leaves a factor 7.
_FD_STEP = 3e-5
_FD_RTOL = 2e-5

SETTINGS = SimSettings(duration=1.0, settle_time=0.2, backend="mjx")
TRUTH = params.get_set("thesis_grid").to_array()
FREE = ("Sp", "Ds", "Swy")
Z_SETS = (np.array([0.5, -0.3, 0.2]), np.array([-0.4, 0.6, -0.8]))


@pytest.fixture(scope="module")
def objective():
    ref = objective_lib.synthetic_reference(SETTINGS, TRUTH, motions=("vertical",))
    return objective_lib.Objective(SETTINGS, ref, motions=("vertical",))


def test_bounds_round_trip_and_limits():
    b = bounds_lib.Bounds.from_table(["Sp", "Ds", "Swx", "Dnz"])
    np.testing.assert_array_equal(b.log, [True, False, True, False])
    np.testing.assert_array_equal(b.lower, [60000, 0, 250, 0])
    np.testing.assert_array_equal(b.upper, [100000, 2000, 100000, 80])
    z = np.random.default_rng(0).uniform(-6, 6, size=(50, 4))
    theta = np.asarray(b.to_theta(z))
    assert np.all(theta >= b.lower) and np.all(theta <= b.upper)
    np.testing.assert_allclose(b.to_z(theta), z, rtol=0, atol=1e-9)
    # Far out, the transform saturates at the bounds and never leaves them.
    ends = np.asarray(b.to_theta(np.array([[-60.0] * 4, [60.0] * 4])))
    np.testing.assert_allclose(ends, [b.lower, b.upper], rtol=1e-12, atol=1e-12)
    # z = 0 is the geometric middle of a stiffness range, the arithmetic middle of a damping's.
    np.testing.assert_allclose(b.to_theta(np.zeros(4)), [np.sqrt(6e9), 1000, np.sqrt(2.5e7), 40])
    # Values on or outside a bound map to finite z just inside it.
    zc = b.to_z(np.array([1e6, -5.0, 250.0, 0.0]))
    assert np.all(np.isfinite(zc))
    inside = np.asarray(b.to_theta(zc))
    assert np.all(inside > b.lower) and np.all(inside < b.upper)
    # embed: only the free entries change.
    full = np.asarray(b.embed(np.zeros(4), TRUTH))
    keep = np.setdiff1d(np.arange(32), b.index)
    np.testing.assert_array_equal(full[keep], TRUTH[keep])
    with pytest.raises(ValueError, match="no bounds"):
        bounds_lib.Bounds.from_table(["Sp"], table={})


def test_reference_is_the_models_own_gains(objective):
    """The C-simulated synthetic reference matches the MJX objective: criterion ~ 0 at truth."""
    assert float(objective.evaluate(TRUTH)[0]) < 1e-9


@pytest.mark.parametrize("z", Z_SETS, ids=["set_a", "set_b"])
def test_gradient_matches_central_differences(objective, z):
    bounds = bounds_lib.Bounds.from_table(FREE)
    vg = objective_lib.make_value_and_grad(objective, bounds, TRUTH, "reverse")
    (value, per_motion), grad = vg(z)
    grad = np.asarray(grad)
    assert np.isfinite(float(value)) and float(value) > 1e-4
    assert np.all(np.isfinite(grad)) and np.all(grad != 0)
    fd = np.empty(len(FREE))
    for i in range(len(FREE)):
        dz = np.zeros(len(FREE))
        dz[i] = _FD_STEP
        up, down = (float(objective.evaluate(bounds.embed(z + s * dz, TRUTH))[0]) for s in (1, -1))
        fd[i] = (up - down) / (2 * _FD_STEP)
    np.testing.assert_allclose(grad, fd, rtol=_FD_RTOL, atol=_FD_RTOL * np.abs(fd).max())


def test_adam_decreases_the_criterion(objective, tmp_path):
    """Two parameters perturbed from the reference's: a few Adam steps move them back."""
    start = TRUTH.copy()
    start[names.PARAM_INDEX["Sp"]] = 75000.0       # truth 95000
    start[names.PARAM_INDEX["Ds"]] = 1200.0        # truth 750
    rs = refine_settings.RefineSettings(params=("Sp", "Ds"), motions=("vertical",), iterations=2,
                               learning_rate=0.2)
    res = refine.refine(objective, start, rs,
                        on_history=lambda h: refine_step.write_history(tmp_path, h))
    h = res.history
    assert list(h.columns) == refine.history_columns(("vertical",))
    assert len(h) == 3 and h["accepted"].all() and h["iteration"].tolist() == list(range(3))
    crit = h["criterion"].to_numpy()
    # Measured: 0.0227 -> 0.0144 in 2 steps (-36 %); require a 25 % cut. Two steps, not
    # more: each reverse-mode gradient of this 1.2 s record costs ~25 s on 2 CPU cores.
    assert crit[-1] < 0.75 * crit[0] and res.criterion == pytest.approx(crit.min())
    idx = [names.PARAM_INDEX["Sp"], names.PARAM_INDEX["Ds"]]
    err0 = np.abs(np.log(start[idx] / TRUTH[idx]))
    err = np.abs(np.log(res.theta[idx] / TRUTH[idx]))
    assert err.sum() < err0.sum()
    stored = pd.read_parquet(tmp_path / store.REFINE_HISTORY)
    pd.testing.assert_frame_equal(stored, h)
    assert not list(tmp_path.glob(".*tmp*"))      # the atomic write left no temp file


class _Bowl:
    """A cheap stand-in objective: a quadratic bowl in z, minimum at (1, -1), that "diverges"
    (inf) for z0 > 1.2, so Adam steps overshoot into it and get rejected, undone and the
    learning rate halved."""

    motions = ("vertical",)

    @staticmethod
    def vg(z):
        import jax.numpy as jnp

        value = jnp.sum((z - jnp.array([1.0, -1.0])) ** 2)
        value = jnp.where(z[0] > 1.2, jnp.inf, value)
        return (value, value[None]), 2 * (z - jnp.array([1.0, -1.0]))


def test_batched_starts_follow_the_sequential_iterates():
    """Same starts, same Adam rules per start (rejections, undo, halving, a start that
    diverges at once): batched and sequential histories are equal."""
    rs = dict(params=("Sp", "Ds"), iterations=12, learning_rate=0.4, n_starts=4,
              start_spread=1.5, seed=4)
    theta0 = TRUTH.copy()
    theta0[names.PARAM_INDEX["Sp"]] = 77460.0       # z0 ~ 0 (the range's geometric middle)
    seq = refine.refine(_Bowl(), theta0, refine_settings.RefineSettings(**rs, batch_starts=False),
                        vg=_Bowl.vg)
    bat = refine.refine(_Bowl(), theta0, refine_settings.RefineSettings(**rs, batch_starts=True),
                        vg=_Bowl.vg)
    h_seq, h_bat = (r.history.drop(columns="wall_s") for r in (seq, bat))
    # seed 4: starts 1 and 2 land in the diverging region and stop at once; 0 and 3 run on,
    # with rejected steps and halved learning rates
    assert h_seq.groupby("start").size().tolist() == [13, 1, 1, 13]
    assert (~h_seq["accepted"]).sum() > 2 and h_seq["learning_rate"].min() < 0.4 / 8
    pd.testing.assert_frame_equal(h_bat, h_seq, check_exact=False, rtol=1e-12)
    assert bat.criterion == pytest.approx(seq.criterion, rel=1e-12) and bat.criterion < 0.05
    assert bat.n_evaluations == seq.n_evaluations == 28


# Opt-in (pytest -m heavy): the vmapped stages take ~3 min to compile on a 2-core CPU, too
# much for CI; bench/gpu_refine.py runs it on a GPU (bench/GRADIENTS.md).
@pytest.mark.heavy
def test_vmapped_gradient_equals_one_at_a_time(objective):
    """The batched path's jax.vmap over the staged derivatives gives each start's own
    criterion and gradient."""
    import jax

    bounds = bounds_lib.Bounds.from_table(FREE)
    vg = objective_lib.make_value_and_grad(objective, bounds, TRUTH, "reverse")
    z = np.stack(Z_SETS)
    (value, _), grad = jax.vmap(vg)(z)
    for i, zi in enumerate(Z_SETS):
        (v1, _), g1 = vg(zi)
        assert float(value[i]) == pytest.approx(float(v1), rel=1e-9)
        np.testing.assert_allclose(np.asarray(grad[i]), np.asarray(g1), rtol=1e-7,
                                   atol=1e-9 * np.abs(np.asarray(g1)).max())


def test_sweep_config_refine_section():
    from mjx_shm.sweep.config import ConfigError, parse_config

    base = {"name": "t", "reference": {"synthetic": {}},
            "pairs": [{"motion": "vertical", "params": ["Sp", "Ds"],
                       "grid": {"Sp": {"values": [80000, 90000]}, "Ds": {"values": [0, 750]}}}]}
    assert parse_config(base).refine is None
    c = parse_config(base | {"refine": True})
    assert c.refine == refine_settings.RefineSettings(params=("Sp", "Ds"))
    c = parse_config(base | {"refine": {"params": ["Swx"], "motions": ["lateral"],
                                        "iterations": 5, "mode": "forward"}})
    assert c.refine.params == ("Swx",) and c.refine.iterations == 5
    # Refinement runs after the search: it does not change what the grid nodes are.
    assert c.definition_hash() == parse_config(base).definition_hash()
    for bad, where in (({"mode": "backward"}, "refine.mode"), ({"itertions": 3}, "refine.itertions"),
                       ({"params": ["Sx"]}, "refine.params[0]"),
                       ({"learning_rate": 0}, "refine.learning_rate")):
        with pytest.raises(ConfigError, match=re.escape(f"<sweep>: {where}: ")):
            parse_config(base | {"refine": bad})


def test_sweep_with_refine_section_end_to_end(objective, tmp_path):
    """`refine:` in a sweep YAML: grid search (MuJoCo C), then Adam (MJX) from its result;
    refine.parquet, params_refined.yaml and the report's refinement section appear.
    The sweep fits the module objective's reference (written to a file) with the same
    simulation settings, so the runner can reuse the objective's compiled stages (tracing
    them again costs ~2 minutes here)."""
    import yaml

    from mjx_shm.criterion import reference as reference_lib
    from mjx_shm.plot.report import make_report
    from mjx_shm.sweep.config import load_config
    from mjx_shm.sweep.runner import run_sweep

    ref = objective_lib.synthetic_reference(SETTINGS, TRUTH, motions=("vertical",))   # SYNTHETIC
    reference_lib.write_reference(ref.table, tmp_path / "ref.parquet", synthetic=True)
    definition = {
        "name": "refine_e2e", "reference": {"file": "ref.parquet"},
        "start": "thesis_initial",
        "simulation": {"duration": SETTINGS.duration, "settle_time": SETTINGS.settle_time,
                       "backend": "native"},
        "pairs": [{"motion": "vertical", "params": ["Sp", "Ds"],
                   "grid": {"Sp": {"values": [80000, 95000]}, "Ds": {"values": [750]}}}],
        "loop": {"strategy": "pairwise", "max_passes": 1},
        "identify": False,
        "refine": {"motions": ["vertical"], "iterations": 1, "learning_rate": 0.1},
        "output": str(tmp_path / "out"),
    }
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(definition, sort_keys=False))
    config = load_config(path)
    result = run_sweep(config, progress=False, refine_objective=objective)
    out = tmp_path / "out"
    h = pd.read_parquet(out / store.REFINE_HISTORY)
    assert len(h) == 2 and h["accepted"].all()
    # It starts from the grid search's answer and only moves the pair's parameters.
    first = h.iloc[0]
    np.testing.assert_allclose([first[n] for n in names.PARAM_NAMES], result.theta, rtol=2e-3)
    fixed = [n for n in names.PARAM_NAMES if n not in ("Sp", "Ds")]
    assert (h[fixed].nunique() == 1).all()
    assert h["criterion"].min() <= first["criterion"]
    best = yaml.safe_load((out / store.REFINED_PARAMS).read_text())
    best = best.get("params", best)
    i = int(h["criterion"].idxmin())
    assert best["Sp"] == pytest.approx(h.loc[i, "Sp"]) and best["Ds"] == pytest.approx(h.loc[i, "Ds"])
    report = make_report(out).read_text()
    assert "## Gradient refinement" in report and (out / "plots" / "refine_history.png").is_file()


def test_refine_cli_rejects_bad_input(tmp_path, capsys):
    """`mjx-shm refine`: a missing file or an unknown start set is one clear error line."""
    import yaml

    from mjx_shm.cli import main

    assert main(["refine", str(tmp_path / "missing.yaml")]) == 2
    assert "missing.yaml" in capsys.readouterr().err
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump({
        "name": "r", "reference": {"synthetic": {}},
        "pairs": [{"motion": "vertical", "params": ["Sp", "Ds"],
                   "grid": {"Sp": {"values": [80000]}, "Ds": {"values": [750]}}}],
        "refine": {"iterations": 1}}))
    assert main(["refine", str(path), "--start", "no_such_set"]) == 2
    err = capsys.readouterr().err
    assert "mjx-shm refine: error" in err and "no_such_set" in err
