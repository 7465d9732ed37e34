"""The pytest plugin (ventctl.pytest_plugin) and the assertions of ventctl.testing.

The plugin is exercised the way a user meets it: a throwaway project outside the repository, built
from the example in docs/pytest.md (its ini, design and test-file blocks, and its commands), with the
plugin loaded through the ``pytest11`` entry point that pyproject.toml declares.
"""

import importlib.metadata
import importlib.util
import json
import os
import re
import shlex
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from ventctl.testing import assert_diagnoses, assert_fits, assert_requirements

pytest_plugins = ["pytester"]

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "pytest.md"
DOC_TEXT = DOC.read_text()
#: files of the example project: blocks of docs/pytest.md whose first line is "# file: PATH"
FILES = {m.group(2): m.group(3) for m in re.finditer(r"```(ini|yaml|python)\n# file: (\S+)\n(.*?)```", DOC_TEXT, re.S)}
BASH = [ln.strip() for b in re.findall(r"```bash\n(.*?)```", DOC_TEXT, re.S) for ln in b.splitlines()]
PASSING, FAILING = "designs/gentle.yaml", "designs/aggressive.yaml"
REQUIREMENTS = ("max_overshoot_pct", "max_rise_time_s", "min_phase_margin_deg")


def _doc_command(fragment: str) -> list[str]:
    """The arguments of the docs' ``python -m pytest`` command containing ``fragment``."""
    cmds = [c for c in BASH if c.startswith("python -m pytest") and fragment in c]
    assert cmds, f"docs/pytest.md has no 'python -m pytest' command with {fragment!r}"
    return shlex.split(cmds[0])[3:]


@pytest.fixture(scope="module")
def entry_point_path(tmp_path_factory) -> str:
    """A path entry under which pytest finds the ``pytest11`` entry point pyproject.toml declares (a
    dist-info of its own while the installed ventctl's metadata predates it), and this tree's ventctl."""
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["pytest11"]
    assert declared == {"ventctl": "ventctl.pytest_plugin"}
    installed = {e.name: e.value for e in importlib.metadata.entry_points(group="pytest11")}
    entries = [str(ROOT)]
    if installed.get("ventctl") != declared["ventctl"]:
        d = tmp_path_factory.mktemp("entry_point")
        info = d / "ventctl_pytest_plugin-0.dist-info"
        info.mkdir()
        (info / "METADATA").write_text("Metadata-Version: 2.1\nName: ventctl-pytest-plugin\nVersion: 0\n")
        (info / "entry_points.txt").write_text("[pytest11]\n" + "".join(f"{k} = {v}\n" for k, v in declared.items()))
        entries.append(str(d))
    return ":".join(entries)


@pytest.fixture(scope="module")
def warm(tmp_path_factory):
    """Everything the in-process runs import, imported before them: pytester restores ``sys.modules``
    after each run, and a C extension (numpy.fft, ...) cannot be imported twice."""
    from ventctl.cli import main  # noqa: F401
    from ventctl.evaluate import evaluate
    from ventctl.report.evaluation import write_outputs
    from ventctl.spec import load_spec
    import ventctl.pytest_plugin  # noqa: F401

    d = tmp_path_factory.mktemp("warm")
    (d / "a.yaml").write_text(FILES[FAILING])
    write_outputs(evaluate(load_spec(d / "a.yaml")), d / "report")


@pytest.fixture()
def run(pytester, monkeypatch, entry_point_path, tmp_path_factory, warm):
    """``run(*args, subprocess=False)``: pytest in the throwaway project with the plugin autoloaded."""
    monkeypatch.setenv("PYTHONPATH", entry_point_path + ":" + os.environ.get("PYTHONPATH", ""))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("MPLCONFIGDIR", str(tmp_path_factory.getbasetemp() / "mpl"))
    for p in reversed(entry_point_path.split(":")):
        monkeypatch.syspath_prepend(p)

    def go(*args, subprocess=False):
        if subprocess:
            return pytester.runpytest_subprocess(*args, "-p", "no:cacheprovider", timeout=300)
        return pytester.runpytest_inprocess(*args, "-p", "no:cacheprovider")

    return go


@pytest.fixture()
def project(pytester):
    """The docs' example project (outside the repository) with its bench recording."""
    assert {"pytest.ini", PASSING, FAILING, "tests/test_lung.py"} <= set(FILES)
    assert not str(pytester.path).startswith(str(ROOT))
    for name, text in FILES.items():
        (pytester.path / name).parent.mkdir(parents=True, exist_ok=True)
        (pytester.path / name).write_text(text)
    synth = [shlex.split(c) for c in BASH if c.startswith("ventctl synth")]
    assert synth, "docs/pytest.md makes its bench recording with 'ventctl synth'"
    from ventctl.cli import main

    with pytest.raises(SystemExit) as e:
        main(synth[0][1:])
    assert e.value.code == 0
    return pytester.path


