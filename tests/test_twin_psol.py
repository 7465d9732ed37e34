"""The PSOL (oxygen) ventilator of UFlow-Performance as a twin: commands reconstructed from the
recorded error, the PSOL identified from command -> flow on the other tests, and the ringing of
test 7 (R50/C10) predicted by the closed-loop free run while test 1 stays quiet (real data)."""

import numpy as np
import pytest

from ventctl.twin.actuators import ValveData, fit_valve

UFLOW = "2020-07-31-UFlow-Performance"
CONTROL = "2020-07-01-Control-Tests-AIR"
PREDICTED = (1, 7)
#: the issue's tolerance on the ring crossings per breath
CROSSINGS_TOLERANCE = 3


@pytest.fixture(scope="module")
def runs(respiraworks):
    from ventctl.io import read_replay
    from ventctl.twin.psol import predict_psol, psol_twin

    air = [ValveData.from_replay(read_replay(respiraworks / CONTROL / f"covent_pc_{n}.dat")) for n in (1, 4, 7)]
    exhale = fit_valve("exhale", air, delays=(2,), hysteresis=False, with_stderr=False).valve
    reps = {n: read_replay(respiraworks / UFLOW / f"covent_pc_{n}.dat") for n in range(1, 9)}
    others = [reps[n] for n in reps if n not in PREDICTED]   # the PSOL never sees tests 1 and 7
    out = {}
    for n in PREDICTED:
        tw = psol_twin(reps[n], others, exhale)
        out[n] = (tw, predict_psol(tw, reps[n]).comparison)
    return out


def test_the_psol_is_a_choked_valve(runs):
    tw, _ = runs[7]
    psol = tw.actuators.inhale
    # fed from the oxygen regulator: the flow hardly depends on the circuit pressure
    assert psol.flow(1.0, 40.0) / psol.flow(1.0, 5.0) > 0.9
    assert np.all(np.diff(psol.g(np.linspace(0.05, 1, 20))) >= 0)


def test_ringing_test_is_predicted_to_ring(runs):
    s = runs[7][1]["summary"]
    assert s["ring_crossings_recorded"] >= 10
    assert abs(s["ring_crossings_predicted"] - s["ring_crossings_recorded"]) <= CROSSINGS_TOLERANCE
    ptp = [b["predicted"]["plateau_ptp"] for b in runs[7][1]["breaths"]]
    assert np.mean(ptp) > 15.0   # a ring, not noise


def test_quiet_test_is_predicted_quiet(runs):
    s = runs[1][1]["summary"]
    assert s["ring_crossings_recorded"] <= 1 and s["ring_crossings_predicted"] <= 1


#: the re-tuned RespiraWorks PI gains (1/kPa, 1/(kPa s)) that ventctl.twin.redesign.retune picks on the
#: twins of the eight Control-Tests and UFlow tests 1 and 7 (docs/twin.md, section 7)
REDESIGN = (0.35, 1.0)


@pytest.mark.parametrize("test", PREDICTED)
def test_redesigned_gains_remove_the_ringing_with_overshoot_within_10_percent(runs, respiraworks, test, tmp_path):
    """Through the design factory: the PSOL twin written as a twin file is the plant of a design spec
    whose target is the recording's breath; the firmware's gains ring there, the re-tuned ones do not."""
    from ventctl.control.respiraworks import KI_PSOL, KP_PER_KPA, PSOL_MAPPING
    from ventctl.io import read_replay
    from ventctl.twin.model import write_twin
    from ventctl.twin.redesign import case_design, predicted_metrics

    tw, _ = runs[test]
    r = read_replay(respiraworks / UFLOW / f"covent_pc_{test}.dat")
    d = case_design(write_twin(tw.to_twin(), tmp_path / "twin.yaml"), r, gains=(KP_PER_KPA, KI_PSOL))
    assert d.controller.mapping == PSOL_MAPPING and np.allclose([d.controller.kp, d.controller.ki], [KP_PER_KPA, KI_PSOL])
    recorded_gains, new = predicted_metrics(d, [KP_PER_KPA, REDESIGN[0]], [KI_PSOL, REDESIGN[1]])
    assert new["ring_crossings"] <= 1 and new["overshoot"] <= 10.0
    if test == 7:  # the recorded gains ring on the same twin (noise-free here)
        assert recorded_gains["ring_crossings"] >= 10
