"""Errors a user can cause.

Every such error is a :class:`VentctlError`: its message says what is wrong, where (file, line,
column or field) and what would be valid. The CLI prints it as one line and exits with code 2;
library code raises it and never prints or exits.
"""

from __future__ import annotations


class VentctlError(Exception):
    """Base class of every error that bad user input can cause."""


class InputFileError(VentctlError):
    """A replay or data file that cannot be read as what it claims to be.

    Parameters
    ----------
    path : str
        File the problem is in.
    message : str
        What is wrong and what would be valid.
    line : int, optional
        1-based line number in the file, when the problem is on one line.
    column : str, optional
        Column name, when the problem is in one column.
    """

    def __init__(self, path: str, message: str, line: int | None = None, column: str | None = None):
        self.path = str(path)
        self.line = line
        self.column = column
        where = self.path
        if line is not None:
            where += f":{line}"
        if column is not None:
            where += f": column '{column}'"
        super().__init__(f"{where}: {message}")


class ModelError(VentctlError):
    """A model description (effect name, parameter value, chain) that is not valid."""


class FitError(VentctlError):
    """Data that cannot support the requested fit (too short, no excitation, ...)."""


class SpecError(VentctlError):
    """A design spec that is not valid; ``messages`` holds one line per bad field."""

    def __init__(self, message: str, messages: list[str] | None = None):
        super().__init__(message)
        self.messages = messages or [message]


class DataNotFoundError(VentctlError):
    """Real data that were asked for but are not present."""


class TuningError(VentctlError):
    """A design that cannot be computed for this plant (e.g. a non-positive gain results)."""


class InvalidGainsError(VentctlError, ValueError):
    """PID gains or timing that are not valid (negative, non-finite, dt <= 0)."""


class ControllerError(VentctlError, ValueError):
    """A controller asked for something it cannot do (an MPC horizon < 1, targets that do not match
    the loops it runs, a lung model it cannot predict with, ...)."""


class FetchError(VentctlError):
    """A download that failed: offline, unreachable, HTTP error, or a file that does not parse."""
