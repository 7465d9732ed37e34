"""Metrics: definitions against python-control's step_info, damping, ramps, missing targets, noise."""

import control
import numpy as np
import pytest

from ventctl.metrics import breath_metrics, closed_loop_metrics, replay_metrics
from ventctl.replay import Replay, ReplayMeta

DT = 0.01
PEEP, PIP = 5.0, 25.0


def second_order_breath(zeta=0.3, wn=20.0, n_insp=150, n=300, dt=DT, noise=0.0, seed=0):
    sys = control.tf([wn ** 2], [1, 2 * zeta * wn, wn ** 2])
    t = np.arange(n) * dt
    y = control.step_response(sys, T=t[:n_insp]).outputs
    p = np.full(n, PEEP)
    p[:n_insp] = PEEP + (PIP - PEEP) * y
    # expiration: exponential decay back to PEEP
    p[n_insp:] = PEEP + (p[n_insp - 1] - PEEP) * np.exp(-(t[n_insp:] - t[n_insp]) / 0.1)
    p = p + np.random.default_rng(seed).normal(0, noise, n) if noise else p
    target = np.where(np.arange(n) < n_insp, PIP, PEEP)
    return sys, t, p, target, np.arange(n) < n_insp


@pytest.mark.parametrize("zeta", [0.2, 0.5, 0.8, 1.2])
def test_cross_check_with_step_info_on_deviation_data(zeta):
    sys, t, p, target, insp = second_order_breath(zeta=zeta)
    m = breath_metrics(p[None], target[None], insp[None], DT)
    ins = insp
    info = control.step_info(p[ins] - PEEP, T=t[ins], yfinal=PIP - PEEP, SettlingTimeThreshold=0.02)
    assert m.overshoot[0] == pytest.approx(info["Overshoot"], abs=1e-9)
    # we interpolate crossings, step_info takes the first sample at/above the level: < 1 sample apart
    assert abs(m.rise_time[0] - info["RiseTime"]) < DT
    # settling: same sample-based rule and band on clean data (band relative to the target = yfinal)
    assert m.settling_2[0] == pytest.approx(info["SettlingTime"], abs=1e-9)
    # step_info on absolute pressure measures from 0: its 10 % level (2.5 cmH2O) lies below PEEP, so
    # its rise time starts at t = 0 and comes out longer than the true 10-90 % rise
    wrong = control.step_info(p[ins], T=t[ins])
    assert wrong["RiseTime"] > m.rise_time[0] + DT


@pytest.mark.parametrize("zeta", [0.1, 0.2, 0.35])
def test_damping_ratio_from_log_decrement(zeta):
    _, t, p, target, insp = second_order_breath(zeta=zeta, wn=30.0)
    m = breath_metrics(p[None], target[None], insp[None], DT)
    assert m.damping[0] == pytest.approx(zeta, abs=0.02)
    # crossings of the +-10 % band: the undershoot exp(-2 pi zeta / sqrt(1 - zeta^2)) ... of the step
    # exceeds 10 % only for light damping
    if zeta <= 0.2:
        assert m.ring_crossings[0] >= 2 and m.rings[0]
    else:
        assert m.ring_crossings[0] <= 1


def test_overdamped_has_no_ringing_and_no_damping_estimate():
    _, t, p, target, insp = second_order_breath(zeta=1.5)
    m = breath_metrics(p[None], target[None], insp[None], DT)
    assert m.overshoot[0] == 0 and m.ring_crossings[0] == 0 and not m.rings[0]
    assert np.isnan(m.damping[0])


