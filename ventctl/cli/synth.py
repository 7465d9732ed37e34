"""``ventctl synth``: write synthetic replays from a reference lung under PI control."""

from __future__ import annotations

from pathlib import Path

import click

from ventctl import limits
from ventctl.cli.app import cli
from ventctl.cli.options import Bounded, writable_dir, writable_file
from ventctl.errors import VentctlError
from ventctl.io import write_replay
from ventctl.physics.effects import effect_class
from ventctl.synth import SynthConfig, bundled_configs, synthesize


@cli.command("synth")
@click.option("--R", "R", type=float, help="Reference resistance, cmH2O/(L/s).")
@click.option("--C", "C", type=float, help="Reference compliance, mL/cmH2O.")
@click.option("--peep", type=float, default=5.0, show_default=True, help="PEEP, cmH2O.")
@click.option("--dt", type=Bounded(limits.DT), default=0.03, show_default=True, help="Sample period, s.")
@click.option("--breaths", type=Bounded(limits.SYNTH_BREATHS), default=30, show_default=True, help="Number of breaths.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")
@click.option("--no-flow", is_flag=True, help="Leave the flow column out (command-driven recording).")
@click.option("--effect", "effects", multiple=True, metavar="NAME",
              help="Hidden physical effect of the reference lung (repeatable), e.g. rohrer_resistance.")
@click.option("--param", "params", multiple=True, metavar="K=V",
              help="Effect parameter in user units (repeatable), e.g. K2=30, Ct=2 (mL/cmH2O), delay=0.05.")
@click.option("--out", type=click.Path(dir_okay=False), callback=writable_file("--out"), help="Output canonical CSV file.")
@click.option("--bundled", type=click.Path(file_okay=False), callback=writable_dir("--bundled"),
              help="Instead: regenerate the bundled SYNTHETIC set (9 QuickLung settings, DIR/synthetic/synth_R*_C*.csv) into this directory.")
def synth(R, C, peep, dt, breaths, seed, no_flow, effects, params, out, bundled) -> None:
    """Synthesise a replay: a lung (R, C) plus optional hidden effects, under per-breath random PI
    control with command excitation and sensor noise, written as a canonical ventctl CSV."""
    if bundled:
        d = Path(bundled)
        d.mkdir(parents=True, exist_ok=True)
        for name, cfg in bundled_configs():
            (d / name).parent.mkdir(parents=True, exist_ok=True)
            write_replay(synthesize(cfg), d / name)
            click.echo(f"wrote {d / name}")
        return
    if R is None or C is None or out is None:
        raise click.UsageError("give --R, --C and --out (or --bundled DIR)")
    values = {}
    for item in params:
        key, sep, val = item.partition("=")
        try:
            values[key.strip()] = float(val)
        except ValueError:
            sep = ""
        if not sep or not key.strip():
            raise VentctlError(f"synth: --param {item!r} must be NAME=NUMBER, e.g. K2=30")
    for e in effects:
        effect_class(e)
    cfg = SynthConfig(R=R, C=C, peep=peep, dt=dt, breaths=breaths, seed=seed, with_flow=not no_flow,
                      effects=tuple(effects), effect_params=values)
    limits.check_batch(breaths, cfg.rr, dt, "synth", "fewer --breaths")
    try:
        replay = synthesize(cfg)
    except ValueError as e:
        raise VentctlError(f"synth: {e}") from None
    write_replay(replay, out)
    click.echo(f"wrote {out}: {len(replay)} samples, {breaths} breaths, dt {dt:g} s")
