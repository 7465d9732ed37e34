"""The twin's closed-loop free run through ventctl's one driver: the protocol a real ventilator's
controller and valves need (always-on loop, exhale command carried to the actuator), the blower's
supply droop, and the free run against the real recordings."""

import numpy as np
import pytest

from ventctl.control.respiraworks import RespiraWorksPI
from ventctl.physics.actuators import ExhalePinchValve, InhalePinchValve, VentilatorActuators
from ventctl.physics.lung import LungModel
from ventctl.sim.closed_loop import simulate_closed_loop
from ventctl.twin.actuators import ValveData, fit_valve

from _cli import run as _run, one_line_exit_2

DT = 0.01
INHALE = InhalePinchValve(knots=(0.05, 0.5, 1.0), opening=(0.01, 0.08, 0.2), supply_cmh2o=50.0, tau_s=0.015,
                          delay_steps=2)
EXHALE = ExhalePinchValve(knots=(0.05, 0.3, 0.6), opening=(0.05, 0.1, 0.17), exponent=0.5, tau_s=0.01,
                          delay_steps=2)
LUNG = LungModel("single_compartment", (), {"R": 10.0, "C": 20.0})


def _breaths(pip, peep, n_breaths=4, period_s=3.0, ti_s=1.0):
    t = np.arange(int(n_breaths * period_s / DT)) * DT
    insp = (t % period_s) < ti_s
    return np.where(insp, pip, peep)[None, :], (~insp).astype(float)[None, :]


def test_supply_droop_solves_the_implicit_fan_curve_and_vanishes_at_zero():
    droopy = InhalePinchValve(knots=INHALE.knots, opening=INHALE.opening, supply_cmh2o=50.0, supply_droop=8.0)
    u, p = np.linspace(0.05, 1, 20), np.linspace(0, 45, 20)
    q = droopy.flow(u, p)
    # q = g sqrt(P0 - R_b q - P): the flow is what the drooped supply drives through the opening
    np.testing.assert_allclose(q, droopy.g(u) * np.sqrt(50.0 - 8.0 * q - p), rtol=1e-12)
    assert np.all(q < INHALE.flow(u, p))
    np.testing.assert_allclose(InhalePinchValve(knots=INHALE.knots, opening=INHALE.opening, supply_cmh2o=50.0,
                                                supply_droop=0.0).flow(u, p), INHALE.flow(u, p))


def test_the_plant_protocol_gives_the_valves_flows():
    act = VentilatorActuators(INHALE, EXHALE, dt=DT)
    s1, s2 = act.init(3), act.init(3)
    rng = np.random.default_rng(0)
    for _ in range(20):
        u_in, u_ex, p = rng.uniform(0.05, 1, 3), rng.uniform(0.05, 0.6, 3), rng.uniform(1, 40, 3)
        q_in, q_ex = act.step(s1, u_in, u_ex, p)
        qv, g, p_ref = act.inputs(s2, 100 * u_in, u_ex, p)   # inhale in %, as a controller returns it
        np.testing.assert_allclose(qv, q_in)
        np.testing.assert_allclose(g * (p - p_ref), q_ex)     # chord conductance to atmosphere
    assert act.g_max >= float(np.max(EXHALE.conductance(0.6, np.linspace(0, 50, 100))))
    d = act.for_driver()
    assert (d.inhale.delay_steps, d.exhale.delay_steps) == (1, 1)
    assert act.for_driver(5).inhale.delay_steps == 0
    s0 = act.for_driver(5).init(3)                           # no delay line: the command acts at once
    qv, _, _ = act.for_driver(5).inputs(s0, np.full(3, 100.0), np.full(3, 0.05), np.full(3, 5.0))
    assert np.all(qv > INHALE.flow(0.0, 5.0))


