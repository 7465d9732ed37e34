"""``ventctl evaluate``: the main job (open-loop test of the bundled or given replays)."""

from __future__ import annotations

import json
import sys

import click
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from ventctl.cli.app import cli
from ventctl.evaluate import evaluate as run_evaluate


def _num(x, fmt=".2f") -> str:
    return "-" if x is None else format(x, fmt)


def print_evaluation(ev, console: Console) -> None:
    """Terminal table: labelled vs identified R and C, and the open-loop MAE per replay."""
    t = Table(title=f"open-loop test (single compartment) - {ev.source}", title_justify="left")
    for name in ("replay", "R label", "R fit", "C label", "C fit", "fit MAE", "mode",
                 "open-loop MAE", "MAE insp."):
        t.add_column(name, justify="left" if name in ("replay", "mode") else "right")
    for r in ev.rows:
        t.add_row(r.name, _num(r.R_label, "g"), _num(r.R_fit), _num(r.C_label, "g"), _num(r.C_fit),
                  _num(r.fit_mae, ".3f"), r.mode, _num(r.mae, ".3f"), _num(r.mae_inspiration, ".3f"))
    console.print(t)
    console.print("units: R cmH2O/(L/s), C mL/cmH2O, MAE cmH2O")


@cli.command("evaluate")
@click.argument("paths", nargs=-1, type=click.Path(exists=False))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout and nothing else.")
def evaluate(paths: tuple, as_json: bool) -> None:
    """Run the open-loop test: fit R, C, P0 to each replay, replay its recorded valve command
    through the fitted model, and report the pressure error (default: the bundled data/)."""
    tty = sys.stdout.isatty()
    console = Console(width=None if tty else 160)
    show_progress = not as_json and tty
    if show_progress:
        with Progress(console=console, transient=True) as bar:
            task = bar.add_task("replays", total=None)
            ev = run_evaluate(list(paths) or None, progress=lambda name: bar.advance(task))
    else:
        ev = run_evaluate(list(paths) or None)
    if as_json:
        click.echo(json.dumps(ev.to_dict(), allow_nan=False))
    else:
        print_evaluation(ev, console)
