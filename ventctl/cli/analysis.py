"""``ventctl bode SPEC`` and ``ventctl step SPEC``: the analysis scripts as commands."""

from __future__ import annotations

import click

from ventctl.analysis import bode_figure, load_design, margins_table, step_figure
from ventctl.cli.app import cli
from ventctl.cli.options import writable_file
from ventctl.report.html import png_bytes, write_atomic


@cli.command("bode")
@click.argument("spec", type=click.Path(dir_okay=False))
@click.option("--out", default="bode.png", show_default=True, type=click.Path(dir_okay=False), callback=writable_file("--out"),
              help="PNG file.")
def bode(spec, out) -> None:
    """Bode plot of the design SPEC's linearised plant at each operating point and of its loop."""
    design = load_design(spec)
    write_atomic(out, png_bytes(bode_figure(design)))
    for row in margins_table(design):
        click.echo(f"u_in {row['u_in']:g} %: PM {row['phase_margin_deg']} deg, GM {row['gain_margin_db']} dB, Ms {row['ms']}")
    click.echo(f"wrote {out}")


@cli.command("step")
@click.argument("spec", type=click.Path(dir_okay=False))
@click.option("--out", default="step.png", show_default=True, type=click.Path(dir_okay=False), callback=writable_file("--out"),
              help="PNG file.")
def step(spec, out) -> None:
    """Closed-loop breaths of the design SPEC, with rise, overshoot and settling marked."""
    fig, breaths = step_figure(load_design(spec))
    write_atomic(out, png_bytes(fig))
    for b in breaths:
        click.echo(f"PIP {b['target_pip']:g} cmH2O: rise {b['rise_time']} s, overshoot {b['overshoot']} %, "
                   f"settling {b['settling_5']} s")
    click.echo(f"wrote {out}")