def test_the_recorded_controller_regulates_pip_and_peep_through_the_driver():
    """The always-on PI with integral action reaches both levels of a square set point (no steady
    error) and the driver hands its exhale command to the exhale valve (recorded in u_out)."""
    target, u_out = _breaths(25.0, 5.0, n_breaths=3, period_s=6.0, ti_s=3.0)
    ctl = RespiraWorksPI.for_settings(25.0, 5.0)
    act = VentilatorActuators(INHALE, EXHALE, dt=DT).for_driver()
    res = simulate_closed_loop(LUNG, ctl, target, u_out, DT, actuator=act)
    assert res.stable.all()
    p = res.pressure[0]
    k = int(6.0 / DT)
    assert p[2 * k + int(2.9 / DT)] == pytest.approx(25.0, abs=0.3)   # end of the third plateau
    assert p[3 * k - 2] == pytest.approx(5.0, abs=0.3)                # end of its expiration: PEEP
    out = res.u_in[0] / 100 - ctl.mapping.inhale_offset
    unclamped = (res.u_in[0] > 5.01) & (res.u_in[0] < 99.99)
    np.testing.assert_allclose(res.u_out[0][unclamped], ctl.mapping.exhale(out)[unclamped], atol=1e-12)
    # a phase-driven controller still gets the phase as u_out
    from ventctl.control.pid import PID

    r2 = simulate_closed_loop(LUNG, PID(kp=1.0, ki=10.0, kd=0.0, dt=DT), target, u_out, DT)
    np.testing.assert_array_equal(r2.u_out, u_out)


def test_droop_is_recovered_from_synthetic_data():
    """SYNTHETIC: flows made with a known droop R_b = 6 cmH2O/(L/s); the fit finds it."""
    from ventctl.twin.actuators import INHALE_KNOTS

    k = np.array(INHALE_KNOTS)
    truth = InhalePinchValve(knots=INHALE_KNOTS, opening=tuple(0.01 + 0.29 * k ** 2), supply_cmh2o=60.0,
                             supply_droop=6.0, tau_s=0.015, delay_steps=2)
    rng = np.random.default_rng(3)
    data = []
    for seed in range(2):
        m = 1200
        t = np.arange(m) * DT
        u_in = np.clip(0.5 + 0.45 * np.sin(2 * np.pi * t / 2.0 + seed) + rng.normal(0, 0.03, m), 0.05, 1.0)
        p = 5 + 30 * (0.5 + 0.5 * np.sin(2 * np.pi * t / 1.3 + 2 * seed))
        q = truth.flow_sequence(u_in, p, DT) + rng.normal(0, 0.005, m)
        data.append(ValveData(f"synthetic-{seed}", DT, u_in, 0.6 - 0.55 * u_in, p, q, np.zeros(m)))
    f = fit_valve("inhale", data, delays=(2,), hysteresis=False, with_stderr=False)
    assert f.params["supply_droop"] == pytest.approx(6.0, rel=0.2)  # P_0 and R_b share a shallow valley
    assert f.params["supply_cmh2o"] == pytest.approx(60.0, rel=0.05)
    stiff = fit_valve("inhale", data, delays=(2,), hysteresis=False, droop=False, with_stderr=False)
    assert stiff.mae > f.mae  # a stiff supply cannot follow the droop (its curve absorbs most of it)


# --------------------------------------------------------------------------- real recordings
CONTROL = "2020-07-01-Control-Tests-AIR"
#: the two recordings predicted here; the valves are fitted on the other six (cross-validated)
HELD_OUT = (4, 7)


@pytest.fixture(scope="module")
def held_out_twin(respiraworks):
    """A twin of tests 4 and 7 whose valves never saw them: fitted on the six other tests; each lung
    identified on its recording's first three breaths and refined on their closed-loop free run with
    those valves, as ``fit_twin`` does (the later breaths are scored)."""
    from ventctl.io import read_replay
    from ventctl.twin.model import Twin, identify_lung
    from ventctl.twin.refine import refine_lung

    reps = {n: read_replay(respiraworks / CONTROL / f"covent_pc_{n}.dat") for n in range(1, 9)}
    data = [ValveData.from_replay(reps[n]) for n in reps if n not in HELD_OUT]
    valves = {k: fit_valve(k, data, delays=(2,), hysteresis=False, with_stderr=False).valve for k in ("inhale", "exhale")}
    act = VentilatorActuators(dt=DT, **valves)
    lungs = [refine_lung(identify_lung(reps[n]), reps[n], act)[0] for n in HELD_OUT]
    return Twin(lungs=lungs, actuators=act), {n: reps[n] for n in HELD_OUT}


