"""Design specs: valid ones load; each malformed one names the bad field and its line, exit 2."""

import json
import textwrap

import pytest

from ventctl.cli import main
from ventctl.errors import SpecError
from ventctl.spec import json_schema, load_spec

VALID = """\
name: minimal
lung:
  model: single_compartment
  params: {R: 20, C: 20}
controller:
  type: pid
  gains: {kp: 1.0, ki: 10.0}
"""

# name -> (yaml text, the field path the message must name)
BAD = {
    "unknown_top_key": (VALID + "colour: blue\n", "colour"),
    "missing_lung": ("name: x\ncontroller: {type: pid, gains: {kp: 1}}\n", "lung"),
    "missing_controller": ("name: x\nlung: {params: {R: 5, C: 10}}\n", "controller"),
    "missing_name": ("lung: {params: {R: 5, C: 10}}\ncontroller: {type: pid, gains: {kp: 1}}\n", "name"),
    "unknown_effect": (VALID.replace("single_compartment", "single_compartment+turbulence"), "lung.model"),
    "unknown_base": (VALID.replace("single_compartment", "triple_compartment"), "lung.model"),
    "negative_R": (VALID.replace("R: 20", "R: -20"), "lung"),
    "unknown_param": (VALID.replace("R: 20", "R: 20, Rx: 3"), "lung"),
    "C_with_unit_string": (VALID.replace("C: 20", "C: '20 mL/cmH2O'"), "lung.params.C"),
    "no_params_no_fit": ("name: x\nlung: {model: single_compartment}\ncontroller: {type: pid, gains: {kp: 1}}\n", "lung"),
    "bad_tuning_method": (VALID.replace("gains: {kp: 1.0, ki: 10.0}", "tuning: {method: imx}"), "controller.tuning.method"),
    "bad_controller_type": (VALID.replace("type: pid", "type: lqg"), "controller.type"),
    "pid_without_gains": (VALID.replace("  gains: {kp: 1.0, ki: 10.0}\n", ""), "controller"),
    "negative_kp": (VALID.replace("kp: 1.0", "kp: -1.0"), "controller.gains.kp"),
    "gains_wrong_type": (VALID.replace("{kp: 1.0, ki: 10.0}", "[1.0, 10.0]"), "controller.gains"),
    "dt_zero": (VALID + "dt: 0\n", "dt"),
    "dt_string": (VALID + "dt: fast\n", "dt"),
    "pip_below_peep": (VALID + "target: {peep: 10, pip: 8}\n", "target"),
    "ti_too_long": (VALID + "target: {ti: 4, rr: 20}\n", "target"),
    "operating_point_out_of_range": (VALID + "operating_points: [40, 140]\n", "operating_points.1"),
    "valve_unknown": (VALID + "valve: {type: butterfly}\n", "valve.type"),
    "requirement_negative": (VALID + "requirements: {max_overshoot_pct: -5}\n", "requirements.max_overshoot_pct"),
    "requirement_unknown": (VALID + "requirements: {max_overshot: 5}\n", "requirements.max_overshot"),
    "mpc_weight_misspelled": (VALID.replace("type: pid\n  gains: {kp: 1.0, ki: 10.0}",
                                            "type: mpc\n  weights: {pressure: 1, input: 0.1}"),
                              "controller.weights.input"),
    "mpc_weight_negative": (VALID.replace("type: pid\n  gains: {kp: 1.0, ki: 10.0}",
                                          "type: mpc\n  weights: {flow_rate: -3}"), "controller.weights.flow_rate"),
    "not_a_mapping": ("- just\n- a list\n", ""),
    "broken_yaml": ("name: x\nlung: {params: {R: 5\n", ""),
}


def test_valid_spec_loads(tmp_path):
    p = tmp_path / "ok.yaml"
    p.write_text(VALID)
    s = load_spec(p)
    assert s.lung.params == {"R": 20.0, "C": 20.0}
    assert s.controller.gains.kp == 1.0
    assert s.path == str(p)


def test_schema_states_units():
    text = json.dumps(json_schema())
    for unit in ("cmH2O", "mL/cmH2O", "L/s", "%/cmH2O"):
        assert unit in text


def test_at_least_twenty_bad_specs():
    assert len(BAD) >= 20


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_spec_names_field_and_exits_2(name, tmp_path, capsys):
    text, field = BAD[name]
    p = tmp_path / f"{name}.yaml"
    p.write_text(textwrap.dedent(text))
    with pytest.raises(SpecError) as ei:
        load_spec(p)
    assert all(m.startswith(str(p)) for m in ei.value.messages)
    if field:
        assert any(f": {field}:" in m for m in ei.value.messages), ei.value.messages
        assert any(f"{p}:" in m and m.split(":")[1].strip().isdigit() for m in ei.value.messages)
    with pytest.raises(SystemExit) as ex:
        main(["spec", "check", str(p)])
    assert ex.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == len(ei.value.messages)


def test_missing_spec_file(tmp_path, capsys):
    with pytest.raises(SystemExit) as ex:
        main(["spec", "check", str(tmp_path / "nope.yaml")])
    assert ex.value.code == 2
    assert "no such spec file" in capsys.readouterr().err


def test_docs_spec_reference_is_generated_from_schema():
    from ventctl.datapaths import PROJECT_ROOT
    from ventctl.spec import reference_markdown

    assert (PROJECT_ROOT / "docs" / "spec.md").read_text() == reference_markdown(), \
        "docs/spec.md is stale: run 'ventctl spec --markdown > docs/spec.md'"


def test_every_mpc_weight_of_the_spec_is_a_field_of_the_mpc(tmp_path):
    """The spec's MPC weights are exactly MPCWeights' fields (the documented names reach the MPC)."""
    from dataclasses import fields

    from ventctl.control.mpc import MPCWeights
    from ventctl.spec import MPCWeightsSpec

    assert set(MPCWeightsSpec.model_fields) == {f.name for f in fields(MPCWeights)}
    p = tmp_path / "mpc.yaml"
    p.write_text(VALID.replace("type: pid\n  gains: {kp: 1.0, ki: 10.0}", "type: mpc\n  weights: {flow_rate: 20}"))
    assert load_spec(p).controller.weights.model_dump(exclude_none=True) == {"flow_rate": 20.0}
