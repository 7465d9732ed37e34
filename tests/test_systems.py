"""ventctl's PID and MPC as python-control discrete nlsys, interconnected with a plant written here
independently (single compartment + tanh valve + exhalation limb, discretised by hand) and simulated by
``control.input_output_response``: two independent implementations of one closed loop must agree
with ventctl's own driver sample for sample."""

import control
import numpy as np
import pytest

from ventctl.control.mpc import PressureMPC
from ventctl.control.pid import PID, InvalidGainsError
from ventctl.control.systems import PID_STATES, pid_initial_state, pid_nlsys
from ventctl.physics.lung import SingleCompartment
from ventctl.sim.closed_loop import simulate_closed_loop
from ventctl.sim.waveform import target_batch

DT = 0.03
R, C_ML, P0, PEEP, R_EXH = 15.0, 25.0, 5.0, 6.0, 5.0
C = C_ML / 1000.0           # L/cmH2O
N = 120


def valve_flow(u):
    """The tanh valve from its data sheet formula, L/s: clip(tanh(0.03 (3u - 130)) + 1, 0, 1.72)."""
    return float(np.clip(np.tanh(0.03 * (3.0 * u - 130.0)) + 1.0, 0.0, 1.72))


def plant_sys():
    """V' = Q, P = P0 + V/C + R Q, Q = Qv(u_in) - u_out (P - PEEP)/r, the flow held over the sample
    (V advances by Q dt exactly); output the airway pressure P (direct feed-through of the flow)."""
    def flow(v, u):
        g = u[1] / R_EXH
        return (valve_flow(u[0]) - g * (P0 + v / C - PEEP)) / (1.0 + g * R)

    def upd(t, x, u, params):
        return np.array([x[0] + flow(x[0], u) * DT])

    def out(t, x, u, params):
        return np.array([P0 + x[0] / C + R * flow(x[0], u)])

    return control.nlsys(upd, out, inputs=["u_in", "u_out"], outputs=["y"], states=["V"], dt=DT, name="lung")


def scenario():
    tg, uo = target_batch(PEEP, 22.0, 1.2, 0.2, N, DT)
    return tg, uo


def interconnected(ctrl_sys, x0_ctrl):
    loop = control.interconnect([ctrl_sys, plant_sys()], inplist=["r", "u_out"], outlist=["y", "u_in"],
                                name="loop")
    tg, uo = scenario()
    t = np.arange(N) * DT
    x0 = np.concatenate([x0_ctrl, [C * (PEEP - P0)]])
    return control.input_output_response(loop, t, np.vstack([tg, uo]), x0)


def test_pid_nlsys_in_an_interconnection_reproduces_ventctls_closed_loop():
    pid = PID(kp=1.5, ki=25.0, kd=0.02, dt=DT, bias=20.0)
    sys = pid_nlsys(pid)
    assert sys.isdtime() and sys.dt == DT
    assert sys.input_labels == ["r", "y", "u_out"] and sys.output_labels == ["u_in"]
    assert sys.state_labels == list(PID_STATES)
    resp = interconnected(sys, pid_initial_state(pid, PEEP))
    tg, uo = scenario()
    ref = simulate_closed_loop(SingleCompartment(R, C_ML, P0), pid, tg, uo, DT, peep=PEEP, r_exhale=R_EXH)
    y_ic, u_ic = resp.outputs[0], resp.outputs[1]
    assert np.ptp(ref.pressure) > 10.0                       # a real breath, not a flat line
    np.testing.assert_allclose(u_ic, ref.u_in[0], atol=1e-9)
    np.testing.assert_allclose(y_ic, ref.pressure[0], atol=1e-9)


def test_mpc_nlsys_in_an_interconnection_reproduces_ventctls_closed_loop():
    lung = SingleCompartment(R, C_ML, P0)

    def mpc():
        return PressureMPC(lung, DT, horizon=15, peep=PEEP, r_exhale=R_EXH, solve_budget=10.0)
    resp = interconnected(mpc().to_nlsys(), [0.0, PEEP])
    tg, uo = scenario()
    ref = simulate_closed_loop(lung, mpc(), tg, uo, DT, peep=PEEP, r_exhale=R_EXH)
    assert np.ptp(ref.pressure) > 10.0
    np.testing.assert_allclose(resp.outputs[1], ref.u_in[0], atol=1e-6)
    np.testing.assert_allclose(resp.outputs[0], ref.pressure[0], atol=1e-6)
    np.testing.assert_array_equal(resp.states[0], np.arange(N))   # the MPC's step counter


def test_controller_systems_run_one_loop():
    with pytest.raises(InvalidGainsError, match="one loop"):
        pid_nlsys(PID(kp=np.array([1.0, 2.0]), ki=0.0, kd=0.0, dt=DT))
