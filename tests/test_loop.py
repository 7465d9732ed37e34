"""The one closed-loop driver on the one sampled plant: the same conventions on every lung.

The exact backend (linear lung) and the RK4 backend (Rohrer, or any lung forced onto it) must agree
on the per-loop PEEP, the divergence reset and the sample timing; a Rohrer resistance with K2 = 0 *is*
the linear lung, so the two backends are compared trajectory for trajectory.
"""

from dataclasses import dataclass

import numpy as np
import pytest

from ventctl.control.pid import PID
from ventctl.physics.lung import LungModel, SingleCompartment
from ventctl.physics.valve import TanhValve
from ventctl.sim.actuator import Actuator, ValveAndLimb
from ventctl.sim.closed_loop import simulate_closed_loop
from ventctl.sim.delay import DelayLine, shift_delay
from ventctl.sim.openloop import command_driven_batch
from ventctl.sim.plant import SampledPlant
from ventctl.sim.waveform import target_batch

DT = 0.03
R, C, P0 = 10.0, 30.0, 5.0
PEEPS = np.array([5.0, 10.0])
N_STEPS = 150          # 4.5 s: 1 s inspiration, 3.5 s expiration (tau = C (R + r) = 0.45 s)
RTOL_RK4 = 1e-5        # RK4 truncation at |lambda| h <= 0.25


def linear():
    return SingleCompartment(R, C, P0)


def rohrer(k2=8.0):
    return LungModel.from_chain("single_compartment+rohrer_resistance", {"K1": R, "K2": k2, "C": C, "P0": P0})


def breaths(peep=PEEPS, pip=(20.0, 25.0)):
    return target_batch(np.asarray(peep), np.asarray(pip), 1.0, 0.0, N_STEPS, DT)


def pid():
    return PID(kp=2.0, ki=20.0, kd=0.0, dt=DT)


@pytest.mark.parametrize("lung", [linear(), rohrer()], ids=["linear", "rohrer"])
def test_each_loop_rests_at_and_returns_to_its_own_peep(lung):
    tg, uo = breaths()
    res = simulate_closed_loop(lung, pid(), tg, uo, DT, peep=PEEPS)
    assert res.stable.all()
    # the lung starts at rest at its PEEP: the first sample reads it plus the airway drop of the first flow
    q0, k2 = res.flow[:, 0], lung.params.get("K2", 0.0)
    np.testing.assert_allclose(res.pressure[:, 0], PEEPS + R * q0 + k2 * q0 * np.abs(q0), atol=1e-9)
    # after 3.5 s (~8 limb time constants) of expiration every loop is back at its own PEEP
    np.testing.assert_allclose(res.pressure[:, -1], PEEPS, atol=0.01)
    # and it reached its own PIP
    assert np.all(res.pressure[:, 25:33].max(axis=1) > np.array([20.0, 25.0]) - 0.5)


def test_the_rk4_backend_reproduces_the_exact_backend_sample_for_sample():
    """Same timing on both backends: the linear lung (exact), Rohrer with K2 = 0 (RK4) and the linear
    lung forced onto RK4 give the same command, pressure and flow at every sample."""
    tg, uo = breaths()
    ref = simulate_closed_loop(linear(), pid(), tg, uo, DT, peep=PEEPS)
    assert SampledPlant(linear(), DT).backend == "exact" and SampledPlant(rohrer(0.0), DT).backend == "rk4"
    for res in (simulate_closed_loop(rohrer(0.0), pid(), tg, uo, DT, peep=PEEPS),
                simulate_closed_loop(linear(), pid(), tg, uo, DT, peep=PEEPS, backend="rk4")):
        for k in ("pressure", "flow", "u_in", "measured"):
            np.testing.assert_allclose(getattr(res, k), getattr(ref, k), rtol=RTOL_RK4, atol=RTOL_RK4, err_msg=k)


@dataclass(frozen=True)
class FlowValve:
    """A valve whose flow is the command itself, L/s per % (to force a divergence)."""

    def flow(self, u):
        return np.asarray(u, dtype=float)


class Blast:
    """Commands 1e4 % to loop 0 during inspiration (its pressure leaves the divergence limit at once), 0 to loop 1."""

    def init(self, n):
        return None

    def step(self, state, r, y, active):
        return np.where(active & (np.arange(len(r)) == 0), 1e4, 0.0)


@pytest.mark.parametrize("lung", [linear(), rohrer()], ids=["linear", "rohrer"])
def test_a_diverged_loop_is_flagged_and_put_back_to_rest_at_its_peep(lung):
    tg, uo = breaths(peep=(10.0, 5.0))
    res = simulate_closed_loop(lung, Blast(), tg, uo, DT, valve=FlowValve(), peep=np.array([10.0, 5.0]))
    insp = uo[0] < 0.5
    assert res.stable.tolist() == [False, True]
    assert np.all(np.isnan(res.pressure[0, insp]))
    # the first expiratory sample reads the rest state the reset put it in: its own PEEP, not 0, not P0
    first_exp = int(np.argmax(~insp))
    assert res.pressure[0, first_exp] == pytest.approx(10.0, abs=1e-9)
    assert np.all(np.isfinite(res.pressure[0, ~insp]))
    # the other loop never left rest
    np.testing.assert_allclose(res.pressure[1], 5.0, atol=1e-9)


