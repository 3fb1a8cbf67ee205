"""The excitation term of the identify covariance (mjx_shm.identify.excitation, information.py).

  * `analyse` with draws d_m against an independent computation (numpy's lstsq for each draw's
    parameter shift and its unexplained part), for the residual, given and per-channel sigma;
    with d_m = 0 the analysis is the noise-only one exactly;
  * unbiasedness on a linear model r = J du + e + n with known covariances: the mean of the
    analysed covariance over many replications equals the analytic covariance of the
    least-squares estimate, A (Cov e + sigma^2 I) A^T, for a synthetic reference with its own
    excitation (scale 1) and for a measured one (scale 0.5);
  * a recovery-style study of a linear-Gaussian problem whose errors are correlated across
    channels (no simulation): the intervals with the excitation term cover ~95 %, the
    noise-only ones of the same fits do not;
  * seeds, "auto" and the identify block's `excitation_draws`;
  * end to end on the real model (native backend, 2 s records): the draws are simulated with
    distinct seeds that collide with nothing, and se_u is at least the noise-only se_u.
"""

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from mjx_shm.criterion import reference as reference_lib
from mjx_shm.identify import excitation, information, recovery, study
from mjx_shm.search.space import LogSpace
from mjx_shm.model import params as params_lib
from mjx_shm.simulate import settings as settings_lib
from mjx_shm.simulate.settings import SimSettings
from mjx_shm.simulate.simulation import Simulation
from mjx_shm.sweep.config import ConfigError, parse_config

_TOLERANCE = 1e-10          # linear algebra against numpy's lstsq
_MC_TOLERANCE = 0.06        # relative: mean analysed covariance over 4000 replications
_COVERAGE_RANGE = (0.91, 0.99)   # 400 fits x 2 parameters with the excitation term (t quantiles)
_UNDERCOVER = 0.85          # the noise-only intervals of the same fits stay below this

TINY_SIM = {"timestep": 0.001, "duration": 2.0, "sample_rate": 50.0, "settle_time": 0.3,
            "signal_seed": 0, "backend": "native"}


def _smooth_cov(n: int, scale: float, length: float) -> np.ndarray:
    """(n, n) covariance of a smooth random function over n channels (squared exponential)."""
    f = np.arange(n, dtype=float)
    return scale**2 * np.exp(-0.5 * ((f[:, None] - f[None]) / length) ** 2) + 1e-12 * np.eye(n)


def _jacobian(n: int) -> np.ndarray:
    """(n, 2) smooth columns, as gains' sensitivities are across frequency."""
    f = np.linspace(0.0, 1.0, n)
    return np.stack([np.exp(-((f - 0.4) / 0.2) ** 2), np.sin(3.0 * f)], axis=1)


def test_analyse_excitation_term_is_the_formula():
    rng = np.random.default_rng(0)
    space = LogSpace.of(("Sp", "Ds", "Sto"))
    n_r, m = 50, 6
    jac = rng.normal(size=(n_r, 3))
    r = 0.3 * rng.normal(size=n_r)
    d = rng.normal(size=(m, n_r))
    u = np.array([11.0, 6.5, 10.0])
    for scale in (1.0, 0.5):
        an = information.analyse(jac, r, space, u, excitation=information.Excitation(d, scale))
        du = -np.stack([np.linalg.lstsq(jac, dm, rcond=None)[0] for dm in d])   # (M, P)
        left = d + du @ jac.T                                   # (I - J J^+) d_m
        c_exc = scale / m * du.T @ du
        s2n = max(0.0, r @ r - scale / m * np.sum(left**2)) / (n_r - 3)
        cov = s2n * np.linalg.inv(jac.T @ jac) + c_exc
        np.testing.assert_allclose(an.covariance_excitation, c_exc, rtol=1e-9, atol=_TOLERANCE)
        np.testing.assert_allclose(an.sigma_noise**2, s2n, rtol=1e-9)
        np.testing.assert_allclose(an.covariance, cov, rtol=1e-9, atol=_TOLERANCE)
        np.testing.assert_allclose(an.se**2, an.se_noise**2 + an.se_excitation**2, rtol=1e-12)
        np.testing.assert_allclose(an.se, np.sqrt(np.diag(cov)), rtol=1e-9)
        np.testing.assert_allclose(an.excitation_shift, du.mean(axis=0), rtol=1e-9,
                                   atol=_TOLERANCE)
        sd = np.sqrt(np.diag(cov))
        np.testing.assert_allclose(an.correlation, cov / np.outer(sd, sd), atol=1e-9)
        # Welch-Satterthwaite degrees of freedom of se^2 = noise (R - P dof) + excitation (M)
        v_n, v_e = np.diag(s2n * np.linalg.inv(jac.T @ jac)), np.diag(c_exc)
        nu = (v_n + v_e)**2 / (v_n**2 / (n_r - 3) + v_e**2 / m)
        np.testing.assert_allclose(an.quantile, stats.t.ppf(0.975, nu), rtol=1e-12)
        np.testing.assert_allclose(an.upper, np.exp(u + an.quantile * an.se)
                                   - space.offset, rtol=1e-9)
        # the noise-only analysis is untouched: sigma from the whole RSS, the old se
        np.testing.assert_allclose(an.sigma**2, r @ r / (n_r - 3), rtol=1e-12)
        np.testing.assert_allclose(an.se_noise_only, np.sqrt(np.diag(
            an.sigma**2 * np.linalg.inv(jac.T @ jac))), rtol=1e-9)
        assert an.excitation_draws == m and an.excitation_scale == scale
    # a given noise level is kept; per-channel sigma whitens the draws as J and r
    an = information.analyse(jac, r, space, u, sigma=0.2, excitation=information.Excitation(d, 1))
    np.testing.assert_allclose(an.sigma_noise, 0.2)
    np.testing.assert_allclose(an.covariance, 0.04 * np.linalg.inv(jac.T @ jac)
                               + an.covariance_excitation, rtol=1e-9)
    w = rng.uniform(0.5, 2.0, n_r)
    an_w = information.analyse(jac, r, space, u, sigma=w, excitation=information.Excitation(d, 1))
    an_1 = information.analyse(jac / w[:, None], r / w, space, u, sigma=1.0,
                               excitation=information.Excitation(d / w[None], 1))
    np.testing.assert_allclose(an_w.covariance, an_1.covariance, rtol=1e-9)


