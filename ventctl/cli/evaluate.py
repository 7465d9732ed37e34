"""``ventctl evaluate [SPEC]``: the main job - a design from spec to verdict, with a report."""

from __future__ import annotations

import sys

import click
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from ventctl.cli.app import cli
from ventctl.cli.fmt import gains_text, num, params_text
from ventctl.metrics import plateau_error
from ventctl.cli.options import writable_dir

#: stages of an evaluation, for the progress bar
STAGES = ("data", "lung", "open-loop test", "closed loop", "metrics", "limiting causes", "population")


def _num(x, fmt=".3g") -> str:
    return "-" if x is None or x != x else format(x, fmt)


def print_evaluation(ev, console: Console, out_dir) -> None:
    """Terminal summary: verdict, identified model, open-loop test, controller, closed loop, requirements."""
    from ventctl.analysis import format_margins_row, margins_table
    from ventctl.report.evaluation import verdict_text

    verdict = verdict_text(ev)
    console.print(f"[bold {'green' if ev.passed else 'red'}]{verdict}[/]")
    lung = ev.lung
    params = params_text(lung.params)
    console.print(f"[bold]{ev.spec.name}[/bold]\nlung {lung.model} ({lung.source}): {params}")
    if ev.diagnosis:
        console.print(f"diagnosis: recommended effect [bold]{ev.diagnosis.get('recommended')}[/bold]")
    if ev.open_loop:
        t = Table(title="open-loop test (R, C: single-compartment fit per replay, R cmH2O/(L/s), C mL/cmH2O; "
                        "MAE cmH2O: the design's model)", title_justify="left")
        for name in ("replay", "R label", "R fit", "C label", "C fit", "fit MAE", "mode", "open-loop MAE", "MAE insp."):
            t.add_column(name, justify="left" if name in ("replay", "mode") else "right")
        for r in ev.open_loop:
            t.add_row(r.name, _num(r.R_label, "g"), _num(r.R_fit, ".2f"), _num(r.C_label, "g"), _num(r.C_fit, ".2f"),
                      _num(r.fit_mae, ".3f"), r.mode, _num(r.mae, ".3f"), _num(r.mae_inspiration, ".3f"))
        console.print(t)
    info = ev.controller
    gains = f": {gains_text(info.gains)}" if info.gains else ""
    console.print(f"controller {info.type} ({info.method}){gains}")
    for row in margins_table(ev.design):
        console.print(format_margins_row(row))
    t = Table(title="closed loop, predicted (per PIP level)", title_justify="left")
    for name in ("PIP cmH2O", "rise s", "overshoot %", "settling 5 % s", "plateau err (p - PIP) cmH2O", "ringing", "L1 cmH2O s"):
        t.add_column(name, justify="right")
    for p, s in ev.closed_loop.by_pip.items():
        t.add_row(p, _num(s["rise_time"]), _num(s["overshoot"]), _num(s["settling_5"]), _num(plateau_error(s["sse"])),
                  _num(s["ring_crossings"]), _num(s["l1"]))
    console.print(t)
    for c in ev.comparison:
        for m, v in (c.recorded_loop or {}).get("models", {}).items():
            console.print(f"recorded loop of {c.replay} predicted by {m}: overshoot error "
                          f"{_num(v['overshoot_mean_abs_error'])} points, rise-time error {_num(v['rise_time_mean_abs_error'])} s, "
                          f"pressure MAE {_num(v['pressure_mae'])} cmH2O")
    for r in ev.requirements:
        verdict = "[green]PASS[/green]" if r.passed else "[red]FAIL[/red]"
        console.print(f"{verdict} {r.name}: {num(r.value, r.unit, none='missing')} (limit {num(r.limit, r.unit)}; {r.where})")
        if r.cause:
            console.print(f"     limiting cause: {r.cause}")
    console.print(f"report: {out_dir}/report.html")


@cli.command("evaluate")
@click.argument("spec", required=False, type=click.Path(dir_okay=False))
@click.option("--out", "out_dir", default="ventctl-report", show_default=True, type=click.Path(file_okay=False),
              callback=writable_dir("--out"), help="Directory for results.json, report.html and the PNG figures.")
@click.option("--json", "as_json", is_flag=True, help="Print results.json on stdout and nothing else.")
def evaluate(spec, out_dir, as_json) -> int:
    """Evaluate the design SPEC (default: designs/default.yaml on the bundled data): identify the
    lung, tune the controller, simulate the closed loop, compare with the data, check the
    requirements. Exit 0 when every requirement passes, 1 when one fails, 2 on bad input."""
    # the pipeline and matplotlib only once the options are valid
    from ventctl.evaluation import evaluate as run_evaluate
    from ventctl.report.evaluation import results_json, write_outputs

    tty = sys.stdout.isatty()
    console = Console(width=None if tty else 160)
    if tty and not as_json:
        with Progress(console=console, transient=True) as bar:
            task = bar.add_task("evaluate", total=len(STAGES))
            ev = run_evaluate(spec, progress=lambda stage: bar.update(task, advance=1, description=stage))
    else:
        ev = run_evaluate(spec)
    write_outputs(ev, out_dir)
    if as_json:
        click.echo(results_json(ev), nl=False)
    else:
        print_evaluation(ev, console, out_dir)
    return 0 if ev.passed else 1