@pytest.mark.parametrize("lung", [linear(), rohrer()], ids=["linear", "rohrer"])
def test_a_closed_loop_recording_replays_exactly_open_loop(lung):
    """Closed and open loop share the plant and its timing: the recorded command, replayed through the
    same valve from the same rest state, gives the recorded pressure."""
    tg, uo = breaths()
    res = simulate_closed_loop(lung, pid(), tg, uo, DT, peep=PEEPS)
    for i, peep in enumerate(PEEPS):
        y = command_driven_batch(lung, TanhValve().flow(res.u_in[i:i + 1]), uo[i:i + 1], None, DT, peep,
                                 x0=lung.state_at_pressure(np.array([peep])))
        np.testing.assert_allclose(y[0], res.pressure[i], atol=1e-9)


def test_the_sensor_delay_shifts_what_the_controller_sees_on_either_backend():
    delayed = {b: simulate_closed_loop(linear() + "sensor_delay", pid(), *breaths(), DT, peep=PEEPS, backend=b)
               for b in ("exact", "rk4")}
    lung = linear() + "sensor_delay"
    for res in delayed.values():
        np.testing.assert_allclose(res.measured, shift_delay(res.pressure, lung.delay, DT), atol=1e-12)
    np.testing.assert_allclose(delayed["rk4"].pressure, delayed["exact"].pressure, rtol=RTOL_RK4, atol=RTOL_RK4)


@pytest.mark.parametrize("delay", [0.0, 0.03, 0.075, 0.2])
def test_the_delay_line_equals_the_array_shift(delay):
    y = np.random.default_rng(1).normal(size=(3, 40))
    line = DelayLine(delay, DT)
    stepped = np.stack([line.push(y[:, t]) for t in range(y.shape[1])], axis=1)
    np.testing.assert_allclose(stepped, shift_delay(y, delay, DT), atol=1e-15)
    n = int(round(delay / DT))
    if abs(delay / DT - n) < 1e-9 and n > 0:
        np.testing.assert_array_equal(stepped[:, n:], y[:, :-n])


@dataclass(frozen=True)
class HalfOpenLimb:
    """A pluggable actuator: the exhale conductance is a command (here half the limb's) times g_max."""

    r_exhale: float
    peep: np.ndarray
    opening: float = 0.5

    @property
    def g_max(self):
        return 1.0 / self.r_exhale

    def init(self, n):
        return {"calls": 0}

    def inputs(self, state, u_in, u_out, p):
        state["calls"] += 1
        return TanhValve().flow(u_in), self.opening * u_out * self.g_max, self.peep


@pytest.mark.parametrize("lung", [linear(), rohrer()], ids=["linear", "rohrer"])
def test_a_pluggable_actuator_with_a_proportional_exhale_conductance(lung):
    """Half the conductance of a limb is the limb of twice the resistance."""
    tg, uo = breaths()
    act = HalfOpenLimb(5.0, PEEPS)
    assert isinstance(act, Actuator)
    a = simulate_closed_loop(lung, pid(), tg, uo, DT, peep=PEEPS, actuator=act)
    b = simulate_closed_loop(lung, pid(), tg, uo, DT, peep=PEEPS, r_exhale=10.0)
    np.testing.assert_allclose(a.pressure, b.pressure, atol=1e-9)
    np.testing.assert_allclose(a.flow, b.flow, atol=1e-9)


def test_the_exact_step_solves_the_exhale_loop():
    """Q = q_valve - g (P - p_ref) and P = P0 + V/C + R Q hold at every sample, for any per-loop g."""
    plant = SampledPlant(linear(), DT, ValveAndLimb())
    rng = np.random.default_rng(0)
    p_rest = rng.uniform(5, 30, 50)
    x = plant.rest_state(p_rest)
    qv, g, pref = rng.uniform(0, 1.5, 50), rng.uniform(0, 0.5, 50), rng.uniform(0, 10, 50)
    x1, p, q = plant.step(x, qv, g, pref)
    np.testing.assert_allclose(q, qv - g * (p - pref), atol=1e-12)
    np.testing.assert_allclose(p, p_rest + R * q, atol=1e-12)
    # a single compartment integrates the held flow exactly: V1 = V0 + Q dt
    np.testing.assert_allclose(plant.lung_states(x1)[:, 0] - plant.lung_states(x)[:, 0], q * DT, atol=1e-12)


def test_closed_loop_result_as_a_python_control_time_response():
    tg, uo = breaths()
    res = simulate_closed_loop(linear(), pid(), tg, uo, DT, peep=PEEPS)
    resp = res.to_response()
    assert resp.output_labels == ["pressure", "measured", "flow", "u_in"]
    assert resp.input_labels == ["target", "u_out"]
    assert resp.ntraces == 2
    np.testing.assert_allclose(resp.time, np.arange(N_STEPS) * DT)
    np.testing.assert_array_equal(resp.outputs[0], res.pressure)
    np.testing.assert_array_equal(resp.outputs[3], res.u_in)
    np.testing.assert_array_equal(resp.inputs[0], tg)
    pd = pytest.importorskip("pandas")
    df = resp.to_pandas()
    assert isinstance(df, pd.DataFrame) and len(df) == 2 * N_STEPS
    assert {"time", "trace", "pressure", "flow", "u_in", "target"} <= set(df.columns)
    np.testing.assert_allclose(df[df["trace"] == "loop1"]["pressure"].to_numpy(), res.pressure[1])
