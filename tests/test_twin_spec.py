"""A fitted twin as a design spec's plant (``plant: {twin: twin.yaml}``): the design factory runs the
firmware's PI law on the twin's lung and valves through the one closed-loop driver; bad twin files
are one line and exit 2 before any work. The twin here is synthetic (a linear lung and valves of the
identified kind with round numbers, labelled synthetic), so the tests run without the real data."""

import dataclasses

import numpy as np
import pytest

from ventctl.cli import main
from ventctl.control.respiraworks import KP_PER_KPA, RespiraWorksPI, scheduled_ki
from ventctl.design import build_design, simulate
from ventctl.errors import SpecError
from ventctl.metrics import breath_metrics, closed_loop_metrics
from ventctl.physics.actuators import ExhalePinchValve, InhalePinchValve, VentilatorActuators
from ventctl.physics.lung import LungModel
from ventctl.sim.closed_loop import simulate_closed_loop
from ventctl.spec import load_spec
from ventctl.twin.model import LungEntry, Twin, write_twin
from ventctl.units import CMH2O_PER_KPA

INHALE = InhalePinchValve(knots=(0.05, 0.5, 1.0), opening=(0.01, 0.08, 0.2), supply_cmh2o=50.0, tau_s=0.015,
                          delay_steps=2)
EXHALE = ExhalePinchValve(knots=(0.05, 0.3, 0.6), opening=(0.05, 0.1, 0.17), exponent=0.5, tau_s=0.01,
                          delay_steps=2)
PEEP, PIP = 5.0, 25.0


def _lung(leak: float = 0.0) -> LungModel:
    p = {"R": 10.0, "C": 20.0, "P0": PEEP}
    return LungModel("single_compartment", ("leak",), {**p, "G": leak}) if leak else LungModel(
        "single_compartment", (), p)


@pytest.fixture()
def twin_file(tmp_path):
    lungs = [LungEntry(file=f"synthetic_{k}.dat", model=_lung(leak), labels={"covent_test": str(k)}, mae=0.0,
                       breaths_fitted=3, diagnosis="synthetic", pip=PIP, peep=PEEP)
             for k, leak in ((1, 0.0), (2, 0.01))]
    return write_twin(Twin(lungs=lungs, actuators=VentilatorActuators(INHALE, EXHALE, dt=0.01)),
                      tmp_path / "twin.yaml")


def _spec(tmp_path, body: str, name: str = "design.yaml"):
    p = tmp_path / name
    p.write_text("name: on-the-twin\n" + body + f"\ntarget: {{peep: {PEEP}, pip: {PIP}, ti: 1.0, rr: 20, breaths: 2}}\n")
    return p


def test_the_factory_runs_the_firmware_law_on_the_twin_through_the_one_driver(twin_file, tmp_path):
    d = build_design(_spec(tmp_path, "plant: {twin: twin.yaml, recording: 2}\ncontroller: {type: respiraworks_pi}"))
    assert d.spec.dt == 0.01                                  # the twin's sample period, not the spec default
    assert d.lung == _lung(0.01) and d.actuator.inhale == INHALE
    assert isinstance(d.controller, RespiraWorksPI)
    np.testing.assert_allclose(d.controller.ki, scheduled_ki(PIP, PEEP))
    # the loop starts in a steady expiration: its commands hold PEEP against the exhale valve and the leak
    q_in, q_ex, _ = d.actuator.static(*d.actuator.rest_commands, PEEP)
    assert q_in == pytest.approx(q_ex + 0.01 * PEEP, abs=1e-9)
    mp = d.controller.mapping
    assert d.actuator.rest_commands == pytest.approx((mp.inhale(d.controller.integral_start),
                                                     mp.exhale(d.controller.integral_start)))
    res = simulate(d)
    direct = simulate_closed_loop(d.lung, d.controller, d.targets.pressure, d.targets.u_out, 0.01,
                                  actuator=d.actuator.for_driver(), peep=PEEP)
    np.testing.assert_array_equal(res.pressure, direct.pressure)
    hold = simulate_closed_loop(d.lung, d.controller, np.full((2, 100), PEEP), np.ones((2, 100)), 0.01,
                                actuator=d.actuator.for_driver(), peep=PEEP)
    np.testing.assert_allclose(hold.pressure, PEEP, atol=1e-6)    # no start transient at PEEP
    p = res.pressure[0]
    assert p[95] == pytest.approx(PIP, abs=0.3)                 # the plateau reaches PIP
    assert p[-1] == pytest.approx(PEEP, abs=0.3)                # and expiration returns to PEEP
    # the actuator got the law's exhale command (0..1, not the phase); breaths are still split by the
    # set point's phase: the metrics' inspiration is the target's
    np.testing.assert_array_equal(res.phase, d.targets.u_out)
    assert not np.isin(res.u_out, (0.0, 1.0)).all()
    by_phase = breath_metrics(res.pressure, res.target, d.targets.u_out < 0.5, res.dt).values
    by_command = breath_metrics(res.pressure, res.target, res.u_out < 0.5, res.dt).values
    m = closed_loop_metrics(res).values
    assert np.array_equal(m["peep_error"], by_phase["peep_error"], equal_nan=True)
    assert not np.array_equal(m["peep_error"], by_command["peep_error"], equal_nan=True)


