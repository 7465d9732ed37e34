"""The flow's slope at the samples in expiration, read with the recording's exhale limb (issue 12).

While the exhalation valve is open the flow out of the lung follows the airway pressure through the
limb with the valve's lag, ``tau dQ/dt = offset - conductance P - Q``. Right after the onset the flow turns
within a sample period, so the backward difference there is far from the slope at the sample, where an
inertance's pressure is read. ``Replay.exhale_limb`` reads the limb from the recorded pressure and flow;
``flow_rate`` uses it. Judged analytically (a flow integrated by scipy's solve_ivp) and on the independent
reference simulator (SYNTHETIC recordings: exhale limb 6 cmH2O/(L/s), valve lag 20 ms, bias flow 0.03 L/s).
"""

import numpy as np
import pytest
import scipy.integrate

from ventctl.physics.lung import flow_derivative, flow_rate
from ventctl.replay import Replay, ReplayMeta
from ventctl.synth import SynthConfig, synthesize
from ventctl.testing.reference import simulate
from ventctl.testing.suite import simulate_cases, suite_cases

TAU, G, OFFSET = 0.02, 1.0 / 6.0, 0.9      # s, (L/s)/cmH2O, L/s


def _limb_replay(dt, n_breaths=6, seed=0):
    """Breaths of 0.5 s inspiration (flow 0.5 L/s) and 1.5 s expiration whose flow obeys the limb's ODE
    exactly (solve_ivp, rtol 1e-11) under a pressure joined linearly between its samples."""
    rng = np.random.default_rng(seed)
    ni, ne = int(round(0.5 / dt)), int(round(1.5 / dt))
    n = n_breaths * (ni + ne)
    u_out = np.tile(np.r_[np.zeros(ni), np.ones(ne)], n_breaths)
    t = np.arange(n) * dt
    # a decaying expiratory pressure with a random ripple, PEEP 5 cmH2O
    since = np.where(u_out > 0, (np.arange(n) % (ni + ne) - ni) * dt, 0.0)
    p = 5.0 + np.where(u_out > 0, 15.0 * np.exp(-since / 0.15), 20.0) + rng.normal(0, 0.5, n)
    q = np.full(n, 0.5)
    for b in range(n_breaths):
        k0 = b * (ni + ne) + ni
        k = np.arange(k0, k0 + ne)
        q[k0] = 0.5
        sol = scipy.integrate.solve_ivp(lambda s, y: [(OFFSET - G * np.interp(s, t[k], p[k]) - y[0]) / TAU],
                                        (t[k0], t[k[-1]]), [0.5], t_eval=t[k], rtol=1e-11, atol=1e-12, max_step=dt / 4)
        q[k] = sol.y[0]
    slope = np.full(n, np.nan)
    open_before = np.r_[False, u_out[:-1] > 0]
    slope[open_before] = (OFFSET - G * p[open_before] - q[open_before]) / TAU
    bid = np.repeat(np.arange(n_breaths), ni + ne)
    return Replay(time=t, pressure=p, flow=q, u_out=u_out, breath_id=bid, meta=ReplayMeta(dt=dt)), slope


@pytest.mark.parametrize("dt", [0.005, 0.01])
def test_the_limb_is_recovered_from_an_exact_response(dt):
    r, slope = _limb_replay(dt)
    limb = r.exhale_limb()
    assert limb is not None
    assert limb.tau == pytest.approx(TAU, rel=1e-3)
    assert limb.conductance == pytest.approx(G, rel=1e-3)
    assert limb.offset == pytest.approx(OFFSET, rel=1e-3)
    assert limb.r2 > 0.99
    k = np.isfinite(slope)
    np.testing.assert_allclose(flow_rate(r)[k], slope[k], rtol=1e-3, atol=1e-3 * np.abs(slope[k]).max())


def test_no_limb_without_a_measured_continuous_flow_or_when_it_does_not_hold():
    r, _ = _limb_replay(0.01)
    assert r.with_(flow=None).exhale_limb() is None
    # a flow unrelated to the pressure explains none of its changes
    assert r.with_(flow=np.random.default_rng(1).normal(0.0, 0.2, len(r))).exhale_limb() is None
    # a flow that decays on its own whatever the pressure (the lung emptying): not the limb's law
    decay = np.where(r.u_out > 0, 0.5 * np.exp(-np.arange(len(r)) % 200 * r.dt / 0.3), 0.5)
    assert r.with_(flow=decay).exhale_limb() is None
    held = synthesize(SynthConfig(R=10, C=30, breaths=4, seed=1))       # ventctl's own SYNTHETIC data
    assert held.flow_sampling == "held" and held.exhale_limb() is None


