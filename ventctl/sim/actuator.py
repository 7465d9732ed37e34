"""Actuators: what turns the controller's commands into the flows that drive the lung.

The protocol (vectorised over a batch of ``n`` loops; every array (n,), scalars broadcast)::

    class Actuator(Protocol):
        g_max: float                                   # largest exhale-path conductance, L/s/cmH2O
        def init(self, n: int) -> object: ...          # per-loop state (None when memoryless)
        def inputs(self, state, u_in, u_out, p) -> tuple[q_valve, g_exhale, p_ref]: ...

``inputs`` is called once per sample, before the lung steps, with the command ``u_in`` (%), the
expiratory-valve command ``u_out`` (0/1, or whatever the controller side derives) and the airway
pressure ``p`` of the previous sample (cmH2O, undelayed). It returns, held over the sample:

- ``q_valve``: inspiratory flow into the circuit, L/s (may depend on ``u_in`` and ``p``);
- ``g_exhale``: conductance of the exhale path, L/s/cmH2O (0 closed);
- ``p_ref``: pressure the exhale path vents to, cmH2O (the PEEP valve's setting).

The net flow into the patient is then ``Q = q_valve - g_exhale (P - p_ref)``, solved with the lung's
pressure ``P`` by :class:`~ventctl.sim.plant.SampledPlant` (in closed form for a linear lung, by
Newton inside the RK4 step otherwise). ``g_max`` bounds ``g_exhale``: it decides the exhalation
convention (:func:`~ventctl.sim.plant.exhalation_convention`) and sizes the RK4 sub-steps. A
``g_exhale`` returned as the scalar 0.0 tells the plant that no loop exhales this sample (the fast path).

:class:`ValveAndLimb` is the default: a static inspiratory valve (e.g. :class:`~ventctl.physics.valve.TanhValve`,
u_in % -> L/s) and an on/off exhalation limb of resistance ``r_exhale`` to PEEP.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ventctl.errors import ModelError
from ventctl.physics.valve import TanhValve

#: default resistance of the open exhalation limb plus PEEP valve, cmH2O/(L/s)
R_EXHALE_DEFAULT = 5.0
#: default PEEP, cmH2O
PEEP_DEFAULT_CMH2O = 5.0


@runtime_checkable
class Actuator(Protocol):
    """Commands -> (valve flow L/s, exhale conductance L/s/cmH2O, vent pressure cmH2O); see the module."""

    g_max: float

    def init(self, n: int) -> object: ...

    def inputs(self, state, u_in: np.ndarray, u_out: np.ndarray, p: np.ndarray): ...


@dataclass(frozen=True)
class ValveAndLimb:
    """Static inspiratory valve plus an on/off exhalation limb (the default actuator).

    Attributes
    ----------
    valve
        Valve with ``flow(u) -> L/s`` (default :class:`TanhValve`); its static characteristic is used.
    r_exhale : float
        Resistance of the open exhalation limb, cmH2O/(L/s).
    peep : float or ndarray (n,)
        Pressure the limb vents to, cmH2O (one per loop, or one for all).
    """

    valve: object = None
    r_exhale: float = R_EXHALE_DEFAULT
    peep: float | np.ndarray = PEEP_DEFAULT_CMH2O

    def __post_init__(self):
        if self.valve is None:
            object.__setattr__(self, "valve", TanhValve())
        if not self.r_exhale > 0:
            raise ModelError(f"r_exhale must be > 0 cmH2O/(L/s), got {self.r_exhale!r}")

    @property
    def g_max(self) -> float:
        """Conductance of the open limb, L/s/cmH2O."""
        return 1.0 / self.r_exhale

    def init(self, n: int) -> None:
        return None

    def inputs(self, state, u_in, u_out, p):
        """``(valve.flow(u_in), u_out / r_exhale, peep)``; g is a scalar when every loop is in the same
        phase (0.0: none exhales)."""
        u_out = np.asarray(u_out)
        if not u_out.any():
            g = 0.0
        elif (u_out == 1.0).all():
            g = self.g_max
        else:
            g = u_out * self.g_max
        return self.valve.flow(u_in), g, self.peep


@dataclass(frozen=True)
class FlowSource:
    """The measured flow itself drives the lung (flow-driven replay): ``u_in`` is a flow, L/s; no
    exhale path."""

    g_max: float = 0.0

    def init(self, n: int) -> None:
        return None

    def inputs(self, state, u_in, u_out, p):
        return np.asarray(u_in, dtype=float), 0.0, 0.0
