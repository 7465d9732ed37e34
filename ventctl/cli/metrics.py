"""``ventctl metrics FILE``: per-breath step-response metrics of a recording."""

from __future__ import annotations

import json

import click
from rich.console import Console
from rich.table import Table

from ventctl.cli.app import cli
from ventctl.io import FORMATS, read_replay
from ventctl.metrics import METRIC_UNITS, replay_metrics

#: columns of the table view: (metric, header, format)
_COLS = [("rise_time", "rise s", "{:.3f}"), ("t90", "t90 s", "{:.3f}"), ("overshoot", "OS %", "{:.1f}"),
         ("settling_2", "ts2 s", "{:.2f}"), ("settling_5", "ts5 s", "{:.2f}"), ("sse", "sse", "{:+.2f}"),
         ("ring_crossings", "cross", "{:d}"), ("ring_ptp", "ptp", "{:.1f}"), ("damping", "zeta", "{:.2f}"),
         ("noise_std", "noise", "{:.2f}"), ("peep_error", "PEEP err", "{:+.2f}"), ("l1", "L1", "{:.3f}")]


def metrics_report(path: str, fmt: str | None = None) -> dict:
    """The JSON document of ``ventctl metrics``: file, units, breaths (one dict each), summary."""
    rep = read_replay(path, fmt)
    m = replay_metrics(rep)
    breaths = []
    for i, b in enumerate(m.breaths()):
        d = b.to_dict()
        d["breath"] = i
        d["onset_s"] = float(rep.time[m.onset[i]])
        d["settled_2"] = d["settling_2"] is not None
        d["settled_5"] = d["settling_5"] is not None
        breaths.append(d)
    return {"path": str(path), "format": rep.format, "dt_s": rep.dt, "units": METRIC_UNITS,
            "breaths": breaths, "summary": m.summary()}


def _cell(v, f):
    if v is None:
        return "-"
    return f.format(int(v)) if f == "{:d}" else f.format(v)


@cli.command("metrics")
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout and nothing else.")
@click.option("--format", "fmt", type=click.Choice(FORMATS), default=None,
              help="Read as this format instead of detecting it from the content.")
def metrics(file: str, as_json: bool, fmt: str | None) -> None:
    """Per-breath metrics of the recording FILE, relative to each breath's PEEP and PIP: rise time
    10-90 % and t90 (s), overshoot (% of PIP-PEEP), settling 2 %/5 % (s, '-' = not settled within the
    plateau), steady-state error (cmH2O), ringing (band crossings, plateau peak-to-peak cmH2O, damping
    ratio), noise (cmH2O), PEEP error (cmH2O), L1 loss (cmH2O s); then the summary."""
    doc = metrics_report(file, fmt)
    if as_json:
        click.echo(json.dumps(doc, allow_nan=False))
        return
    con = Console(width=max(Console().width, 150))
    t = Table(title=f"{doc['path']} ({doc['format']}, dt {doc['dt_s']:g} s)", title_justify="left")
    for h in ["#", "PEEP", "PIP"] + [c[1] for c in _COLS]:
        t.add_column(h, justify="right")
    for b in doc["breaths"]:
        t.add_row(str(b["breath"]), f"{b['peep']:.1f}", f"{b['pip']:.1f}", *[_cell(b[k], f) for k, _, f in _COLS])
    con.print(t)
    s = doc["summary"]
    st = Table(title=f"summary over {s['n_breaths']} breaths ({s['n_ringing']} ringing, "
                     f"{s['n_settled_5']} settled to 5 %)", title_justify="left")
    for h in ("metric", "unit", "mean", "median", "min", "max"):
        st.add_column(h, justify="left" if h in ("metric", "unit") else "right")
    for k, _, f in _COLS:
        v = s[k]
        st.add_row(k, v["unit"], *[_cell(v[q], "{:.3g}") for q in ("mean", "median", "min", "max")])
    con.print(st)
