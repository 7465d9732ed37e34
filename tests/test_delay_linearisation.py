"""Delays in the sampled linearisation (``Plant.linearize(..., dt=)``, the loop analysis of
``ventctl.control.tuning``): exact on the sample grid as the simulators apply them.

The zoh of a Padé approximation is wrong for a delay shorter than a sample: its fast all-pass settles
within the sample and the sampled model keeps its instantaneous ``D = (-1)^N`` jump, flipping the sign
of the plant's resistive feed-through at the sample instant (a 4.9 ms sensor delay at dt 30 ms made
the default design's loop "unstable"). These tests check the physics instead: the sampled impulse
response is the delay-free one shifted and interpolated, the margins tend to the delay-free margins as
the delay vanishes, the phase lag at crossover is omega_c * delay, the linear model reproduces the
nonlinear simulator's small-signal step, and the margins' verdict agrees with the closed-loop
simulation.
"""

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ventctl.control.pid import PID
from ventctl.control.tuning import LinearPlant, loop, margins
from ventctl.physics.lung import LungModel
from ventctl.physics.plant import Plant
from ventctl.physics.valve import TanhValve, ValveDynamics
from ventctl.sim.actuator import FlowSource
from ventctl.sim.closed_loop import simulate_closed_loop

DT = 0.03                 # s, the default design's sample period
PEEP = 10.0               # cmH2O
#: the default design's lung identified from CoVent 4 with the sensor delay the diagnosis finds there
#: (C mL/cmH2O, P0 cmH2O, K1 cmH2O/(L/s), K2 cmH2O/(L/s)^2, delay s)
COVENT4 = {"C": 20.0, "P0": PEEP, "K1": 9.81, "K2": 7.09, "delay": 0.00487}
U0 = 40.0                 # %, a design operating point of the tanh valve
P_RISE = 22.5             # cmH2O, the pressure of the rise it is linearised on
KP, KI = 0.6, 15.0        # a PI at U0, %/cmH2O and %/(cmH2O s): crossover about 27 rad/s, PM about 70 deg


def rohrer_plant(delay: float, valve=None) -> Plant:
    lung = LungModel.from_chain("single_compartment+rohrer_resistance+sensor_delay", {**COVENT4, "delay": delay})
    return Plant(lung, valve)


def impulse(sysd, n: int) -> np.ndarray:
    u = np.zeros(n)
    u[0] = 1.0
    return np.asarray(control.forced_response(sysd, T=np.arange(n) * sysd.dt, U=u).outputs).ravel()


@settings(max_examples=25, deadline=None)
@given(delay_samples=st.floats(0.0, 3.0), dead_samples=st.floats(0.0, 2.0))
def test_sampled_delays_shift_and_interpolate_the_delay_free_impulse_response(delay_samples, dead_samples):
    # a sensor delay and a valve dead time of n + f samples: h_d[k] = (1 - f) h[k - n] + f h[k - n - 1]
    valve = ValveDynamics(TanhValve(), tau=0.02, dead_time=dead_samples * DT)
    plant = rohrer_plant(delay_samples * DT, valve)
    op = plant.operating_point(U0, P_RISE)
    h0 = impulse(plant.linearize(op, delays=False, dt=DT), 40)
    hd = impulse(plant.linearize(op, dt=DT), 40)

    def kernel(d):      # the delay line's weights of d samples: (1 - f) at n, f at n + 1
        n = int(np.floor(d + 1e-9))
        f = d - n if d - n > 1e-9 else 0.0
        k = np.zeros(n + 2)
        k[n], k[n + 1] = 1.0 - f, f
        return k

    # the two delays in series (input and output of a linear plant): the convolution of their kernels
    expect = np.convolve(np.convolve(kernel(delay_samples), kernel(dead_samples)), h0)[:40]
    scale = np.max(np.abs(h0))
    np.testing.assert_allclose(hd, expect, atol=1e-9 * scale, err_msg=f"{delay_samples:.3f} + {dead_samples:.3f} samples")


def test_the_sampled_feed_through_keeps_its_sign_with_a_sub_sample_delay():
    # at the Nyquist frequency (z = -1) the sampled plant with a delay of f < 1/2 sample is
    # (1 - 2 f) times the delay-free one: same sign; the zoh of the Padé approximation flips it
    plant = rohrer_plant(COVENT4["delay"])
    op = plant.operating_point(U0, P_RISE)
    p0 = complex(np.asarray(plant.linearize(op, delays=False, dt=DT)(-1.0)).ravel()[0]).real
    pd = complex(np.asarray(plant.linearize(op, dt=DT)(-1.0)).ravel()[0]).real
    f = COVENT4["delay"] / DT
    assert p0 > 0 and pd == pytest.approx((1 - 2 * f) * p0, rel=1e-9)
    pade = control.c2d(plant.linearize(op), DT, method="zoh")
    assert complex(np.asarray(pade(-1.0)).ravel()[0]).real < 0   # what the Padé got wrong


def margins_at(delay: float):
    lp = LinearPlant.from_plant(rohrer_plant(delay), U0, P_RISE, DT)
    return lp, margins(loop(KP, KI, 0.0, lp))


