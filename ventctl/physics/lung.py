"""Lung models as python-control systems (flow into the lung, L/s -> airway pressure, cmH2O).

A lung model's linear part is a :class:`control.StateSpace` from flow Q (L/s) to the airway
pressure *above its resting offset* ``P0`` (cmH2O); the absolute pressure is ``P0 + y``.
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np

from ventctl.units import compliance_to_internal


@dataclass(frozen=True)
class SingleCompartment:
    """Single-compartment equation of motion ``P = R Q + V / C + P0``.

    Attributes
    ----------
    R : float
        Airway resistance, cmH2O/(L/s).
    C : float
        Compliance, mL/cmH2O.
    P0 : float
        Pressure at zero volume above FRC (end-expiratory), cmH2O.

    The state is the volume above FRC, V (L). Transfer function flow -> pressure:
    ``Z(s) = R + 1 / (C s)`` with C in L/cmH2O.
    """

    R: float
    C: float
    P0: float = 0.0

    @property
    def C_L(self) -> float:
        """Compliance, L/cmH2O."""
        return compliance_to_internal(self.C)

    def to_ss(self) -> control.StateSpace:
        """State space, state V (L), input Q (L/s), output P - P0 (cmH2O)."""
        return control.ss([[0.0]], [[1.0]], [[1.0 / self.C_L]], [[self.R]],
                          states=["V"], inputs=["Q"], outputs=["P"], name="single_compartment")

    def to_tf(self) -> control.TransferFunction:
        """Impedance ``Z(s) = R + 1/(C s) = (R C s + 1) / (C s)``, cmH2O per L/s."""
        return control.tf([self.R * self.C_L, 1.0], [self.C_L, 0.0], inputs="Q", outputs="P")

    def state_at_pressure(self, p) -> np.ndarray:
        """Resting state (no flow) at airway pressure ``p`` (cmH2O): V = C (p - P0), shape (..., 1)."""
        return (self.C_L * (np.asarray(p, dtype=float) - self.P0))[..., None]
