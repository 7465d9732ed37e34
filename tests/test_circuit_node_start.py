"""Where a free run starts a circuit compliance's node (issue 12, thesis criterion).

The sensor reads the circuit node, which does not jump with the flow, so a breath that starts with gas
already moving has its airway carrying the flow that reached the node before the breath's first sample
(:func:`ventctl.sim.openloop.flow_before_start`); a breath from rest carries none. Judged on the
independent reference simulator (SYNTHETIC recordings), whose breaths start before the lung has emptied,
and by the nesting the diagnosis relies on: at Ct -> 0 the free run becomes the single compartment's."""

import numpy as np
import pytest

from ventctl.physics.lung import LungModel
from ventctl.sim.openloop import batch_breaths, flow_before_start, flow_driven_batch
from ventctl.testing.reference import Config, Lung, Protocol, simulate

CC = "single_compartment+circuit_compliance"
ML = 1e-3  # L per mL


def test_state_at_output_passes_the_flow_before_through_the_airway():
    R, C, P0, Ct = 10.0, 20.0, 5.0, 2.0
    m = LungModel.from_chain(CC, {"R": R, "C": C, "P0": P0, "Ct": Ct})
    V, Pc = m.state_at_output(12.0, 0.8, 0.3)
    assert Pc == pytest.approx(12.0)              # the node reads the pressure, whatever the flow now
    assert V == pytest.approx(C * ML * (12.0 - R * 0.3 - P0))   # alveoli below it by R Q_before
    # no flow before (None or NaN: a breath from rest): the alveoli at the node's pressure
    for qb in (None, np.nan):
        np.testing.assert_allclose(m.state_at_output(12.0, 0.8, qb), m.state_at_pressure(12.0))
    # without a circuit compliance the flow before plays no part: the output reads p at the flow now
    sc = LungModel.from_chain("single_compartment", {"R": R, "C": C, "P0": P0})
    x = sc.state_at_output(12.0, 0.8, 0.3)
    assert sc.pressure(x, 0.8) == pytest.approx(12.0)


def test_flow_before_start_follows_the_sampling():
    q = np.array([0.1, 0.2, 0.3, 0.4])
    starts = np.array([0, 2])
    np.testing.assert_allclose(flow_before_start(q, starts, "linear"), [0.1, 0.3])   # continuous flow
    np.testing.assert_allclose(flow_before_start(q, starts, "held"), [np.nan, 0.2])  # the interval before


def free_run(m, r, flow_before=True):
    """Each breath of ``r`` simulated flow-driven from its first measured sample, as the thesis criterion
    and ``simulate_flow_driven`` do (``flow_before=False``: the node started with no airway flow); the
    valid samples' predicted and measured pressure, cmH2O."""
    q = r.flow_or_derived()
    idx, valid = batch_breaths(r)
    qb = flow_before_start(q, idx[:, 0], r.flow_sampling) if flow_before else None
    y = flow_driven_batch(m, q[idx], r.pressure[idx[:, 0]], r.dt, sampling=r.flow_sampling, q_before=qb)
    return y[valid], r.pressure[idx[valid]]


@pytest.fixture(scope="module")
def null_cut_mid_breath():
    """A reference null recording (R20/C20, SYNTHETIC) with every breath id moved 150 ms later, so each
    breath starts mid-flow."""
    rec = simulate(Config(lung=Lung(R=20, C=20), protocol=Protocol(dt=0.01, duration=15.0), seed=3))
    bid = np.asarray(rec.replay.breath_id)
    k = 15
    return rec.replay.with_(breath_id=np.concatenate([np.full(k, bid[0]), bid[:-k]]))


def test_circuit_compliance_free_run_nests_the_single_compartment(null_cut_mid_breath):
    """At Ct -> 0 the circuit-compliance free run converges to the single compartment's, at first order
    in Ct; started with no airway flow (the rule for breaths from rest) it stays a full R·Q away."""
    r = null_cut_mid_breath
    base, _ = free_run(LungModel.from_chain("single_compartment", {"R": 20, "C": 20, "P0": 5}), r)
    gap = {}
    for ct in (0.01, 0.001):
        cc = LungModel.from_chain(CC, {"R": 20, "C": 20, "P0": 5, "Ct": ct})
        gap[ct] = np.max(np.abs(free_run(cc, r)[0] - base))
    assert gap[0.001] < 0.05                     # cmH2O at Ct = 0.001 mL/cmH2O
    assert 5 < gap[0.01] / gap[0.001] < 20       # first order in Ct
    cc = LungModel.from_chain(CC, {"R": 20, "C": 20, "P0": 5, "Ct": 0.001})
    assert np.max(np.abs(free_run(cc, r, flow_before=False)[0] - base)) > 1.0   # from rest: no nesting


@pytest.mark.parametrize("R, C, Ct", [(50, 10, 3), (5, 50, 8), (20, 20, 3)])
def test_true_circuit_model_free_run_on_reference_breaths(R, C, Ct):
    """The reference's breaths start before the lung has emptied: the true circuit-compliance model,
    started with the flow before each breath in its airway, replays them far closer than started with
    none (the node quasi-steady; its charging current at a breath onset is small)."""
    rec = simulate(Config(lung=Lung(R=R, C=C, Ct=Ct), protocol=Protocol(dt=0.01, duration=15.0), seed=5))
    m = LungModel.from_chain(CC, {"R": R, "C": C, "P0": 5.0, "Ct": Ct})
    steady = np.mean(np.abs(np.subtract(*free_run(m, rec.replay))))
    rest = np.mean(np.abs(np.subtract(*free_run(m, rec.replay, flow_before=False))))
    assert steady < 0.3                          # cmH2O
    assert steady < 0.3 * rest
