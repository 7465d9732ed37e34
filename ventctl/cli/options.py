"""Option types and checks shared by the commands: bounded numbers (:mod:`ventctl.limits`) and output
paths checked before any work starts. A bad value is a click usage error: one line naming the
option, exit code 2."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import click

from ventctl.limits import Bound


class Bounded(click.ParamType):
    """A number inside a :class:`ventctl.limits.Bound` (a float, or an int for a count)."""

    def __init__(self, bound: Bound):
        self.bound = bound
        self.name = "integer" if bound.integer else "float"

    def convert(self, value, param, ctx):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            v = value
        else:
            try:
                v = (int if self.bound.integer else float)(value)
            except ValueError:
                self.fail(f"{value!r} is not {'an integer' if self.bound.integer else 'a number'}", param, ctx)
        msg = self.bound.problem(v)
        if msg is not None:
            self.fail(msg, param, ctx)
        return v

    def get_metavar(self, param, ctx=None):
        lo, hi = self.bound.lo, self.bound.hi
        return f"{'INTEGER' if self.bound.integer else 'FLOAT'} {lo:g}..{hi:g}"


def writable_path(path: str | os.PathLike, option: str, directory: bool = False) -> Path:
    """Check, before any work, that ``path`` can be written; return it as a Path.

    A file (``directory`` False) needs an existing parent directory and must not be a directory; a
    directory may be created, below an existing ancestor directory. Either way a probe file is
    created and removed in the directory that will receive the output, so read-only file systems,
    permissions and pseudo file systems (/proc) are caught.

    Raises
    ------
    click.BadParameter
        One line naming ``option``, what is wrong and what would be valid.
    """
    p = Path(path)
    what = "directory" if directory else "file"

    def bad(msg: str):
        raise click.BadParameter(f"{str(path)!r}: {msg}; give a {what} path in a writable directory",
                                 param_hint=f"'{option}'")

    if directory:
        if p.exists() and not p.is_dir():
            bad("exists and is not a directory")
        target = p
        while not target.exists():
            if target.parent == target:
                break
            target = target.parent
        if not target.is_dir():
            bad(f"{str(target)!r} is not a directory")
    else:
        if p.is_dir():
            bad("is a directory")
        target = p.parent if str(p.parent) else Path(".")
        if not target.exists():
            bad(f"the directory {str(target)!r} does not exist")
        if not target.is_dir():
            bad(f"{str(target)!r} is not a directory")
    try:
        fd, probe = tempfile.mkstemp(prefix=".ventctl-probe-", dir=target)
    except OSError as e:
        bad(f"cannot write in {str(target)!r} ({e.strerror or e.__class__.__name__})")
    os.close(fd)
    os.unlink(probe)
    return p


def writable_file(option: str):
    """A click callback checking a file output option with :func:`writable_path` (None passes)."""
    def callback(ctx, param, value):
        return value if value is None else str(writable_path(value, option))
    return callback


def writable_dir(option: str):
    """A click callback checking a directory output option with :func:`writable_path` (None passes)."""
    def callback(ctx, param, value):
        return value if value is None else str(writable_path(value, option, directory=True))
    return callback
