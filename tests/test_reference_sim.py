"""The independent reference simulator (ventctl.testing.reference) against physics it must obey:
analytic single-compartment responses, DC gains, vanishing limits, conservation of volume, delay and
sensor-filter sampling, and agreement of its two integrators. Short records keep it quick."""

import ast
import inspect
import json
import subprocess
import sys

import numpy as np
import pytest

from ventctl.errors import ModelError
from ventctl.testing import reference as ref
from ventctl.testing.reference import Config, Lung, Protocol, Sensors, Ventilator, simulate, simulate_many

FORBIDDEN = ("ventctl.physics", "ventctl.sim", "ventctl.identify", "ventctl.synth")
QUIET = Sensors(pressure_noise=0.0, flow_noise=0.0)


def short(breath_type="pressure", dt=0.01, duration=2.4, **proto):
    """Two short breaths (ti 0.6 s, te 0.6 s)."""
    kw = {"ti": (0.6, 0.6), "te": (0.6, 0.6), **proto}
    return Protocol(breath_type=breath_type, dt=dt, duration=duration, **kw)


def test_imports_no_physics_sim_identify_or_synth():
    # statically: the module's own import statements
    tree = ast.parse(inspect.getsource(ref))
    names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    names += [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module]
    assert not [n for n in names if n.startswith(FORBIDDEN)], names
    # dynamically: what importing it (and simulating) pulls into a fresh interpreter
    code = ("import sys; import ventctl.testing.reference as r; "
            "r.simulate(r.Config(protocol=r.Protocol(duration=2.4, ti=(0.6, 0.6), te=(0.6, 0.6)))); "
            "print('\\n'.join(sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert not [m for m in out if m.startswith(FORBIDDEN)]


def test_constant_flow_inflation_is_the_equation_of_motion():
    # volume control from rest: the valve's first-order lag shapes the flow Q(t) = Q (1 - exp(-t/tau_v));
    # then P = PEEP + R Q(t) + V(t)/C with V = Q (t - tau_v (1 - exp(-t/tau_v)))
    R, C, tau = 10.0, 20.0, 0.004
    vent = Ventilator(valve_tau=tau)
    cfg = Config(lung=Lung(R=R, C=C), ventilator=vent, sensors=QUIET, protocol=short("volume", pip=(15, 15)))
    rec = simulate(cfg)
    r = rec.replay
    b0 = r.breaths()[0]
    insp = np.flatnonzero(r.u_out[b0.slice] < 0.5)
    t = r.time[insp]
    q = C * 1e-3 * (15.0 - vent.peep) / (len(insp) * r.dt)       # the schedule's set flow
    ex = 1.0 - np.exp(-t / tau)
    p = vent.peep + R * q * ex + q * (t - tau * ex) / (C * 1e-3)
    np.testing.assert_allclose(rec.truth["pressure"][insp], p, atol=1e-4)      # RK4 at h = tau/4: ~3e-5
    np.testing.assert_allclose(rec.truth["flow"][insp], q * ex, atol=1e-5)


def test_passive_expiration_decays_with_the_time_constant_of_lung_and_exhale_limb():
    # after inspiration the lung empties through R + R_exh: P - PEEP = (V/C) R_exh/(R + R_exh) ∝ exp(-t/tau)
    R, C = 20.0, 20.0
    vent = Ventilator(exhale_tau=0.002, valve_tau=0.004, bias_flow=0.0)
    cfg = Config(lung=Lung(R=R, C=C), ventilator=vent, sensors=QUIET,
                 protocol=short("pressure", te=(1.2, 1.2), duration=3.6))
    rec = simulate(cfg)
    r = rec.replay
    b0 = r.breaths()[0]
    exp_idx = np.flatnonzero(r.u_out[b0.slice] > 0.5) + b0.start
    k0 = exp_idx[0] + 10                  # past the valves' transients (>= 20 time constants)
    k1 = exp_idx[-1] - 5
    dp = rec.truth["pressure"] - vent.peep
    tau = (r.time[k1] - r.time[k0]) / np.log(dp[k0] / dp[k1])
    assert tau == pytest.approx((R + vent.r_exhale) * C * 1e-3, rel=1e-3)


def test_outflow_resistor_sets_the_expiratory_time_constant_and_vanishes_at_R():
    # with a resistor of its own for outflow (R_out) the lung empties through R_out + R_exh, fills through R
    R, R_out, C = 20.0, 8.0, 20.0
    vent = Ventilator(exhale_tau=0.0005, valve_tau=0.004, bias_flow=0.0)    # the valve's lag shifts tau by ~tau_e
    proto = short("pressure", te=(1.2, 1.2), duration=3.6)
    same, asym, plain = simulate_many([Config(lung=Lung(R=R, C=C, R_out=R), ventilator=vent, sensors=QUIET, protocol=proto),
                                       Config(lung=Lung(R=R, C=C, R_out=R_out), ventilator=vent, sensors=QUIET, protocol=proto),
                                       Config(lung=Lung(R=R, C=C), ventilator=vent, sensors=QUIET, protocol=proto)])
    np.testing.assert_array_equal(same.replay.pressure, plain.replay.pressure)     # R_out = R: the same resistor
    r = asym.replay
    b0 = r.breaths()[0]
    insp = np.flatnonzero(r.u_out[b0.slice] < 0.5) + b0.start
    exp_idx = np.flatnonzero(r.u_out[b0.slice] > 0.5) + b0.start
    k0, k1 = exp_idx[0] + 10, exp_idx[-1] - 5
    dp = asym.truth["pressure"] - vent.peep
    tau = (r.time[k1] - r.time[k0]) / np.log(dp[k0] / dp[k1])
    assert tau == pytest.approx((R_out + vent.r_exhale) * C * 1e-3, rel=1e-3)
    # inspiration (inflow) meets R: the first breath's inspiration is the plain lung's
    np.testing.assert_allclose(asym.truth["pressure"][insp], plain.truth["pressure"][insp], atol=1e-12)
    assert asym.replay.meta.extra["true_model"] == "single_compartment+asymmetric_resistance"


def test_leak_dc_gain():
    # a constant inflow Q into a leaky lung settles where the leak takes all of it: Q = G P, Q = G_o sqrt(P)
    ti, q = 4.0, 0.6
    lungs = [Lung(R=5, C=10, G=0.05), Lung(R=5, C=10, G_orifice=0.2)]
    p_ss = [q / 0.05, (q / 0.2) ** 2]
    pip = 5.0 + q * ti / (10 * 1e-3)          # volume-control sizing that gives Q = 0.6 L/s
    proto = Protocol("volume", dt=0.02, duration=2 * (ti + 0.5), ti=(ti, ti), te=(0.5, 0.5), pip=(pip, pip))
    recs = simulate_many([Config(lung=L, sensors=QUIET, protocol=proto) for L in lungs])
    for rec, p in zip(recs, p_ss):
        b0 = rec.replay.breaths()[0]
        end = np.flatnonzero(rec.replay.u_out[b0.slice] < 0.5)[-1]          # last inspiratory sample
        assert rec.truth["flow"][end] == pytest.approx(q, rel=1e-6)
        assert rec.truth["pressure"][end] == pytest.approx(p, rel=1e-4)


def test_every_effect_vanishes_to_the_single_compartment():
    # each effect at strength eps and eps/10: the difference from the plain lung shrinks ~10x and is tiny
    base = dict(R=20.0, C=20.0)
    variants = {"K2": 1e-2, "E2": 1e-1, "R2": 1e6, "I": 1e-3, "Ct": 0.5, "G": 1e-4, "G_orifice": 1e-4, "delay": 1e-3}
    proto = short(dt=0.02)
    cfgs = [Config(lung=Lung(**base), sensors=QUIET, protocol=proto)]
    for name, eps in variants.items():
        for scale in (1.0, 0.1):
            if name == "R2":         # a Maxwell branch vanishes as its resistance grows
                kw = {"R2": eps / scale, "C2": 10.0}
            else:
                kw = {name: eps * scale}
            cfgs.append(Config(lung=Lung(**base, **kw), sensors=QUIET, protocol=proto))
    recs = simulate_many(cfgs)
    p0 = recs[0].replay.pressure
    diffs = {}
    for i, name in enumerate(variants):
        d = [np.max(np.abs(recs[1 + 2 * i + j].replay.pressure - p0)) for j in (0, 1)]
        diffs[name] = d
        assert d[0] > 0 and 0.05 < d[1] / d[0] < 0.15, (name, d)      # first order in the strength


def test_volume_is_conserved():
    # everything the ventilator delivers is in the lung, the tissue branch, the tubing or the leak
    lung = Lung(R=20, C=20, K2=10, E2=50, R2=30, C2=15, Ct=2.0, G=0.01, G_orifice=0.01, I=0.02)
    rec = simulate(Config(lung=lung, sensors=QUIET, protocol=short()))
    t = rec.truth
    stored = t["V1"] + t["V2"] + lung.Ct * 1e-3 * (t["pressure"] - t["pressure"][0]) + t["leaked_volume"]
    np.testing.assert_allclose(t["delivered_volume"], stored, atol=1e-9)
    # and the trapezoidal integral of the sampled flow is the delivered volume (to O(dt^2))
    q, dt = t["flow"], rec.replay.dt
    integ = np.concatenate([[0.0], np.cumsum(0.5 * (q[1:] + q[:-1]) * dt)])
    assert np.max(np.abs(integ - t["delivered_volume"])) < 2e-3
    # the replay's volume column is the ventilator's integral of its measured flow, reset every breath
    assert np.all(rec.replay.volume[rec.replay.breath_starts()] == 0.0)


def test_sensor_delay_shifts_the_sampled_pressure():
    cfg = Config(lung=Lung(R=20, C=20, delay=0.02), sensors=QUIET, protocol=short("volume"))
    rec = simulate(cfg)
    t = rec.truth
    np.testing.assert_allclose(t["pressure_sensed"][2:], t["pressure"][:-2], atol=1e-12)
    # the delay changes what is measured, not the lung (open loop: same schedule and flow)
    plain = simulate(cfg.with_(lung={"delay": 0.0}))
    np.testing.assert_allclose(plain.truth["pressure"], t["pressure"], atol=1e-12)
    np.testing.assert_allclose(rec.replay.pressure[2:], plain.replay.pressure[:-2], atol=1e-12)


def test_filtered_flow_sensor_samples_the_two_pole_step_response():
    # a square flow through the valve lag (tau_v) read by a first-order sensor (tau_f):
    # Q_meas(t) = Q (1 - (tau_v e^{-t/tau_v} - tau_f e^{-t/tau_f}) / (tau_v - tau_f))
    tv, tf = 0.004, 0.008
    cfg = Config(lung=Lung(R=10, C=20), ventilator=Ventilator(valve_tau=tv),
                 sensors=Sensors(pressure_noise=0.0, flow_noise=0.0, flow_filter_tau=tf, pressure_filter_tau=tf),
                 protocol=short("volume", pip=(15, 15)))
    rec = simulate(cfg)
    r = rec.replay
    insp = np.flatnonzero(r.u_out[r.breaths()[0].slice] < 0.5)
    t = r.time[insp]
    q = 20e-3 * 10.0 / (len(insp) * r.dt)
    expected = q * (1.0 - (tv * np.exp(-t / tv) - tf * np.exp(-t / tf)) / (tv - tf))
    np.testing.assert_allclose(r.flow[insp], expected, atol=1e-5)
    # the filtered pressure lags the true one; a filter of both keeps the sampled P-Q relation linear
    assert np.all(rec.truth["pressure_sensed"][insp[1:]] < rec.truth["pressure"][insp[1:]])


def test_rk4_agrees_with_solve_ivp():
    lung = Lung(R=20, C=20, K2=10, R2=30, C2=15, Ct=2.0, G=0.01)
    cfg = Config(lung=lung, sensors=QUIET, protocol=short(duration=2.4))
    a = simulate(cfg, integrator="rk4")
    b = simulate(cfg, integrator="solve_ivp")
    # to 1 % of the suite's pressure noise (the largest gaps sit where the PEEP valve's max(P - PEEP, 0) kinks)
    assert np.max(np.abs(a.replay.pressure - b.replay.pressure)) < 5e-4
    assert np.median(np.abs(a.replay.pressure - b.replay.pressure)) < 1e-6
    assert np.max(np.abs(a.replay.flow - b.replay.flow)) < 1e-4


def test_noise_is_white_or_ar1_and_drift_is_a_ramp():
    dt, tc = 0.01, 0.05
    cfgs = [Config(lung=Lung(), sensors=Sensors(pressure_noise=0.1, noise_correlation_time=c, pressure_drift=d),
                   protocol=Protocol(dt=dt, duration=15.0), seed=3) for c, d in ((0.0, 0.0), (tc, 0.02))]
    white, col = simulate_many(cfgs)
    for rec, rho in ((white, 0.0), (col, np.exp(-dt / tc))):
        e = rec.truth["pressure_noise"]
        assert np.std(e) == pytest.approx(0.1, rel=0.15)
        assert np.corrcoef(e[1:], e[:-1])[0, 1] == pytest.approx(rho, abs=0.06)
    r = col.replay
    drift = r.pressure - col.truth["pressure_sensed"] - col.truth["pressure_noise"]
    np.testing.assert_allclose(drift, 0.02 * r.time, atol=1e-9)


def test_replay_is_labelled_synthetic_deterministic_and_not_always_at_rest():
    cfg = Config(lung=Lung(R=50, C=50, Ct=1.0), protocol=Protocol(dt=0.02, duration=8.0, te=(0.5, 0.8)), seed=5)
    a, b = simulate(cfg), simulate(cfg)
    assert np.array_equal(a.replay.pressure, b.replay.pressure) and np.array_equal(a.replay.flow, b.replay.flow)
    m = a.replay.meta
    assert m.source.startswith(ref.SOURCE) and m.extra["synthetic"] == "true"
    assert m.extra["true_model"] == "single_compartment+circuit_compliance"
    assert json.loads(m.extra["true_params"])["Ct"] == 1.0
    assert (m.R, m.C, m.PEEP, m.dt) == (50, 50, 5.0, 0.02)
    # RC = 2.5 s and expirations of 0.5-0.8 s: breaths start with volume still in the lung
    starts = a.replay.breath_starts()[1:]
    assert np.all(a.truth["V1"][starts] > 0.02)
    # every breath is whole and carries its id; the controller's command stays in range
    assert a.replay.breath_id[-1] == len(a.replay.breaths()) - 1
    assert 0.0 <= a.replay.u_in.min() and a.replay.u_in.max() <= 100.0


def test_replay_round_trips_through_the_canonical_csv(tmp_path):
    from ventctl.io import read_replay

    rec = simulate(Config(lung=Lung(R=5, C=10, K2=8.0), protocol=short()))
    rec.write(tmp_path / "ref.csv")
    back = read_replay(tmp_path / "ref.csv")
    np.testing.assert_array_equal(back.pressure, rec.replay.pressure)
    np.testing.assert_array_equal(back.flow, rec.replay.flow)
    assert back.meta.source == rec.replay.meta.source
    assert json.loads(back.meta.extra["true_params"])["K2"] == 8.0


@pytest.mark.parametrize("lung, what", [(Lung(C=0.0), "C"), (Lung(Ct=-1.0), "Ct"), (Lung(C2=5.0), "R2"),
                                        (Lung(I=0.01, G=0.01), "circuit compliance"), (Lung(R_out=-1.0), "R_out"),
                                        (Lung(K2_out=5.0), "R_out > 0")])
def test_bad_configuration_is_a_model_error(lung, what):
    with pytest.raises(ModelError, match=what):
        simulate(Config(lung=lung, protocol=short()))
