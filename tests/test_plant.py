"""Plant (valve + circuit + lung): operating points, exact linearisation vs control.linearize,
the family of linear models over the valve's range."""

import control
import numpy as np
import pytest

from ventctl.errors import ModelError
from ventctl.physics.lung import LungModel, SingleCompartment
from ventctl.physics.plant import Plant
from ventctl.physics.valve import TanhValve, ValveDynamics
from ventctl.sim.openloop import command_driven_batch


def _rel(a, b):
    return np.linalg.norm(a - b) / max(np.linalg.norm(a), 1e-12)


@pytest.mark.parametrize("chain, kw, at", [
    ("single_compartment+rohrer_resistance+circuit_compliance+leak", {}, dict(u0=40.0)),
    ("single_compartment+rohrer_resistance+nonlinear_elastance", {}, dict(u0=43.3, pressure=18.0)),
    ("viscoelastic+leak+circuit_compliance", {"r_exhale": 5.0}, dict(u0=46.0)),
    ("parallel_two_compartment+rohrer_resistance+inertance", {"valve": ValveDynamics(TanhValve(), 0.03)},
     dict(u0=41.0, pressure=12.0)),
])
def test_exact_linearisation_matches_control_linearize(chain, kw, at):
    plant = Plant(LungModel.from_chain(chain), **kw)
    op = plant.operating_point(**at)
    exact = plant.linearize(op, delays=False)
    fd = control.linearize(plant.nlsys(), op.state, [op.u0])
    for m in ("A", "B", "C", "D"):
        assert _rel(getattr(exact, m), getattr(fd, m)) < 1e-5, m


def test_single_compartment_plant_is_valve_gain_times_impedance():
    R, C = 20.0, 20.0
    plant = Plant(SingleCompartment(R, C, 5.0))
    op = plant.operating_point(43.3, pressure=15.0)
    assert op.valve_gain == pytest.approx(0.09, abs=1e-6)
    sys = plant.linearize(op)
    w = np.array([0.3, 3.0, 30.0])
    np.testing.assert_allclose(np.asarray(sys(1j * w)).ravel(), op.valve_gain * (R + 1.0 / (C * 1e-3 * 1j * w)),
                               rtol=1e-9)
    # quasi-static rise: the output is the requested pressure, the lung flow the valve flow
    assert plant.output(op.state, op.u0) == pytest.approx(15.0)
    assert op.lung_flow == pytest.approx(op.flow)


def test_equilibrium_operating_points():
    lung = LungModel.from_chain("single_compartment+leak+circuit_compliance", {"G": 0.02})
    plant = Plant(lung)
    op = plant.operating_point(30.0)                        # leak equilibrium G P = q(u0)
    assert op.pressure == pytest.approx(op.flow / 0.02)
    np.testing.assert_allclose(plant.dynamics(op.state, op.u0), 0.0, atol=1e-9)
    plat = plant.operating_point_at_pressure(20.0)          # plateau: the valve supplies the leak G P
    assert plat.flow == pytest.approx(0.02 * 20.0)
    assert plat.u0 == pytest.approx(float(TanhValve().inverse(0.4)))
    np.testing.assert_allclose(plant.dynamics(plat.state, plat.u0), 0.0, atol=1e-9)
    with pytest.raises(ModelError, match="no leak"):
        Plant(SingleCompartment(20, 20, 5)).operating_point_at_pressure(20.0)
    with pytest.raises(ModelError, match="give pressure="):
        Plant(SingleCompartment(20, 20, 5)).operating_point(40.0)
    closed = Plant(SingleCompartment(20, 20, 5))
    q = closed.rise_flow(25.0, rise_time=0.4)
    assert q == pytest.approx(0.02 * 20 / 0.4)
    assert closed.operating_point_at_pressure(25.0, flow=q).flow == pytest.approx(q)


def test_family_over_the_valve_range_spans_more_than_100x_gain():
    plant = Plant(LungModel.from_chain("single_compartment+rohrer_resistance"))
    fam = plant.linear_family(np.linspace(10.0, 53.0, 9), pressure=15.0)
    gains = np.array([f.op.valve_gain for f in fam])
    assert gains.max() / gains.min() > 100
    # each member: valve gain x (small-signal Rohrer resistance K1 + 2 K2 |Q| + 1/(C s))
    K1, K2, C = (plant.lung.params[k] for k in ("K1", "K2", "C"))
    s = 1j * np.array([1.0, 10.0, 100.0])
    for f in fam:
        z = K1 + 2 * K2 * abs(f.op.lung_flow) + 1.0 / (C * 1e-3 * s)
        np.testing.assert_allclose(np.asarray(f.sys(s)).ravel(), f.op.valve_gain * z, rtol=1e-9)


