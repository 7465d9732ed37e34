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
