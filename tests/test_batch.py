"""Batch jobs on dask.distributed: ``ventctl batch diagnose`` and ``ventctl sweep``.

What must hold: every item gives exactly one record (a bad file an error record with the reader's
own message), a worker killed mid-task loses nothing, an interrupted job resumes where it stopped
and leaves only whole lines, the results do not depend on the number of workers, a Kaggle file read
in byte-range parts gives the same breaths as the whole-file reader, and the real RespiraWorks
recordings run both on the embedded cluster and on a cluster started outside ventctl.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ventctl.batch import connect, diagnosis_tasks, read_records, run, sweep_tasks
from ventctl.batch.items import kaggle_index, kaggle_items, read_kaggle_part
from ventctl.batch.output import RecordWriter, completed_keys
from ventctl.batch.sweep import evaluate_point, load_over, population, point_spec
from ventctl.cli import main
from ventctl.errors import SpecError, VentctlError
from ventctl.io import kaggle, read_replay
from ventctl.limits import KAGGLE_ITEM_BREATHS
from ventctl.synth_kaggle import LABEL, write_kaggle_synthetic

ROOT = Path(__file__).resolve().parent.parent
BAD = ROOT / "tests" / "bad_inputs"
BUNDLED = ROOT / "data"
DESIGNS = ROOT / "designs"
#: wall-time bound of any cluster started by a test, s
CLUSTER_TIMEOUT_S = 60


def _body(rec: dict) -> tuple:
    """What a record says about its item (its timing aside)."""
    return rec["key"], rec["status"], json.dumps(rec["result"], sort_keys=True), rec["error"]


@pytest.fixture(scope="module")
def client():
    with connect(workers=2) as c:
        yield c


@pytest.fixture(scope="module")
def kaggle_file(tmp_path_factory) -> Path:
    return write_kaggle_synthetic(tmp_path_factory.mktemp("kaggle") / "synthetic_kaggle.csv", 45, seed=3)


# ------------------------------------------------------------------------- the synthetic Kaggle file
def test_synthetic_kaggle_file_has_the_kaggle_shape_and_says_synthetic(kaggle_file, tmp_path):
    text = kaggle_file.read_text()
    assert text.splitlines()[0] == LABEL and "SYNTHETIC" in LABEL
    r = read_replay(kaggle_file)
    assert r.format == kaggle.FORMAT
    assert len(r.breaths()) == 45 and len(r.time) == 45 * kaggle.BREATH_LEN
    assert r.dt == pytest.approx(0.033, rel=0.01)
    assert set(np.unique(r.extra_columns["R"])) <= {5.0, 20.0, 50.0}
    assert set(np.unique(r.extra_columns["C"])) <= {10.0, 20.0, 50.0}
    assert r.u_in.min() >= 0 and r.u_in.max() <= 100 and set(np.unique(r.u_out)) <= {0.0, 1.0}
    # deterministic, whatever the chunking of the writer's memory
    again = write_kaggle_synthetic(tmp_path / "again.csv", 45, seed=3)
    assert again.read_bytes() == kaggle_file.read_bytes()


def test_kaggle_parts_read_from_byte_ranges_equal_the_whole_file_reader(kaggle_file):
    index = kaggle_index(str(kaggle_file))
    assert index is not None and len(index.breath_id) == 45
    whole = kaggle.split_settings(read_replay(kaggle_file))
    by_setting = {(w.meta.R, w.meta.C): w for w in whole}
    items = kaggle_items(str(kaggle_file), index, KAGGLE_ITEM_BREATHS.hi)
    assert len(items) == len(whole)  # the largest item: one per (R, C) setting of this small file
    covered = []
    for _, part, src in items:
        r = read_kaggle_part(str(kaggle_file), index.header, index.header_line, index.offset[part],
                             index.nbytes[part], index.line[part])
        w = by_setting[(src["R"], src["C"])]
        assert (r.meta.R, r.meta.C) == (src["R"], src["C"])
        for name in ("pressure", "u_in", "u_out", "breath_id"):
            np.testing.assert_array_equal(getattr(r, name), getattr(w, name))
        assert r.dt == pytest.approx(w.dt, rel=0.01)  # the median step of the breaths read (2 % jitter)
        covered.extend(src["breath_ids"])
    assert sorted(covered) == sorted(index.breath_id.tolist())  # every breath in exactly one item
    parts = kaggle_items(str(kaggle_file), index, 2)
    assert all(len(src["breath_ids"]) <= 2 for _, _, src in parts)
    assert sorted(b for _, _, s in parts for b in s["breath_ids"]) == sorted(covered)


# ------------------------------------------------------------------------- the results file
def test_an_unterminated_last_line_is_cut_off_and_its_item_done_again(tmp_path):
    out = tmp_path / "r.jsonl"
    with RecordWriter(out) as w:
        w.write({"key": "a", "status": "ok"})
        w.write({"key": "b", "status": "ok"})
    with open(out, "ab") as f:
        f.write(b'{"key": "c", "sta')  # the job was killed while writing c
    assert completed_keys(out) == {"a", "b"}
    assert out.read_bytes().endswith(b"\n") and len(out.read_bytes().splitlines()) == 2


def test_resume_keeps_the_undone_points_of_a_partly_done_chunk():
    from ventctl.batch import Task
    from ventctl.batch.runner import pending

    chunk = Task(("a", "b", "c"), dict, (), items=(1, 2, 3), sources=({"i": 1}, {"i": 2}, {"i": 3}))
    single = Task(("d",), dict, ())
    left = pending([chunk, single], {"b", "d"})
    assert len(left) == 1 and left[0].keys == ("a", "c") and left[0].items == (1, 3)
    assert left[0].sources == ({"i": 1}, {"i": 3})
    assert pending([chunk], set()) == [chunk] and pending([chunk], {"a", "b", "c"}) == []


def test_resume_of_a_file_that_is_not_a_results_file_is_refused(tmp_path):
    out = tmp_path / "r.jsonl"
    out.write_text("time,pressure\n0,1\n")
    with pytest.raises(VentctlError, match=r"r.jsonl:1: not a batch record"):
        completed_keys(out)


# ------------------------------------------------------------------------- on a cluster
def test_every_bad_file_becomes_one_error_record_with_the_readers_message(client, tmp_path, kaggle_file):
    bad = sorted(BAD.iterdir())
    out = tmp_path / "r.jsonl"
    stats = run(diagnosis_tasks([BAD, kaggle_file], analysis="fit", kaggle_breaths=20), out, client, kind="fit")
    recs = read_records(out)
    assert stats.written == len(recs) and len(set(r["key"] for r in recs)) == len(recs)
    for f in bad:
        mine = [r for r in recs if r["key"] == str(f) or r["key"].startswith(f"{f}::")]
        errors = [r for r in mine if r["status"] == "error"]
        assert len(errors) == 1, (f.name, mine)
        with pytest.raises(VentctlError) as e:
            read_replay(f)
        assert errors[0]["error"] == str(e.value)  # the same file, line and column as the whole-file reader
    good = [r for r in recs if r["key"].startswith(str(kaggle_file))]
    assert good and all(r["status"] == "ok" for r in good)
    # the fits tell the labelled lungs apart: the fitted R grows with the labelled R, the fitted C
    # with the labelled C (the single compartment on an orifice-plus-tubing lung is biased, not blind)
    for name in ("R", "C"):
        by_label = {}
        for r in good:
            by_label.setdefault(r["source"][name], []).append(r["result"]["params"][name])
        means = [np.mean(by_label[k]) for k in sorted(by_label)]
        assert len(means) == 3 and means == sorted(means), (name, by_label)


def test_results_do_not_depend_on_the_number_of_workers(client, tmp_path, kaggle_file):
    tasks = diagnosis_tasks([kaggle_file, BUNDLED / "synthetic" / "synth_R20_C20.csv"], analysis="fit", kaggle_breaths=5)
    assert len(tasks) >= 10
    run(tasks, tmp_path / "two.jsonl", client, kind="fit")
    with connect(workers=1) as one:
        run(tasks, tmp_path / "one.jsonl", one, kind="fit")
    a = sorted(map(_body, read_records(tmp_path / "one.jsonl")))
    b = sorted(map(_body, read_records(tmp_path / "two.jsonl")))
    assert a == b and all(s == "ok" for _, s, _, _ in a)


def test_interrupted_job_resumes_without_redoing_or_losing_items(client, tmp_path, kaggle_file):
    tasks = diagnosis_tasks([kaggle_file], analysis="fit", kaggle_breaths=3)
    keys = sorted(k for t in tasks for k in t.keys)
    out = tmp_path / "r.jsonl"

    def interrupt(records, stats):
        if stats.written >= 3:
            raise KeyboardInterrupt  # what Ctrl-C does in the middle of a job
    with pytest.raises(KeyboardInterrupt):
        run(tasks, out, client, kind="fit", progress=interrupt)
    data = out.read_bytes()
    assert data.endswith(b"\n") and len(data.splitlines()) == 3
    with open(out, "ab") as f:
        f.write(b'{"key": "half a line')
    first = {r["key"] for r in read_records(out)}
    with pytest.raises(VentctlError, match="exists: pass --resume"):
        run(tasks, out, client, kind="fit")
    stats = run(tasks, out, client, kind="fit", resume=True)
    assert stats.skipped == 3 and stats.written == len(keys) - 3
    recs = read_records(out)
    assert sorted(r["key"] for r in recs) == keys  # every item exactly once
    assert first <= {r["key"] for r in recs}
    assert run(tasks, out, client, kind="fit", resume=True).written == 0


def test_a_worker_killed_mid_task_loses_nothing(tmp_path):
    files = sorted((BUNDLED / "synthetic").glob("*.csv"))[:6]
    tasks = diagnosis_tasks(files)  # the full diagnosis: seconds per file, so a worker is busy when killed
    out = tmp_path / "r.jsonl"
    killed = {}
    with connect(workers=2) as c:
        def kill_a_busy_worker(records, stats):
            if killed:
                return
            busy = [w for w, keys in c.processing().items() if keys]
            if busy:
                pid = c.run(os.getpid, workers=busy[:1])[busy[0]]
                killed[pid] = c.processing()[busy[0]]
                os.kill(pid, signal.SIGKILL)
        t0 = time.perf_counter()
        stats = run(tasks, out, c, kind="diagnose", progress=kill_a_busy_worker)
        assert time.perf_counter() - t0 < 600
        assert killed, "no worker was busy to kill"
        pid = next(iter(killed))
        assert pid not in c.run(os.getpid).values()  # the killed process is gone; the nanny started another
    recs = read_records(out)
    assert sorted(r["key"] for r in recs) == sorted(str(f) for f in files)  # each exactly once
    assert all(r["status"] == "ok" for r in recs), [r["error"] for r in recs]
    assert stats.ok == len(files)


# ------------------------------------------------------------------------- sweeps
def test_grid_population_is_every_combination_and_random_draws_are_seeded(tmp_path):
    over = load_over(DESIGNS / "populations/quicklung_extremes.yaml")
    pts = population(over)
    assert len(pts) == 2 * 2 * 2 * 2 and len({json.dumps(p, sort_keys=True) for p in pts}) == 16
    f = tmp_path / "random.yaml"
    f.write_text("mode: random\nsamples: 50\nseed: 7\nparameters:\n  lung.params.R: {log_uniform: [5, 50]}\n"
                 "  lung.params.C: {uniform: [10, 50]}\n  controller.tuning.method: [imc, simc]\n")
    a, b = population(load_over(f)), population(load_over(f))
    assert a == b and len(a) == 50
    assert all(5 <= p["lung.params.R"] <= 50 and 10 <= p["lung.params.C"] <= 50 for p in a)
    assert {p["controller.tuning.method"] for p in a} == {"imc", "simc"}
    # log-uniform: as many draws below the geometric mean as above it (binomial, 50 draws: 10..40)
    assert 10 <= sum(p["lung.params.R"] < np.sqrt(5 * 50) for p in a) <= 40


@pytest.mark.parametrize("text,what", [
    ("parameters: {lung.params.R: [-5]}\n", "lung.params.R"),
    ("parameters: {controller.tuning.method: [pid9]}\n", "controller.tuning.method"),
    ("mode: grid\nparameters: {lung.params.R: {uniform: [5, 50]}}\n", "needs mode: random"),
    ("mode: random\nparameters: {lung.params.R: [5]}\n", "samples"),
    ("parameters: {mismatch.Q: [1.2]}\n", "no parameter Q"),
    ("parameters: {mismatch.R: [0]}\n", "factors must be numbers > 0"),
    ("parameters: {}\n", "at least one parameter"),
])
def test_a_bad_population_stops_before_any_work(tmp_path, text, what):
    f = tmp_path / "over.yaml"
    f.write_text(text)
    with pytest.raises(SpecError, match=what):
        sweep_tasks(DESIGNS / "sweep_pid.yaml", f)


def test_a_mismatch_factor_of_one_is_the_designs_own_closed_loop():
    import yaml

    raw = yaml.safe_load((DESIGNS / "sweep_pid.yaml").read_text())
    spec_path = str(DESIGNS / "sweep_pid.yaml")
    same = evaluate_point(raw, spec_path, {"lung.params.R": 5, "mismatch.R": 1.0, "mismatch.C": 1.0})
    assert same["mismatch"]["plant_params"] == same["lung"]["params"]
    assert same["mismatch"]["mean"] == same["closed_loop"]["mean"]
    assert same["mismatch"]["max_pressure"] == same["closed_loop"]["max_pressure"]
    # a stiffer plant (half the compliance) than designed for: the same PI meets the pressure sooner
    stiff = evaluate_point(raw, spec_path, {"lung.params.R": 5, "mismatch.C": 0.5})
    assert stiff["controller"] == same["controller"]
    assert stiff["mismatch"]["plant_params"]["C"] == pytest.approx(0.5 * same["lung"]["params"]["C"])
    assert stiff["mismatch"]["mean"]["rise_time"] < same["closed_loop"]["mean"]["rise_time"]
    spec, mismatch = point_spec(raw, spec_path, {"target.pip": 30, "mismatch.R": 2})
    assert spec.target.pip == [30.0] and mismatch == {"R": 2.0}


def test_sweep_cli_writes_one_record_per_point(tmp_path, capsys):
    f = tmp_path / "over.yaml"
    f.write_text("chunk: 2\nparameters:\n  lung.params.C: [10, 50]\n  target.pip: [15, 35]\n")
    out = tmp_path / "s.jsonl"
    with pytest.raises(SystemExit) as e:
        main(["sweep", str(DESIGNS / "sweep_pid.yaml"), "--over", str(f), "--out", str(out), "--workers", "2"])
    assert e.value.code == 0
    recs = read_records(out)
    assert len(recs) == 4 and all(r["status"] == "ok" for r in recs)
    assert "design points pass every requirement" in capsys.readouterr().out


# ------------------------------------------------------------------------- CLI errors
def _one_line_exit_2(argv, capsys, what):
    with pytest.raises(SystemExit) as e:
        main(argv)
    out, err = capsys.readouterr()
    assert e.value.code == 2 and err.count("\n") == 1 and what in err and "Traceback" not in err, err


def test_cli_bad_arguments_exit_2_with_one_line(tmp_path, capsys):
    exists = tmp_path / "r.jsonl"
    exists.write_text("")
    f = str(BUNDLED / "synthetic" / "synth_R20_C20.csv")
    _one_line_exit_2(["batch", "diagnose", f, "--out", str(exists)], capsys, "pass --resume")
    _one_line_exit_2(["batch", "diagnose", f, "--out", str(tmp_path)], capsys, "is a directory")
    _one_line_exit_2(["batch", "diagnose", f, "--out", str(tmp_path / "no" / "r.jsonl")], capsys, "does not exist")
    _one_line_exit_2(["batch", "diagnose", str(tmp_path / "nothing*.csv"), "--out", str(tmp_path / "a.jsonl")],
                     capsys, "matches no file")
    _one_line_exit_2(["batch", "diagnose", f, "--model", "single_compartment+warp", "--out", str(tmp_path / "a.jsonl")],
                     capsys, "warp")
    _one_line_exit_2(["batch", "diagnose", f, "--out", str(tmp_path / "a.jsonl"), "--scheduler", "tcp://127.0.0.1:9"],
                     capsys, "cannot connect")
    for n in ("0", "2001"):   # an item that large would not fit one worker's memory budget
        _one_line_exit_2(["batch", "diagnose", f, "--kaggle-breaths", n, "--out", str(tmp_path / "a.jsonl")],
                         capsys, "2 breaths to 2000 breaths")
    assert not (tmp_path / "a.jsonl").exists()


# ------------------------------------------------------------------------- the real recordings
def _rw_files(respiraworks) -> list[Path]:
    files = sorted(respiraworks.rglob("*.dat"))
    assert len(files) == 32
    return files


def _fit_refusals(files) -> dict:
    """file -> the message of the single-compartment fit's refusal, for recordings it refuses (the
    2020-07-01 control tests hold the volume constant: the compliance is not determined)."""
    from ventctl.identify.fit import fit

    out = {}
    for f in files:
        try:
            fit("single_compartment", read_replay(f))
        except VentctlError as e:
            out[str(f)] = str(e)
    return out


def _check_real_records(recs, files):
    """One record per recording; an error record exactly where the fit refuses the data, with its message."""
    assert sorted(r["key"] for r in recs) == sorted(str(f) for f in files)
    refused = _fit_refusals(files)
    assert len(refused) < len(files) // 2
    assert {r["key"]: r["error"] for r in recs if r["status"] == "error"} == refused
    return [r for r in recs if r["status"] == "ok"]


def test_batch_diagnose_of_the_respiraworks_recordings_on_the_embedded_cluster(respiraworks, tmp_path, capsys):
    out = tmp_path / "r.jsonl"
    with pytest.raises(SystemExit) as e:
        main(["batch", "diagnose", str(respiraworks), "--out", str(out), "--workers", "2", "--progress"])
    assert e.value.code == 0
    captured = capsys.readouterr()
    ok = _check_real_records(read_records(out), _rw_files(respiraworks))
    for r in ok:
        res = r["result"]
        earning = [c["effect"] for c in res["candidates"] if c["earns"]]
        assert res["recommended"] == (earning[0] if earning else "none")  # the best-ranked earning effect
        assert res["noise_floor"] > 0 and res["recording"]["breaths"] >= 2
    assert "32/32" in captured.err  # the progress bar reached the end
    assert "recommended effect" in captured.out


def test_batch_fit_of_the_respiraworks_recordings_on_an_external_cluster(respiraworks, tmp_path, capsys):
    sched_file = tmp_path / "scheduler.json"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    common = ["--no-dashboard", "--host", "127.0.0.1"]
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--port", "0",
                               "--scheduler-file", str(sched_file), *common], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        t0 = time.monotonic()
        while not sched_file.exists() and time.monotonic() - t0 < CLUSTER_TIMEOUT_S:
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nworkers", "2",
                                       "--nthreads", "1", "--lifetime", f"{10 * CLUSTER_TIMEOUT_S}s", *common],
                                      env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client

        with Client(address, timeout=CLUSTER_TIMEOUT_S) as c:
            c.wait_for_workers(2, timeout=CLUSTER_TIMEOUT_S)
        out = tmp_path / "r.jsonl"
        with pytest.raises(SystemExit) as e:
            main(["batch", "diagnose", str(respiraworks / "*" / "*.dat"), "--analysis", "fit", "--out", str(out),
                  "--scheduler", address, "--progress"])
        assert e.value.code == 0
        ok = _check_real_records(read_records(out), _rw_files(respiraworks))
        assert all(r["result"]["params"]["R"] > 0 and r["result"]["params"]["C"] > 0 for r in ok)
        assert "32/32" in capsys.readouterr().err
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
