"""Reliability pass (issue 8): bad CLI arguments and effect parameters across every entry point,
random corruptions of valid files, physical invariants of every model, and concurrent, atomic output."""

from __future__ import annotations

import json
import subprocess
import sys
import threading

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ventctl.cli import main
from ventctl.errors import ModelError, VentctlError
from ventctl.io import read_replay, write_replay
from ventctl.physics.effects import EFFECTS, PARAMS
from ventctl.physics.lung import LungModel
from ventctl.sim.openloop import flow_driven_batch
from ventctl.synth import SynthConfig, synthesize

# name -> argv (after "ventctl"); every one must exit 2 with one stderr line and write nothing.
# "{tmp}" is replaced by a fresh temporary directory, "{csv}" by a valid replay file in it.
BAD_ARGS = {
    "unknown_command": ["frobnicate"],
    "info_missing_file": ["info", "{tmp}/missing.csv"],
    "info_no_argument": ["info"],
    "info_bad_format_choice": ["info", "{csv}", "--format", "parquet"],
    "synth_negative_R": ["synth", "--R", "-5", "--C", "10", "--out", "{tmp}/out.csv"],
    "synth_zero_C": ["synth", "--R", "5", "--C", "0", "--out", "{tmp}/out.csv"],
    "synth_R_not_a_number": ["synth", "--R", "five", "--C", "10", "--out", "{tmp}/out.csv"],
    "synth_missing_out": ["synth", "--R", "5", "--C", "10"],
    "synth_unknown_effect": ["synth", "--R", "5", "--C", "10", "--effect", "turbulence", "--out", "{tmp}/out.csv"],
    "synth_param_out_of_bounds": ["synth", "--R", "5", "--C", "10", "--effect", "rohrer_resistance",
                                  "--param", "K2=-3", "--out", "{tmp}/out.csv"],
    "synth_param_not_key_value": ["synth", "--R", "5", "--C", "10", "--effect", "leak", "--param", "G",
                                  "--out", "{tmp}/out.csv"],
    "synth_zero_breaths": ["synth", "--R", "5", "--C", "10", "--breaths", "0", "--out", "{tmp}/out.csv"],
    "evaluate_missing_spec": ["evaluate", "{tmp}/missing.yaml", "--out", "{tmp}/report"],
    "evaluate_spec_is_replay": ["evaluate", "{csv}", "--out", "{tmp}/report"],
    "tune_negative_R": ["tune", "--R", "-1", "--C", "20"],
    "tune_unknown_method": ["tune", "--R", "20", "--C", "20", "--method", "zn"],
    "tune_negative_gain": ["tune", "--R", "20", "--C", "20", "--kp", "-1", "--ki", "5"],
    "metrics_missing_file": ["metrics", "{tmp}/missing.dat"],
    "spec_check_missing": ["spec", "check", "{tmp}/missing.yaml"],
    "data_fetch_unknown_source": ["data", "fetch", "physionet", "--dest", "{tmp}/d"],
}


@pytest.fixture()
def corpus_dir(tmp_path):
    write_replay(synthesize(SynthConfig(R=20, C=20, breaths=3, seed=1)), tmp_path / "valid.csv")
    return tmp_path


def _argv(args, d):
    return [a.replace("{tmp}", str(d)).replace("{csv}", str(d / "valid.csv")) for a in args]


@pytest.mark.parametrize("name", sorted(BAD_ARGS))
def test_bad_cli_arguments_exit_2_with_one_line(name, corpus_dir, capsys):
    before = sorted(p.name for p in corpus_dir.rglob("*"))
    with pytest.raises(SystemExit) as ex:
        main(_argv(BAD_ARGS[name], corpus_dir))
    out = capsys.readouterr()
    assert ex.value.code == 2, (out.out, out.err)
    lines = out.err.strip().splitlines()
    assert len(lines) == 1, out.err
    assert "Traceback" not in out.err
    assert sorted(p.name for p in corpus_dir.rglob("*")) == before, "something was written"


@pytest.mark.parametrize("name", sorted(PARAMS))
def test_every_parameter_rejects_out_of_bounds_values(name):
    p = PARAMS[name]
    owners = [c for c in [*EFFECTS.values()] if name in c.param_names]
    chain = "single_compartment" if not owners else f"single_compartment+{owners[0].name}"
    if name in ("R1", "C1"):
        chain = "parallel_two_compartment"
    bad = p.lower - max(1.0, abs(p.lower)) if np.isfinite(p.lower) else None
    for value in ([bad] if bad is not None else []) + [float("nan"), "abc"]:
        with pytest.raises(ModelError, match=name):
            LungModel.from_chain(chain, {name: value})


# ------------------------------------------------------------------ corruptions never crash
def _valid_texts(tmp_path_factory):
    d = tmp_path_factory.mktemp("valid")
    write_replay(synthesize(SynthConfig(R=5, C=50, breaths=2, seed=2, dt=0.05)), d / "c.csv")
    kag = ["id,breath_id,R,C,time_step,u_in,u_out,pressure"]
    for b in range(2):
        for k in range(80):
            kag.append(f"{b * 80 + k + 1},{b + 1},20,50,{k * 0.033:.4f},{10.0 if k < 30 else 0.0},{int(k >= 30)},{5 + (k < 30) * 10}")
    dat = ["# covent_pc_4", "# captured", "# built", "time(sec) pc_setpoint pressure volume net_flow"]
    for k in range(400):
        t = k * 0.01
        insp = (t % 3.0) < 1.0
        dat.append(f"{t:.3f} {35.0 if insp else 10.0:.3f} {30.0 if insp else 10.0:.3f} {100.0 * insp:.3f} {50.0 * insp:.3f}")
    return [(d / "c.csv").read_bytes(), ("\n".join(kag) + "\n").encode(), ("\n".join(dat) + "\n").encode()]


