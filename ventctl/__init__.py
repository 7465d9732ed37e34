"""ventctl: a control-engineering design workbench for ventilator pressure control.

Units everywhere (see :mod:`ventctl.units`): pressure cmH2O, flow L/s, volume L, time s,
resistance cmH2O/(L/s); compliance is mL/cmH2O in user-facing places and L/cmH2O inside
equations. Defaults shared by the library and the CLI live in :mod:`ventctl.defaults`.

The public API (imported lazily: ``import ventctl`` stays cheap, each name loads its module on
first use)::

    from ventctl import load_spec, build_design, evaluate      # spec -> Design -> Evaluation
    from ventctl import LungModel, Plant, read_replay, fit, diagnose
"""

from __future__ import annotations

from importlib import import_module

#: public name -> module that defines it (one meaning per name)
_EXPORTS = {
    # data
    "Replay": "ventctl.replay", "read_replay": "ventctl.io", "read_replays": "ventctl.io",
    "write_replay": "ventctl.io",
    # models
    "LungModel": "ventctl.physics.lung", "SingleCompartment": "ventctl.physics.lung",
    "Plant": "ventctl.physics.plant", "OperatingPoint": "ventctl.physics.plant",
    "TanhValve": "ventctl.physics.valve", "TableValve": "ventctl.physics.valve",
    "ValveDynamics": "ventctl.physics.valve",
    # identification
    "fit": "ventctl.identify.fit", "FitResult": "ventctl.identify.fit", "diagnose": "ventctl.identify.diagnose",
    "Diagnosis": "ventctl.identify.diagnose",
    # control
    "PID": "ventctl.control.pid", "ScheduledPID": "ventctl.control.schedule", "PressureMPC": "ventctl.control.mpc",
    "LinearPlant": "ventctl.control.tuning", "TunedPID": "ventctl.control.tuning", "Margins": "ventctl.control.tuning",
    # simulation, metrics
    "simulate_closed_loop": "ventctl.sim.closed_loop", "closed_loop_metrics": "ventctl.metrics",
    # designs
    "DesignSpec": "ventctl.spec", "load_spec": "ventctl.spec", "Design": "ventctl.design",
    "build_design": "ventctl.design", "register_controller": "ventctl.design",
    "Evaluation": "ventctl.evaluation", "Requirement": "ventctl.evaluation", "evaluate": "ventctl.evaluation",
    # errors
    "VentctlError": "ventctl.errors", "InputFileError": "ventctl.errors", "ModelError": "ventctl.errors",
    "FitError": "ventctl.errors", "SpecError": "ventctl.errors", "TuningError": "ventctl.errors",
    "InvalidGainsError": "ventctl.errors", "ControllerError": "ventctl.errors", "DataNotFoundError": "ventctl.errors",
    "FetchError": "ventctl.errors",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def _version() -> str:
    """The installed distribution's version (importlib.metadata costs tens of ms: read on first use)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ventctl")
    except PackageNotFoundError:  # running from a source tree that is not installed
        return "0.0.0+unknown"


def __getattr__(name: str):
    if name == "__version__":
        value = _version()
        globals()[name] = value
        return value
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'ventctl' has no attribute {name!r}")
    value = getattr(import_module(module), name)
    globals()[name] = value  # cache: the next access is a plain attribute
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
