"""Bounded work for every input: out-of-bound sizes and periods, and output paths that cannot be
written, are refused before any work (exit 2, one line, nothing written); the worst accepted values
run to completion under a memory limit."""

import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest

from ventctl import limits
from ventctl.cli import main

ROOT = Path(__file__).resolve().parent.parent
SPEC = str(ROOT / "designs" / "default.yaml")
REPLAY = str(ROOT / "data" / "synthetic" / "synth_R20_C20.csv")


def _refused(argv, cwd, monkeypatch, capsys, needle):
    """Run the CLI in-process in ``cwd``: exit 2, one line on stderr naming ``needle``, nothing on
    stdout, nothing written. (That it happens before any work -- no python-control, CasADi or
    matplotlib loaded -- is checked in a fresh process by tests/test_cli_startup.py; the time it takes
    is in bench/bench_startup.py.)"""
    monkeypatch.chdir(cwd)
    before = sorted(Path(cwd).rglob("*"))
    with pytest.raises(SystemExit) as e:
        main(argv)
    out, err = capsys.readouterr()
    assert e.value.code == 2, err
    assert out == ""
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert needle in err, err
    assert sorted(Path(cwd).rglob("*")) == before
    return err


@pytest.mark.parametrize("dt", ["1e9", "5", "1e-6", "0", "-0.03", "nan", "inf", "abc"])
def test_tune_refuses_a_dt_out_of_bounds(dt, tmp_path, monkeypatch, capsys):
    err = _refused(["tune", "--R", "20", "--C", "20", "--dt", dt], tmp_path, monkeypatch, capsys, "'--dt'")
    if dt != "abc":
        assert f"{limits.DT.lo:g} s to {limits.DT.hi:g} s" in err


@pytest.mark.parametrize("argv,needle", [
    (["tune", "--R", "1e9", "--C", "20"], "--R"),
    (["tune", "--R", "20", "--C", "0"], "--C"),
    (["tune", "--R", "20", "--C", "20", "--u0", "150"], "--u0"),
    (["tune", "--R", "20", "--C", "20", *sum((["--pip", str(10 + i)] for i in range(21)), [])], "--pip"),
    (["tune", "--R", "20", "--C", "20", "--method", "grid", "--dt", "0.001", "--pip", "20", "--pip", "30"],
     "memory bound"),
    (["data", "fetch", "respiraworks", "--timeout", "1e9"], "--timeout"),
    (["synth", "--R", "20", "--C", "20", "--breaths", "100000", "--out", "x.csv"], "--breaths"),
    (["synth", "--R", "20", "--C", "20", "--dt", "1e-5", "--out", "x.csv"], "--dt"),
    (["synth", "--R", "20", "--C", "20", "--dt", "0.001", "--breaths", "1000", "--out", "x.csv"], "memory bound"),
])
def test_options_out_of_bounds_are_refused(argv, needle, tmp_path, monkeypatch, capsys):
    _refused(argv, tmp_path, monkeypatch, capsys, needle)


def test_spec_out_of_bounds_is_refused(tmp_path, monkeypatch, capsys):
    spec = tmp_path / "big.yaml"
    spec.write_text("name: big\ndt: 0.001\nlung: {params: {R: 20, C: 20}}\n"
                    "target: {rr: 4, ti: 2, breaths: 100, pip: [15, 25]}\ncontroller: {type: pid, gains: {kp: 1}}\n")
    _refused(["step", str(spec), "--out", str(tmp_path / "s.png")], tmp_path, monkeypatch, capsys, "memory bound")
    spec.write_text("name: big\ndt: 0.03\nlung: {params: {R: 20, C: 20}}\ncontroller: {type: mpc, horizon: 1000}\n")
    _refused(["step", str(spec), "--out", str(tmp_path / "s.png")], tmp_path, monkeypatch, capsys, "controller.horizon")


def _writers(tmp_path):
    """Every command that writes, as a function of the output path it is given."""
    return {
        "evaluate --out": (lambda p: ["evaluate", SPEC, "--out", p], "dir"),
        "bode --out": (lambda p: ["bode", SPEC, "--out", p], "file"),
        "step --out": (lambda p: ["step", SPEC, "--out", p], "file"),
        "synth --out": (lambda p: ["synth", "--R", "20", "--C", "20", "--out", p], "file"),
        "synth --bundled": (lambda p: ["synth", "--bundled", p], "dir"),
        "diagnose --report": (lambda p: ["diagnose", REPLAY, "--report", p], "dir"),
        "data fetch --dest": (lambda p: ["data", "fetch", "respiraworks", "--dest", p, "--base-url",
                                         "http://127.0.0.1:9/none"], "dir"),
    }


WRITERS = sorted(_writers(None))


