"""``ventctl info FILE``: what a replay file holds."""

from __future__ import annotations

import json

import click
from ventctl.cli.app import cli
from ventctl.io import FORMATS, describe, read_replay


def _fmt(x) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.6g}"
    return str(x)


def _print_table(d: dict) -> None:
    from rich.console import Console  # not needed for --json
    from rich.table import Table

    con = Console()
    head = Table(show_header=False, title=d["path"], title_justify="left")
    head.add_column("field", style="bold")
    head.add_column("value")
    head.add_row("format", d["format"])
    head.add_row("source", d["source"] or "-")
    head.add_row("samples", str(d["samples"]))
    head.add_row("duration", f"{d['duration_s']:.6g} s")
    head.add_row("dt", f"{d['dt_s']:.6g} s")
    head.add_row("breaths", f"{d['breaths']} ({d['complete_breaths']} complete)")
    head.add_row("mode", f"{d['mode']}-driven")
    head.add_row("flow", _fmt(d["flow_source"]))
    units = {"R": " cmH2O/(L/s)", "C": " mL/cmH2O", "PEEP": " cmH2O", "PIP": " cmH2O", "RR": " 1/min", "Ti": " s"}
    labels = ", ".join(f"{k} {_fmt(v)}{units.get(k, '')}" for k, v in d["labels"].items() if v is not None)
    head.add_row("labels", labels or "-")
    if d["corr_flow_dvolume_dt"] is not None:
        head.add_row("corr(flow, dV/dt)", f"{d['corr_flow_dvolume_dt']:.4f}")
    b = d["between_samples"]
    if b is not None:
        text = ("joined linearly (a sensor's samples)" if b["flow_sampling"] == "linear"
                else "held over each period (ventctl's synthetic data)")
        if b["exhale_onsets"] is not None:
            text += f"; {b['exhale_onsets']} exhalation onsets within one sample"
        if b["valve_lag_s"] is not None:
            text += f"; inspiratory valve lag {1e3 * b['valve_lag_s']:.1f} ms"
        head.add_row("flow between samples", text)
    con.print(head)
    cols = Table(title="columns", title_justify="left")
    for name in ("column", "min", "max"):
        cols.add_column(name, justify="left" if name == "column" else "right")
    for c, (lo, hi) in d["ranges"].items():
        cols.add_row(c, _fmt(lo), _fmt(hi))
    con.print(cols)


@cli.command("info")
@click.argument("file", type=click.Path(dir_okay=True))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout and nothing else.")
@click.option("--format", "fmt", type=click.Choice(FORMATS), default=None,
              help="Read as this format instead of detecting it from the content.")
def info(file: str, as_json: bool, fmt: str | None) -> None:
    """Describe the replay FILE: format, duration, dt, breaths, columns and their ranges,
    flow- or command-driven, labels (R cmH2O/(L/s), C mL/cmH2O, PEEP, PIP cmH2O)."""
    d = describe(read_replay(file, fmt))
    if as_json:
        click.echo(json.dumps(d, allow_nan=False))
    else:
        _print_table(d)