def test_zero_draws_give_the_noise_only_analysis_exactly():
    rng = np.random.default_rng(1)
    space = LogSpace.of(("Sp", "Ds"))
    jac, r, u = rng.normal(size=(40, 2)), 0.1 * rng.normal(size=40), np.array([11.0, 6.0])
    old = information.analyse(jac, r, space, u)
    for exc in (information.Excitation(np.zeros((8, 40)), 1.0),
                information.Excitation(np.zeros((0, 40)), 1.0),
                information.Excitation(rng.normal(size=(8, 40)), 0.0)):
        new = information.analyse(jac, r, space, u, excitation=exc)
        for field in ("covariance", "se", "correlation", "lower", "upper", "information",
                      "eigvals", "eigvecs"):
            np.testing.assert_array_equal(getattr(new, field), getattr(old, field), field)
        assert new.label == old.label and new.sigma == old.sigma == new.sigma_noise
        np.testing.assert_array_equal(new.se_noise_only, old.se)
        np.testing.assert_array_equal(new.se_excitation, 0.0)
    with pytest.raises(ValueError, match="residuals"):
        information.analyse(jac, r, space, u, excitation=information.Excitation(
            np.zeros((3, 39)), 1.0))


@pytest.mark.parametrize("design", ["own", "measured"])
def test_mean_covariance_is_the_least_squares_covariance(design):
    """r = J du + err: the model's record's error e_0, the reference's (its own record's e_ref,
    or nothing for a measured one, whose estimation error is in n) and independent noise n;
    draws d_m = e_m - e_0. Mean of `analyse`'s C over replications = A Cov(err) A^T."""
    rng = np.random.default_rng(2)
    n_r, m, reps, sigma = 60, 8, 4000, 0.02
    space = LogSpace.of(("Sp", "Sto"))
    jac = _jacobian(n_r)
    sig_e = _smooth_cov(n_r, 0.02, 6.0)
    chol = np.linalg.cholesky(sig_e)
    a = np.linalg.pinv(jac)
    cov_err = (2.0 if design == "own" else 1.0) * sig_e + sigma**2 * np.eye(n_r)
    exact = a @ cov_err @ a.T                                           # (P, P)
    scale = excitation.SCALE[design]
    total, old, errs = np.zeros((2, 2)), np.zeros(2), []
    for _ in range(reps):
        e = chol @ rng.normal(size=(n_r, m + 2))                         # records' errors
        err = e[:, 0] - (e[:, 1] if design == "own" else 0.0) + sigma * rng.normal(size=n_r)
        du = -a @ err                                                   # the LS estimate's error
        r = err + jac @ du                                              # residuals at the fit
        d = (e[:, 2:] - e[:, :1]).T                                     # (M, R)
        an = information.analyse(jac, r, space, np.zeros(2),
                                 excitation=information.Excitation(d, scale))
        total += an.covariance
        old += an.se_noise_only**2
        errs.append(du)
    errs = np.array(errs)
    np.testing.assert_allclose(errs.T @ errs / reps, exact, rtol=_MC_TOLERANCE)   # the setup
    np.testing.assert_allclose(total / reps, exact, rtol=_MC_TOLERANCE)
    # without the term the same fits' variances are far too small
    assert (old / reps < 0.5 * np.diag(exact)).all(), (old / reps, np.diag(exact))