def test_the_reference_simulators_limb_is_read_from_its_samples():
    """dt 5 and 10 ms (noise 0.05 cmH2O, 0.002 L/s): the limb's lag, resistance and steady flow
    (PEEP / R_exh + bias) within 10 %, 3 % and 0.03 L/s; at dt 33 ms the 20 ms lag is not pinned (None)."""
    names = [f"inertance I=0.03 R10C20 dt{d}" for d in (5, 10, 33)]
    recs = simulate_cases([c for c in suite_cases() if c.name in names])
    v = recs[names[0]].config.ventilator
    for name in names[:2]:
        limb = recs[name].replay.exhale_limb()
        assert limb.tau == pytest.approx(v.exhale_tau, rel=0.1)
        assert 1.0 / limb.conductance == pytest.approx(v.r_exhale, rel=0.03)
        assert limb.offset == pytest.approx(v.peep / v.r_exhale + v.bias_flow, abs=0.03)
    assert recs[names[2]].replay.exhale_limb() is None


def test_the_expiratory_slope_at_the_samples_is_the_true_one():
    """Noise-free reference recording with an inertance (R10/C20, I 0.03, dt 10 ms): the true dQ/dt at each
    sample is (P - P_alv - R Q) / I. In expiration flow_rate is within a quarter of the backward
    difference's error (with or without the valve lag's correction)."""
    case = next(c for c in suite_cases() if c.name == "inertance I=0.03 R10C20 dt10")
    cfg = case.config.with_(sensors={"pressure_noise": 0.0, "flow_noise": 0.0})
    rec = simulate(cfg)
    r, T, L = rec.replay, rec.truth, cfg.lung
    true = (T["pressure"] - cfg.ventilator.peep - T["V1"] / (L.C * 1e-3) - L.R * T["flow"]) / L.I
    exp = np.r_[False, ~r.inspiration()[:-1]]
    err = np.abs(flow_rate(r) - true)[exp].mean()
    for lag in (None, r.valve_lag()):
        assert err < 0.25 * np.abs(flow_derivative(r.flow, r.dt, lag=lag) - true)[exp].mean()
    # inspiration keeps the valve lag's slope
    ins = ~exp
    ins[0] = False
    np.testing.assert_array_equal(flow_rate(r)[ins], flow_derivative(r.flow, r.dt, lag=r.valve_lag())[ins])


def test_fit_reports_the_valve_dynamics_it_read(tmp_path, capsys):
    """``ventctl fit`` shows and returns (JSON ``valve_lag_s``, ``exhale_limb``) what it read of the
    recording's valves: the reference's 15 ms valve lag and 20 ms / 6 cmH2O/(L/s) exhale limb at dt 10 ms;
    null for ventctl's own held SYNTHETIC data."""
    import json

    from ventctl.cli import main
    from ventctl.io import write_replay

    name = "inertance I=0.03 R10C20 dt10"
    rec = simulate_cases([c for c in suite_cases() if c.name == name])[name]
    path = tmp_path / "reference.csv"
    write_replay(rec.replay, path)
    held = tmp_path / "held.csv"
    write_replay(synthesize(SynthConfig(R=10, C=30, breaths=4, seed=1)), held)

    def run(argv):
        with pytest.raises(SystemExit) as e:
            main(argv)
        out, err = capsys.readouterr()
        assert e.value.code == 0, err
        return out

    d = json.loads(run(["fit", str(path), "--model", "single_compartment+inertance", "--json"]))
    assert d["valve_lag_s"] == pytest.approx(0.015, rel=0.05)
    assert d["exhale_limb"]["tau"] == pytest.approx(0.02, rel=0.1)
    assert 1.0 / d["exhale_limb"]["conductance"] == pytest.approx(6.0, rel=0.03)
    assert "exhale limb read from the recording" in run(["fit", str(path), "--model", "single_compartment+inertance"])
    d = json.loads(run(["fit", str(held), "--json"]))
    assert d["valve_lag_s"] is None and d["exhale_limb"] is None
