"""``ventctl bode SPEC`` and ``ventctl step SPEC``: the analysis scripts as commands."""

from __future__ import annotations

import click

from ventctl.cli.app import cli
from ventctl.cli.fmt import num
from ventctl.metrics import plateau_error
from ventctl.cli.options import writable_file
from ventctl.report.html import png_bytes, write_atomic


@cli.command("bode")
@click.argument("spec", type=click.Path(dir_okay=False))
@click.option("--out", default="bode.png", show_default=True, type=click.Path(dir_okay=False), callback=writable_file("--out"),
              help="PNG file.")
def bode(spec, out) -> None:
    """Bode plot of the design SPEC's linearised plant at each operating point and of its loop."""
    from ventctl.analysis import bode_figure, format_margins_row, load_design, margins_table  # once the options are valid

    design = load_design(spec)
    write_atomic(out, png_bytes(bode_figure(design)))
    for row in margins_table(design):
        click.echo(format_margins_row(row))
    click.echo(f"wrote {out}")


@cli.command("step")
@click.argument("spec", type=click.Path(dir_okay=False))
@click.option("--out", default="step.png", show_default=True, type=click.Path(dir_okay=False), callback=writable_file("--out"),
              help="PNG file.")
def step(spec, out) -> None:
    """Closed-loop breaths of the design SPEC, with rise, overshoot and settling marked."""
    from ventctl.analysis import load_design, step_figure  # once the options are valid

    fig, closed = step_figure(load_design(spec))
    write_atomic(out, png_bytes(fig))
    worst = {}
    for b in closed.per_breath:  # the requirements take the worst breath, the lines below the mean
        if b["overshoot"] is not None:
            worst[b["target_pip"]] = max(worst.get(b["target_pip"], b["overshoot"]), b["overshoot"])
    for p, s in closed.by_pip.items():  # one line per PIP level
        click.echo(f"PIP {num(p, 'cmH2O')}: rise {num(s['rise_time'], 's')}, overshoot {num(s['overshoot'], '%')}, "
                   f"plateau error (p - PIP) {num(plateau_error(s['sse']), 'cmH2O', signed=True)}, "
                   f"settling (5 %) {num(s['settling_5'], 's', none='not within the plateau')} "
                   f"(means over the breaths; worst-breath overshoot {num(worst.get(float(p)), '%')})")
    click.echo(f"wrote {out}")