def test_given_gains_in_cmh2o_units_are_the_firmware_gains(twin_file, tmp_path):
    fw = build_design(_spec(tmp_path, "plant: {twin: twin.yaml}\ncontroller: {type: respiraworks_pi}"))
    per = 100.0 / CMH2O_PER_KPA                                 # %/cmH2O per (1/kPa on a 0-1 output)
    ki = float(scheduled_ki(PIP, PEEP))
    given = build_design(_spec(tmp_path, "plant: {twin: twin.yaml}\ncontroller: {type: respiraworks_pi, gains: "
                               f"{{kp: {KP_PER_KPA * per!r}, ki: {ki * per!r}}}}}", "given.yaml"))
    np.testing.assert_allclose(simulate(given).pressure, simulate(fw).pressure, atol=1e-9)
    # copies of the breaths with per-copy gains: copy 0 is the design itself
    ctl = dataclasses.replace(fw.controller, kp=np.repeat([KP_PER_KPA, 0.2], 2), ki=np.full(4, ki))
    two = simulate(fw, controller=ctl, copies=2)
    np.testing.assert_allclose(two.pressure[:2], simulate(fw).pressure, atol=1e-12)
    assert not np.allclose(two.pressure[2:], two.pressure[:2])


@pytest.mark.parametrize("body,field,needle", [
    ("plant: {twin: nope.yaml}", "plant.twin", "cannot read the twin file"),
    ("plant: {twin: other.yaml}", "plant.twin", "not a ventctl twin file"),
    ("plant: {twin: twin.yaml, recording: 9}", "plant.recording", "no lung for 9"),
    ("plant: {twin: twin.yaml}\ndt: 0.03", "dt", "twin's sample period 0.01 s"),
    ("plant: {twin: twin.yaml}\nlung: {params: {R: 5, C: 20}}", "(top level)", "plant: a twin plant has its own lung"),
])
def test_bad_twin_plants_are_one_line_naming_the_field(twin_file, tmp_path, body, field, needle):
    (tmp_path / "other.yaml").write_text("just: yaml\n")
    with pytest.raises(SpecError) as e:
        load_spec(_spec(tmp_path, body + "\ncontroller: {type: respiraworks_pi}"))
    assert len(e.value.messages) == 1 and f": {field}: " in str(e.value) and needle in str(e.value), str(e.value)


@pytest.mark.parametrize("body", ["plant: {twin: twin.yaml}\ncontroller: {type: pid, gains: {kp: 1}}",
                                  "lung: {params: {R: 5, C: 20}}\ncontroller: {type: respiraworks_pi}"])
def test_the_firmware_law_and_a_twin_plant_go_together(twin_file, tmp_path, body):
    with pytest.raises(SpecError, match="respiraworks_pi runs on a twin plant"):
        load_spec(_spec(tmp_path, body))


def test_cli_bad_twin_path_exits_2_with_one_line_before_any_work(tmp_path, capsys):
    spec = _spec(tmp_path, "plant: {twin: missing.yaml}\ncontroller: {type: respiraworks_pi}")
    out_dir = tmp_path / "report"
    with pytest.raises(SystemExit) as e:
        main(["evaluate", str(spec), "--out", str(out_dir)])
    out, err = capsys.readouterr()
    assert e.value.code == 2 and err.count("\n") == 1 and "plant.twin" in err and "missing.yaml" in err, err
    assert "Traceback" not in err and not out_dir.exists()


def test_retune_refuses_designs_named_twice():
    """Two designs with one name (the UFlow and Control-Tests files are both covent_pc_N.dat) would share
    one entry of the per-design metrics: refused with one line before any simulation."""
    from types import SimpleNamespace

    from ventctl.twin.model import TwinError
    from ventctl.twin.redesign import retune

    d = SimpleNamespace(spec=SimpleNamespace(name="covent_pc_7.dat"))
    with pytest.raises(TwinError, match="covent_pc_7.dat more than once.*name="):
        retune([d, SimpleNamespace(spec=SimpleNamespace(name="uflow-1")), d])