def _outcomes(xml: Path) -> dict:
    """{nodeid-like key: (outcome, failure text, evaluation seconds or None)} from a junit XML."""
    out = {}
    for tc in ET.parse(xml).iter("testcase"):
        fail = tc.find("failure")
        props = {p.get("name"): p.get("value") for p in tc.iter("property")}
        key = f"{tc.get('classname')}::{tc.get('name')}"
        out[key] = ("failed" if fail is not None else "skipped" if tc.find("skipped") is not None else "passed",
                    "" if fail is None else (fail.text or ""), props.get("ventctl_evaluated"))
    return out


def _design_keys(outcomes: dict, spec: str) -> dict:
    prefix = spec.replace("/", ".") + "::"
    return {k.removeprefix(prefix): v for k, v in outcomes.items() if k.startswith(prefix)}


def test_example_project_fails_on_the_failing_requirement_and_writes_reports(project, run):
    args = _doc_command("--ventctl-report")
    res = run(*args, "--junitxml=plain.xml")
    assert res.ret == pytest.ExitCode.TESTS_FAILED
    out = res.stdout.str()
    # the passing design's items are green, each by name
    for name in ("evaluate",) + REQUIREMENTS:
        assert re.search(rf"{re.escape(PASSING)}::{name} PASSED", out), name
    results = _outcomes(project / "plain.xml")
    good, bad = _design_keys(results, PASSING), _design_keys(results, FAILING)
    assert set(good) == set(bad) == {"evaluate", *REQUIREMENTS}
    assert all(v[0] == "passed" for v in good.values())
    assert {k for k, v in bad.items() if v[0] == "failed"} == {"max_overshoot_pct", "min_phase_margin_deg"}
    assert sum(v[0] == "failed" for v in results.values()) == 2  # the hand-written tests pass
    # every design evaluated once, shared by its items and the ventctl_design fixture
    assert sum(v[2] is not None for v in good.values()) == 1 and sum(v[2] is not None for v in bad.values()) == 1
    assert "ventctl: 2 evaluation(s) of 2 design(s)" in out

    # one report per design, under the spec's path
    reports = project / args[args.index("--ventctl-report") + 1]
    assert sorted(p.parent.relative_to(reports).as_posix() for p in reports.rglob("report.html")) == \
        ["designs/aggressive", "designs/gentle"]
    fail_json = json.loads((reports / "designs/aggressive/results.json").read_text())
    pass_json = json.loads((reports / "designs/gentle/results.json").read_text())
    assert fail_json["passed"] is False and pass_json["passed"] is True
    req = next(r for r in fail_json["requirements"] if r["name"] == "max_overshoot_pct")
    # twice the proportional gain on the same lung: more overshoot
    over = [b["overshoot"] for b in fail_json["closed_loop"]["per_breath"]]
    assert max(over) > max(b["overshoot"] for b in pass_json["closed_loop"]["per_breath"])

    # the messages: requirement, value and limit with the unit, the deciding breath / operating point,
    # where the report is
    msg = bad["max_overshoot_pct"][1]
    worst = int(np.argmax(over))
    pip = fail_json["closed_loop"]["per_breath"][worst]["target_pip"]
    assert "requirement max_overshoot_pct FAILED" in msg
    assert f"measured     {req['value']:.4g} %" in msg
    assert f"limit        <= {req['limit']:g} %" in msg
    assert f"breath       #{worst + 1} of {len(over)}, target PIP {pip:g} cmH2O" in msg
    assert str(reports / "designs/aggressive/report.html") in msg
    pm = bad["min_phase_margin_deg"][1]
    assert "requirement min_phase_margin_deg FAILED" in pm and "limit            >= 45 deg" in pm
    assert "no value" in pm and re.search(r"operating point  u_in 40 %", pm)
    assert msg in out and "Traceback" not in out


@pytest.mark.skipif(importlib.util.find_spec("xdist") is None, reason="pytest-xdist is not installed")
def test_example_project_gives_the_same_outcome_under_xdist(project, run):
    plain = run("--junitxml=plain.xml")
    par = run(*_doc_command("-n 2"), "--junitxml=par.xml", subprocess=True)
    assert plain.ret == par.ret == pytest.ExitCode.TESTS_FAILED
    a, b = _outcomes(project / "plain.xml"), _outcomes(project / "par.xml")
    assert {k: v[0] for k, v in a.items()} == {k: v[0] for k, v in b.items()}
    assert {k: v[1] for k, v in a.items()} == {k: v[1] for k, v in b.items()}  # the same messages
    # still one evaluation per design for its items: they stay on one worker; a hand-written test that
    # asks the ventctl_design fixture for a design may run on the other worker and evaluate it there
    for spec in (PASSING, FAILING):
        assert sum(v[2] is not None for v in _design_keys(b, spec).values()) == 1
    by_fixture = sum(v[2] is not None for k, v in b.items() if k.startswith("tests."))
    assert f"ventctl: {2 + by_fixture} evaluation(s) of 2 design(s)" in par.stdout.str()


