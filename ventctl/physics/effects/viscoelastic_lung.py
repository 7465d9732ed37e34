"""The viscoelastic (Kelvin body) lung as a base model: airway R, static C and a Maxwell branch R2–C2."""

from __future__ import annotations

import numpy as np

from ventctl.physics.effects._core import ML, Base
from ventctl.physics.effects.single_compartment import C, P0, R, SingleCompartment
from ventctl.physics.effects.two_compartment import C2, R2
from ventctl.units import ML_PER_L
from ventctl.lazy import lazy_module

ca = lazy_module("casadi")

#: start time constant of the Maxwell branch, s, and its compliance as a share of the fitted C
START_TAU_S, START_C2_SHARE = 0.3, 0.3
#: plausible Maxwell time constants: at least this many samples, at most this share of the record
TAU_MIN_SAMPLES, TAU_MAX_SHARE = 1.0, 0.5


def maxwell_tau(v) -> float:
    """Stress-relaxation time constant ``R2 C2 C/(C + C2)`` (s) of user-unit values ``v``."""
    c, c2 = v["C"] * ML, v["C2"] * ML
    return v["R2"] * c2 * c / (c + c2)


def maxwell_guess(data) -> dict:
    """Start values splitting the linear stage's compliance into C and a Maxwell branch C2, R2."""
    c2 = START_C2_SHARE * data.C
    c = data.C - c2
    return {"C": c, "C2": c2, "R2": START_TAU_S * (c + c2) / (c * c2) * ML_PER_L}


def maxwell_plausibility(params, data) -> list[str]:
    tau = maxwell_tau(params)
    lo, hi = TAU_MIN_SAMPLES * data.dt, TAU_MAX_SHARE * data.duration
    if not lo <= tau <= hi:
        return [f"Maxwell time constant {tau:.3g} s is outside [{lo:.3g}, {hi:.3g}] s"]
    return []


class ViscoelasticLung(Base):
    """Viscoelastic (Kelvin body, Bates / Similowski) lung: airway R, static compliance C, and a Maxwell
    element R2–C2 in parallel with C (states V1 in C, V2 in C2). Same as
    ``single_compartment+viscoelastic``; registered as the base model ``viscoelastic``.
    ``Z(s) = R + 1 / (C s + 1/(R2 + 1/(C2 s)))``."""

    name = "viscoelastic"
    params = (R, C, P0, R2, C2)
    physics = SingleCompartment.physics + " with a Maxwell element R2–C2 in parallel with C"
    linear_part = "itself (linear)"
    meaning = ("the tissue relaxes (a Maxwell element R2–C2 beside the static compliance): pressure keeps "
               "falling after the flow stops")
    states = ("V1", "V2")

    @staticmethod
    def equations(x, q, p, recoil):
        px = recoil(x[0])
        q2 = (px - x[1] / p["C2"]) / p["R2"]
        return ca.vertcat(q - q2, q2), px

    @staticmethod
    def rest(dp, v, volume):
        return [volume(dp), v["C2"] * ML * np.asarray(dp, dtype=float)]

    @staticmethod
    def compliance(v):
        return (v["C"] + v["C2"]) * ML

    @classmethod
    def regression_base(cls):
        return SingleCompartment

    @classmethod
    def guess(cls, start, data):
        return maxwell_guess(data)

    @classmethod
    def plausibility(cls, params, model, data):
        return maxwell_plausibility(params, data)


def viscoelastic_impedance_coefficients(R, C, R2, C2):
    """``(R_inf, A, B, p)`` of ``Z(s) = R_inf + A/s + B/(s + p)`` for the viscoelastic lung.

    User units in (C, C2 in mL/cmH2O); A in cmH2O/L, B in cmH2O/L/s, p in 1/s.
    """
    c1, c2 = C * ML, C2 * ML
    cs = c1 + c2
    return R, 1.0 / cs, c2 / (c1 * cs), cs / (c1 * R2 * c2)
