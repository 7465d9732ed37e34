"""Inertance of the gas column ``ΔP = I·dQ/dt``."""

from __future__ import annotations

from ventctl.physics.effects._core import Effect, Param


class Inertance(Effect):
    """Inertance of the gas column ``ΔP = I·dQ/dt`` (airway plus tubing; adults ≈ 0.01 cmH2O·s²/L).

    With a circuit compliance the airway flow is a state and ``I dQ_aw/dt = P_c - P_x - ΔP_R``
    is exact. Without it the pressure drop uses the derivative of the measured (flow-driven) or valve
    (command-driven) flow, by the one convention :func:`ventctl.physics.lung.flow_derivative`:
    ``P = ... + I dQ/dt`` — exact without a leak; with a leak it neglects the inertia of the leak flow
    (``I G dP/dt``). The flow -> pressure impedance is then improper (``Z = R + I s + 1/(C s)``):
    :meth:`LungModel.to_tf` returns it, :meth:`LungModel.to_ss` cannot.

    Linear part: itself (linear).
    """

    name = "inertance"
    params = (Param("I", "cmH2O*s^2/L", 0.01, 1e-4, 1.0, "inertance of the gas column (airway + tubing)"),)
    slot = "inertance"
    exact_regression = True
    physics = "ΔP = I·dQ/dt"
    linear_part = "itself (linear)"
    meaning = "the gas column has inertia, ΔP = I·dQ/dt: pressure spikes where the flow changes fast"
    vanishing = {"I": 0.0}
    near_vanishing = {"I": 1e-3}

    @staticmethod
    def series_inertance(p):
        return p["I"]

    @staticmethod
    def regressors(sig):
        return {"I": sig["Qdot"]}

    @staticmethod
    def signature(sig):
        return sig["Qdot"]
