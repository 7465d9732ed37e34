"""ventctl: a control-engineering design workbench for ventilator pressure control.

Units everywhere (see :mod:`ventctl.units`): pressure cmH2O, flow L/s, volume L, time s,
resistance cmH2O/(L/s); compliance is mL/cmH2O in user-facing places and L/cmH2O inside
equations.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ventctl")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

from ventctl.errors import VentctlError  # noqa: E402


def __getattr__(name: str):
    # numpy (via Replay) only when Replay is used: ``ventctl --help`` starts without it
    if name == "Replay":
        from ventctl.replay import Replay

        return Replay
    raise AttributeError(f"module 'ventctl' has no attribute {name!r}")

__all__ = ["Replay", "VentctlError", "__version__"]
