"""In-process runs of ventctl's CLI for the tests (imported by the test modules)."""

import pytest

from ventctl.cli import main


def run(capsys, *argv):
    """``ventctl ARGV`` in process: (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as e:
        main(list(argv))
    out, err = capsys.readouterr()
    return e.value.code, out, err


def one_line_exit_2(code, out, err, *needles):
    """A bad input's contract: exit 2, nothing on stdout, one line on stderr naming ``needles``, no traceback."""
    assert code == 2 and out == "" and err.count("\n") == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, (n, err)
