"""LungModel: the single compartment against its analytic solution, the linear part, the CasADi
Jacobians against finite differences, and the open-loop simulation paths (exact, RK4, command-driven)."""

import control
import numpy as np
import pytest

from ventctl.errors import ModelError
from ventctl.physics import effects as fx
from ventctl.physics.lung import LungModel, SingleCompartment
from ventctl.replay import Replay, ReplayMeta
from ventctl.sim.openloop import (command_driven_batch, flow_driven_batch, simulate_command_driven,
                                  simulate_flow_driven)

DT = 0.01
ML = 1e-3


def test_single_compartment_step_response_is_analytic():
    R, C, P0, q0 = 20.0, 20.0, 5.0, 0.6
    m = SingleCompartment(R, C, P0)
    t = np.arange(300) * DT
    y = flow_driven_batch(m, np.full((1, t.size), q0), None, DT, x0=m.state_at_pressure(P0))[0]
    np.testing.assert_allclose(y, P0 + R * q0 + q0 * t / (C * ML), rtol=0, atol=1e-9)
    ss, tf = m.to_ss(), m.to_tf()
    assert isinstance(ss, control.StateSpace) and isinstance(tf, control.TransferFunction)
    np.testing.assert_allclose(tf.num[0][0] / tf.den[0][0][0], [R, 1 / (C * ML)])
    assert m.state_at_pressure(np.array([5.0, 15.0])).shape == (2, 1)
    assert m.state_at_pressure(15.0)[0] == pytest.approx(C * ML * 10.0)


def test_command_driven_exhalation_decays_with_the_limb_time_constant():
    """Valve closed, exhalation limb open: the alveolar pressure decays to PEEP with tau = C (R + r) —
    exactly (continuous limb) or as its held-flow sampled version (the shared convention)."""
    R, C, P0, peep, r, p1 = 10.0, 30.0, 5.0, 5.0, 5.0, 25.0
    t = np.arange(200) * DT
    tau = C * ML * (R + r)
    cont = peep + (p1 - peep) * np.exp(-t / tau) * r / (R + r)
    held = peep + (p1 - peep) * (1 - DT / tau) ** np.arange(t.size) * r / (R + r)
    for m, method in ((SingleCompartment(R, C, P0), "exact"),
                      (LungModel.from_chain("single_compartment+rohrer_resistance",
                                            {"K1": R, "K2": 0.0, "C": C, "P0": P0}), "rk4")):
        for conv, expect in (("continuous", cont), ("held", held)):
            y = command_driven_batch(m, np.zeros((1, t.size)), np.ones((1, t.size)), None, DT, peep, r,
                                     method=method, x0=m.state_at_pressure(p1), exhalation=conv)[0]
            np.testing.assert_allclose(y, expect, atol=1e-9 if method == "exact" else 1e-6)


def test_fast_exhalation_switches_to_the_continuous_limb():
    from ventctl.sim.openloop import exhalation_convention
    assert exhalation_convention(SingleCompartment(10, 30, 5), 0.03) == "held"
    ct = LungModel.from_chain("single_compartment+circuit_compliance", {"Ct": 2.0})
    assert exhalation_convention(ct, 0.03) == "continuous"
    y = command_driven_batch(ct, np.zeros((1, 100)), np.ones((1, 100)), np.array([20.0]), 0.03, 5.0)
    assert np.all(np.isfinite(y)) and abs(y[0, -1] - 5.0) < abs(y[0, 0] - 5.0)


def test_exhalation_loop_is_solved():
    """Newton on Q = Qv - g (P(Q) - PEEP) for a flow-dependent resistance, leak, no circuit compliance."""
    m = LungModel.from_chain("single_compartment+rohrer_resistance+leak+nonlinear_elastance",
                             {"K1": 2.0, "K2": 40.0, "G": 0.02})
    eq, p = m.equations, m.param_vector()
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, qv, g = rng.uniform(-0.2, 1.0, 1), rng.uniform(0, 1.5), rng.uniform(0, 1.0)
        Q = float(eq.q_cmd(x, qv, g, 5.0, 0.0, p))
        P = float(eq.h(x, Q, 0.0, p))
        assert Q == pytest.approx(qv - g * (P - 5.0), abs=1e-10)


@pytest.mark.parametrize("chain", ["single_compartment+rohrer_resistance+circuit_compliance+leak",
                                   "single_compartment+nonlinear_elastance+inertance+circuit_compliance",
                                   "parallel_two_compartment+rohrer_resistance+leak",
                                   "viscoelastic+nonlinear_elastance+leak+rohrer_resistance"])
def test_casadi_jacobian_matches_finite_differences(chain):
    m = LungModel.from_chain(chain)
    rng = np.random.default_rng(4)
    x = m.state_at_pressure(15.0) + rng.normal(0, 0.01, len(m.state_names))
    q = 0.4
    A, B, C, D, _ = m.jacobians(x, q)
    eps = 1e-6
    f0, h0 = m.derivative(x, q), m.pressure(x, q)
    Afd = np.column_stack([(m.derivative(x + eps * e, q) - f0) / eps for e in np.eye(len(x))])
    Cfd = np.array([[(m.pressure(x + eps * e, q) - h0) / eps for e in np.eye(len(x))]])
    Bfd = ((m.derivative(x, q + eps) - f0) / eps)[:, None]
    Dfd = np.array([[(m.pressure(x, q + eps) - h0) / eps]])
    for ex, fd in ((A, Afd), (B, Bfd), (C, Cfd), (D, Dfd)):
        assert np.linalg.norm(ex - fd) <= 1e-5 * max(np.linalg.norm(ex), 1.0)


