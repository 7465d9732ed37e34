"""ventctl evaluate: the shipped designs run, the results are deterministic, exit codes follow the
requirements, and the numbers agree with the physics they come from."""

import json

import pytest

from ventctl.cli import main
from ventctl.datapaths import PROJECT_ROOT
from ventctl.evaluation import evaluate
from ventctl.io import read_replay, read_replays
from ventctl.synth import BUNDLED_EFFECTS
from ventctl.spec import load_spec

DESIGNS = sorted((PROJECT_ROOT / "designs").glob("*.yaml"))
SYNTHETIC = [d for d in DESIGNS if "realdata/" not in d.read_text() and d.stem != "default"]


def load_replay_label(path) -> float:
    return read_replay(path).meta.C


def run_cli(args, capsys):
    with pytest.raises(SystemExit) as ex:
        main(args)
    out = capsys.readouterr()
    return ex.value.code, out.out, out.err


@pytest.fixture(scope="module")
def default_runs(tmp_path_factory):
    """``ventctl evaluate`` on the default design twice, once with --json: (dirs, stdout, exit codes)."""
    d = tmp_path_factory.mktemp("default")
    a, b = d / "a", d / "b"
    runs = []
    for args in (["evaluate", "--json", "--out", str(a)], ["evaluate", "--out", str(b)]):
        with pytest.raises(SystemExit) as ex:
            main(args)
        runs.append(ex.value.code)
    return a, b, runs


