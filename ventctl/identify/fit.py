"""Fitting lung models to replays.

The single-compartment equation of motion ``P = R Q + V / C + P0`` is linear in (R, 1/C, P0), so
the flow-driven fit is one bounded linear least-squares solve. Volume is the integral of measured
flow from the start of each breath, and every breath gets its own pressure offset (the lung's elastic
recoil at the breath's start): real flow sensors drift, and integrated flow wanders over a record.
The offsets are eliminated by the within-breath transformation (demeaning per breath), so the solve
stays two columns wide whatever the number of breaths.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ventctl.errors import FitError
from ventctl.identify.linear import linear_fit
from ventctl.physics.lung import SingleCompartment
from ventctl.replay import Replay
from ventctl.units import ML_PER_L

#: fewest breaths a fit accepts
MIN_BREATHS = 2


@dataclass(frozen=True)
class FitResult:
    """A fitted model and how well it explains the replay it was fitted to.

    Attributes
    ----------
    model
        The fitted lung model.
    params : dict
        Parameters in user units (R cmH2O/(L/s), C mL/cmH2O, P0 cmH2O, ...).
    stderr : dict
        Standard errors of ``params``, same units.
    mode : str
        ``"flow"`` (measured flow drives the model) or ``"command"``.
    prediction : ndarray
        Fitted pressure, cmH2O.
    residual : ndarray
        Measured minus fitted pressure, cmH2O.
    mae, rmse, mae_inspiration : float
        Errors over the whole record and over inspiration, cmH2O.
    breath_mae : ndarray
        MAE per breath, cmH2O.
    aic, bic : float
        Gaussian information criteria, ``n ln(RSS/n) + 2k`` and ``n ln(RSS/n) + k ln n``.
    n_params : int
        Parameters counted in the criteria (including per-breath offsets).
    condition : float
        Condition number of the scaled regressor matrix.
    warnings : list of str
        Parameters the data barely excite, bounds that are active, ...
    """

    model: object
    params: dict
    stderr: dict
    mode: str
    prediction: np.ndarray
    residual: np.ndarray
    mae: float
    rmse: float
    mae_inspiration: float
    breath_mae: np.ndarray
    aic: float
    bic: float
    n_params: int
    condition: float
    warnings: list = field(default_factory=list)


def breath_volume(replay: Replay, flow: np.ndarray | None = None) -> np.ndarray:
    """Volume (L) delivered since the start of each breath, reset at every breath start.

    Sample-and-hold convention (the valve command is held over each sample period, and so is the
    flow): ``V[t] = dt * sum(Q[k] for k < t)``, the same as ``control.c2d(..., method="zoh")`` in the
    simulators. On a continuously sampled flow this places volume half a sample early, which shifts
    the fitted R by ``-dt / (2 C)`` (0.25 cmH2O/(L/s) at C = 20 mL/cmH2O, dt = 10 ms).
    """
    q = replay.flow_or_derived() if flow is None else flow
    inc = np.concatenate([[0.0], q[:-1] * replay.dt])
    v = np.cumsum(inc)
    starts = replay.breath_starts()
    bidx = replay.breath_index()
    return v - v[starts][bidx]


def _within(x: np.ndarray, bidx: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Subtract each breath's mean."""
    return x - (np.bincount(bidx, weights=x) / counts)[bidx]


def score(replay: Replay, prediction: np.ndarray, n_params: int):
    """MAE, RMSE, inspiratory MAE, per-breath MAE, AIC, BIC of a prediction (cmH2O)."""
    res = replay.pressure - prediction
    n = len(res)
    insp = replay.inspiration()
    bidx = replay.breath_index()
    rss = float(res @ res)
    ll = n * np.log(max(rss, 1e-300) / n)
    breath_mae = np.bincount(bidx, weights=np.abs(res)) / np.bincount(bidx)
    return dict(residual=res, mae=float(np.mean(np.abs(res))), rmse=float(np.sqrt(rss / n)),
                mae_inspiration=float(np.mean(np.abs(res[insp]))) if insp.any() else float("nan"),
                breath_mae=breath_mae, aic=float(ll + 2 * n_params), bic=float(ll + n_params * np.log(n)))


def fit_single_compartment(replay: Replay) -> FitResult:
    """Flow-driven fit of ``P = R Q + V/C + P0_b`` (one offset per breath) by linear least squares.

    Bounds: R >= 0, 1/C >= 0. Reports P0 as the median breath offset (cmH2O).

    Raises
    ------
    FitError
        Fewer than 2 breaths, no flow or volume, or flow that does not excite R and C independently.
    """
    if replay.mode != "flow":
        raise FitError(f"{replay.path or 'replay'}: a flow-driven fit needs a flow or volume column")
    breaths = replay.breaths()
    if len(breaths) < MIN_BREATHS:
        raise FitError(f"{replay.path or 'replay'}: {len(breaths)} breath(s) found; a fit needs at least {MIN_BREATHS}")
    q = replay.flow_or_derived()
    v = breath_volume(replay, q)
    bidx = replay.breath_index()
    counts = np.bincount(bidx).astype(float)
    X = np.column_stack([_within(q, bidx, counts), _within(v, bidx, counts)])
    y = _within(replay.pressure, bidx, counts)
    lf = linear_fit(X, y, ["R", "E"], lower=[0.0, 0.0], what=replay.path or "replay")
    R, E = lf.coef
    if E <= 0:
        raise FitError(f"{replay.path or 'replay'}: the fitted elastance is 0: the data do not show compliance")
    offsets = np.bincount(bidx, weights=replay.pressure - R * q - E * v) / counts
    prediction = R * q + E * v + offsets[bidx]
    n_params = 2 + len(counts)
    # the within transformation used up one degree of freedom per breath
    dof_fix = np.sqrt((len(y) - 2) / max(len(y) - n_params, 1))
    se_R, se_E = lf.stderr * dof_fix
    C_ml = ML_PER_L / E
    P0 = float(np.median(offsets))
    model = SingleCompartment(R=float(R), C=float(C_ml), P0=P0)
    warnings = [f"{name} sits on its lower bound 0" for name, c in (("R", R), ("1/C", E)) if c == 0.0]
    return FitResult(model=model, params={"R": float(R), "C": float(C_ml), "P0": P0},
                     stderr={"R": float(se_R), "C": float(C_ml * se_E / E), "P0": float(np.std(offsets) / np.sqrt(len(offsets)))},
                     mode="flow", prediction=prediction, n_params=n_params, condition=lf.condition,
                     warnings=warnings, **score(replay, prediction, n_params))
