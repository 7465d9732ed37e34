"""The oxygen (PSOL) ventilator of RespiraWorks' 2020-07-31 UFlow-Performance tests, as a twin.

Those recordings hold set point, pressure and the *net* flow, but no command. The firmware's PSOL
loop is known (:class:`~ventctl.control.respiraworks.RespiraWorksPI` with ``ki = KI_PSOL`` and
:data:`~ventctl.control.respiraworks.PSOL_MAPPING`: psol = clamp(out + 0.05, 0, 1), exhale =
1 − 0.6·out − 0.4), so the commands are reconstructed from the recorded error, and the PSOL is
identified from command → flow:

    q_psol = net flow + q_exhale(exhale command, P)

with the exhale pinch valve of an air twin (the same valve design, identified on the Control-Tests
with its own commands). The PSOL is an :class:`~ventctl.physics.actuators.InhalePinchValve` fitted by
:func:`ventctl.twin.actuators.fit_valve` (opening curve, supply, lag, delay); fed from the oxygen
supply its fitted supply pressure goes to its upper bound: the flow does not depend on the circuit
pressure (choked), as expected of a proportional solenoid behind a high-pressure regulator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ventctl.control.respiraworks import KI_PSOL, PSOL_MAPPING, RespiraWorksPI
from ventctl.physics.actuators import ExhalePinchValve, VentilatorActuators
from ventctl.twin.actuators import ValveData, fit_valve
from ventctl.twin.model import Twin, TwinError, identify_lung
from ventctl.twin.predict import Prediction, free_run, score_start, scored
from ventctl.units import PERCENT_PER_FRACTION

#: transport delays scanned for the PSOL, samples
PSOL_DELAY_SCAN = (0, 1, 2, 3)


def psol_controller(dt: float) -> RespiraWorksPI:
    """The firmware's oxygen loop: kp 0.04 /kPa, ki 20 /(kPa·s), the PSOL valve mapping."""
    return RespiraWorksPI(ki=KI_PSOL, mapping=PSOL_MAPPING, dt=dt)


def reconstruct_psol_commands(replay) -> tuple[np.ndarray, np.ndarray]:
    """(PSOL command, exhale command), 0-1, re-run from the recording's set point and pressure (the
    integrator starts reset; its start-up transient is over within the first breath)."""
    if replay.target is None or replay.flow is None:
        raise TwinError(f"{replay.path or 'replay'}: the PSOL identification needs the set point and the net flow "
                        "(RespiraWorks UFlow-Performance .dat files)")
    ctl = psol_controller(replay.dt)
    state, on = ctl.init(1), np.ones(1, bool)
    u_in, u_ex = np.empty(len(replay)), np.empty(len(replay))
    for k in range(len(replay)):
        u_in[k] = ctl.step(state, replay.target[k:k + 1], replay.pressure[k:k + 1], on)[0] / PERCENT_PER_FRACTION
        u_ex[k] = state.exhale[0]
    return u_in, u_ex


def psol_valve_data(replay, exhale: ExhalePinchValve) -> ValveData:
    """What one UFlow recording gives the PSOL identification: reconstructed commands, pressure, the
    PSOL flow (net flow + the exhale valve's modelled flow) and that exhale flow."""
    u_in, u_ex = reconstruct_psol_commands(replay)
    q_ex = exhale.flow_sequence(u_ex, replay.pressure, replay.dt)
    return ValveData(name=replay.path or replay.meta.source, dt=replay.dt, u_in=u_in, u_ex=u_ex,
                     pressure=np.asarray(replay.pressure, float), q_in=np.asarray(replay.flow, float) + q_ex, q_ex=q_ex)


@dataclass(frozen=True)
class PsolTwin:
    """The PSOL ventilator of one recording: identified valves (PSOL + exhale), its lung, its loop."""

    actuators: VentilatorActuators
    lung: object
    controller: RespiraWorksPI
    psol_mae: float

    def to_twin(self):
        """As a :class:`~ventctl.twin.model.Twin` (this lung, the PSOL and exhale valves, the oxygen
        mapping), e.g. to write as a design's plant (:func:`~ventctl.twin.model.write_twin`)."""
        return Twin(lungs=[self.lung], actuators=self.actuators, mapping=PSOL_MAPPING)


def psol_twin(replay, others: list, exhale: ExhalePinchValve) -> PsolTwin:
    """A cross-validated PSOL twin of ``replay``: the PSOL fitted on the ``others`` recordings only,
    the lung identified on ``replay``'s first breaths (:func:`ventctl.twin.model.identify_lung`)."""
    if not others:
        raise TwinError("the PSOL is identified on the other recordings: give at least one")
    fit = fit_valve("inhale", [psol_valve_data(r, exhale) for r in others], delays=PSOL_DELAY_SCAN,
                    hysteresis=False, with_stderr=False)
    return PsolTwin(actuators=VentilatorActuators(inhale=fit.valve, exhale=exhale, dt=float(replay.dt)),
                    lung=identify_lung(replay), controller=psol_controller(replay.dt), psol_mae=fit.mae)


def predict_psol(tw: PsolTwin, replay) -> Prediction:
    """Free run of the recorded oxygen loop on a PSOL twin, scored on the breaths its lung did not see
    (as :func:`ventctl.twin.predict.predict` does for an air twin: set point only, the sensor noise of
    the recording, :func:`~ventctl.twin.compare.compare_breaths` from
    :func:`~ventctl.twin.predict.score_start`); ``cross_validated`` is True (the PSOL of
    :func:`psol_twin` never saw ``replay``).

    Raises
    ------
    TwinError
        No set point, no breath left to score, or a diverged run.
    """
    res = free_run(None, replay, actuators=tw.actuators, lung=tw.lung.model, controller=tw.controller)
    return scored(replay, res, score_start(replay, tw.lung.breaths_fitted), cross_validated=True)
