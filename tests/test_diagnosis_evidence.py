"""The diagnosis's evidence and declarations, without fits: effective samples, the near-equivalence
mappings as physics (impedances), the plausibility rules, artefact detection, several recordings."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ventctl.errors import FitError
from ventctl.identify.diagnose import combine_replays
from ventctl.identify.residuals import artefacts, clipping, effective_samples
from ventctl.physics import effects as fx
from ventctl.physics.lung import LungModel
from ventctl.synth import SynthConfig, synthesize

#: angular frequencies of the impedance checks, rad/s (breathing band and its harmonics)
OMEGA = np.logspace(-1, 2, 13)


def _data(**kw):
    return fx.FitData(dt=0.01, duration=15.0, volume_range=(0.0, 0.4), **kw)


@settings(max_examples=15, deadline=None)
@given(rho=st.floats(0.0, 0.95), seed=st.integers(0, 1000))
def test_effective_samples_of_ar1_noise(rho, seed):
    """AR(1) noise of lag-one correlation rho carries n (1 - rho)/(1 + rho) independent samples."""
    rng = np.random.default_rng(seed)
    n = 20000
    e = rng.standard_normal(n)
    x = np.empty(n)
    x[0] = e[0]
    for k in range(1, n):
        x[k] = rho * x[k - 1] + np.sqrt(1 - rho ** 2) * e[k]
    bidx = np.repeat(np.arange(10), n // 10)
    expected = n * (1 - rho) / (1 + rho)
    assert effective_samples(x, bidx) == pytest.approx(expected, rel=0.15, abs=50)


@settings(max_examples=20, deadline=None)
@given(R=st.floats(0.5, 30), C=st.floats(0.5, 10), R2=st.floats(5, 100), C2=st.floats(5, 80))
def test_viscoelastic_is_circuit_compliance_plus_its_first_resistance(R, C, R2, C2):
    """The declared mapping is exact: viscoelastic (R, C, R2, C2) has the impedance of a circuit
    compliance Ct = C in front of airway R2 and lung C2, plus R in series; R -> 0 is the circuit compliance."""
    v = LungModel.from_chain("single_compartment+viscoelastic").with_params(R=R, C=C, R2=R2, C2=C2)
    c = LungModel.from_chain("single_compartment+circuit_compliance").with_params(R=R2, C=C2, Ct=C)
    s = 1j * OMEGA
    np.testing.assert_allclose(v.to_tf()(s) - c.to_tf()(s), R, rtol=1e-6, atol=1e-6 * R)
    ne = {n.other: n for n in fx.EFFECTS["viscoelastic"].near_equivalent}["circuit_compliance"]
    assert ne.holds({"R": 0.1 * R2, "C": C, "R2": R2, "C2": C2}, _data())


def test_viscoelastic_rejects_a_tubing_sized_tissue():
    """UFlow test 6's former answer (C = 1.01 mL/cmH2O beside C2 = 22.3) is tubing, not tissue; the
    reference lung's tissue (C 20, C2 15) is plausible."""
    cls = fx.EFFECTS["viscoelastic"]
    tubing = {"R": 8.9, "C": 1.01, "R2": 21.9, "C2": 22.3}
    tissue = {"R": 20.0, "C": 20.0, "R2": 30.0, "C2": 15.0}
    reasons = cls.plausibility(tubing, None, _data())
    assert any("tubing" in r for r in reasons)
    assert cls.plausibility(tissue, None, _data()) == []


def test_long_maxwell_time_constant_is_declared_leak_like():
    ne = {n.other: n for n in fx.EFFECTS["viscoelastic"].near_equivalent}["leak"]
    slow = {"R": 20.0, "C": 20.0, "R2": 200.0, "C2": 30.0}     # tau = 200 * 0.012 = 2.4 s
    fast = {"R": 20.0, "C": 20.0, "R2": 30.0, "C2": 15.0}      # tau = 0.26 s
    assert ne.holds(slow, _data(t_insp=1.0)) and not ne.holds(fast, _data(t_insp=1.0))
    assert ne.experiment and ne.mapping


@pytest.mark.parametrize("effect, params", [("leak", {"G": 1e-4}), ("orifice_leak", {"Go": 5e-4})])
def test_a_leak_within_flow_sensor_tolerance_is_not_a_leak(effect, params):
    """At 20 cmH2O over 1 s of a 0.4 L breath: G = 1e-4 L/s/cmH2O loses 0.5 % of the volume; 100x more
    loses 50 %."""
    cls = fx.EFFECTS[effect]
    data = _data(p_insp=20.0, v_insp=0.4, t_insp=1.0)
    assert cls.plausibility(params, None, data)
    big = {k: 100 * v for k, v in params.items()}
    assert cls.plausibility(big, None, data) == []


def test_clipping_found_on_a_saturated_sensor_only():
    rng = np.random.default_rng(1)
    t = np.arange(3000) * 0.01
    clean = 20 + 15 * np.sin(2 * np.pi * t / 3.0)
    noisy = clean + 0.07 * rng.standard_normal(t.size)
    assert clipping(noisy) == []
    clipped = np.minimum(clean, 30.0) + 0.07 * rng.standard_normal(t.size) * (clean < 30.0)
    found = clipping(clipped)
    assert [a.kind for a in found] == ["clipping"] and "30" in found[0].evidence
    assert found[0].size >= 0.15 * t.size     # the sine spends ~18 % of the time above 30


def test_flow_offset_reported_as_artefact():
    rep = synthesize(SynthConfig(R=20, C=20, dt=0.01, breaths=6, seed=2))
    assert [a.kind for a in artefacts(rep)] == []
    q = rep.flow_or_derived()
    shifted = rep.with_(flow=q + 0.3 * np.max(np.abs(q)))
    kinds = [a.kind for a in artefacts(shifted)]
    assert "flow_offset" in kinds


def test_several_recordings_become_one_with_every_breath():
    a = synthesize(SynthConfig(R=20, C=20, dt=0.01, breaths=3, seed=1))
    b = synthesize(SynthConfig(R=20, C=20, dt=0.01, breaths=4, seed=2))
    both = combine_replays([a, b])
    assert len(both) == len(a) + len(b)
    assert len(both.breaths()) == len(a.breaths()) + len(b.breaths())
    np.testing.assert_array_equal(both.pressure[len(a):], b.pressure)
    c = synthesize(SynthConfig(R=20, C=20, dt=0.02, breaths=3, seed=3))
    with pytest.raises(FitError, match="sample period"):
        combine_replays([a, c])