def test_noise_is_not_ringing_but_oscillation_is():
    n, n_insp = 300, 100
    rng = np.random.default_rng(1)
    t = np.arange(n) * DT
    base = np.where(np.arange(n) < n_insp, PIP, PEEP).astype(float)
    noisy = base + rng.normal(0, 0.4, n)  # about +-1 cmH2O of sensor noise
    osc = base.copy()
    osc[5:n_insp] += 6.0 * np.sin(2 * np.pi * 8 * t[5:n_insp])  # sustained 8 Hz plateau oscillation
    insp = np.arange(n) < n_insp
    m = breath_metrics(np.stack([noisy, osc]), np.stack([base, base]), np.stack([insp, insp]), DT)
    assert m.ring_crossings[0] == 0 and not m.rings[0]
    assert m.ring_crossings[1] >= 10 and m.rings[1]
    assert m.ring_ptp[1] > 3 * m.ring_ptp[0]
    assert m.noise_std[0] == pytest.approx(0.4, rel=0.25)


def test_l1_sse_and_peep_error():
    n, n_insp = 200, 100
    p = np.where(np.arange(n) < n_insp, PIP - 1.0, PEEP + 0.5)
    target = np.where(np.arange(n) < n_insp, PIP, PEEP)
    insp = np.arange(n) < n_insp
    m = breath_metrics(p[None], target[None], insp[None], DT)
    assert m.l1[0] == pytest.approx(1.0 * n_insp * DT)  # 1 cmH2O for 1 s
    assert m.sse[0] == pytest.approx(1.0)
    assert m.peep_error[0] == pytest.approx(0.5)
    assert np.isnan(m.rise_time[0]) or m.rise_time[0] == 0  # PIP-1 = 95 % of the span: reached at once


def _replay(p, target, dt=DT, with_target=True):
    n = len(p)
    return Replay(time=np.arange(n) * dt, pressure=p, meta=ReplayMeta(dt=dt, PEEP=PEEP, PIP=PIP),
                  target=target if with_target else None)


def test_ramped_target_onset_and_plateau():
    # RespiraWorks style: 3 cmH2O per sample set-point ramp; pressure follows one sample late
    period, n_insp, breaths = 300, 100, 4
    one_t = np.full(period, PEEP)
    ramp = np.minimum(PEEP + 3.0 * np.arange(1, 8), PIP)
    one_t[:len(ramp)] = ramp
    one_t[len(ramp):n_insp] = PIP
    target = np.concatenate([np.full(50, PEEP)] + [one_t] * breaths)
    p = np.concatenate([[PEEP], target[:-1]])
    m = replay_metrics(_replay(p, target))
    assert len(m) >= breaths - 1
    # onset = first sample of the ramp (8 cmH2O): the pressure, one sample late, is 5 + 3 k and
    # reaches 90 % of the step (23 cmH2O) at k = 6
    assert np.allclose(m.t90, (18.0 / 3.0) * DT, atol=1e-9)
    assert np.all(m.overshoot == 0) and np.all(m.ring_crossings == 0)
    assert np.allclose(m.pip, PIP) and np.allclose(m.peep, PEEP)


def test_recording_without_target_uses_labels():
    period, n_insp = 300, 100
    one = np.where(np.arange(period) < n_insp, PIP, PEEP).astype(float)
    p = np.concatenate([np.full(20, PEEP)] + [one] * 3)
    m = replay_metrics(_replay(p, None, with_target=False))
    assert len(m) >= 2
    assert np.allclose(m.pip, PIP) and np.allclose(m.l1, 0.0)


def test_diverged_rows_are_reported_not_nan_l1():
    from types import SimpleNamespace

    p = np.array([[5, 10, 20, 25, 25, 5.0], [5, 50, np.nan, np.nan, np.nan, np.nan]])
    tg = np.array([[25, 25, 25, 25, 25, 5.0]] * 2)
    uo = np.array([[0, 0, 0, 0, 0, 1.0]] * 2)
    m = closed_loop_metrics(SimpleNamespace(pressure=p, target=tg, phase=uo, dt=DT))
    assert np.isfinite(m.l1[0]) and np.isposinf(m.l1[1]) and m.rings[1]
    s = m.summary()
    assert s["n_breaths"] == 2
