"""Command-line interface (thin: parse, call the library, print, exit code).

Exit codes: 0 success, 1 a requirement or check failed, 2 bad input (one line on stderr, no
traceback, nothing written).
"""

from __future__ import annotations

import atexit
import gc
import os
import sys

import click

from ventctl.cli.app import cli
from ventctl.errors import VentctlError


#: OpenBLAS threads of a ventctl process unless the environment says otherwise: its linear algebra is
#: on matrices of a few states and parameters, where waking a second BLAS thread costs milliseconds
#: per call on a loaded machine and never pays (set before numpy loads: no command imports it up front)
BLAS_THREADS = {"OPENBLAS_NUM_THREADS": "1"}


def _fast_exit() -> None:
    """At interpreter exit (an ``atexit`` handler), move every object to the garbage collector's permanent
    generation (``gc.freeze``): the interpreter's final collections then skip what lives until exit
    anyway (numpy's, scipy's and CasADi's modules: 81 -> 18 ms of teardown on this machine). The other
    exit handlers still run and the command's output is already flushed; cyclic garbage left at exit is
    reclaimed by the operating system instead of the collector."""
    gc.freeze()


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``ventctl`` console script."""
    if "numpy" not in sys.modules:          # read when numpy loads: later it would only mislead
        for k, v in BLAS_THREADS.items():
            os.environ.setdefault(k, v)
    atexit.unregister(_fast_exit)
    atexit.register(_fast_exit)             # once, whatever the number of calls (tests call main in process)
    try:
        rv = cli.main(args=argv, prog_name="ventctl", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("ventctl: aborted", err=True)
        sys.exit(130)
    except click.UsageError as e:
        cmd = e.ctx.command_path if e.ctx is not None else "ventctl"
        click.echo(f"{cmd}: {e.format_message()}".replace("\n", " "), err=True)
        sys.exit(2)
    except click.ClickException as e:
        click.echo(f"ventctl: {e.format_message()}".replace("\n", " "), err=True)
        sys.exit(e.exit_code)
    except VentctlError as e:
        for line in getattr(e, "messages", None) or [str(e)]:
            click.echo(f"ventctl: error: {line}".replace("\n", " "), err=True)
        sys.exit(2)
    sys.exit(rv if isinstance(rv, int) else 0)
