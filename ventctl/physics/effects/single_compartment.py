"""The single compartment ``P = R Q + V/C + P0``: one balloon behind one airway resistance."""

from __future__ import annotations

import numpy as np

from ventctl.physics.effects._core import ML, Base, Param
from ventctl.units import ML_PER_L
from ventctl.lazy import lazy_module

ca = lazy_module("casadi")

#: the base parameters every compartment structure shares
R = Param("R", "cmH2O/(L/s)", 20.0, 0.1, 500.0, "airway resistance")
C = Param("C", "mL/cmH2O", 20.0, 0.5, 2000.0, "lung (static) compliance", ML)
P0 = Param("P0", "cmH2O", 5.0, -20.0, 60.0, "pressure at zero volume above FRC (end-expiratory)")


class SingleCompartment(Base):
    """Single compartment, the equation of motion ``P = R Q + V / C + P0``.

    One balloon (state V, volume above FRC, L) behind one airway resistance R. Impedance
    ``Z(s) = R + 1/(C s)``; time constant R C. An IngMar QuickLung is physically this (a bellows behind
    an orifice, whose flow dependence is :class:`RohrerResistance`).
    """

    name = "single_compartment"
    params = (R, C, P0)
    physics = "P = R·Q + V/C + P0, dV/dt = Q"
    linear_part = "itself (linear)"
    meaning = "one balloon behind one airway resistance"
    states = ("V",)
    exact_regression = True

    @staticmethod
    def equations(x, q, p, recoil):
        return ca.vertcat(q), recoil(x[0])

    @staticmethod
    def rest(dp, v, volume):
        return [volume(dp)]

    @staticmethod
    def compliance(v):
        return v["C"] * ML

    @staticmethod
    def regressors(sig):
        # the pressure offset P0 is eliminated per breath by the fit
        return {"R": sig["Q"], "E": sig["V"]}

    @classmethod
    def coefficient_bounds(cls):
        return {"R": (R.lower, R.upper), "E": (ML_PER_L / C.upper, ML_PER_L / C.lower)}

    @classmethod
    def from_regression(cls, coef, stderr):
        E = coef["E"]
        out, err = {"C": ML_PER_L / E}, {"C": ML_PER_L * stderr["E"] / E ** 2}
        if "R" in coef:
            out["R"], err["R"] = float(coef["R"]), float(stderr["R"])
        return out, err


def recoil_volume(dp, E1):
    """Volume (L) at recoil pressure ``dp`` (cmH2O) of a linear compliance with elastance E1 (cmH2O/L)."""
    return np.asarray(dp, dtype=float) / E1
