"""Each effect's model, fitted to flow-driven data synthesised from it (with sensor noise), recovers its
parameters within 10 % (the general fit, :func:`ventctl.identify.fit.fit`, which absorbed the physics
issue's quick fit)."""

import numpy as np
import pytest

from ventctl.physics.lung import LungModel
from ventctl.identify.fit import fit
from ventctl.replay import Replay, ReplayMeta
from ventctl.sim.openloop import batch_breaths, flow_driven_batch

DT = 0.01
NOISE_CMH2O = 0.02
N_BREATHS = 5
BREATH_S = 2.0


def excitation_flow(rng, n_breaths=N_BREATHS):
    """Flow (L/s) of breaths with random amplitude: pause, fast-edged square inspiration, pause,
    exhalation returning the volume, pause. Breaths start and end at zero flow."""
    n = int(BREATH_S / DT)
    k = np.arange(n)
    out = []
    for _ in range(n_breaths):
        a = rng.uniform(0.3, 0.8)
        insp = np.clip((k - 5) / 3.0, 0, 1) * np.clip((95 - k) / 3.0, 0, 1)   # 30 ms edges
        exh = np.clip((k - 120) / 3.0, 0, 1) * np.clip((180 - k) / 3.0, 0, 1)
        q = a * insp - a * insp.sum() / exh.sum() * exh
        out.append(q)
    return np.concatenate(out)


def synth(model, seed=0, noise=NOISE_CMH2O):
    """A flow-driven replay synthesised from ``model``, with Gaussian pressure noise (sd ``noise``, cmH2O)."""
    rng = np.random.default_rng(seed)
    q = excitation_flow(rng)
    n = q.size
    bid = np.arange(n) // int(BREATH_S / DT)
    r = Replay(time=np.arange(n) * DT, pressure=np.full(n, model.P0), meta=ReplayMeta(dt=DT), flow=q, breath_id=bid)
    idx, valid = batch_breaths(r)
    # the replay's flow samples are instantaneous (its default flow_sampling): joined linearly
    y = flow_driven_batch(model, q[idx], np.full(idx.shape[0], model.P0), DT, sampling=r.flow_sampling)
    p = np.empty(n)
    p[idx[valid]] = y[valid]
    return r.with_(pressure=p + rng.normal(0, noise, n))


CASES = {
    "rohrer_resistance": {"K1": 6.0, "K2": 20.0, "C": 20.0, "P0": 5.0},
    "nonlinear_elastance": {"R": 15.0, "C": 25.0, "E2": 40.0, "P0": 5.0},
    "inertance": {"R": 10.0, "C": 20.0, "I": 0.05, "P0": 5.0},
    "viscoelastic": {"R": 8.0, "C": 20.0, "R2": 30.0, "C2": 10.0, "P0": 5.0},
    "circuit_compliance": {"R": 20.0, "C": 20.0, "Ct": 4.0, "P0": 5.0},
    "leak": {"R": 15.0, "C": 30.0, "G": 0.015, "P0": 5.0},
    "sensor_delay": {"R": 20.0, "C": 20.0, "delay": 0.06, "P0": 5.0},
}


@pytest.mark.parametrize("effect", list(CASES))
def test_fit_recovers_the_parameters_of_each_effect(effect):
    truth = LungModel.from_chain(f"single_compartment+{effect}", CASES[effect])
    data = synth(truth, seed=len(effect))
    # start every parameter 25-35 % away from the truth (P0 from the first measured pressure)
    start = {k: v * (1.3 if i % 2 else 0.7) for i, (k, v) in enumerate(truth.params.items()) if k != "P0"}
    start["P0"] = float(data.pressure[0])
    result = fit(truth.with_params(**start), data)
    for name, value in truth.params.items():
        if name == "P0":
            continue                  # not fitted: P0 cancels with the per-breath rest start
        assert result.model.params[name] == pytest.approx(value, rel=0.10), (name, dict(result.model.params))
    assert result.rmse < 2 * NOISE_CMH2O


def test_fit_started_at_Ct_1_reaches_a_true_Ct_of_0_03():
    """RK4 sub-steps follow the current parameters at every evaluation: started at Ct = 1 mL/cmH2O (4
    sub-steps per sample), the fit reaches Ct = 0.03 (32 sub-steps); with the step count frozen at the
    start the simulation blew up on the way (issue 12)."""
    truth = LungModel.from_chain("single_compartment+circuit_compliance", {"R": 50.0, "C": 20.0, "Ct": 0.03, "P0": 5.0})
    data = synth(truth, seed=3, noise=0.002)
    result = fit(truth.with_params(Ct=1.0, R=40.0, C=25.0), data)
    assert result.params["Ct"] == pytest.approx(0.03, rel=0.10), result.params
    assert result.params["R"] == pytest.approx(50.0, rel=0.02)
    assert result.rmse < 1.5 * 0.002


def test_inertance_in_closed_loop_data_uses_the_same_flow_derivative():
    """The closed-loop simulator differentiates the flow backwards; the fit uses the same convention
    (:func:`ventctl.physics.lung.flow_derivative`), so I = 0.1 is recovered (it came out as 0.038 when
    the fit used np.gradient)."""
    from ventctl.synth import SynthConfig, synthesize

    r = synthesize(SynthConfig(R=20, C=20, dt=0.01, breaths=6, seed=3, effects=("inertance",),
                               effect_params={"I": 0.1}, pressure_noise=0.02, flow_noise=0.0))
    assert fit("single_compartment+inertance", r).params["I"] == pytest.approx(0.1, rel=0.10)