def _bad_paths(tmp_path, kind):
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    paths = {"below a file": str(a_file / "x.png"), "/proc": "/proc/x/out.png" if kind == "file" else "/proc/x",
             "a file where a directory is needed" if kind == "dir" else "a directory where a file is needed":
             str(a_file) if kind == "dir" else str(tmp_path)}
    if kind == "file":
        paths["missing parent"] = str(tmp_path / "nonexist" / "sub" / "b.png")
    return paths


@pytest.mark.parametrize("writer", WRITERS)
def test_unwritable_output_is_refused_before_any_work(writer, tmp_path, monkeypatch, capsys):
    build, kind = _writers(tmp_path)[writer]
    option = writer.split()[-1]
    for what, path in _bad_paths(tmp_path, kind).items():
        _refused(build(path), tmp_path, monkeypatch, capsys, f"'{option}'")


# ------------------------------------------------------------------ the worst accepted values
MEMORY_LIMIT_BYTES = 4 * 2**30
TIME_LIMIT_S = 600


def _run_limited(argv, cwd):
    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT_BYTES, MEMORY_LIMIT_BYTES))

    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1",
           "OPENBLAS_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", "from ventctl.cli import main; main()", *argv], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=TIME_LIMIT_S, preexec_fn=limit)


def _largest_steps_within(rows, rr=20.0, limit=limits.MAX_BATCH_SAMPLES):
    """The smallest accepted dt for ``rows`` breaths (the largest batch that is accepted)."""
    dt = max(limits.DT.lo, rows * 60.0 / rr / limit)
    while rows * limits.steps_per_breath(rr, dt) > limit:
        dt *= 1.001
    return dt


@pytest.mark.parametrize("case", ["tune grid", "synth", "mpc", "spec target"])
def test_worst_accepted_values_complete_under_a_memory_limit(case, tmp_path):
    if case == "tune grid":
        dt = _largest_steps_within(limits.GRID_CANDIDATES)
        argv = ["tune", "--R", "5", "--C", "10", "--method", "grid", "--dt", f"{dt:.6g}", "--pip", "35", "--json"]
    elif case == "synth":
        breaths = limits.MAX_BATCH_SAMPLES // limits.steps_per_breath(20.0, limits.DT.lo)
        argv = ["synth", "--R", "50", "--C", "50", "--dt", f"{limits.DT.lo:g}", "--breaths", str(breaths),
                "--out", "s.csv"]
    elif case == "spec target":  # the most breaths x steps a design's closed-loop check accepts
        pips = [15 + 5 * i for i in range(6)]
        breaths = min(int(limits.BREATHS_PER_PIP.hi),
                      limits.MAX_BATCH_SAMPLES // (len(pips) * limits.steps_per_breath(20.0, limits.DT.lo)))
        spec = tmp_path / "worst.yaml"
        spec.write_text(f"name: worst\ndt: {limits.DT.lo:g}\nlung: {{params: {{R: 50, C: 50}}}}\n"
                        f"target: {{pip: {pips}, breaths: {breaths}}}\n"
                        f"controller: {{type: pid, gains: {{kp: 0.1, ki: 5}}}}\n")
        argv = ["step", str(spec), "--out", "s.png"]
    else:
        rows = 2
        dt = _largest_steps_within(rows, limit=limits.MAX_MPC_SOLVES)
        spec = tmp_path / "mpc.yaml"
        spec.write_text(f"name: worst mpc\ndt: {dt:.6g}\nlung: {{params: {{R: 50, C: 50}}}}\n"
                        f"target: {{pip: [35], breaths: {rows}}}\n"
                        f"controller: {{type: mpc, horizon: {int(limits.MPC_HORIZON.hi)}}}\n")
        argv = ["tune", str(spec), "--json"]
    p = _run_limited(argv, tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]


def test_grid_candidates_bound_is_the_search_grid():
    from ventctl.control import search

    assert limits.GRID_CANDIDATES == search.GRID_POINTS ** 2


@pytest.mark.parametrize("bound", [limits.DT, limits.RR, limits.TI, limits.PIP_LEVELS, limits.BREATHS_PER_PIP,
                                   limits.SYNTH_BREATHS, limits.MPC_HORIZON, limits.REQUEST_TIMEOUT])
def test_bound_accepts_its_ends_and_refuses_beyond(bound):
    assert bound.problem(bound.lo) is None and bound.problem(bound.hi) is None
    step = 1 if bound.integer else bound.lo * 1e-3
    for bad in (bound.lo - step, bound.hi + step, float("nan"), float("inf"), "x"):
        msg = bound.problem(bad)
        assert msg is not None and f"{bound.hi:g}" in msg
    with pytest.raises(limits.LimitError, match="^--x: "):
        bound.check(bound.hi * 10, "--x")