def test_rk4_path_matches_the_exact_path_on_linear_models():
    rng = np.random.default_rng(5)
    q = 0.3 * np.sin(np.arange(400)[None, :] * DT * 2 * np.pi * np.array([[0.5], [1.3]])) + rng.normal(0, 0.01, (2, 400))
    for chain in ("viscoelastic+leak", "single_compartment+circuit_compliance+inertance+leak",
                  "series_two_compartment+leak"):
        m = LungModel.from_chain(chain)
        a = flow_driven_batch(m, q, np.array([5.0, 7.0]), DT, method="exact")
        b = flow_driven_batch(m, q, np.array([5.0, 7.0]), DT, method="rk4")
        np.testing.assert_allclose(b, a, atol=1e-5)   # RK4 truncation at |lambda| h <= 0.25
        qv, uo = np.abs(q), (np.arange(400) > 200)[None, :] * np.ones((2, 1))
        a = command_driven_batch(m, qv, uo, np.array([5.0, 7.0]), DT, 5.0, method="exact")
        b = command_driven_batch(m, qv, uo, np.array([5.0, 7.0]), DT, 5.0, method="rk4")
        np.testing.assert_allclose(b, a, atol=1e-5)   # RK4 truncation at |lambda| h <= 0.25


def _replay(n_breaths=4, n=150):
    k = np.arange(n_breaths * n)
    ph = k % n
    u_in = np.where(ph < 60, 45.0 + 5 * (k // n), 0.0)
    flow = np.where(ph < 60, 0.4, np.where(ph < 120, -0.4, 0.0)) * (ph > 0)
    return Replay(time=k * DT, pressure=np.full(k.size, 5.0), meta=ReplayMeta(dt=DT, PEEP=5.0),
                  flow=flow, u_in=u_in, u_out=(ph >= 60).astype(float), breath_id=k // n)


def test_replay_simulation_every_model_both_modes():
    r = _replay()
    for chain in ("single_compartment", "single_compartment+rohrer_resistance+circuit_compliance",
                  "viscoelastic+sensor_delay", "single_compartment+inertance+leak"):
        m = LungModel.from_chain(chain)
        for res in (simulate_flow_driven(m, r), simulate_command_driven(m, r)):
            assert res.pressure.shape == r.pressure.shape and np.all(np.isfinite(res.pressure))
            assert res.breath_mae.shape == (4,)
            # every breath starts at rest at its measured pressure (5) and inflates during inspiration
            starts = r.breath_starts()
            assert np.all(res.pressure[starts + 40] > 5.5)
            if not any(e in chain for e in ("circuit_compliance", "sensor_delay", "inertance")):
                # the start state reads the measured first pressure at the first sample's flow
                np.testing.assert_allclose(res.pressure[starts], r.pressure[starts], atol=1e-9)


def test_c2d_is_zoh_of_the_linear_part():
    m = LungModel.from_chain("viscoelastic+circuit_compliance")
    d = m.c2d(0.03)
    assert d.dt == 0.03
    ref = control.c2d(m.to_ss(), 0.03, method="zoh")
    w = np.array([0.5, 3.0, 20.0])
    np.testing.assert_allclose(np.asarray(d(np.exp(1j * w * 0.03))).ravel(),
                               np.asarray(ref(np.exp(1j * w * 0.03))).ravel(), rtol=1e-9)


def test_constant_for_derivatives_keeps_the_value_and_drops_the_derivative():
    """The SX stop-derivative of the Newton solve: the value to 2⁻⁵² (absolute below 1, relative above),
    every derivative zero."""
    import casadi as ca

    from ventctl.physics.lung import constant_for_derivatives
    x = ca.SX.sym("x")
    y = constant_for_derivatives(x ** 3)
    f = ca.Function("f", [x], [y, ca.jacobian(y, x), ca.jacobian(x * y, x)])
    for v in (-3.7, -1e-9, 0.0, 2.5e-7, 0.61803, 12.0, 300.0):
        val, d, d2 = (float(a) for a in f(v))
        assert abs(val - v ** 3) <= 2.0 ** -52 * max(1.0, abs(v ** 3)) and d == 0.0
        assert d2 == pytest.approx(v ** 3)          # d(x·c)/dx = c: only the constant's own derivative is gone


@pytest.mark.parametrize("effect", [None, *fx.EFFECTS])
def test_the_rest_at_p0_is_moved_by_p0_alone(effect):
    """At rest at its own P0 every model has no volume and no branch state, whatever its other parameters:
    the flow-driven fit's breath starts need no sensitivity to them."""
    rng = np.random.default_rng(3)
    for base in fx.BASES:
        try:
            m = LungModel(base, [effect] if effect else [])
        except ModelError:
            continue                                     # the effect does not apply to this base
        s0 = m.state_at_pressure(m.P0)
        for q in m.parameters():
            if q.name == "P0":
                continue
            hi = q.upper if np.isfinite(q.upper) else q.lower + 10.0
            v = q.lower + (hi - q.lower) * rng.uniform(0.1, 0.9)
            assert np.array_equal(m.with_params(**{q.name: v}).state_at_pressure(m.P0), s0), (base, q.name)