@pytest.fixture(scope="module")
def predictions(held_out_twin):
    from ventctl.twin.predict import predict

    twin, reps = held_out_twin
    return {n: predict(twin, r) for n, r in reps.items()}


def test_free_run_uses_only_the_set_point(held_out_twin):
    """Changing the recorded pressure and commands does not change the free run (at a given sensor
    noise: by default its level is estimated from the recorded pressure)."""
    from ventctl.twin.predict import free_run

    twin, reps = held_out_twin
    r = reps[7]
    cols = {k: v * 0 + 0.5 for k, v in r.extra_columns.items()}
    a = free_run(twin, r, noise_std=0.1).pressure
    b = free_run(twin, r.with_(pressure=r.pressure * 0 + 20.0, extra_columns=cols), noise_std=0.1).pressure
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("test", HELD_OUT)
def test_free_run_pressure_mae_target(predictions, test):
    assert predictions[test].comparison["summary"]["pressure_mae"] <= 1.5


@pytest.mark.parametrize("test", HELD_OUT)
def test_free_run_overshoot_target(predictions, test):
    assert predictions[test].comparison["summary"]["overshoot_error_pts"] <= 5.0


def test_test_7_lung_keeps_its_identified_structure(held_out_twin):
    """Test 7's lung is viscoelastic + asymmetric_resistance (the second, airway-resistance step of
    identify_lung); the closed-loop refinement moves its parameters, not its structure."""
    twin, reps = held_out_twin
    e = twin.lung(reps[7].path)
    assert e.model.effect_names == ("viscoelastic", "asymmetric_resistance")
    assert set(e.refinement["free"]) == set(e.model.params) - {"P0"}


@pytest.mark.parametrize("test", HELD_OUT)
def test_free_run_rise_time_target(predictions, test):
    """Within 2 samples on both held-out tests with the refined lungs (flow-driven lungs: 6.1 samples
    on test 4, docs/twin.md section 5)."""
    assert predictions[test].comparison["summary"]["rise_time_error_samples"] <= 2.0


def test_quiet_recordings_are_predicted_quiet(predictions):
    for p in predictions.values():
        s = p.comparison["summary"]
        assert abs(s["ring_crossings_predicted"] - s["ring_crossings_recorded"]) <= 3


# --------------------------------------------------------------------------- ventctl twin predict
def test_predict_bad_inputs_exit_2_with_one_line(respiraworks, tmp_path, capsys):
    f = str(respiraworks / CONTROL / "covent_pc_7.dat")
    one_line_exit_2(*_run(capsys, "twin", "predict", str(tmp_path / "none.yaml"), f), "none.yaml")
    (tmp_path / "bad.yaml").write_text("name: not a twin\n")
    one_line_exit_2(*_run(capsys, "twin", "predict", str(tmp_path / "bad.yaml"), f), "not a ventctl twin")


def test_predict_json_contract_and_unknown_recording(held_out_twin, respiraworks, tmp_path, capsys):
    import json

    from ventctl.twin.model import write_twin

    twin, _ = held_out_twin
    path = write_twin(twin, tmp_path / "twin.yaml")
    one_line_exit_2(*_run(capsys, "twin", "predict", str(path), str(respiraworks / CONTROL / "covent_pc_1.dat")),
                    "no lung for")
    one_line_exit_2(*_run(capsys, "twin", "predict", str(path), str(tmp_path / "nope.dat")), "nope.dat")
    code, out, err = _run(capsys, "twin", "predict", str(path), str(respiraworks / CONTROL / "covent_pc_7.dat"),
                          "--json")
    assert code == 0, err
    d = json.loads(out)
    keys = {"overshoot", "rise_time", "ring_crossings", "plateau_ptp", "peep_error"}
    assert d["breaths"] and all(set(b["recorded"]) == keys == set(b["predicted"]) for b in d["breaths"])
    assert {"pressure_mae", "overshoot_error_pts", "rise_time_error_s", "ring_crossings_recorded",
            "ring_crossings_predicted"} <= set(d["summary"])
    assert d["summary"]["pressure_mae"] <= 1.5