def test_select_a_requirement_or_a_design(project, run):
    res = run(*_doc_command("-k max_overshoot"))
    assert res.ret == pytest.ExitCode.TESTS_FAILED
    res.assert_outcomes(passed=1, failed=1, deselected=2 * (1 + len(REQUIREMENTS)) + 3 - 2)  # 2 designs' items + 3 tests
    res = run(*_doc_command(PASSING))
    assert res.ret == pytest.ExitCode.OK
    res.assert_outcomes(passed=1 + len(REQUIREMENTS))


def test_inert_without_opt_in_naming_convention_slow_mark_and_bad_specs(pytester, run):
    design = FILES[PASSING]
    pytester.makepyfile(test_plain="def test_plain():\n    assert 1 + 1 == 2\n")
    (pytester.path / "designs").mkdir()
    (pytester.path / "designs" / "plain.yaml").write_text(design)  # no ini option: not collected
    searched = design.replace("gains: {kp: 0.5, ki: 5.0}", "tuning: {method: search, operating_point: 40}")
    assert searched != design
    (pytester.path / "tuned.design.yaml").write_text(searched)
    res = run("--collect-only", "-q", "-m", "slow")
    assert res.ret == pytest.ExitCode.OK
    lines = [ln for ln in res.stdout.lines if "::" in ln]
    assert lines == [f"tuned.design.yaml::{n}" for n in ("evaluate",) + REQUIREMENTS]
    res = run("--collect-only", "-q", "-m", "not slow")
    assert [ln for ln in res.stdout.lines if "::" in ln] == ["test_plain.py::test_plain"]

    # a spec that is not valid: one line naming file, line, field and what would be valid
    (pytester.path / "tuned.design.yaml").write_text(design.replace("gains: {kp: 0.5, ki: 5.0}", "tuning: {method: imx}"))
    res = run("-q")
    assert res.ret == pytest.ExitCode.INTERRUPTED
    assert re.search(r"ventctl design spec not valid: \S*tuned\.design\.yaml:5: controller\.tuning\.method: "
                     r"'imx' is not one of imc, simc", res.stdout.str())
    assert "Traceback" not in res.stdout.str()

    # a design that cannot be evaluated (its data file is missing): every item fails with the one-line reason
    (pytester.path / "tuned.design.yaml").write_text(design + "data: [recordings/missing.csv]\n")
    res = run("-q", "--junitxml=missing.xml")
    assert res.ret == pytest.ExitCode.TESTS_FAILED
    res.assert_outcomes(passed=1, failed=1 + len(REQUIREMENTS))
    fails = [v[1] for k, v in _outcomes(pytester.path / "missing.xml").items() if v[0] == "failed"]
    assert len(fails) == 1 + len(REQUIREMENTS) and all("evaluation of tuned.design.yaml failed" in f
                                                        and "missing.csv" in f for f in fails)
    assert "Traceback" not in res.stdout.str()

    # a report directory that cannot be one
    (pytester.path / "afile").write_text("")
    res = run("--ventctl-report", "afile")
    assert res.ret == pytest.ExitCode.USAGE_ERROR
    assert "--ventctl-report" in res.stderr.str() and "not a directory" in res.stderr.str()


# ------------------------------------------------------------------------------------ assertions
@pytest.fixture(scope="module")
def orifice():
    """Synthetic recording (ventctl synth): R 20 cmH2O/(L/s) as an orifice resistor, C 20 mL/cmH2O."""
    from ventctl.synth import SynthConfig, synthesize

    cfg = SynthConfig(R=20, C=20, breaths=8, seed=3, effects=("rohrer_resistance",))
    return cfg, synthesize(cfg)


LINEAR_EFFECTS = ["rohrer_resistance", "inertance", "nonlinear_elastance"]


def test_assert_fits_passes_a_model_with_the_effect_and_recovers_it(orifice):
    cfg, replay = orifice
    fit = assert_fits(replay, "single_compartment+rohrer_resistance", max_mae=2 * cfg.pressure_noise)
    truth = cfg.lung().params
    for k in ("K1", "K2", "C"):
        assert fit.params[k] == pytest.approx(truth[k], rel=0.05)
    # the true lung as given (no refit): the recorded valve command through the valve reproduces it
    sim = assert_fits(replay, cfg.lung(), max_mae=2 * cfg.pressure_noise, refit=False)
    assert sim.mode == "command"