def test_nlsys_response_matches_the_open_loop_simulator():
    lung = LungModel.from_chain("single_compartment+rohrer_resistance+leak")
    plant = Plant(lung)
    dt, n = 0.01, 120
    u = np.where(np.arange(n) < 60, 45.0, 35.0)
    x0 = lung.state_at_pressure(5.0)
    t = np.arange(n) * dt
    resp = control.input_output_response(plant.nlsys(), t, u, x0, solve_ivp_method="LSODA",
                                         solve_ivp_kwargs={"rtol": 1e-10, "atol": 1e-12, "max_step": dt / 4})
    ref = command_driven_batch(lung, TanhValve().flow(u)[None], np.zeros((1, n)), None, dt, 5.0, x0=x0)[0]
    # zoh of the command: compare at samples where the command has been constant for a while
    np.testing.assert_allclose(resp.outputs[1:60], ref[1:60], atol=1e-4)


@pytest.mark.parametrize("u0", [35.0, 40.0, 45.0])
def test_rise_point_with_circuit_compliance_is_where_the_nonlinear_plant_goes(u0):
    """Circuit compliance + Rohrer: the valve flow splits between the circuit and the airway, so the
    Rohrer resistance is linearised at K1 + 2 K2 |Q_aw| with Q_aw = Q_v C/(C + Ct), not at K1; the point
    is the one a constant valve flow from PEEP really passes through, and the linearisation there equals
    a finite-difference linearisation of the nonlinear plant at that simulated state (1e-4)."""
    lung = LungModel.from_chain("single_compartment+rohrer_resistance+circuit_compliance",
                                {"K1": 8.0, "K2": 15.0, "C": 20.0, "Ct": 4.0, "P0": 5.0})
    plant = Plant(lung)
    p = 15.0
    op = plant.operating_point(u0, pressure=p)
    K1, K2, C, Ct = (lung.params[k] for k in ("K1", "K2", "C", "Ct"))
    C, Ct = C * 1e-3, Ct * 1e-3
    assert op.pressure == pytest.approx(p, abs=1e-9)
    assert op.lung_flow == pytest.approx(op.flow * C / (C + Ct), rel=1e-9)
    Rd = K1 + 2 * K2 * op.lung_flow
    s = 1j * np.array([0.5, 5.0, 50.0])
    z = 1.0 / (Ct * s + 1.0 / (Rd + 1.0 / (C * s)))
    np.testing.assert_allclose(np.asarray(plant.linearize(op)(s)).ravel(), op.valve_gain * z, rtol=1e-9)
    # the nonlinear plant under this constant valve command, from rest far below p (so that its
    # transient has died out, the model is valid for any pressure), until it passes p
    x0 = lung.state_at_pressure(p - 150.0)
    t = np.linspace(0.0, 12.0, 12001)
    resp = control.input_output_response(plant.nlsys(), t, np.full_like(t, u0), x0, solve_ivp_method="LSODA",
                                         solve_ivp_kwargs={"rtol": 1e-11, "atol": 1e-13, "max_step": 2e-2})
    y = resp.outputs
    i = int(np.argmax(y >= p))
    assert 0 < i, "the plant never reached the pressure"
    f = (p - y[i - 1]) / (y[i] - y[i - 1])
    x_sim = resp.states[:, i - 1] + f * (resp.states[:, i] - resp.states[:, i - 1])
    assert _rel(x_sim, op.state) < 1e-4
    fd = control.linearize(plant.nlsys(), x_sim, [u0])
    exact = plant.linearize(op, delays=False)
    for m in ("A", "B", "C", "D"):
        assert np.linalg.norm(getattr(exact, m) - getattr(fd, m)) <= 1e-4 * max(np.linalg.norm(getattr(exact, m)), 1.0), m
    # the rest-state (K1) linearisation of the old operating point differs: this test fails there
    assert abs(Rd - K1) > 1.0