def test_recovery_coverage_with_correlated_errors():
    """400 fits of a linear model whose model-minus-reference error is smooth across the
    channels (two independent records' errors) plus small independent noise, through the
    recovery machinery (fit_many, analyse, recovery_table, coverage) with the default 8 draws:
    ~95 % coverage with the excitation term, far less without it."""
    n_fits, n_r, sigma = 400, 80, 0.003
    space = LogSpace.of(("Sp", "Sto"))
    rng = np.random.default_rng(3)
    jac = _jacobian(n_r)
    chol = np.linalg.cholesky(_smooth_cov(n_r, 0.02, 8.0))
    m = excitation.DEFAULT_DRAWS
    u_hidden = space.draw(rng, n_fits)                                  # (N, P)
    e = np.einsum("rs,nsk->nrk", chol, rng.normal(size=(n_fits, n_r, m + 2)))   # (N, R, M+2)
    # model at u: J u + e_0 (its own record); reference: J u_h + e_ref (its own) + noise
    ref = u_hidden @ jac.T + e[:, :, 1] + sigma * rng.normal(size=(n_fits, n_r))

    def fn_rows(u):
        k = u.shape[0] // n_fits
        return u @ jac.T + np.repeat(e[:, :, 0] - ref, k, axis=0), np.zeros(len(u), bool)

    u_start = np.repeat(np.mean(space.u_bounds(), axis=0)[None], n_fits, 0)
    u_fit, r, jfit, _, failed = recovery.fit_many(fn_rows, fn_rows, space, u_start, iterations=5)
    assert not failed.any()
    d = np.transpose(e[:, :, 2:] - e[:, :, :1], (0, 2, 1))             # (N, M, R)
    an = [information.analyse(jfit[k], r[k], space, u_fit[k],
                              excitation=information.Excitation(d[k], excitation.SCALE["own"]))
          for k in range(n_fits)]
    table = recovery.recovery_table(space, u_hidden, u_fit, an)
    cov = recovery.coverage(table).set_index("param")
    lo, hi = _COVERAGE_RANGE
    assert lo <= cov.loc["all", "coverage"] <= hi, cov
    assert cov.loc["all", "coverage_noise_only"] < _UNDERCOVER, cov
    # rms of t with M = 8 degrees of freedom: sqrt(8 / 6) = 1.15 (C_exc is estimated)
    assert cov.loc["all", "rms_z"] < 1.3 and cov.loc["all", "rms_z_noise_only"] > 2.0, cov
    assert (table["se_u"] >= table["se_u_noise"]).all()


def test_draw_seeds_collide_with_nothing():
    base = 7
    draws = set(excitation.draw_seeds(base, 500))
    assert len(draws) == 500
    own = {base + o for o in settings_lib.MOTION_SEED_OFFSET.values()}
    refs = {base + recovery.SEED_STRIDE * (k + 1) + o for k in range(500)
            for o in settings_lib.MOTION_SEED_OFFSET.values()}
    ensemble = {base + settings_lib.ENSEMBLE_SEED_STRIDE * k + o for k in range(50)
                for o in settings_lib.MOTION_SEED_OFFSET.values()}
    with_motions = {s + o for s in draws for o in settings_lib.MOTION_SEED_OFFSET.values()}
    assert len(with_motions) == 3 * len(draws)
    assert not with_motions & (own | refs | ensemble)
    assert excitation.draw_seeds(base, 2, first=3) == [base + 35, base + 45]


def test_auto_resolves_by_the_reference():
    settings = SimSettings(**TINY_SIM)
    table = pd.DataFrame({"motion": ["vertical"], "segment": ["head"], "dof": ["z"],
                          "freq_hz": [1.0], "gain": [1.0]})
    table = reference_lib.validate_reference(table)
    rec = lambda **kw: json.dumps(dataclasses.replace(settings, **kw).as_dict())  # noqa: E731
    same = reference_lib.Reference(table, True, meta={"settings": rec(backend="mujoco")})
    other = reference_lib.Reference(table, True, meta={"settings": rec(signal_seed=3)})
    longer = reference_lib.Reference(table, True, meta={"settings": rec(duration=4.0)})
    bare = reference_lib.Reference(table, True)
    measured = reference_lib.Reference(table, False)
    assert excitation.reference_relation(same, settings) == "same"
    assert excitation.reference_relation(other, settings) == "own"
    assert excitation.reference_relation(longer, settings) == "own"
    assert excitation.reference_relation(bare, settings) == "own"
    assert excitation.reference_relation(measured, settings) == "measured"
    assert excitation.resolve(None, "same")[:2] == (0, 0.0)
    assert excitation.resolve(5, "same")[:2] == (0, 0.0)
    assert excitation.resolve(None, "own")[:2] == (excitation.DEFAULT_DRAWS, 1.0)
    assert excitation.resolve(None, "measured")[:2] == (excitation.DEFAULT_DRAWS, 0.5)
    assert excitation.resolve(3, "measured")[:2] == (3, 0.5)
    assert excitation.resolve(0, "own")[0] == 0
    with pytest.raises(ValueError):
        excitation.resolve(-1, "own")


