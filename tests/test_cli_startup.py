"""Start-up: ``ventctl --help`` lists every command without importing any, and light commands
(``info``) do not pay for python-control, CasADi, scipy or matplotlib. (The timings are in
bench/bench_startup.py; this checks the behaviour that gives them.)"""

import importlib
import os
import subprocess
import sys
from pathlib import Path

import click
import pytest

from ventctl.cli.app import cli
from ventctl.cli.commands import COMMANDS

ROOT = Path(__file__).resolve().parent.parent
HEAVY = ("control", "casadi", "matplotlib", "scipy", "osqp", "pydantic", "yaml", "scipy.signal", "scipy.stats", "rich")

_PROBE = """
import sys
from ventctl.cli import main
try:
    main(sys.argv[1:])
except SystemExit as e:
    code = e.code
from ventctl.lazy import is_loaded
heavy = sorted(m for m in {heavy!r} if is_loaded(m))
cmds = sorted(m for m in sys.modules if m.startswith("ventctl.cli.") and m not in ("ventctl.cli.app", "ventctl.cli.commands"))
print("RESULT", code, ",".join(heavy) or "-", ",".join(cmds) or "-")
"""


def _imports(*argv: str) -> tuple[int, set[str], set[str]]:
    p = subprocess.run([sys.executable, "-c", _PROBE.format(heavy=HEAVY), *argv], capture_output=True, text=True,
                       timeout=120, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    _, code, heavy, cmds = line.split(" ")
    return int(code), set(heavy.split(",")) - {"-"}, set(cmds.split(",")) - {"-"}


def test_help_lists_every_command_and_imports_none():
    code, heavy, cmds = _imports("--help")
    assert code == 0
    assert heavy == set() and cmds == set()


def test_info_imports_no_heavy_library():
    code, heavy, cmds = _imports("info", str(ROOT / "data" / "synthetic" / "synth_R20_C20.csv"))
    assert code == 0
    assert not heavy & {"control", "casadi", "matplotlib", "scipy", "osqp"}, heavy
    assert cmds == {"ventctl.cli.info"}


def test_diagnose_imports_neither_python_control_nor_scipy_signal():
    """The diagnosis needs numpy, scipy's least squares and CasADi: not python-control (which pulls
    matplotlib), scipy.signal or scipy.stats (the exact discretisation is scipy.linalg's expm), and its
    JSON output draws nothing (no rich)."""
    code, heavy, cmds = _imports("diagnose", str(ROOT / "data" / "synthetic" / "synth_R20_C20.csv"), "--json")
    assert code == 0
    assert {"casadi", "scipy"} <= heavy
    assert not heavy & {"control", "matplotlib", "scipy.signal", "scipy.stats", "osqp", "rich"}, heavy
    assert "ventctl.cli.fit" in cmds


def test_help_output_names_every_command_with_its_short_help():
    r = subprocess.run([sys.executable, "-c", "from ventctl.cli import main; main()", "--help"], capture_output=True,
                       text=True, timeout=60, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    lines = r.stdout.split("Commands:")[1].splitlines()
    listed = {ln.split()[0] for ln in lines if ln.strip()}
    assert listed == set(COMMANDS)


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_registry_matches_the_real_command(name):
    """The static table (module, short help) agrees with the command its module registers."""
    module, short = COMMANDS[name]
    importlib.import_module(module)
    cmd = cli.commands[name]
    assert cmd.name == name
    assert cmd.get_short_help_str(limit=10_000) == short


def test_every_registered_command_is_in_the_registry():
    for module in {m for m, _ in COMMANDS.values()}:
        importlib.import_module(module)
    assert set(cli.commands) == set(COMMANDS)
    assert cli.list_commands(click.Context(cli)) == sorted(COMMANDS)


@pytest.mark.parametrize("argv", [
    ["tune", "--R", "20", "--C", "20", "--dt", "5"],
    ["evaluate", "--out", "/proc/x"],
    ["bode", "designs/default.yaml", "--out", "nonexist/sub/b.png"],
    ["step", "designs/default.yaml", "--out", "/proc/x/s.png"],
    ["synth", "--R", "20", "--C", "20", "--out", "/proc/x.csv"],
    ["diagnose", "data/synthetic/synth_R20_C20.csv", "--report", "/proc/x"],
], ids=lambda a: " ".join(a[:1] + a[-2:]))
def test_bad_options_are_refused_before_any_heavy_library_loads(argv):
    code, heavy, _ = _imports(*argv)
    assert code == 2
    assert not heavy & {"control", "casadi", "matplotlib", "osqp"}, heavy


def test_the_cli_freezes_the_collector_at_exit_and_its_output_is_whole():
    """``main`` registers one exit handler that moves what lives until exit to the collector's permanent
    generation (the interpreter's final collections skip it); the command's output is complete and the
    handlers registered before it still run."""
    probe = ("import atexit, gc, sys\n"
             "atexit.register(lambda: print('FROZEN', gc.get_freeze_count() > 0))\n"
             "from ventctl.cli import main\n"
             "for argv in (['--help'], sys.argv[1:]):\n"
             "    try:\n"
             "        main(argv)\n"
             "    except SystemExit as e:\n"
             "        assert e.code == 0, e.code\n")
    p = subprocess.run([sys.executable, "-c", probe, "diagnose", str(ROOT / "data" / "synthetic" / "synth_R20_C20.csv"),
                        "--json"], capture_output=True, text=True, timeout=300, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert lines[-1] == "FROZEN True"
    import json
    assert json.loads(lines[-2])["recommended"]


def test_the_cli_sets_openblas_threads_only_before_numpy_loads(monkeypatch, capsys):
    """OpenBLAS reads OPENBLAS_NUM_THREADS when numpy loads: set later, it would change nothing and tell
    the fit (which skips its own thread limit when the variable says one thread) something untrue."""
    from ventctl.cli import main
    assert "numpy" in sys.modules
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    with pytest.raises(SystemExit):
        main(["--help"])
    capsys.readouterr()
    assert "OPENBLAS_NUM_THREADS" not in os.environ
