"""Volume-dependent elastance ``E(V) = E1 + E2·V`` of the static compliance."""

from __future__ import annotations

import numpy as np

from ventctl.physics.effects._core import Effect, Param
from ventctl.units import ML_PER_L
from ventctl.lazy import lazy_module

ca = lazy_module("casadi")

#: the elastance must stay above this share of E1 = 1/C over the recorded volume range (dimensionless)
MIN_ELASTANCE_SHARE = 0.05


class NonlinearElastance(Effect):
    """Volume-dependent elastance ``E(V) = E1 + E2·V`` (overdistension when E2 > 0, recruitment < 0).

    The elastic recoil pressure of the (static) compliance becomes ``P_el = E1·V + E2·V·|V|`` with
    E1 = 1/C (the volume V above FRC is positive in normal breathing, where this is ``E1 V + E2 V²``;
    the ``|V|`` keeps the recoil odd so that the static characteristic stays invertible below FRC).
    With E2 < 0 the incremental elastance ``E1 + 2 E2 |V|`` vanishes at ``|V| = E1/(2|E2|)``: beyond it
    the recoil falls with volume, which is not a lung. The fit flags such values over the recorded
    volume range (:meth:`plausibility`) and :meth:`LungModel.state_at_pressure` refuses pressures above
    the recoil's maximum.

    Linear part: at zero volume above FRC the elastance is E1 = 1/C; at volume V0 it is E1 + 2 E2 |V0|.
    """

    name = "nonlinear_elastance"
    params = (Param("E2", "cmH2O/L^2", 10.0, -100.0, 2000.0, "volume-dependence of elastance, E(V) = E1 + E2 V"),)
    slot = "elastance"
    applies_to = ("single_compartment", "viscoelastic")
    linear = False
    # not exact: the regression assumes every breath starts at its rest volume, and with a volume-dependent
    # elastance a breath that starts elsewhere reads differently (the nonlinear stage estimates each
    # breath's start; reference suite E2=60 at dt 10 ms: E2 51.8 regressed, 60.5 fitted)
    exact_regression = False
    physics = "P_el = E1·V + E2·V·|V|, E1 = 1/C"
    linear_part = "E1 = 1/C (at V = 0); E1 + 2 E2 |V0| at volume V0"
    meaning = "the lung stiffens (or recruits) with volume, E(V) = E1 + E2·V: overdistension at high volume"
    vanishing = {"E2": 0.0}
    near_vanishing = {"E2": 0.0}

    @staticmethod
    def recoil_extra(V, p):
        return p["E2"] * V * ca.fabs(V)

    @staticmethod
    def recoil_volume(dp, E1, values):
        dp = np.asarray(dp, dtype=float)
        disc = E1 * E1 + 4.0 * values["E2"] * np.abs(dp)
        with np.errstate(invalid="ignore"):
            return np.where(disc >= 0.0, 2.0 * dp / (E1 + np.sqrt(np.maximum(disc, 0.0))), np.nan)

    @staticmethod
    def regressors(sig):
        return {"E2": sig["V"] * np.abs(sig["V"])}

    @classmethod
    def plausibility(cls, params, model, data):
        e1 = ML_PER_L / params["C"]
        v = max(abs(data.volume_range[0]), abs(data.volume_range[1]))
        e = e1 + 2.0 * params["E2"] * v
        if e < MIN_ELASTANCE_SHARE * e1:
            return [f"E2 = {params['E2']:.4g} cmH2O/L^2 makes the elastance {e:.3g} cmH2O/L at V = {v:.3g} L "
                    f"(below {MIN_ELASTANCE_SHARE:.0%} of E1 = {e1:.3g}): recoil would not rise with volume"]
        return []

    @staticmethod
    def signature(sig):
        return sig["V"] * np.abs(sig["V"])
