"""What the data determine: the Gauss-Newton information of a least-squares fit in u.

With weighted residuals r (R,) and their Jacobian J (R, P) in the log coordinates u
(space.py), the Gauss-Newton information is I = J^T J / sigma^2 and the noise-only covariance
of the fitted u is sigma^2 (J^T J)^+ (pseudo-inverse: directions with no information get no
variance from it and are flagged instead). sigma^2 is the residual noise variance:
  * "residuals": RSS / (R - P), from the fit's own residuals (the default), or
  * "coherence": per channel from the reference's coherence (`residuals.coherence_sigma`);
    J and r are then whitened by it and sigma = 1.

The excitation term (optional, `Excitation`; docs/identify.md, "The excitation term"). The
model's and the reference's gains are Welch estimates from different random-vibration
records: their difference has a part that is smooth and correlated across frequency, which
the independent-noise model above ignores. Given M draws d_m (M, R) of that part (the model's
residuals at u with other excitation seeds minus those with its own, excitation.py), a
linearised parametric bootstrap over excitations:
  A = (J^T J)^+ J^T,  delta_u_m = -A d_m,
  C_exc = scale / M sum_m delta_u_m delta_u_m^T,
  sigma_n^2 = max(0, RSS - scale / M sum_m ||(I - J A) d_m||^2) / (R - P)
    (the noise left once the excitation's expected part of the RSS is taken out; with a
    given sigma or coherence the noise level is kept as given),
  C = sigma_n^2 (J^T J)^+ + C_exc.
`scale` is 1 where the reference is a model realisation with its own excitation (d_m is then
distributed as model-minus-reference), 0.5 for a measured reference (only the model's record
is a realisation). With no draws, or d_m = 0, C is the noise-only covariance exactly.

Standard errors se_i = sqrt(C_ii); 95 % intervals u_i +- q_i se_i, mapped back to theta,
with q_i Student's t quantile for the Welch-Satterthwaite degrees of freedom of se_i^2
(`t_quantile`: R - P for a noise level from the residuals, M for the excitation term; 1.96
where the noise level is given and there is no excitation term); correlations and labels
from C. The information matrix, its eigen-decomposition and the
eigen half widths stay the noise-only ones (J^T J / sigma^2, sigma from the whole RSS).

Calibration. The intervals are linearised: where the criterion surface is far from quadratic
over the excitation's scatter (dampings near 0, thin resonance peaks) they are too narrow. A
recovery study through the sweep (`mjx-shm recover`) measures how far the found values lie
from known answers in units of their half widths and writes the factor that makes 95 % of
them covered (calibration.json); `interval_scale` multiplies every half width by it, and the
labels follow the scaled widths.

Labels (thresholds in u, i.e. in factors of theta + offset):
  determined          1.96 se < log 2   (the 95 % interval lies within a factor 2 either way)
  weakly determined   1.96 se < log 10  (within a decade)
  not determined      otherwise, or the parameter loads on a direction whose eigenvalue is
                      below EIG_RTOL x the largest (numerically no information).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from mjx_shm.search.space import LogSpace

Z95 = 1.959963984540054       # two-sided 95 % normal quantile
DETERMINED = np.log(2.0)      # 1.96 se below this: "determined"
WEAKLY = np.log(10.0)         # 1.96 se below this: "weakly determined"
EIG_RTOL = 1e-10              # eigenvalues below this x the largest count as zero
LOAD_MIN = 0.1                # |eigenvector entry| above this: the parameter loads on it
LABELS = ("determined", "weakly determined", "not determined")


@dataclasses.dataclass(frozen=True, eq=False)
class Excitation:
    """Draws of the excitation's part of the residuals (module docstring).

    Attributes:
      d: (M, R) residuals at the analysed point with M other excitation seeds minus those
        with the model's own (0 where a channel is not finite in both).
      scale: 1 for a synthetic reference with its own excitation, 0.5 for a measured one.
    """

    d: np.ndarray
    scale: float

    def __post_init__(self):
        d = np.asarray(self.d, dtype=float)
        if d.ndim != 2 or not np.isfinite(d).all():
            raise ValueError(f"Excitation: d must be a finite (M, R) array, got shape {d.shape}")
        if not (np.isfinite(self.scale) and self.scale >= 0):
            raise ValueError(f"Excitation: scale must be >= 0, got {self.scale!r}")
        object.__setattr__(self, "d", d)
        object.__setattr__(self, "scale", float(self.scale))

    @property
    def draws(self) -> int:
        return self.d.shape[0]


@dataclasses.dataclass(frozen=True, eq=False)
class Identifiability:
    """Gauss-Newton analysis at one point.

    Attributes:
      names: (P,) parameter names.
      u: (P,) point in log coordinates; theta: (P,) its values.
      sigma: residual noise standard deviation of the information (1 if whitened): from the
        whole RSS, as without the excitation term.
      information: (P, P) J^T J / sigma^2.
      eigvals: (P,) eigenvalues of `information`, descending; eigvecs: (P, P) columns.
      covariance: (P, P) in u, noise and excitation terms; se: (P,);
        correlation: (P, P) (nan where se is 0 or inf).
      lower, upper: (P,) 95 % interval in theta (clipped at 0 for dampings).
      label: (P,) one of LABELS.
      dof: R - P, the residual degrees of freedom.
      sigma_noise: sigma_n, the noise left beside the excitation term (= sigma without it).
      covariance_noise: (P, P) sigma_n^2 (J^T J)^+; covariance_excitation: (P, P) C_exc.
      se_noise, se_excitation: (P,) square roots of their diagonals (se^2 is their sum).
      se_noise_only: (P,) the intervals' se without the excitation term (sigma^2 (J^T J)^+).
      excitation_draws: M (0: no excitation term); excitation_scale: its scale.
      excitation_shift: (P,) mean of delta_u_m: how far the fit would move on average were
        the model's record another (minus it: the model's own record's part of the error).
      quantile: (P,) the factor on se of each 95 % half width (t quantile x interval_scale).
      interval_scale: the calibration factor applied (1: uncalibrated; module docstring).
    """

    names: tuple[str, ...]
    u: np.ndarray
    theta: np.ndarray
    sigma: float
    information: np.ndarray
    eigvals: np.ndarray
    eigvecs: np.ndarray
    covariance: np.ndarray
    se: np.ndarray
    correlation: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    label: tuple[str, ...]
    dof: int
    sigma_noise: float
    covariance_noise: np.ndarray
    covariance_excitation: np.ndarray
    se_noise: np.ndarray
    se_excitation: np.ndarray
    se_noise_only: np.ndarray
    excitation_draws: int
    excitation_scale: float
    excitation_shift: np.ndarray
    quantile: np.ndarray
    interval_scale: float = 1.0

    @property
    def excitation_share(self) -> np.ndarray:
        """(P,) the excitation term's part of each variance, se_excitation^2 / se^2 (nan where
        se is 0 or inf)."""
        ok = np.isfinite(self.se) & (self.se > 0)
        return np.where(ok, self.se_excitation**2 / np.where(ok, self.se, 1.0)**2, np.nan)

    def table(self) -> pd.DataFrame:
        """One row per parameter: value, se in u (and its noise and excitation parts, and the
        noise-only se), 95 % interval, label."""
        return pd.DataFrame({"param": list(self.names), "value": self.theta, "u": self.u,
                             "se_u": self.se, "ci95_lower": self.lower,
                             "ci95_upper": self.upper, "label": list(self.label),
                             "se_u_noise": self.se_noise, "se_u_excitation": self.se_excitation,
                             "se_u_noise_only": self.se_noise_only,
                             "excitation_share": self.excitation_share,
                             "excitation_draws": self.excitation_draws,
                             "quantile": self.quantile, "interval_scale": self.interval_scale})

    def eigen_table(self) -> pd.DataFrame:
        """One row per eigen-direction: eigenvalue, 1.96/sqrt(eigenvalue) (the 95 % half width
        along it, in u) and the loadings on each parameter."""
        half = np.where(self.eigvals > 0, Z95 / np.sqrt(np.maximum(self.eigvals, 1e-300)), np.inf)
        df = pd.DataFrame(self.eigvecs.T, columns=[f"load_{n}" for n in self.names])
        df.insert(0, "half_width_u", half)
        df.insert(0, "eigenvalue", self.eigvals)
        df.insert(0, "direction", np.arange(len(self.eigvals)))
        return df


def noise_sigma(r: np.ndarray, n_params: int) -> float:
    """sqrt(RSS / (R - P)); RSS / R if R <= P."""
    r = np.asarray(r, dtype=float)
    return float(np.sqrt(np.sum(r**2) / max(r.size - n_params, 1)))


def t_quantile(se_noise: np.ndarray, se_excitation: np.ndarray, dof_noise: float,
               draws: int) -> np.ndarray:
    """(P,) two-sided 95 % quantiles of the intervals: Student's t with the Welch-Satterthwaite
    degrees of freedom of a variance that is the sum of the noise part (dof_noise: R - P where
    sigma comes from the residuals, inf where it is given) and the excitation part (estimated
    from `draws` draws, so `draws` degrees of freedom). Z95 where both are exact (inf dof).

    Why: with C_exc estimated from 8 draws, normal-quantile intervals of an excitation-dominated
    parameter behave like t with ~8 dof and cover ~93 %, not 95 %."""
    from scipy import stats

    v_n, v_e = np.asarray(se_noise, float)**2, np.asarray(se_excitation, float)**2
    with np.errstate(invalid="ignore", divide="ignore"):
        den = (v_n**2 / dof_noise if np.isfinite(dof_noise) else 0.0) \
            + (v_e**2 / draws if draws > 0 else 0.0)
        nu = np.where(den > 0, (v_n + v_e)**2 / np.where(den > 0, den, 1.0), np.inf)
    nu = np.where(np.isfinite(v_n + v_e), nu, np.inf)
    return np.where(np.isfinite(nu), stats.t.ppf(0.975, np.where(np.isfinite(nu), nu, 1.0)),
                    Z95)


def label_of(se: np.ndarray, eigvals: np.ndarray, eigvecs: np.ndarray,
             quantile: np.ndarray | float = Z95) -> tuple[str, ...]:
    """LABELS per parameter (module docstring); `quantile`: the intervals' (P,) t quantiles."""
    top = float(np.max(eigvals)) if eigvals.size else 0.0
    null = eigvals <= EIG_RTOL * max(top, 1e-300)                       # (P,) directions
    in_null = (np.abs(eigvecs[:, null]) > LOAD_MIN).any(axis=1)        # (P,) parameters
    half = quantile * se
    out = np.where(half < DETERMINED, LABELS[0], np.where(half < WEAKLY, LABELS[1], LABELS[2]))
    return tuple(np.where(in_null | ~np.isfinite(half), LABELS[2], out))


