"""Bounded linear least squares on named regressors, with standard errors and excitation checks.

Models that are linear in their parameters (the single-compartment equation of motion and several
effects) are fitted here in one solve: no grid search, no iteration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ventctl.errors import FitError
from ventctl.lazy import lazy_module

optimize = lazy_module("scipy.optimize")

#: a regressor whose relative contribution to the data's singular spectrum is below this is unexcited
EXCITATION_RTOL = 1e-8


@dataclass(frozen=True)
class LinearFit:
    """Result of a linear least-squares fit.

    Attributes
    ----------
    names : list of str
        Regressor names, in column order.
    coef : ndarray
        Fitted coefficients (in the regressors' units).
    stderr : ndarray
        Standard errors from the residual variance and (X'X)^-1 (white-noise assumption: optimistic
        when residuals are correlated).
    residual : ndarray
        y - X coef.
    condition : float
        Condition number of the column-scaled regressor matrix.
    """

    names: list
    coef: np.ndarray
    stderr: np.ndarray
    residual: np.ndarray
    condition: float

    def __getitem__(self, name: str) -> float:
        return float(self.coef[self.names.index(name)])


def linear_fit(X: np.ndarray, y: np.ndarray, names: list[str], lower=None, upper=None,
               what: str = "data") -> LinearFit:
    """Solve ``min ||X c - y||`` subject to ``lower <= c <= upper``.

    Columns are scaled to unit norm before solving (so the condition number and the bounds solver
    see a well-posed problem). Raises :class:`FitError` when a column is all zero or the scaled
    matrix is rank deficient: the data do not excite that parameter, and a number would be a guess.
    """
    X = np.asarray(X, dtype=float)
    y = np.asarray(y, dtype=float)
    n, m = X.shape
    if n <= m:
        raise FitError(f"{what}: {n} samples cannot determine {m} parameters")
    scale = np.linalg.norm(X, axis=0)
    dead = [names[j] for j in range(m) if not scale[j] > 0 or not np.isfinite(scale[j])]
    if dead:
        raise FitError(f"{what}: the data do not excite {', '.join(dead)} (regressor is zero)")
    Xs = X / scale
    sv = np.linalg.svd(Xs, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    if not sv[-1] > EXCITATION_RTOL * sv[0]:
        raise FitError(f"{what}: the data do not excite all of {', '.join(names)} independently "
                       f"(condition number {cond:.3g})")
    lo = -np.inf * np.ones(m) if lower is None else np.asarray(lower, float) * scale
    hi = np.inf * np.ones(m) if upper is None else np.asarray(upper, float) * scale
    if np.all(np.isinf(lo)) and np.all(np.isinf(hi)):
        cs = np.linalg.lstsq(Xs, y, rcond=None)[0]
    else:
        cs = optimize.lsq_linear(Xs, y, bounds=(lo, hi), method="bvls").x
    coef = cs / scale
    if lower is not None or upper is not None:
        # on a bound, unscaling can leave the coefficient an ulp outside it
        coef = np.clip(coef, -np.inf if lower is None else lower, np.inf if upper is None else upper)
    res = y - X @ coef
    sigma2 = float(res @ res) / (n - m)
    cov = np.linalg.inv(Xs.T @ Xs) * sigma2
    stderr = np.sqrt(np.clip(np.diag(cov), 0.0, None)) / scale
    return LinearFit(names=list(names), coef=coef, stderr=stderr, residual=res, condition=cond)
