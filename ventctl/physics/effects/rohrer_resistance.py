"""Flow-dependent (Rohrer) airway resistance ``ΔP = K1·Q + K2·Q·|Q|``."""

from __future__ import annotations

import numpy as np

from ventctl.errors import ModelError
from ventctl.physics.effects._core import Effect, Param

#: flow at which a Rohrer resistor's effective resistance (K1 + K2 |Q|) equals the labelled R, L/s
NOMINAL_FLOW = 0.5
#: share of the labelled R that is laminar (K1) when only R is given (an orifice is mostly turbulent)
LAMINAR_FRACTION = 0.4


class RohrerResistance(Effect):
    """Flow-dependent (Rohrer) airway resistance ``ΔP = K1·Q + K2·Q·|Q|``.

    Laminar (K1) plus turbulent / orifice (K2) pressure drop across the airway; test-lung resistors are
    orifices, so K2 dominates on a QuickLung. Replaces the base's airway resistance R (K1 plays its
    role; R is not a parameter of the combined model). The limit K2 = 0, K1 = R is the plain model.

    Linear part: linearised at zero flow the resistance is K1 (``dΔP/dQ = K1 + 2 K2 |Q|``).
    """

    name = "rohrer_resistance"
    params = (Param("K1", "cmH2O/(L/s)", 10.0, 0.1, 500.0, "laminar (Rohrer) resistance coefficient"),
              Param("K2", "cmH2O/(L/s)^2", 10.0, 0.0, 1000.0, "turbulent (Rohrer) resistance coefficient"))
    slot = "airway_resistance"
    replaces = ("R",)
    linear = False
    exact_regression = True
    physics = "ΔP_aw = K1·Q_aw + K2·Q_aw·|Q_aw|"
    linear_part = "K1 (the slope at zero flow); at flow Q0 the small-signal resistance is K1 + 2 K2 |Q0|"
    meaning = ("the airway resistance grows with flow (turbulent / orifice flow, ΔP = K1·Q + K2·Q·|Q|): "
               "test-lung resistors are orifices")
    vanishing = {"K2": 0.0}
    near_vanishing = {"K2": 0.0}

    @staticmethod
    def resistance(p):
        return p["K1"], p["K2"]

    @classmethod
    def from_labels(cls, params):
        """Split a labelled R (cmH2O/(L/s)) into ``K1 + K2·NOMINAL_FLOW = R``: ``K1 = LAMINAR_FRACTION·R``,
        or ``K1 = R - K2·NOMINAL_FLOW`` when only K2 is given."""
        params = dict(params)
        r = params.pop("R")
        if "K1" not in params:
            k2 = params.get("K2")
            params["K1"] = LAMINAR_FRACTION * r if k2 is None else r - k2 * NOMINAL_FLOW
            if params["K1"] <= 0:
                raise ModelError(f"rohrer_resistance: K2 = {k2:g} cmH2O/(L/s)^2 leaves no laminar part of "
                                 f"R = {r:g} (K1 = R - K2·{NOMINAL_FLOW:g} L/s must be > 0); give K1")
        params.setdefault("K2", (1.0 - LAMINAR_FRACTION) * r / NOMINAL_FLOW)
        return params

    @staticmethod
    def regressors(sig):
        return {"K1": sig["Q"], "K2": sig["Q"] * np.abs(sig["Q"])}

    @classmethod
    def guess(cls, start, data):
        return {} if "K1" in start else {"K1": data.R}

    @staticmethod
    def signature(sig):
        return sig["Q"] * np.abs(sig["Q"])