def test_margins_tend_to_the_delay_free_margins_as_the_delay_vanishes():
    _, m0 = margins_at(0.0)
    assert m0.stable
    prev = None
    for delay in (3e-3, 1e-3, 1e-4, 1e-5, 1e-6):
        _, m = margins_at(delay)
        assert m.stable
        err = (abs(m.phase_margin_deg - m0.phase_margin_deg), abs(m.gain_margin - m0.gain_margin),
               abs(m.ms - m0.ms))
        if prev is not None:
            assert all(e < p for e, p in zip(err, prev)), (delay, err, prev)
        prev = err
    # linear in the delay: 1 us changes the phase margin by omega_c * 1 us (about 2e-3 deg)
    assert prev[0] < 2 * np.degrees(m0.crossover_rad_s * 1e-6)


def test_the_phase_lag_of_the_delay_at_crossover_is_omega_c_times_the_delay():
    lp0, m0 = margins_at(0.0)
    delay = COVENT4["delay"]
    f = delay / DT
    lpd, md = margins_at(delay)
    wc = md.crossover_rad_s
    for w, rel in ((wc / 8, 0.002), (wc / 4, 0.005), (wc, 0.08)):
        th = w * DT
        lag = -np.angle(complex(lpd.discrete()(np.exp(1j * th))) / complex(lp0.discrete()(np.exp(1j * th))))
        # the delay line's linear interpolation (1 - f) + f z^-1, exactly ...
        assert lag == pytest.approx(np.arctan2(f * np.sin(th), 1 - f + f * np.cos(th)), rel=1e-9)
        # ... which is omega * delay up to a relative O((omega dt)^2) (6 % at crossover, omega dt 0.79)
        assert lag == pytest.approx(w * delay, rel=rel)
    # the phase margin drops by about the lag at crossover (the crossover itself moves a little)
    drop = m0.phase_margin_deg - md.phase_margin_deg
    assert drop == pytest.approx(np.degrees(wc * delay), rel=0.2)
    assert abs(wc - m0.crossover_rad_s) < 0.1 * wc


class CommandSequence:
    """An open-loop 'controller': replays a fixed command per loop (batch-first protocol)."""

    def __init__(self, u):
        self.u = np.asarray(u, float)

    def init(self, n):
        return {"t": 0}

    def step(self, state, r, y, active):
        t = state["t"]
        state["t"] += 1
        return self.u[:, t]


@pytest.mark.parametrize("delay_samples", [0.0, 0.1623, 0.5, 1.37])
def test_the_linear_plant_matches_the_nonlinear_simulators_small_signal_step(delay_samples):
    # the Rohrer lung filling at constant valve flow is on its quasi-static rise from the first
    # sample; a small command step on top of it, divided by its size, is the linear step response
    plant = rohrer_plant(delay_samples * DT)
    n, k0 = 60, 10
    op = plant.operating_point(U0, P_RISE)   # a linear compliance: the same at every pressure of the rise
    step = np.zeros(n)
    step[k0:] = 1.0
    lin = np.asarray(control.forced_response(plant.linearize(op, dt=DT), T=np.arange(n) * DT, U=step).outputs).ravel()
    err = {}
    for du in (1e-3, 1e-4):
        u = np.full((2, n), U0)
        u[1, k0:] += du
        res = simulate_closed_loop(plant.lung, CommandSequence(u), np.full((2, n), PEEP), np.zeros((2, n)), DT,
                                   peep=PEEP)
        small = (res.measured[1] - res.measured[0]) / du
        assert np.all(small[:k0] == 0.0)
        err[du] = np.max(np.abs(small - lin)) / np.max(np.abs(lin))
    # what is left is second order in du (the valve's curvature, K2 Q^2): it shrinks tenfold with du
    assert err[1e-4] < 1e-5
    assert err[1e-3] / err[1e-4] == pytest.approx(10.0, rel=0.1)


@pytest.mark.parametrize("delay_samples", [0.0, 0.1623, 1.5])
def test_the_margins_verdict_agrees_with_the_closed_loop_simulation(delay_samples):
    # a linear lung fed by the PID's flow demand (no valve, no clamp): the loop is exactly linear, so
    # it must be stable below the gain margin and diverge above it (below a sample of delay the gain
    # margin sits at the Nyquist frequency, where the resistive feed-through kp R meets -180 deg)
    lung = LungModel.from_chain("single_compartment+sensor_delay", {"R": 20.0, "C": 20.0, "P0": PEEP,
                                                                    "delay": delay_samples * DT})
    plant = Plant(lung)
    lp = LinearPlant.from_plant(plant, U0, P_RISE, DT)
    g = lp.g
    m = margins(loop(KP, KI, 0.0, lp))
    assert m.stable and np.isfinite(m.gain_margin) and m.gain_margin > 1
    n = 4000
    tgt = np.full((1, n), PEEP + 5.0)
    tgt[:, 0] = PEEP
    for scale in (0.97, 1.03):
        k = scale * m.gain_margin
        mk = margins(loop(k * KP, k * KI, 0.0, lp))
        assert mk.stable == (scale < 1)
        pid = PID(kp=k * KP * g, ki=k * KI * g, kd=0.0, dt=DT, u_min=-1e9, u_max=1e9)
        res = simulate_closed_loop(lung, pid, tgt, np.zeros((1, n)), DT, peep=PEEP, actuator=FlowSource())
        assert bool(res.stable.all()) == mk.stable, (delay_samples, scale, mk.max_pole_radius)
        if mk.stable:
            assert abs(res.pressure[0, -1] - (PEEP + 5.0)) < 1e-6
