"""mjx_shm.identify against independent references (issue 23).

  * Gauss-Newton covariance and standard errors: the analytic linear least-squares answer
    sigma^2 (X^T X)^-1 with sigma^2 = RSS / (n - p), from numpy's lstsq;
  * eigen-analysis: a hand-built rank-deficient Jacobian (two identical columns) whose null
    direction and labels are known;
  * coverage machinery: a linear-Gaussian model, where Gauss-Newton intervals are exact and
    their coverage is 95 % up to the binomial error of the draws;
  * residuals: sum r^2 of the new criterion's weighted residuals equals the criterion squared
    (`criteria.new_criterion`);
  * Jacobians: batched central differences against `jax.jacfwd` on a smooth analytic gain (a
    base-excited oscillator), and `compare` flags a column that is wrong;
  * simulation: the fixed-length settle of the identify simulation reproduces the noise-free
    SYNTHETIC reference of `objective.synthetic_reference` (residuals ~ 0);
  * end to end: a tiny sweep with an `identify:` block (native backend, 2 s records) writes
    identify.parquet, its plots and a report section; `mjx-shm identify` with a 2-set recovery.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from scipy import stats
import yaml

from mjx_shm import cli
from mjx_shm.criterion import criteria
from mjx_shm.criterion import residuals
from mjx_shm.identify import information, jacobian, recovery
from mjx_shm.search.space import LogSpace
from mjx_shm.model import names, params as params_lib
from mjx_shm.search import objective as objective_lib
from mjx_shm.simulate.settings import SimSettings
from mjx_shm.sweep.config import ConfigError, IdentifySpec, load_config, parse_config

_TOLERANCE = 1e-9           # linear algebra against numpy's own answer
_JAC_TOLERANCE = 1e-6       # central differences (step 1e-4) against forward-mode autodiff
_SIM_TOLERANCE = 1e-8       # residuals of the model at its own noise-free reference
_COVERAGE_TOLERANCE = 0.03  # 4 binomial standard errors of 800 interval checks at 95 %

TINY_SIM = {"timestep": 0.001, "duration": 2.0, "sample_rate": 50.0, "settle_time": 0.3,
            "signal_seed": 0, "backend": "native"}


def _linear_problem(seed=0, n=60, sigma=0.05):
    rng = np.random.default_rng(seed)
    space = LogSpace.of(("Sp", "Sto", "Swx"))
    x = rng.normal(size=(n, 3))
    u_true = np.mean(space.u_bounds(), axis=0)
    y = x @ u_true + sigma * rng.normal(size=n)
    return space, x, y


def test_gauss_newton_covariance_is_linear_least_squares():
    space, x, y = _linear_problem()
    u_hat, rss, *_ = np.linalg.lstsq(x, y, rcond=None)
    s2 = rss[0] / (len(y) - 3)
    cov_ref = s2 * np.linalg.inv(x.T @ x)
    an = information.analyse(x, x @ u_hat - y, space, u_hat)
    np.testing.assert_allclose(an.sigma**2, s2, rtol=_TOLERANCE)
    np.testing.assert_allclose(an.covariance, cov_ref, rtol=1e-7, atol=_TOLERANCE)
    np.testing.assert_allclose(an.se, np.sqrt(np.diag(cov_ref)), rtol=1e-7)
    d = np.sqrt(np.diag(cov_ref))
    np.testing.assert_allclose(an.correlation, cov_ref / np.outer(d, d), atol=1e-7)
    # the classical regression interval: Student's t with n - p dof (sigma from the residuals)
    half = stats.t.ppf(0.975, len(y) - 3) * an.se
    np.testing.assert_allclose(an.lower, np.exp(u_hat - half), rtol=1e-7)   # offset 0: stiffnesses
    np.testing.assert_allclose(an.upper, np.exp(u_hat + half), rtol=1e-7)
    # a given sigma replaces the residual estimate; per-channel sigma whitens
    an1 = information.analyse(x, x @ u_hat - y, space, u_hat, sigma=0.1)
    np.testing.assert_allclose(an1.covariance, 0.01 * np.linalg.inv(x.T @ x), rtol=1e-7)
    an2 = information.analyse(x, x @ u_hat - y, space, u_hat, sigma=np.full(len(y), 0.1))
    np.testing.assert_allclose(an2.covariance, an1.covariance, rtol=1e-7)


def test_rank_deficient_jacobian_has_its_null_direction_and_labels():
    space = LogSpace.of(("Sp", "Ds", "Sto"))
    rng = np.random.default_rng(1)
    a, c = rng.normal(size=(40, 1)), rng.normal(size=(40, 1))
    jac = np.hstack([a, a, 30.0 * c])       # Sp and Ds enter only as their sum
    u = np.array([11.0, 6.0, 10.0])
    an = information.analyse(jac, 0.01 * rng.normal(size=40), space, u)
    assert an.eigvals[-1] <= information.EIG_RTOL * an.eigvals[0]
    null = an.eigvecs[:, -1]
    np.testing.assert_allclose(np.abs(null), [2**-0.5, 2**-0.5, 0.0], atol=1e-9)
    assert null[0] * null[1] < 0                          # the combination u_Sp - u_Ds
    assert an.label == ("not determined", "not determined", "determined")
    assert np.isinf(an.se[:2]).all() and np.isfinite(an.se[2])
    assert np.isnan(an.correlation[0, 1])
    # unbounded intervals fall back to the Table 3-5 bounds
    np.testing.assert_allclose(an.lower[:2], space.lower[:2])
    np.testing.assert_allclose(an.upper[:2], space.upper[:2])
    eig = an.eigen_table()
    assert np.isinf(eig["half_width_u"].iloc[-1]) or eig["half_width_u"].iloc[-1] > 1e3


def test_labels_follow_the_stated_thresholds():
    space = LogSpace.of(("Sp", "Ds", "Sto"))
    half = np.array([0.5 * information.DETERMINED, 0.5 * (information.DETERMINED +
                     information.WEAKLY), 2 * information.WEAKLY])
    jac = np.diag(information.Z95 / half)            # sigma 1: se = 1 / diag = half / 1.96
    an = information.analyse(jac, np.zeros(3), space, np.zeros(3), sigma=1.0)
    np.testing.assert_allclose(information.Z95 * an.se, half, rtol=1e-12)
    assert an.label == information.LABELS


def test_recovery_coverage_on_a_linear_gaussian_model():
    """400 fits of a linear model with known Gaussian noise: the machinery (batched LM fits,
    analyse at each fit, recovery_table, coverage) must give 95 % coverage."""
    n_fits, n_obs, sigma = 400, 60, 0.02
    space = LogSpace.of(("Sp", "Sto"))
    rng = np.random.default_rng(3)
    x = rng.normal(size=(n_obs, 2))
    u_hidden = space.draw(rng, n_fits)                          # (N, P)
    y = u_hidden @ x.T + sigma * rng.normal(size=(n_fits, n_obs))   # (N, R)

    def fn_rows(u):
        k = u.shape[0] // n_fits
        r = u @ x.T - np.repeat(y, k, axis=0)
        return r, np.zeros(u.shape[0], bool)

    u_start = np.repeat(np.mean(space.u_bounds(), axis=0)[None], n_fits, 0)
    u_fit, r, jac, hist, failed = recovery.fit_many(fn_rows, fn_rows, space, u_start, iterations=5)
    u_ls = np.linalg.lstsq(x, y.T, rcond=None)[0].T
    assert not failed.any()
    np.testing.assert_allclose(u_fit, u_ls, atol=1e-8)            # LM reaches least squares
    np.testing.assert_allclose(jac[0], x, atol=1e-8)
    an = [information.analyse(jac[k], r[k], space, u_fit[k]) for k in range(n_fits)]
    table = recovery.recovery_table(space, u_hidden, u_fit, an)
    cov = recovery.coverage(table)
    total = float(cov[cov["param"] == "all"]["coverage"].iloc[0])
    assert abs(total - 0.95) < _COVERAGE_TOLERANCE, total
    assert table["synthetic"].all()
    assert set(hist["iteration"]) == set(range(6))
    # intervals three times too narrow must not pass
    narrow = np.mean(np.abs(u_fit - u_hidden) <= information.Z95 * np.stack(
        [a.se for a in an]) / 3)
    assert narrow < 0.95 - 5 * _COVERAGE_TOLERANCE


def test_new_criterion_residuals_square_to_the_criterion():
    rng = np.random.default_rng(4)
    freqs = np.arange(1, 61) / 6.0
    rows = [{"motion": m, "segment": s, "dof": d, "freq_hz": f, "gain": g}
            for m in names.MOTIONS for s in names.RESPONSE_SEGMENTS for d in names.DOFS
            for f, g in zip(freqs, rng.uniform(0.2, 2.0, freqs.size))]
    from mjx_shm.criterion import reference as reference_lib

    ref = reference_lib.Reference(reference_lib.validate_reference(pd.DataFrame(rows)), True)
    lay = residuals.layout(ref, freqs, names.MOTIONS, "new", band=(0.25, 8.0))
    gains = {m: rng.uniform(0.2, 2.0, (2, 3, 6, freqs.size)) for m in names.MOTIONS}
    r = lay.residuals(gains)                                    # (2, R)
    for m in names.MOTIONS:
        part = lay.residuals({k: gains[m] if k == m else lay.ref[k][None].repeat(2, 0)
                              for k in names.MOTIONS})
        crit = np.asarray(criteria.new_criterion(gains[m], reference_lib.reference_arrays(
            ref, m, freqs, band=(0.25, 8.0)), freqs, m, band=(0.25, 8.0)))
        np.testing.assert_allclose(np.sum(part**2, axis=1), crit**2, rtol=1e-10)
    assert r.shape == (2, lay.size) and lay.size == len(lay.channels)


def _oscillator_gains(u):
    """(M, F) |H| of a base-excited oscillator, u = (log k, log(c + 250)), m = 80 kg."""
    f = jnp.linspace(0.5, 8.0, 16)
    w = (2 * jnp.pi * f).reshape((1,) * (u.ndim - 1) + (16,))     # (..., F), no rank promotion
    k, c = jnp.exp(u[..., :1]), jnp.exp(u[..., 1:]) - 250.0
    num = k**2 + (c * w) ** 2
    den = (k - 80.0 * w**2) ** 2 + (c * w) ** 2
    return jnp.sqrt(num / den)


def test_central_difference_matches_autodiff_on_a_smooth_case():
    space = LogSpace.of(("Sp", "Ds"))
    u0 = np.array([[np.log(90000.0), np.log(750.0 + 250.0)],
                   [np.log(60000.0), np.log(1500.0 + 250.0)]])

    def fn(u):
        return np.asarray(_oscillator_gains(jnp.asarray(u))), np.zeros(len(u), bool)

    r0, jac_cd, div = jacobian.central_difference(fn, u0, step=1e-4)
    assert jac_cd.shape == (2, 16, 2) and not div.any()
    for i in range(2):
        jac_ad = np.asarray(jax.jacfwd(lambda u: _oscillator_gains(u))(jnp.asarray(u0[i])))
        cmp = jacobian.compare(jac_ad, jac_cd[i], space, rtol=_JAC_TOLERANCE)
        assert cmp["agree"].all(), cmp
        np.testing.assert_allclose(r0[i], np.asarray(_oscillator_gains(jnp.asarray(u0[i]))))
        wrong = jac_ad.copy()
        wrong[:, 1] *= 1.01                                         # a 1 % error is reported
        cmp = jacobian.compare(wrong, jac_cd[i], space, rtol=jacobian.AGREE_RTOL)
        assert list(cmp["agree"]) == [True, False]


def test_log_space_round_trip_and_damping_offset():
    space = LogSpace.of(("Sp", "Ds", "Swx", "Dwx"))
    np.testing.assert_array_equal(space.offset, [0.0, 250.0, 0.0, 50.0])
    theta = np.array([[95000.0, 0.0, 500.0, 10.0]])
    np.testing.assert_allclose(space.to_theta(space.to_u(theta)), theta, atol=1e-9)
    full = space.embed(space.to_u(theta), params_lib.get_set("thesis_grid").to_array())
    np.testing.assert_allclose(space.free_of(full), theta, atol=1e-9)
    with pytest.raises(ValueError, match="unknown parameter"):
        LogSpace.of(("Sp", "Spp"))


def test_fixed_settle_simulation_reproduces_the_noise_free_reference():
    settings = SimSettings(**TINY_SIM)
    theta = params_lib.get_set("thesis_grid").to_array()
    ref = objective_lib.synthetic_reference(settings, theta, ("vertical",), noise=0.0)
    freqs = jacobian.evaluate.welch_for(settings).freqs()
    lay = residuals.layout(ref, freqs, ("vertical",), "new")
    space = LogSpace.of(("Sp", "Ds"))
    sim = jacobian.fixed_settle_simulation(settings)
    try:
        fn = jacobian.simulated_residuals(sim, lay, space, theta)
        r, div = fn(space.to_u(space.free_of(theta))[None])
        moved, _ = fn(space.to_u(space.free_of(theta))[None] + 0.05)
    finally:
        sim.close()
    assert not div.any()
    assert np.max(np.abs(r)) < _SIM_TOLERANCE
    assert np.max(np.abs(moved)) > 1e3 * _SIM_TOLERANCE       # the residuals do respond


def test_identify_block_errors_name_the_key():
    base = {"reference": {"synthetic": {"params": "thesis_grid"}},
            "pairs": [{"motion": "vertical", "params": ["Sp", "Ds"],
                       "grid": {"Sp": {"values": [80000, 95000]}, "Ds": {"values": [0, 750]}}}]}
    assert parse_config(base).identify == IdentifySpec()      # on by default
    assert parse_config(base | {"identify": False}).identify is None
    spec = parse_config(base | {"identify": True}).identify
    assert spec.free_params(parse_config(base).pairs) == ("Sp", "Ds")
    for bad, key in (({"jacobian": "exact"}, "identify.jacobian"),
                     ({"step": 0}, "identify.step"), ({"recovery": -2}, "identify.recovery"),
                     ({"params": ["Sp", "Sp"]}, "identify.params"),
                     ({"params": "Sp"}, "identify.params"),
                     ({"motions": ["up"]}, r"identify.motions\[0\]"),
                     ({"sigma": "guess"}, "identify.sigma"), ({"recover": 3}, "identify.recover")):
        with pytest.raises(ConfigError, match=key):
            parse_config(base | {"identify": bad})


TINY_SWEEP = {
    "name": "identify_tiny",
    "reference": {"synthetic": {"params": "thesis_grid", "seed": 0, "noise": 0.05}},
    "start": "thesis_grid",
    "simulation": TINY_SIM,
    "criterion": "new",
    "pairs": [{"motion": "vertical", "params": ["Sp", "Ds"],
               "grid": {"Sp": {"values": [80000, 95000]}, "Ds": {"values": [750]}}}],
    "loop": {"strategy": "pairwise", "max_passes": 1, "abs_tol": None, "rel_tol": None},
    "batch": {"chunk_size": 4},
    "identify": {"motions": ["vertical"]},
}


def test_sweep_identify_step_and_cli_end_to_end(tmp_path, capsys):
    sweep = tmp_path / "tiny.yaml"
    out = tmp_path / "out"
    sweep.write_text(yaml.safe_dump(TINY_SWEEP | {"output": str(out)}, sort_keys=False))
    assert cli.main(["sweep", str(sweep), "--no-progress"]) == 0
    summary = pd.read_parquet(out / "identify.parquet")
    assert list(summary["param"]) == ["Sp", "Ds"]
    assert set(summary["label"]) <= set(information.LABELS)
    assert (summary["reference"] == "SYNTHETIC").all()
    assert pq.read_schema(out / "identify.parquet").metadata[b"synthetic"] == b"true"
    assert (summary["ci95_lower"] < summary["value"]).all()
    assert (summary["value"] < summary["ci95_upper"]).all()
    for png in ("identify_sensitivity", "identify_correlation", "identify_intervals"):
        assert (out / "plots" / f"{png}.png").stat().st_size > 0
    report = (out / "report.md").read_text()
    assert "## Identifiability (SYNTHETIC reference)" in report

    capsys.readouterr()
    rec = tmp_path / "rec"
    assert cli.main(["identify", "--sweep", str(sweep), "--out", str(rec), "--recovery", "2",
                     "--iterations", "1", "--free", "Sp"]) == 0
    printed = capsys.readouterr().out
    assert "SYNTHETIC" in printed and "coverage" in printed
    table = pd.read_parquet(rec / "recovery.parquet")
    assert len(table) == 2 and table["synthetic"].all()
    assert {"hidden", "recovered", "error_grid_steps", "error_pct", "covered"} <= set(table)
    assert (rec / "plots" / "identify_recovery.png").is_file()
    assert "Recovery study (SYNTHETIC references)" in (rec / "identify_report.md").read_text()


def test_interval_scale_widens_half_widths_and_labels_follow():
    """A calibration factor k multiplies every half width in u exactly, and the labels are
    those of the scaled widths (a factor 2 within log 2 at k = 1 is not at k = 3)."""
    space = LogSpace.of(("Sp", "Ds", "Sto"))
    half = np.array([0.3, 0.5, 1.5]) * information.DETERMINED
    jac = np.diag(information.Z95 / half)
    u0 = np.mean(space.u_bounds(), axis=0)
    plain = information.analyse(jac, np.zeros(3), space, u0, sigma=1.0)
    wide = information.analyse(jac, np.zeros(3), space, u0, sigma=1.0, interval_scale=3.0)
    u_hi = lambda an: np.log(an.upper + space.offset) - u0            # noqa: E731
    np.testing.assert_allclose(u_hi(plain), half, rtol=1e-12)
    np.testing.assert_allclose(u_hi(wide), 3.0 * half, rtol=1e-12)
    assert plain.label == ("determined", "determined", "weakly determined")
    assert wide.label == ("determined", "weakly determined", "not determined")
    assert wide.table()["interval_scale"].eq(3.0).all()
    with pytest.raises(ValueError, match="interval_scale"):
        information.analyse(jac, np.zeros(3), space, u0, sigma=1.0, interval_scale=0.5)


def test_identify_calibration_key_reads_a_recovery_studys_file(tmp_path):
    base = {"reference": {"synthetic": {"params": "thesis_grid"}},
            "pairs": [{"motion": "vertical", "params": ["Sp", "Ds"],
                       "grid": {"Sp": {"values": [80000, 95000]}, "Ds": {"values": [0, 750]}}}]}
    (tmp_path / "calibration.json").write_text('{"interval_scale": 2.5, "synthetic": true}')
    yaml_path = tmp_path / "s.yaml"
    yaml_path.write_text(yaml.safe_dump(base | {"identify": {"calibration": "calibration.json"}}))
    spec = load_config(yaml_path).identify
    assert spec.interval_scale == 2.5 and spec.calibration == tmp_path / "calibration.json"
    assert parse_config(base | {"identify": {"interval_scale": 1.5}}).identify.interval_scale == 1.5
    (tmp_path / "bad.json").write_text('{"interval_scale": 0.5}')
    (tmp_path / "junk.json").write_text('not json')
    for bad in ({"interval_scale": 0.9}, {"interval_scale": 2, "calibration": "calibration.json"},
                {"calibration": "missing.json"}, {"calibration": "bad.json"},
                {"calibration": "junk.json"}):
        yaml_path.write_text(yaml.safe_dump(base | {"identify": bad}))
        with pytest.raises((ConfigError, FileNotFoundError), match="identify"):
            load_config(yaml_path)