def test_default_evaluate_writes_report_and_is_deterministic(default_runs):
    a, b, codes = default_runs
    passed = json.loads((a / "results.json").read_text())["passed"]
    assert codes == [0 if passed else 1] * 2  # the exit code follows the verdict (FAIL on the real lung today)
    for name in ("results.json", "report.html", "open_loop.png", "bode.png", "closed_loop.png"):
        assert (a / name).stat().st_size > 1000, name
    assert (a / "results.json").read_bytes() == (b / "results.json").read_bytes()
    html = (a / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 3


def test_json_is_one_object_and_matches_file(tmp_path, capsys, quick_spec_text):
    spec = tmp_path / "quick.yaml"
    spec.write_text(quick_spec_text)
    code, out, _ = run_cli(["evaluate", str(spec), "--json", "--out", str(tmp_path / "r")], capsys)
    d = json.loads(out)
    assert d == json.loads((tmp_path / "r" / "results.json").read_text())
    assert code == (0 if d["passed"] else 1)
    assert {"spec", "lung", "open_loop", "operating_points", "controller", "closed_loop", "requirements"} <= set(d)


@pytest.mark.xfail(strict=True, reason="with the measured flow joined linearly between samples (issue 12), the "
                   "diagnosis of CoVent 4 recommends circuit_compliance first (Ct 0.44 mL/cmH2O, node time constant "
                   "6.3 ms; MAE 0.710 -> 0.648, then rohrer_resistance 0.496 cmH2O); adopting it in designs/default.yaml "
                   "makes the PI loop linearise with PM 19.9 deg at u_in 35 % and unstable at 40/45 % and the closed "
                   "loop overshoot 137 %, so the default keeps rohrer_resistance alone until the closed loop of a fast "
                   "circuit node is checked")
def test_default_design_finds_and_uses_the_effect_of_its_real_recording(default_runs):
    """The real CoVent 4 recording shows an orifice resistor: the design adds exactly what the diagnosis
    recommends."""
    d = json.loads((default_runs[0] / "results.json").read_text())
    assert d["diagnosis"]["recommended"] == "rohrer_resistance"
    assert d["diagnosis"]["recommendation_adopted"]
    assert d["lung"]["model"] == "single_compartment+rohrer_resistance"


@pytest.mark.parametrize("design", SYNTHETIC, ids=lambda p: p.stem)
def test_every_synthetic_design_evaluates_with_physical_results(design, tmp_path):
    spec = load_spec(design)
    ev = evaluate(spec)
    assert ev.closed_loop.stable
    assert len(ev.open_loop) == len([r for p in spec.data for r in read_replays(spec.resolve(p))])
    assert all(r.R_fit > 0 and r.C_fit > 0 and r.mae > 0 for r in ev.open_loop)
    if set(spec.lung.add) >= set(BUNDLED_EFFECTS):
        # the bundled recordings come from the labelled lung plus exactly these hidden effects: with
        # them in the model, the identified compliance is the truth, and the open-loop test is near
        # the noise floor on every replay
        truth = load_replay_label(spec.resolve(spec.lung.fit_from))
        assert ev.lung.params["C"] == pytest.approx(truth, rel=0.05)
        for row in ev.open_loop:
            assert row.C_model == pytest.approx(row.C_label, rel=0.05)
            assert row.mae < 0.5 * row.fit_mae  # the single compartment is visibly worse
    # every requirement reported is judged against the right side of its limit
    for r in ev.requirements:
        if r.value is not None:
            assert r.passed == ((r.value >= r.limit) if r.name.startswith("min_") else (r.value <= r.limit))


def test_failing_requirement_exits_1(tmp_path, capsys, quick_spec_text):
    spec = tmp_path / "strict.yaml"
    spec.write_text(quick_spec_text.replace("max_rise_time_s: 0.5", "max_rise_time_s: 0.001"))
    code, out, _ = run_cli(["evaluate", str(spec), "--out", str(tmp_path / "r")], capsys)
    assert code == 1
    assert "FAIL max_rise_time_s" in out


def test_bad_spec_exits_2_and_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nlung: {params: {R: 5, C: 10}}\ncontroller: {type: pid, tuning: {method: imx}}\n")
    out_dir = tmp_path / "out"
    code, _, err = run_cli(["evaluate", str(bad), "--out", str(out_dir)], capsys)
    assert code == 2
    assert "controller.tuning.method" in err and "Traceback" not in err
    assert not out_dir.exists()


def test_respiraworks_design_reports_identified_model(respiraworks, tmp_path):
    ev = evaluate(PROJECT_ROOT / "designs" / "respiraworks_fit.yaml")
    assert ev.lung.source.startswith("fit:covent_pc_4")
    assert ev.lung.params["C"] == pytest.approx(20, rel=0.15)
    assert ev.controller.gains["ki"] > 0
    assert ev.comparison and ev.comparison[0].measured["rise_time"] is not None


def test_a_breath_without_the_metric_fails_its_requirement(tmp_path, quick_spec_text):
    """Issue 15: with pip [15, 25, 1e9] the 1e9 breath never reaches 90 % of its step (no rise time);
    the requirement FAILs naming that breath, instead of passing on the others."""
    spec = tmp_path / "huge_pip.yaml"
    spec.write_text(quick_spec_text.replace("pip: [25]", "pip: [15, 25, 1e9]").replace("data: [bundled/synthetic/synth_R20_C20.csv]\n", ""))
    ev = evaluate(spec)
    (r,) = [r for r in ev.requirements if r.name == "max_rise_time_s"]
    assert not r.passed and r.value is None
    assert r.breath == 2 and r.pip == 1e9 and "rise_time" in r.detail
    assert not ev.passed
    # the breaths that have the metric still decide nothing on their own
    assert all(b["rise_time"] is not None for b in ev.closed_loop.per_breath[:2])


def test_every_requirement_names_what_decided_it(tmp_path, quick_spec_text):
    spec = tmp_path / "all.yaml"
    spec.write_text(quick_spec_text.replace(
        "requirements: {max_rise_time_s: 0.5}",
        "requirements: {max_rise_time_s: 0.5, max_overshoot_pct: 50, min_phase_margin_deg: 1, "
        "min_gain_margin_db: 1, max_open_loop_mae: 10}"))
    ev = evaluate(spec)
    rows = {r.name: r for r in ev.requirements}
    for name in ("max_rise_time_s", "max_overshoot_pct"):
        b = rows[name].breath
        assert b is not None and rows[name].pip == ev.closed_loop.per_breath[b]["target_pip"]
        key = "rise_time" if name == "max_rise_time_s" else "overshoot"
        assert rows[name].value == max(x[key] for x in ev.closed_loop.per_breath)
    for name, attr in (("min_phase_margin_deg", "phase_margin_deg"), ("min_gain_margin_db", "gain_margin_db")):
        u = rows[name].operating_point
        assert u in [op.u_in for op in ev.operating_points]
        assert rows[name].value == min(getattr(op.margins, attr) for op in ev.operating_points)
    assert rows["max_open_loop_mae"].replay == "synth_R20_C20.csv"
    d = ev.to_dict()["requirements"][0]
    assert {"name", "limit", "value", "unit", "passed", "breath", "pip", "operating_point"} <= set(d)


def test_report_opens_with_the_verdict_banner(tmp_path, quick_spec_text):
    from ventctl.report.evaluation import write_outputs

    spec = tmp_path / "strict.yaml"
    spec.write_text(quick_spec_text.replace("max_rise_time_s: 0.5", "max_rise_time_s: 0.001"))
    ev = evaluate(spec)
    html = (write_outputs(ev, tmp_path / "r") / "report.html").read_text()
    body = html[html.index("<body>"):]
    assert body.index('class="banner fail"') < body.index("<h2>")
    assert "FAIL - max_rise_time_s (breath 0 (PIP 25 cmH2O)" in html
