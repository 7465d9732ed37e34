"""Issue 2's first vertical slice: synthetic replays from a known lung, the single-compartment fit,
and the open-loop test."""

import numpy as np
import pytest

from ventctl.identify.fit import fit_single_compartment
from ventctl.physics.lung import SingleCompartment
from ventctl.sim.openloop import simulate_command_driven, simulate_flow_driven
from ventctl.synth import SynthConfig, synthesize

SETTINGS = [(5, 10), (5, 50), (20, 20), (50, 10), (50, 50)]


@pytest.mark.parametrize("R,C", SETTINGS)
def test_fit_recovers_known_lung_within_2_percent(R, C):
    replay = synthesize(SynthConfig(R=R, C=C, seed=7))
    fit = fit_single_compartment(replay)
    assert fit.params["R"] == pytest.approx(R, rel=0.02)
    assert fit.params["C"] == pytest.approx(C, rel=0.02)
    assert fit.params["P0"] == pytest.approx(replay.meta.PEEP, abs=0.1)


@pytest.mark.parametrize("R,C", SETTINGS)
def test_open_loop_mae_of_fitted_model_is_at_noise_level(R, C):
    noise = 0.1  # cmH2O
    replay = synthesize(SynthConfig(R=R, C=C, seed=3, pressure_noise=noise))
    fit = fit_single_compartment(replay)
    res = simulate_command_driven(fit.model, replay)
    floor = noise * np.sqrt(2 / np.pi)  # E|N(0, sigma)|
    assert res.mode == "command"
    assert res.mae < 1.25 * floor
    assert res.mae > 0.75 * floor  # the comparison is with noisy data: it cannot beat the noise


def test_true_model_replays_noise_free_recording_exactly():
    replay = synthesize(SynthConfig(R=20, C=20, seed=1, pressure_noise=0.0, flow_noise=0.0))
    lung = SingleCompartment(R=20, C=20, P0=replay.meta.PEEP)
    cmd = simulate_command_driven(lung, replay)
    flow = simulate_flow_driven(lung, replay)
    # only the recording's rounding to sensor resolution remains
    assert cmd.mae < 2e-3 and flow.mae < 2e-3


def test_wrong_model_is_visibly_wrong():
    replay = synthesize(SynthConfig(R=20, C=20, seed=1))
    good = simulate_command_driven(SingleCompartment(R=20, C=20, P0=5), replay)
    bad = simulate_command_driven(SingleCompartment(R=20, C=10, P0=5), replay)
    assert bad.mae > 5 * good.mae


def test_synth_is_deterministic_and_seed_dependent():
    a = synthesize(SynthConfig(R=5, C=20, seed=11))
    b = synthesize(SynthConfig(R=5, C=20, seed=11))
    c = synthesize(SynthConfig(R=5, C=20, seed=12))
    assert np.array_equal(a.pressure, b.pressure) and np.array_equal(a.u_in, b.u_in)
    assert not np.array_equal(a.pressure, c.pressure)


def test_single_compartment_step_response_is_analytic():
    """Flow step Q0 into P = R Q + V/C: P(t) - P0 = R Q0 + Q0 t / C, exactly (ramp plus jump)."""
    import control

    R, C, Q0 = 20.0, 20.0, 0.5
    lung = SingleCompartment(R=R, C=C)
    t = np.linspace(0, 2, 201)
    resp = control.forced_response(lung.to_ss(), T=t, U=Q0 * np.ones_like(t))
    analytic = R * Q0 + Q0 * t / (C / 1000.0)
    np.testing.assert_allclose(resp.outputs, analytic, rtol=0, atol=1e-9)
    # the transfer function is R + 1/(C s)
    s = 2j
    assert lung.to_tf()(s) == pytest.approx(R + 1 / (C / 1000 * s), rel=1e-12)


def test_open_loop_replay_as_a_time_response():
    replay = synthesize(SynthConfig(R=15.0, C=25.0, seed=2))
    res = simulate_command_driven(SingleCompartment(15.0, 25.0, replay.meta.PEEP), replay)
    resp = res.to_response()
    assert resp.output_labels == ["pressure", "measured"] and resp.input_labels == ["u_in", "u_out"]
    np.testing.assert_allclose(resp.time, replay.time)
    np.testing.assert_array_equal(resp.outputs[0], res.pressure)
    np.testing.assert_array_equal(resp.outputs[1], replay.pressure)
    np.testing.assert_array_equal(resp.inputs[0], replay.u_in)
    flow = simulate_flow_driven(SingleCompartment(15.0, 25.0, replay.meta.PEEP), replay).to_response()
    assert flow.input_labels == ["flow"]
    np.testing.assert_array_equal(flow.inputs[0], replay.flow_or_derived())