def test_identify_block_excitation_draws():
    base = {"reference": {"synthetic": {"params": "thesis_grid"}},
            "pairs": [{"motion": "vertical", "params": ["Sp", "Ds"],
                       "grid": {"Sp": {"values": [80000, 95000]}, "Ds": {"values": [0, 750]}}}]}
    assert parse_config(base | {"identify": True}).identify.excitation_draws is None
    for value, want in (("auto", None), (0, 0), (12, 12)):
        spec = parse_config(base | {"identify": {"excitation_draws": value}}).identify
        assert spec.excitation_draws == want
    for bad in (-1, 2.5, "many", True):
        with pytest.raises(ConfigError, match="identify.excitation_draws"):
            parse_config(base | {"identify": {"excitation_draws": bad}})


def test_study_simulates_distinct_draws_and_widens_intervals(tmp_path):
    from mjx_shm.simulate.engines import native

    if native.compiler() is None:
        pytest.skip("no C compiler for the native backend")
    settings = SimSettings(**TINY_SIM)
    theta = params_lib.get_set("thesis_grid").to_array()
    motions = ("vertical",)
    other = settings.signal_seed + recovery.SEED_STRIDE            # a recovery reference's seed
    sim = Simulation(settings)
    try:
        ref = recovery.synthetic_references(sim, theta[None], motions, 0.05, [0], [other])[0]
    finally:
        sim.close()
    ref = dataclasses.replace(ref, meta={"settings": json.dumps(dataclasses.replace(
        settings, signal_seed=other).as_dict())})
    ids = study.IdentifySettings(params=("Sp", "Ds"), motions=motions, excitation_draws=4)
    res = study.identify_at(settings, ref, theta, ids, tmp_path)
    exc = res["excitation"]
    assert exc["relation"] == "own" and exc["draws"] == 4 and exc["scale"] == 1.0
    draws = pd.read_parquet(tmp_path / "identify_excitation.parquet")
    seeds = list(draws["signal_seed"])
    assert seeds == excitation.draw_seeds(settings.signal_seed, 4) == list(exc["seeds"])
    assert len(set(seeds)) == 4 and settings.signal_seed not in seeds and other not in seeds
    assert (draws["sum_sq"] > 0).all()               # another record: other gains
    summary = pd.read_parquet(tmp_path / "identify.parquet")
    assert (summary["excitation_draws"] == 4).all()
    assert (summary["se_u_excitation"] > 0).all()
    assert (summary["se_u"] >= summary["se_u_noise_only"]).all(), summary
    np.testing.assert_allclose(summary["se_u"]**2, summary["se_u_noise"]**2
                               + summary["se_u_excitation"]**2, rtol=1e-12)
    assert "Excitation term: 4 draws" in (tmp_path / "identify_report.md").read_text()
    # the same reference with the model's own excitation: no draws
    same = dataclasses.replace(ref, meta={"settings": json.dumps(settings.as_dict())})
    res = study.identify_at(settings, same, theta, dataclasses.replace(
        ids, excitation_draws=None), tmp_path / "same")
    assert res["excitation"]["draws"] == 0
    assert not (tmp_path / "same" / "identify_excitation.parquet").exists()


def test_t_quantile_limits():
    # excitation only, M draws: Student's t with M dof; exact noise level and no draws: the
    # normal quantile; noise only from residuals: t with R - P dof
    assert information.t_quantile(np.zeros(1), np.ones(1), np.inf, 8)[0] == pytest.approx(
        stats.t.ppf(0.975, 8), rel=1e-12)
    assert information.t_quantile(np.ones(1), np.zeros(1), np.inf, 0)[0] == information.Z95
    assert information.t_quantile(np.ones(1), np.zeros(1), 20, 0)[0] == pytest.approx(
        stats.t.ppf(0.975, 20), rel=1e-12)
    # an infinite se (a parameter with no information) keeps the normal quantile
    assert information.t_quantile(np.array([np.inf]), np.zeros(1), 20, 8)[0] == information.Z95
