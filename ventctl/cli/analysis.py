"""``ventctl bode SPEC`` and ``ventctl step SPEC``: the analysis scripts as commands."""

from __future__ import annotations

import click

from ventctl.analysis import bode_figure, format_margins_row, load_design, margins_table, step_figure
from ventctl.cli.app import cli
from ventctl.report.html import png_bytes, write_atomic


def _num(x, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


@cli.command("bode")
@click.argument("spec", type=click.Path(dir_okay=False))
@click.option("--out", default="bode.png", show_default=True, type=click.Path(dir_okay=False), help="PNG file.")
def bode(spec, out) -> None:
    """Bode plot of the design SPEC's linearised plant at each operating point and of its loop."""
    design = load_design(spec)
    write_atomic(out, png_bytes(bode_figure(design)))
    for row in margins_table(design):
        click.echo(format_margins_row(row))
    click.echo(f"wrote {out}")


@cli.command("step")
@click.argument("spec", type=click.Path(dir_okay=False))
@click.option("--out", default="step.png", show_default=True, type=click.Path(dir_okay=False), help="PNG file.")
def step(spec, out) -> None:
    """Closed-loop breaths of the design SPEC, with rise, overshoot and settling marked."""
    fig, closed = step_figure(load_design(spec))
    write_atomic(out, png_bytes(fig))
    for p, s in closed.by_pip.items():
        click.echo(f"PIP {p} cmH2O: rise {_num(s['rise_time'], '.3f')} s, overshoot {_num(s['overshoot'], '.1f')} %, "
                   f"plateau error {_num(s['sse'], '+.2f')} cmH2O, settling (5 %) {_num(s['settling_5'], '.3f')} s")
    click.echo(f"wrote {out}")
