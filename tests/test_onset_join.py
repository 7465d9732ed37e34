"""The measured flow's join over each exhalation onset (issue 12: fits that do not depend on a sampling
convention).

The exhalation valve opens between two samples and the flow swings from its inspiratory to its
expiratory value within a fraction of the period; the linear join between the two samples misses part
of that interval's volume, and the error persists over the whole expiration. The fit estimates, with
the model, the fraction of the onset interval the flow spends at its expiratory value
(``FitResult.onset_weight``). Judged on the independent reference simulator (SYNTHETIC recordings),
whose noise-free truth gives the volume that really passed over each onset interval.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ventctl.identify.diagnose import diagnose
from ventctl.identify.fit import fit, thesis_mae
from ventctl.physics.lung import flow_slope
from ventctl.replay import Replay, ReplayMeta
from ventctl.sim.openloop import simulate_flow_driven
from ventctl.synth import SynthConfig, synthesize
from ventctl.testing.reference import Config, Lung, Protocol, Sensors, simulate


def _reference(R, C, dt, seed=3, noise=True):
    sensors = Sensors() if noise else Sensors(pressure_noise=0.0, flow_noise=0.0)
    return simulate(Config(lung=Lung(R=R, C=C), sensors=sensors, protocol=Protocol(dt=dt, duration=15.0),
                           seed=seed))


def _true_onset_weight(rec) -> float:
    """The reference's own onset join: over each onset interval, the volume its alveoli took (noise-free,
    fine step) against the two flow samples, ``(ΔV/dt - Q_k) / (Q_k+1 - Q_k)``; the median over onsets."""
    k = rec.replay.exhale_onsets()
    q, v = np.asarray(rec.truth["flow"]), np.asarray(rec.truth["V1"])
    return float(np.median((np.diff(v)[k] / rec.replay.dt - q[k]) / (q[k + 1] - q[k])))


@pytest.mark.parametrize("w", [0.0, 0.3, 0.5, 0.8, 1.0])
def test_the_slope_carries_the_weighted_volume_of_each_interval(w):
    rng = np.random.default_rng(1)
    q, dt = rng.normal(size=12), 0.01
    ew = np.full(12, w)
    s = flow_slope(q, dt, "linear", end_weight=ew)
    # a ramp from Q_k with slope s holds dt (Q_k + s dt / 2) over the interval
    np.testing.assert_allclose((q[:-1] + 0.5 * s[:-1] * dt) * dt, dt * ((1 - w) * q[:-1] + w * q[1:]))
    if w == 0.5:
        np.testing.assert_allclose(s, flow_slope(q, dt, "linear"))     # the linear join
    if w == 0.0:
        np.testing.assert_allclose(s, flow_slope(q, dt, "held"))       # the flow held


def test_onsets_are_where_the_exhalation_flow_falls():
    r = _reference(20, 20, 0.01).replay
    k = r.exhale_onsets()
    exp = r.u_out > 0.5
    assert len(k) == np.count_nonzero(exp[1:] & ~exp[:-1]) > 3
    dq = np.diff(r.flow)
    # the flow swings out of the lung there, more than in the intervals beside it
    assert np.all(dq[k] < -0.3) and np.all(dq[k] < dq[k - 1]) and np.all(dq[k] < dq[k + 1])
    w = r.flow_join(0.9)
    assert np.all(w[k] == 0.9) and np.all(np.delete(w, np.r_[k, len(w) - 1]) == 0.5) and w[-1] == 0
    np.testing.assert_array_equal(r.flow_join(0.5), r.flow_join())


def test_held_and_command_driven_fits_estimate_no_onset_weight():
    rep = synthesize(SynthConfig(R=10, C=30, breaths=6, seed=2))       # ventctl's own SYNTHETIC data: held flow
    assert rep.flow_sampling == "held"
    assert np.all(rep.flow_join(0.9)[:-1] == 0.0)
    res = fit("single_compartment", rep)
    assert np.isnan(res.onset_weight)
    assert np.isnan(fit("single_compartment", rep.with_(flow=None, volume=None), mode="command").onset_weight)


@pytest.mark.parametrize("R,C", [(20, 20), (5, 10)])
def test_the_fit_recovers_the_reference_onset_join_at_dt33(R, C):
    rec = _reference(R, C, 0.033)
    truth = _true_onset_weight(rec)
    assert 0.7 < truth < 0.95                  # far from the linear join's 0.5 at 33 ms
    res = fit("single_compartment", rec.replay)
    assert res.onset_weight == pytest.approx(truth, abs=0.05)
    # and the resistance with it: the linear join alone biased R by +4 % (R20/C20) and +23 % (R5/C10)
    assert res.params["R"] == pytest.approx(R, rel=0.05)


def test_the_onset_join_lowers_the_null_model_error_where_the_sampling_is_coarse():
    rec = _reference(5, 10, 0.033)
    res = fit("single_compartment", rec.replay)
    lin = simulate_flow_driven(res.model, rec.replay)
    joined = simulate_flow_driven(res.model, rec.replay, onset_weight=res.onset_weight)
    assert joined.mae < 0.8 * lin.mae
    # the fit's free run is the one its onset weight describes
    assert res.mae_thesis == pytest.approx(thesis_mae(res.model, rec.replay, onset_weight=res.onset_weight))


def test_nonlinear_and_linear_stages_agree_on_the_onset_weight():
    # the single compartment is a regression (coefficient E (w - 0.5) of the onset volume); the thesis
    # criterion takes the nonlinear stage with the same parameters and the onset weight: on noise-free
    # data from rest both reach the same join
    rec = _reference(20, 20, 0.033, noise=False)
    lin = fit("single_compartment", rec.replay)
    assert lin.stage == "linear"
    non = fit("single_compartment", rec.replay, criterion="thesis")
    assert non.stage == "nonlinear"
    assert non.onset_weight == pytest.approx(lin.onset_weight, abs=0.05)


def test_diagnosis_compares_its_candidates_under_the_linear_join():
    # a nuisance each candidate spent its own way let physical effects buy their gain from the sampling
    # (docs/validation.md): diagnose fits baseline and candidates with onset=False
    rec = _reference(5, 10, 0.033)
    d = diagnose("single_compartment", rec.replay, effects=["leak", "viscoelastic"])
    assert np.isnan(d.baseline.onset_weight)
    assert all(np.isnan(c.fit.onset_weight) for c in d.candidates if c.fit is not None)
    linear = fit("single_compartment", rec.replay, onset=False)
    assert d.baseline.mae == pytest.approx(linear.mae)
    # the linear join there biases the resistance (R5/C10 at dt 33 ms: +23 %), the estimated join does not
    assert linear.params["R"] > 1.15 * 5
    assert fit("single_compartment", rec.replay).params["R"] == pytest.approx(5, rel=0.05)


@pytest.mark.parametrize("seed", [1, 3])
def test_a_fit_started_at_Ct_1_reaches_the_reference_Ct_of_0_03(seed):
    # issue 12's Done-when on data ventctl did not make: the node lag R Ct = 1.5 ms is 0.15 of a sample,
    # and the exhalation onset's volume, missed by the linear join, pulled Ct to 0.001-0.004 (5 seeds)
    from ventctl.physics.lung import LungModel

    rec = simulate(Config(lung=Lung(R=50, C=20, Ct=0.03), sensors=Sensors(pressure_noise=0.002),
                          protocol=Protocol(dt=0.01, duration=15.0), seed=seed))
    start = LungModel.from_chain("single_compartment+circuit_compliance", {"R": 40.0, "C": 25.0, "Ct": 1.0, "P0": 5.0})
    res = fit(start, rec.replay)
    assert res.params["Ct"] == pytest.approx(0.03, rel=0.10), res.params
    assert res.params["R"] == pytest.approx(50.0, rel=0.02)
    assert fit(start, rec.replay, onset=False).params["Ct"] < 0.015      # joined linearly: far off


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=80), st.lists(st.booleans(), min_size=3, max_size=80),
       st.floats(0.0, 1.0))
def test_onsets_and_joins_are_valid_on_any_record(flow, expiring, w):
    n = min(len(flow), len(expiring))
    q = np.asarray(flow[:n])
    u_out = np.asarray(expiring[:n], dtype=float)
    r = Replay(time=np.arange(n) * 0.01, pressure=np.zeros(n), meta=ReplayMeta(dt=0.01), flow=q, u_out=u_out)
    k = r.exhale_onsets()
    assert np.all(np.diff(k) >= 0) and np.all((0 <= k) & (k < n - 1))
    assert np.all(np.diff(q)[k] < 0)                     # the flow falls over every onset interval
    j = r.flow_join(w)
    assert j.shape == (n,) and j[-1] == 0.0
    assert set(np.unique(j[:-1])) <= {0.5, w}
    # the weighted integral lies between the two samples' rectangles, interval by interval
    inc = q[:-1] + j[:-1] * np.diff(q)
    assert np.all(inc >= np.minimum(q[:-1], q[1:]) - 1e-12) and np.all(inc <= np.maximum(q[:-1], q[1:]) + 1e-12)