@pytest.fixture(scope="module")
def redesigned(held_out_twin, tmp_path_factory):
    """The firmware's and the re-tuned gains' predicted metrics, through the design factory on each
    held-out test's twin (its lung, the valves fitted without it, the recording's own breath as the
    target): ``{test: (firmware, re-tuned)}``."""
    from test_twin_psol import REDESIGN

    from ventctl.twin.model import write_twin
    from ventctl.twin.redesign import case_design, predicted_metrics

    twin, reps = held_out_twin
    path = write_twin(twin, tmp_path_factory.mktemp("twin") / "twin.yaml")
    out = {}
    for n, r in reps.items():
        d = case_design(path, r)
        assert d.lung == twin.lung(r.path).model and d.actuator.inhale == twin.actuators.inhale
        out[n] = predicted_metrics(d, [d.controller.kp, REDESIGN[0]], [float(np.mean(d.controller.ki)), REDESIGN[1]])
    return out


def test_redesigned_gains_on_the_air_twins(redesigned):
    """The re-tuned gains on the held-out twins: no ringing, overshoot <= 10 %, and 90 % of the span
    reached within the design's inspiration. The breath metrics take the phases from the set point
    (the law's result carries the exhale command in u_out): the firmware's integral action holds PEEP
    at the end of expiration."""
    for n, (firmware, new) in redesigned.items():
        assert abs(firmware["peep_error"]) <= 0.3, (n, firmware)
        assert new["overshoot"] <= 10.0 and new["ring_crossings"] <= 1, (n, new)
        assert np.isfinite(new["rise_time"]) and new["rise_time"] < 1.0, (n, new)


def test_redesigned_gains_trade_rise_time_for_damping(redesigned):
    """A twentieth of the firmware's integral gain (ki 1 against 20 /(kPa s)) with more proportional
    gain: the rise is slower than the firmware's on both held-out twins (docs/twin.md section 7)."""
    for n, (firmware, new) in redesigned.items():
        assert new["rise_time"] > firmware["rise_time"] + DT, (n, new, firmware)


def test_the_admissibility_rule_and_the_choice_on_a_subset():
    """A candidate that never reaches 90 % (no rise time) has no overshoot and no ringing, and is still
    not admissible; the choice is the fastest admissible one on the designs named, so leaving a
    design out can only widen the admissible set."""
    from ventctl.twin.redesign import admissible, choose

    quiet = {"overshoot": 0.0, "ring_crossings": 0, "rise_time": np.nan}
    assert not admissible(quiet)
    assert admissible({"overshoot": 10.0, "ring_crossings": 1, "rise_time": 0.4})
    assert not admissible({"overshoot": 10.01, "ring_crossings": 0, "rise_time": 0.1})

    def cand(kp, a, b):
        return {"kp_per_kpa": kp, "ki_per_kpa_s": 1.0, "metrics": {"a": a, "b": b}}
    ok = {"overshoot": 5.0, "ring_crossings": 0, "rise_time": 0.3}
    fast = {"overshoot": 5.0, "ring_crossings": 0, "rise_time": 0.1}
    ringing = {"overshoot": 60.0, "ring_crossings": 14, "rise_time": 0.05}
    cands = [cand(0.1, ok, ok), cand(0.2, fast, ringing), cand(0.3, quiet, fast)]
    assert choose(cands)["kp_per_kpa"] == 0.1
    assert choose(cands, names=["a"])["kp_per_kpa"] == 0.2
    assert choose(cands[1:]) is None
