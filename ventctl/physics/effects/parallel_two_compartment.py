"""Two R–C branches in parallel behind a common airway (gas redistribution, Otis / Bates)."""

from __future__ import annotations


from ventctl.physics.effects._core import ML
from ventctl.physics.effects.single_compartment import P0, R
from ventctl.physics.effects.two_compartment import C1, C2, R1, R2, TwoCompliances
from ventctl.lazy import lazy_module

ca = lazy_module("casadi")


class ParallelTwoCompartment(TwoCompliances):
    """Two R–C branches in parallel behind a common airway (gas redistribution, Otis / Bates).

    ``Z(s) = R + 1 / (1/(R1 + 1/(C1 s)) + 1/(R2 + 1/(C2 s)))``. Common airway R, branch i: airway
    resistance Ri and compliance Ci; states V1, V2 (L). The node behind R is at
    ``P_x = (Q + V1/(R1 C1) + V2/(R2 C2)) / (1/R1 + 1/R2)``. From airway-opening data it cannot be told
    from the viscoelastic lung (see :func:`parallel_to_viscoelastic`).
    """

    name = "parallel_two_compartment"
    params = (R.with_default(10.0), R1.with_default(2.0), C1, R2, C2, P0)
    physics = "Q = Q1 + Q2, Qi = (P_x - Vi/Ci)/Ri, P = P_x + R Q + P0"
    linear_part = "itself (linear)"
    meaning = "two lung regions with their own time constants share the airway: gas redistributes between them"
    states = ("V1", "V2")

    @staticmethod
    def equations(x, q, p, recoil):
        r1, c1, r2, c2 = p["R1"], p["C1"], p["R2"], p["C2"]
        px = (q + x[0] / (r1 * c1) + x[1] / (r2 * c2)) / (1.0 / r1 + 1.0 / r2)
        return ca.vertcat((px - x[0] / c1) / r1, (px - x[1] / c2) / r2), px

    @classmethod
    def guess(cls, start, data):
        return {"R": 0.5 * data.R, "R1": data.R, "R2": data.R, "C1": 0.5 * data.C, "C2": 0.5 * data.C}


def parallel_impedance_coefficients(R, R1, C1, R2, C2):
    """``(R_inf, A, B, p)`` of ``Z(s) = R_inf + A/s + B/(s + p)`` for the parallel two-compartment lung
    (user units in; A in cmH2O/L, B in cmH2O/L/s, p in 1/s)."""
    c1, c2 = C1 * ML, C2 * ML
    t1, t2 = R1 * c1, R2 * c2
    k = c1 * t2 + c2 * t1
    p = (c1 + c2) / k
    r_inf = R + R1 * R2 / (R1 + R2)
    B = (1.0 - p * t1) * (1.0 - p * t2) / (-p * k)
    return r_inf, 1.0 / (c1 + c2), B, p


def parallel_to_viscoelastic(R, R1, C1, R2, C2) -> dict:
    """Parameters (user units) of the viscoelastic lung with the same flow -> pressure impedance as a
    parallel two-compartment lung (R common airway, Ri–Ci branches).

    Both impedances have the form ``R_inf + A/s + B/(s + p)``; matching the four coefficients gives
    ``R = R_inf``, ``C + C2 = 1/A``, ``C2/C = B/A``, ``R2 = (C + C2)/(C C2 p)``. Airway-opening data
    therefore cannot tell the two models apart.
    """
    r_inf, A, B, p = parallel_impedance_coefficients(R, R1, C1, R2, C2)
    cs = 1.0 / A
    c1 = cs / (1.0 + B / A)
    c2 = cs - c1
    return {"R": r_inf, "C": c1 / ML, "R2": cs / (c1 * c2 * p), "C2": c2 / ML}
