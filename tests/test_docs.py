"""Every command in the README and docs/ runs (exit 0 or, for evaluate, 1 = a requirement failed),
and the generated references are up to date."""

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from ventctl.cli.reference import cli_reference_markdown

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
#: commands that need what tests must not use (the network) or install things
SKIP = ("pip install", "data fetch")


def _blocks(text: str, lang: str):
    return re.findall(rf"```{lang}\n(.*?)```", text, flags=re.S)


def _commands():
    out = []
    for doc in DOCS:
        for block in _blocks(doc.read_text(), "bash"):
            for line in block.replace("\\\n", " ").splitlines():
                line = line.strip()
                if not line or line.startswith("#") or "<" in line or any(s in line for s in SKIP):
                    continue
                if line.startswith(("ventctl ", "python scripts/", "python -m pytest")):
                    out.append((doc.name, line))
    return out


COMMANDS = [c for c in _commands() if not c[1].startswith("python -m pytest")]


@pytest.fixture()
def workdir(tmp_path):
    for name in ("data", "designs", "scripts"):
        (tmp_path / name).symlink_to(ROOT / name)
    return tmp_path


def test_docs_have_commands():
    assert len(COMMANDS) >= 8


@pytest.mark.parametrize("doc,command", COMMANDS, ids=[f"{d}:{c[:50]}" for d, c in COMMANDS])
def test_documented_command_runs(doc, command, workdir):
    argv = shlex.split(command)
    if argv[0] == "ventctl":
        argv = [sys.executable, "-c", "from ventctl.cli import main; main()", *argv[1:]]
    else:
        argv = [sys.executable, *argv[1:]]
    proc = subprocess.run(argv, cwd=workdir, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "MPLBACKEND": "Agg"})
    allowed = (0, 1) if " evaluate" in command else (0,)
    assert proc.returncode in allowed, f"{doc}: {command}\n{proc.stderr[-2000:]}"
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("doc", [d for d in DOCS if _blocks(d.read_text(), "python")], ids=lambda d: d.name)
def test_documented_python_runs(doc, workdir, monkeypatch):
    monkeypatch.chdir(workdir)
    for block in _blocks(doc.read_text(), "python"):
        exec(compile(block, str(doc), "exec"), {})


def _usage_neutral(text: str) -> str:
    # click >= 8.5 writes a group's usage as "[COMMAND]", older releases as "COMMAND": not a content change
    return text.replace("[COMMAND]", "COMMAND")


def test_cli_reference_is_generated():
    assert _usage_neutral((ROOT / "docs" / "cli.md").read_text()) == _usage_neutral(cli_reference_markdown()), \
        "docs/cli.md is stale: run 'python -m ventctl.cli.reference > docs/cli.md'"
