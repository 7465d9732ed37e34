"""Compliance of the breathing circuit between the pressure sensor and the airway."""

from __future__ import annotations

import numpy as np

from ventctl.physics.effects._core import ML, Effect, Param
from ventctl.units import ML_PER_L

#: start value of the nonlinear stage, mL/cmH2O (adult circuits: a few mL/cmH2O)
START_CT = 1.0
#: a circuit compliance larger than this share of the lung's is not tubing
CT_MAX_SHARE = 0.5
#: a circuit node whose time constant R·Ct·C/(C + Ct) is below this share of the sample period fills
#: and empties within a sample: the samples cannot resolve it (its fit is RK4 round-off, not tubing)
MIN_TAU_SAMPLES = 0.1


class CircuitCompliance(Effect):
    """Compliance of the breathing circuit between the pressure sensor and the airway resistance.

    Tubing and humidifier store gas: ``Ct dP/dt = Q - Q_leak - Q_aw`` where P, the circuit pressure, is
    what the sensor reads (a state). A flow step then gives no instantaneous pressure jump (the R·Q step
    of the plain model is smoothed with time constant ``R·Ct·C/(C + Ct)``), and part of the delivered
    volume never reaches the lung. A few mL/cmH2O in adult circuits. The vanishing limit is Ct -> 0.

    Linear part: itself (linear).
    """

    name = "circuit_compliance"
    params = (Param("Ct", "mL/cmH2O", 2.0, 0.001, 50.0, "compliance of the breathing circuit", ML),)
    slot = "circuit"
    physics = "Ct·dP/dt = Q - Q_leak - Q_aw"
    linear_part = "itself (linear)"
    meaning = ("the tubing between the sensor and the airway stores gas (Ct): the pressure has no "
               "instantaneous jump at a flow step and part of the volume never reaches the lung")
    vanishing = {"Ct": 0.0}
    near_vanishing = {"Ct": 0.3}

    @staticmethod
    def node_compliance(p):
        return p["Ct"]

    @classmethod
    def guess(cls, start, data):
        return {"Ct": START_CT}

    @classmethod
    def plausibility(cls, params, model, data):
        c_lung = model.C_L * ML_PER_L
        out = []
        if params["Ct"] > CT_MAX_SHARE * c_lung:
            out.append(f"Ct = {params['Ct']:.3g} mL/cmH2O is not tubing (more than {CT_MAX_SHARE:.0%} of the "
                       f"lung's {c_lung:.3g} mL/cmH2O)")
        r_aw = params.get("R", params.get("K1", np.nan))       # cmH2O/(L/s), at zero flow
        tau = r_aw * params["Ct"] * c_lung / (c_lung + params["Ct"]) / ML_PER_L
        if np.isfinite(tau) and tau < MIN_TAU_SAMPLES * data.dt:
            out.append(f"the circuit node's time constant {1e3 * tau:.2g} ms is below {MIN_TAU_SAMPLES:g} of the "
                       f"sample period {1e3 * data.dt:g} ms: the samples cannot resolve it")
        return out

    @staticmethod
    def signature(sig):
        return -sig["Qdot"]