def test_assert_fits_fails_with_the_error_in_cmh2o(orifice):
    cfg, replay = orifice
    with pytest.raises(AssertionError) as e:
        assert_fits(replay, "single_compartment", max_mae=2 * cfg.pressure_noise)
    msg = str(e.value)
    from ventctl.identify.fit import fit

    mae = fit("single_compartment", replay).mae
    assert mae > 2 * cfg.pressure_noise
    assert f"MAE              {mae:.4g} cmH2O" in msg and f"limit            <= {2 * cfg.pressure_noise:g} cmH2O" in msg
    assert "cmH2O/(L/s)" in msg and "mL/cmH2O" in msg and "worst breath" in msg
    # a wrong compliance, simulated as given
    wrong = cfg.lung().with_params(C=1.5 * cfg.C)
    with pytest.raises(AssertionError, match=r"open-loop test, parameters as given"):
        assert_fits(replay, wrong, max_mae=2 * cfg.pressure_noise, refit=False)


def test_assert_diagnoses_passes_the_planted_effect_and_fails_a_wrong_one(orifice):
    cfg, replay = orifice
    d = assert_diagnoses(replay, "rohrer_resistance", effects=LINEAR_EFFECTS)
    assert d.recommended == "rohrer_resistance"
    with pytest.raises(AssertionError) as e:
        assert_diagnoses(replay, "inertance", effects=LINEAR_EFFECTS)
    msg = str(e.value)
    assert "expected 'inertance', recommended 'rohrer_resistance'" in msg
    assert "noise floor" in msg and "cmH2O" in msg and "inertance: MAE" in msg
    with pytest.raises(ValueError, match="not one of none"):
        assert_diagnoses(replay, "orifice")


def test_assert_diagnoses_none_on_a_single_compartment():
    from ventctl.synth import SynthConfig, synthesize

    replay = synthesize(SynthConfig(R=20, C=20, breaths=8, seed=4))
    assert_diagnoses(replay, "none", effects=LINEAR_EFFECTS)
    with pytest.raises(AssertionError, match="expected 'rohrer_resistance', recommended 'none'"):
        assert_diagnoses(replay, "rohrer_resistance", effects=LINEAR_EFFECTS)


def test_assert_requirements_names_the_failed_requirement(tmp_path):
    from ventctl.evaluate import evaluate
    from ventctl.spec import load_spec

    (tmp_path / "a.yaml").write_text(FILES[FAILING])
    ev = evaluate(load_spec(tmp_path / "a.yaml"))
    assert_requirements(ev, ["max_rise_time_s"])
    with pytest.raises(AssertionError) as e:
        assert_requirements(ev, report=tmp_path / "r" / "report.html")
    msg = str(e.value)
    req = next(r for r in ev.requirements if r.name == "max_overshoot_pct")
    assert msg.startswith("2 of 3 requirement(s) failed")
    assert f"{req.value:.4g} %" in msg and "<= 20 %" in msg and "breath" in msg and "report.html" in msg
    with pytest.raises(AssertionError, match="not checked"):
        assert_requirements(ev, ["max_settling_time_s"])


def test_a_requirement_that_names_its_breath_and_operating_point_is_taken_at_its_word(tmp_path):
    """Evaluations whose requirements carry ``breath`` (row of the closed-loop batch), ``pip`` and
    ``operating_point`` (u_in %): the message names exactly those."""
    from types import SimpleNamespace

    from ventctl.evaluate import evaluate
    from ventctl.spec import load_spec
    from ventctl.testing.asserts import describe_requirement

    (tmp_path / "a.yaml").write_text(FILES[FAILING])
    ev = evaluate(load_spec(tmp_path / "a.yaml"))
    over = SimpleNamespace(name="max_overshoot_pct", limit=20.0, value=31.7, unit="%", passed=False,
                           detail="worst breath", breath=0, pip=20.0, operating_point=None, replay=None)
    msg = describe_requirement(over, ev)
    assert re.search(r"breath +#1 of 2, target PIP 20 cmH2O, PEEP 5 cmH2O", msg)  # two target breaths
    pm = SimpleNamespace(name="min_phase_margin_deg", limit=45.0, value=None, unit="deg", passed=False,
                         detail="unstable loop", breath=None, pip=None, operating_point=40.0, replay=None)
    msg = describe_requirement(pm, ev)
    assert "no value" in msg and "(unstable loop)" in msg and re.search(r"operating point +u_in 40 %", msg)
    assert "breath" not in msg.replace("worst breath", "")
