"""The registry of ``ventctl`` sub-commands: name -> (module, short help).

A command's module is imported only when the command runs (or its own ``--help`` is asked for);
``ventctl --help`` lists the commands from this table without importing any of them, so start-up
pays for click alone. Adding a command is one line here; its module registers it on
:data:`ventctl.cli.app.cli` with ``@cli.command(NAME)`` (or ``@cli.group(NAME)``). The short help
is the first sentence of the command's docstring (``tests/test_cli_startup.py`` checks they agree).
"""

COMMANDS: dict[str, tuple[str, str]] = {
    "batch": ("ventctl.cli.batch", "Batch jobs on dask.distributed: many recordings at once, and Kaggle-shaped synthetic files."),
    "bode": ("ventctl.cli.analysis", "Bode plot of the design SPEC's linearised plant at each operating point and of its loop."),
    "data": ("ventctl.cli.data", "Real measurement data: list what is found locally, fetch what is not."),
    "diagnose": ("ventctl.cli.fit", "Find the physical effect the model is missing: try every effect, refit, rank by evidence (error reduction, BIC, plausibility, residual signature); \"none\" when nothing earns its parameters."),
    "evaluate": ("ventctl.cli.evaluate", "Evaluate the design SPEC (default: designs/default.yaml on the bundled data): identify the lung, tune the controller, simulate the closed loop, compare with the data, check the requirements."),
    "fit": ("ventctl.cli.fit", "Fit a lung model to a recording (flow-driven when it carries flow, else command-driven)."),
    "info": ("ventctl.cli.info", "Describe the replay FILE: format, duration, dt, breaths, columns and their ranges, flow- or command-driven, labels (R cmH2O/(L/s), C mL/cmH2O, PEEP, PIP cmH2O)."),
    "metrics": ("ventctl.cli.metrics", "Per-breath metrics of the recording FILE, relative to each breath's PEEP and PIP: rise time 10-90 % and t90 (s), overshoot (% of PIP-PEEP), settling 2 %/5 % (s, '-' = not settled within the plateau), steady-state error (cmH2O), ringing (band crossings, plateau peak-to-peak cmH2O, damping ratio), noise (cmH2O), PEEP error (cmH2O), L1 loss (cmH2O s); then the summary."),
    "spec": ("ventctl.cli.spec", "YAML design specs: print the schema or its reference, or check a spec file."),
    "step": ("ventctl.cli.analysis", "Closed-loop breaths of the design SPEC, with rise, overshoot and settling marked."),
    "sweep": ("ventctl.cli.batch", "Evaluate the design SPEC at every point of a population (--over) on a Dask cluster: one JSON record per point in --out (verdict, requirements, gains, closed-loop means, and the closed loop on the mismatched plant), then a summary."),
    "synth": ("ventctl.cli.synth", "Synthesise a replay: a lung (R, C) plus optional hidden effects, under per-breath random PI control with command excitation and sensor noise, written as a canonical ventctl CSV."),
    "twin": ("ventctl.cli.twin", "A twin of a real ventilator: identified lungs, actuators and the recorded controller."),
    "tune": ("ventctl.cli.tune", "Tune a controller for the lung of SPEC (a YAML design spec: any lung, fitted or given, PID tunings, scheduled PID or MPC) or of a single compartment (--R/--C) behind the tanh valve, and print gains, margins of the whole plant linearised at u0 and at each operating point (gain, phase, delay, disk, Ms) and metrics: the linear prediction and the nonlinear closed loop over the scored breaths."),
}