def analyse(jac: np.ndarray, r: np.ndarray, space: LogSpace, u: np.ndarray,
            sigma: float | np.ndarray | None = None,
            excitation: Excitation | None = None,
            interval_scale: float = 1.0) -> Identifiability:
    """Gauss-Newton identifiability at u.

    Args:
      jac: (R, P) Jacobian of the residuals in u.
      r: (R,) residuals at u.
      space: the parameters' coordinates.
      u: (P,) the point.
      sigma: None: from the residuals (`noise_sigma`); a float: that noise level; (R,):
        per-channel noise (e.g. from coherence), used to whiten J, r and the draws.
      excitation: draws of the excitation's part of the residuals (`Excitation`), or None
        for the noise-only analysis.
      interval_scale: factor (>= 1) on every interval's half width and so on the labels: a
        recovery study's calibration (`mjx-shm recover`, calibration.json), where the
        linearised intervals proved too narrow for this sweep's data; 1: uncalibrated.
    """
    if not (np.isfinite(interval_scale) and interval_scale >= 1.0):
        raise ValueError(f"analyse: interval_scale must be a finite number >= 1, got "
                         f"{interval_scale!r}")
    jac, r, u = (np.asarray(x, dtype=float) for x in (jac, r, u))
    n_r, p = jac.shape
    if r.shape != (n_r,) or u.shape != (p,) or p != space.size:
        raise ValueError(f"analyse: expected jac (R, {space.size}), r (R,), u ({space.size},); "
                         f"got {jac.shape}, {r.shape}, {u.shape}")
    d = None if excitation is None or excitation.draws == 0 else excitation.d   # (M, R)
    if d is not None and d.shape[1] != n_r:
        raise ValueError(f"analyse: excitation draws have {d.shape[1]} residuals, not {n_r}")
    if sigma is not None and np.ndim(sigma) == 1:
        w = 1.0 / np.asarray(sigma, dtype=float)                       # (R,)
        jac, r, s = jac * w[:, None], r * w, 1.0
        d = None if d is None else d * w[None, :]
    else:
        s = noise_sigma(r, p) if sigma is None else float(sigma)
    jtj = jac.T @ jac                                                  # (P, P)
    info = jtj / s**2
    eigvals, eigvecs = np.linalg.eigh(info)
    order = np.argsort(eigvals)[::-1]
    eigvals, eigvecs = eigvals[order], eigvecs[:, order]
    keep = eigvals > EIG_RTOL * max(float(eigvals[0]), 1e-300)
    inv = (eigvecs[:, keep] / eigvals[keep]) @ eigvecs[:, keep].T       # (P, P) pseudo-inverse
    cov_exc, noise_ratio, shift = np.zeros((p, p)), 1.0, np.zeros(p)
    if d is not None and excitation.scale > 0:
        a = (inv / s**2) @ jac.T                                       # (P, R) (J^T J)^+ J^T
        du = -d @ a.T                                                  # (M, P)
        shift = du.mean(axis=0)                                        # (P,)
        cov_exc = excitation.scale / len(d) * (du.T @ du)              # (P, P)
        if sigma is None:    # the noise left once the excitation's part of the RSS is out
            rss = float(np.sum(r**2))
            # (I - J A) d_m = d_m + J delta_u_m: the draws' part the fit leaves in the RSS
            exc_rss = excitation.scale / len(d) * float(np.sum((d + du @ jac.T)**2))
            noise_ratio = max(0.0, rss - exc_rss) / rss if rss > 0 else 0.0
    cov_noise = inv * noise_ratio                                      # sigma_n^2 (J^T J)^+
    cov = cov_noise + cov_exc
    # A parameter in the null space has no finite variance: inf, not the pseudo-inverse's 0.
    in_null = (np.abs(eigvecs[:, ~keep]) > LOAD_MIN).any(axis=1)
    root = lambda c: np.sqrt(np.maximum(np.diag(c), 0.0))               # noqa: E731
    se = np.where(in_null, np.inf, root(cov))
    with np.errstate(invalid="ignore", divide="ignore"):
        sd = root(cov)
        corr = cov / np.outer(sd, sd)
    corr = np.where(np.outer(np.isfinite(se) & (sd > 0), np.isfinite(se) & (sd > 0)), corr,
                    np.nan)
    q = t_quantile(root(cov_noise), root(cov_exc), n_r - p if sigma is None else np.inf,
                   0 if d is None else len(d)) * float(interval_scale)
    half = q * se
    lo = np.where(np.isfinite(half), space.to_theta(u - np.where(np.isfinite(half), half, 0)),
                  space.lower)
    hi = np.where(np.isfinite(half), space.to_theta(u + np.where(np.isfinite(half), half, 0)),
                  space.upper)
    return Identifiability(
        space.names, u, space.to_theta(u), float(s), info, eigvals, eigvecs, cov, se, corr,
        lo, hi, label_of(se, eigvals, eigvecs, q), n_r - p,
        sigma_noise=float(s * np.sqrt(noise_ratio)), covariance_noise=cov_noise,
        covariance_excitation=cov_exc, se_noise=np.where(in_null, np.inf, root(cov_noise)),
        se_excitation=root(cov_exc), se_noise_only=np.where(in_null, np.inf, root(inv)),
        excitation_draws=0 if d is None else len(d),
        excitation_scale=0.0 if d is None else excitation.scale, excitation_shift=shift,
        quantile=q, interval_scale=float(interval_scale))