@pytest.fixture(scope="module")
def valid_texts(tmp_path_factory):
    return _valid_texts(tmp_path_factory)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.integers(0, 2), edits=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), min_size=1, max_size=8),
       cut=st.floats(0.05, 1.0))
def test_random_corruptions_raise_only_ventctl_errors(valid_texts, tmp_path, which, edits, cut):
    data = bytearray(valid_texts[which])
    for pos, byte in edits:
        data[int(pos * (len(data) - 1))] = byte
    data = data[: max(1, int(cut * len(data)))]
    name = ("f.csv", "train.csv", "covent_pc_4.dat")[which]
    path = tmp_path / name
    path.write_bytes(bytes(data))
    try:
        r = read_replay(path)
    except VentctlError:
        return
    assert len(r.time) == len(r.pressure) and np.all(np.isfinite(r.pressure))


# ------------------------------------------------------------------ physical invariants
CHAINS = ["single_compartment", "single_compartment+viscoelastic", "parallel_two_compartment",
          "series_two_compartment", "single_compartment+rohrer_resistance", "single_compartment+nonlinear_elastance",
          "single_compartment+circuit_compliance", "single_compartment+leak", "viscoelastic+circuit_compliance+leak"]


@pytest.mark.parametrize("chain", CHAINS)
def test_no_volume_from_nothing(chain):
    """At rest with no flow, every model stays at rest: no pressure appears from nothing."""
    lung = LungModel.from_chain(chain)
    q = np.full((2, 200), float(lung.rest_flow()))
    p = flow_driven_batch(lung, q, np.array([lung.P0, lung.P0]), 0.01)
    np.testing.assert_allclose(p, lung.P0, atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(R=st.floats(1, 100), C=st.floats(5, 100), R2=st.floats(1, 100), C2=st.floats(1, 100),
       p1=st.floats(5, 40))
def test_occluded_viscoelastic_lung_only_relaxes(R, C, R2, C2, p1):
    """After inflation, with the airway occluded (Q = 0), the pressure of a passive viscoelastic lung
    relaxes monotonically towards a lower value: its stored energy never grows."""
    lung = LungModel.from_chain("single_compartment+viscoelastic", {"R": R, "C": C, "R2": R2, "C2": C2, "P0": 5})
    # at rest, then a flow pulse inflates it, then the airway is occluded
    q = np.zeros((1, 400))
    q[0, 1:51] = (p1 - 5) * (C + C2) / 1000.0 / 0.5
    p = flow_driven_batch(lung, q, np.array([5.0]), 0.01)[0, 52:]
    assert np.all(np.diff(p) <= 1e-9)
    assert p[-1] >= 5.0 - 1e-9


@pytest.mark.parametrize("G", [0.005, 0.02])
def test_leak_dc_gain(G):
    """A constant inflow Q into a leaky lung settles at P = P0 + Q/G (DC gain 1/G, cmH2O per L/s)."""
    lung = LungModel.from_chain("single_compartment+leak", {"R": 10, "C": 20, "G": G, "P0": 0})
    sys = lung.to_ss()
    dc = float(np.real(sys(0.0))) if np.isfinite(np.real(sys(1e-12))) else None
    assert dc == pytest.approx(1.0 / G, rel=1e-6)


# ------------------------------------------------------------------ output: atomic and concurrent
def test_two_evaluates_into_different_directories_at_once(tmp_path, quick_spec_text):
    spec = tmp_path / "quick.yaml"
    spec.write_text(quick_spec_text)
    outs = [tmp_path / "a", tmp_path / "b"]
    procs = [subprocess.Popen([sys.executable, "-c", "from ventctl.cli import main; main()", "evaluate", str(spec),
                               "--json", "--out", str(o)], stdout=subprocess.PIPE, stderr=subprocess.PIPE) for o in outs]
    results = [p.communicate(timeout=300) for p in procs]
    for p, (out, err) in zip(procs, results):
        assert p.returncode in (0, 1), err.decode()[-500:]
    a, b = (json.loads((o / "results.json").read_text()) for o in outs)
    assert a == b
    assert not list(tmp_path.rglob(".tmp-*")), "temporary files left behind"


def test_interrupted_write_leaves_previous_results(tmp_path, monkeypatch):
    """A write that fails half-way (here: the rename) leaves the old results.json intact."""
    from ventctl.report import html as html_mod

    target = tmp_path / "results.json"
    target.write_text('{"old": true}')

    def boom(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(html_mod.os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        html_mod.write_atomic(target, b'{"new": tru')
    assert target.read_text() == '{"old": true}'
    assert not list(tmp_path.glob(".tmp-*"))


def test_threads_writing_the_same_file_never_expose_a_partial_one(tmp_path):
    from ventctl.report.html import write_atomic

    target = tmp_path / "results.json"
    payloads = [json.dumps({"k": i, "pad": "x" * 200_000}).encode() for i in range(4)]
    seen = []

    def reader():
        for _ in range(200):
            if target.exists():
                seen.append(json.loads(target.read_bytes())["k"])

    threads = [threading.Thread(target=write_atomic, args=(target, p)) for p in payloads] + [threading.Thread(target=reader)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert json.loads(target.read_bytes())["k"] in range(4)
