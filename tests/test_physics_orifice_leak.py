"""The orifice leak Q_leak = Go·√P: its steady state, linear part and vanishing limit from its physics,
and its recovery by the general fit from synthetic (ventctl-simulated) flow-driven data."""

import numpy as np
import pytest

from ventctl.identify.fit import fit
from ventctl.physics.lung import LungModel, SingleCompartment
from ventctl.sim.openloop import flow_driven_batch
from test_physics_fit import NOISE_CMH2O, synth

DT = 0.01


def test_constant_inflow_settles_where_the_orifice_takes_it_all():
    R, C, Go, P0, q1 = 10.0, 10.0, 0.02, 5.0, 0.08   # leak time constant about C/(Go/(2√16)) = 4 s
    m = LungModel.from_chain("single_compartment+orifice_leak", {"R": R, "C": C, "Go": Go, "P0": P0})
    t = np.arange(5000) * DT
    y = flow_driven_batch(m, np.full((1, t.size), q1), None, DT, x0=m.state_at_pressure(P0))[0]
    # Bernoulli: Go sqrt(P) = Q  ->  P = (Q/Go)^2 = 16 cmH2O (the regularisation below 0.1 cmH2O is negligible)
    assert y[-1] == pytest.approx((q1 / Go) ** 2, rel=1e-3)
    assert np.all(np.diff(y[1:]) > -1e-9)             # fills monotonically
    # at rest at P0 the ventilator supplies Go sqrt(P0); the DC gain is 1/(dQ_leak/dP) = 2 sqrt(P0)/Go
    assert m.rest_flow() == pytest.approx(Go * np.sqrt(P0), rel=1e-3)
    assert m.to_tf()(0.0).real == pytest.approx(2 * np.sqrt(P0) / Go, rel=1e-3)
    # the quasi-static output state reads the pressure it was asked for, at a flow the airway carries
    x = m.state_at_output(12.0, 0.3)
    assert m.pressure(x, 0.3) == pytest.approx(12.0, abs=1e-9)


def test_it_leaks_relatively_more_at_low_pressure_than_a_linear_leak():
    m = LungModel.from_chain("single_compartment+orifice_leak", {"Go": 0.02})
    lin = LungModel.from_chain("single_compartment+leak", {"G": 0.02 / np.sqrt(20.0)})  # equal at 20 cmH2O
    assert m.rest_flow(20.0) == pytest.approx(lin.rest_flow(20.0), rel=1e-3)
    assert m.rest_flow(5.0) > 1.9 * lin.rest_flow(5.0)      # sqrt(20/5) = 2


def test_vanishing_limit_is_the_single_compartment_in_discrete_time():
    rng = np.random.default_rng(2)
    q = np.cumsum(rng.normal(0, 0.05, (3, 300)), axis=1)
    plain = SingleCompartment(12.0, 30.0, 4.0)
    gone = LungModel.from_chain("single_compartment+orifice_leak", {"R": 12.0, "C": 30.0, "P0": 4.0, "Go": 0.0})
    p0 = np.array([4.0, 6.0, 9.0])
    np.testing.assert_allclose(flow_driven_batch(gone, q, p0, DT), flow_driven_batch(plain, q, p0, DT),
                               atol=1e-9)


def test_fit_recovers_the_orifice_coefficient_within_10_percent():
    truth = LungModel.from_chain("single_compartment+orifice_leak", {"R": 15.0, "C": 30.0, "Go": 0.03, "P0": 5.0})
    data = synth(truth, seed=7)          # synthetic, simulated by ventctl itself
    start = truth.with_params(R=10.0, C=40.0, Go=0.02, P0=float(data.pressure[0]))
    result = fit(start, data)
    for name in ("R", "C", "Go"):
        assert result.params[name] == pytest.approx(truth.params[name], rel=0.10), (name, result.params)
    assert result.rmse < 2 * NOISE_CMH2O


def test_the_walkthrough_shows_the_module_as_it_is():
    """docs/adding-an-effect.md shows orifice_leak.py verbatim (the docs test executes that block)."""
    from pathlib import Path

    import ventctl.physics.effects.orifice_leak as mod
    root = Path(__file__).resolve().parent.parent
    assert Path(mod.__file__).read_text() in (root / "docs" / "adding-an-effect.md").read_text()
