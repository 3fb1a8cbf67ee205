"""What the data determine: the Gauss-Newton information of a least-squares fit in u.

With weighted residuals r (R,) and their Jacobian J (R, P) in the log coordinates u
(space.py), the Gauss-Newton information is I = J^T J / sigma^2 and the covariance of the
fitted u is C = sigma^2 (J^T J)^+ (pseudo-inverse: directions with no information get no
variance from it and are flagged instead). sigma^2 is the residual noise variance:
  * "residuals": RSS / (R - P), from the fit's own residuals (the default), or
  * "coherence": per channel from the reference's coherence (`residuals.coherence_sigma`);
    J and r are then whitened by it and sigma = 1.
Standard errors se_i = sqrt(C_ii); 95 % intervals u_i +- 1.96 se_i, mapped back to theta.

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

from mjx_shm.identify.space import LogSpace

Z95 = 1.959963984540054       # two-sided 95 % normal quantile
DETERMINED = np.log(2.0)      # 1.96 se below this: "determined"
WEAKLY = np.log(10.0)         # 1.96 se below this: "weakly determined"
EIG_RTOL = 1e-10              # eigenvalues below this x the largest count as zero
LOAD_MIN = 0.1                # |eigenvector entry| above this: the parameter loads on it
LABELS = ("determined", "weakly determined", "not determined")


@dataclasses.dataclass(frozen=True, eq=False)
class Identifiability:
    """Gauss-Newton analysis at one point.

    Attributes:
      names: (P,) parameter names.
      u: (P,) point in log coordinates; theta: (P,) its values.
      sigma: residual noise standard deviation used (1 if whitened).
      information: (P, P) J^T J / sigma^2.
      eigvals: (P,) eigenvalues of `information`, descending; eigvecs: (P, P) columns.
      covariance: (P, P) in u; se: (P,); correlation: (P, P) (nan where se is 0 or inf).
      lower, upper: (P,) 95 % interval in theta (clipped at 0 for dampings).
      label: (P,) one of LABELS.
      dof: R - P, the residual degrees of freedom.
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

    def table(self) -> pd.DataFrame:
        """One row per parameter: value, se in u, 95 % interval, label."""
        return pd.DataFrame({"param": list(self.names), "value": self.theta, "u": self.u,
                             "se_u": self.se, "ci95_lower": self.lower,
                             "ci95_upper": self.upper, "label": list(self.label)})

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


def label_of(se: np.ndarray, eigvals: np.ndarray, eigvecs: np.ndarray) -> tuple[str, ...]:
    """LABELS per parameter (module docstring)."""
    top = float(np.max(eigvals)) if eigvals.size else 0.0
    null = eigvals <= EIG_RTOL * max(top, 1e-300)                       # (P,) directions
    in_null = (np.abs(eigvecs[:, null]) > LOAD_MIN).any(axis=1)        # (P,) parameters
    half = Z95 * se
    out = np.where(half < DETERMINED, LABELS[0], np.where(half < WEAKLY, LABELS[1], LABELS[2]))
    return tuple(np.where(in_null | ~np.isfinite(half), LABELS[2], out))


def analyse(jac: np.ndarray, r: np.ndarray, space: LogSpace, u: np.ndarray,
            sigma: float | np.ndarray | None = None) -> Identifiability:
    """Gauss-Newton identifiability at u.

    Args:
      jac: (R, P) Jacobian of the residuals in u.
      r: (R,) residuals at u.
      space: the parameters' coordinates.
      u: (P,) the point.
      sigma: None: from the residuals (`noise_sigma`); a float: that noise level; (R,):
        per-channel noise (e.g. from coherence), used to whiten J and r.
    """
    jac, r, u = (np.asarray(x, dtype=float) for x in (jac, r, u))
    n_r, p = jac.shape
    if r.shape != (n_r,) or u.shape != (p,) or p != space.size:
        raise ValueError(f"analyse: expected jac (R, {space.size}), r (R,), u ({space.size},); "
                         f"got {jac.shape}, {r.shape}, {u.shape}")
    if sigma is not None and np.ndim(sigma) == 1:
        w = 1.0 / np.asarray(sigma, dtype=float)                       # (R,)
        jac, r, s = jac * w[:, None], r * w, 1.0
    else:
        s = noise_sigma(r, p) if sigma is None else float(sigma)
    jtj = jac.T @ jac                                                  # (P, P)
    info = jtj / s**2
    eigvals, eigvecs = np.linalg.eigh(info)
    order = np.argsort(eigvals)[::-1]
    eigvals, eigvecs = eigvals[order], eigvecs[:, order]
    keep = eigvals > EIG_RTOL * max(float(eigvals[0]), 1e-300)
    inv = (eigvecs[:, keep] / eigvals[keep]) @ eigvecs[:, keep].T       # (P, P) pseudo-inverse
    cov = inv
    var = np.diag(cov).copy()
    # A parameter in the null space has no finite variance: inf, not the pseudo-inverse's 0.
    in_null = (np.abs(eigvecs[:, ~keep]) > LOAD_MIN).any(axis=1)
    se = np.where(in_null, np.inf, np.sqrt(np.maximum(var, 0.0)))
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.sqrt(np.maximum(var, 0.0))
        corr = cov / np.outer(d, d)
    corr = np.where(np.outer(np.isfinite(se) & (d > 0), np.isfinite(se) & (d > 0)), corr, np.nan)
    half = Z95 * se
    lo = np.where(np.isfinite(half), space.to_theta(u - np.where(np.isfinite(half), half, 0)),
                  space.lower)
    hi = np.where(np.isfinite(half), space.to_theta(u + np.where(np.isfinite(half), half, 0)),
                  space.upper)
    return Identifiability(space.names, u, space.to_theta(u), float(s), info, eigvals, eigvecs,
                           cov, se, corr, lo, hi, label_of(se, eigvals, eigvecs), n_r - p)
