"""``ventctl fit`` and ``ventctl diagnose``: identify a lung model from a recording and find the
physical effect it is missing.

JSON contracts (stable; scripts depend on them):

- ``fit``: ``{"model", "mode", "params": {name: value}, "mae", "rmse", "mae_inspiration", "mae_thesis",
  "criterion"}`` (+ stderr, aic, bic, onset_weight (null when not estimated), valve_lag_s and exhale_limb
  (the recording's valve dynamics the fit read, null where not pinned), warnings);
- ``diagnose``: ``{"baseline": {"model", "mae", "mae_thesis"}, "noise_floor", "candidates": [{"effect", "mae",
  "improvement", "params", "plausible", "evidence"}, ...], "recommended": name | "none", "ambiguous_with":
  [names], "artefacts": [{"kind", "evidence", "size"}]}`` (+ ``added``: the before/after of each
  ``--add``; ``chain`` and ``steps`` with ``--chain``).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import click

from ventctl.cli.app import cli
from ventctl.cli.fmt import params_text
from ventctl.cli.options import writable_dir
from ventctl.io import read_replay
from ventctl.physics.lung import LungModel

if TYPE_CHECKING:
    from rich.console import Console

MODEL_HELP = ("Model: 'single_compartment', a chain like 'single_compartment+rohrer_resistance+leak', "
              "or a YAML design spec (its lung.model + lung.add).")
CRITERION_HELP = ("What the fit minimises: 'offsets' (every breath from rest with its own pressure offset) or "
                  "'thesis' (every breath free-run from its first measured sample, the thesis's open-loop "
                  "test). Both report mae_thesis, that free run's MAE (cmH2O).")
criterion_option = click.option("--criterion", type=click.Choice(["offsets", "thesis"]), default="offsets",
                                show_default=True, help=CRITERION_HELP)


def resolve_model(model: str) -> LungModel:
    """A LungModel from a chain string or a YAML spec path (``lung.model`` plus ``lung.add``)."""
    if model.endswith((".yaml", ".yml")) or Path(model).is_file():
        from ventctl.spec import load_spec

        ls = load_spec(model).lung
        return LungModel.from_chain("+".join([ls.model, *ls.add]), ls.params or None)
    return LungModel.from_chain(model)


def _console() -> tuple[Console, bool]:
    from rich.console import Console  # not needed for --json

    tty = sys.stdout.isatty()
    return Console(width=None if tty else 160), tty


@cli.command("fit")
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("--model", "model", default="single_compartment", show_default=True, help=MODEL_HELP)
@criterion_option
@click.option("--onset/--no-onset", default=True, show_default=True,
              help="Estimate the measured flow's join over each exhalation onset where the flow swings within "
                   "one sample (reported as onset_weight) and read a sensor delay along the flow's curves "
                   "between samples, or join the samples by straight lines throughout. `ventctl diagnose` "
                   "compares its candidates joined by straight lines.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout and nothing else.")
def fit_cmd(file: str, model: str, criterion: str, onset: bool, as_json: bool) -> None:
    """Fit a lung model to a recording (flow-driven when it carries flow, else command-driven).

    Units: R cmH2O/(L/s), C mL/cmH2O, P0 cmH2O, errors cmH2O."""
    from ventctl.identify.fit import fit

    lung = resolve_model(model)
    replay = read_replay(file)
    res = fit(lung, replay, criterion=criterion, onset=onset)
    if as_json:
        click.echo(json.dumps(res.to_dict(), allow_nan=False))
        return
    console, _ = _console()
    from rich.table import Table
    t = Table(title=f"{res.model.name} fitted to {Path(file).name} ({res.mode}-driven, criterion {criterion})",
              title_justify="left")
    for c in ("parameter", "value", "± stderr", "unit"):
        t.add_column(c, justify="left" if c in ("parameter", "unit") else "right")
    units = {p.name: p.unit for p in res.model.parameters()}
    for k, v in res.params.items():
        t.add_row(k, f"{v:.4g}", f"{res.stderr.get(k, float('nan')):.2g}", units[k])
    console.print(t)
    if not math.isnan(res.onset_weight):
        console.print(f"exhalation onset: the flow spends {res.onset_weight:.2f} of the onset interval at its "
                      f"expiratory value (0.50: joined linearly)")
    vd = res.valve_dynamics
    if vd["valve_lag_s"] is not None:
        console.print(f"inspiratory valve lag read from the recording: {1e3 * vd['valve_lag_s']:.1f} ms")
    if vd["exhale_limb"] is not None:
        lb = vd["exhale_limb"]
        console.print(f"exhale limb read from the recording: lag {1e3 * lb['tau']:.1f} ms, resistance "
                      f"{1.0 / lb['conductance']:.2f} cmH2O/(L/s), steady flow at 0 cmH2O {lb['offset']:.3f} L/s")
    console.print(f"MAE {res.mae:.3f}  RMSE {res.rmse:.3f}  MAE inspiration {res.mae_inspiration:.3f}  "
                  f"MAE thesis (free run from each breath's first sample) {res.mae_thesis:.3f} cmH2O  "
                  f"AIC {res.aic:.1f}  BIC {res.bic:.1f}")
    for w in res.warnings:
        console.print(f"[yellow]warning:[/yellow] {w}")


def print_diagnosis(d, console: Console) -> None:
    """Terminal view of a diagnosis: baseline, noise floor, artefacts, ranked candidates with the one
    reason each does or does not earn, the recommendation and what it cannot be told from."""
    console.print(f"baseline {d.baseline.model.name}: MAE {d.baseline.mae:.3f} cmH2O, MAE thesis "
                  f"{d.baseline.mae_thesis:.3f} cmH2O ({params_text(d.baseline.params)}); noise floor "
                  f"{d.noise_floor:.3f} cmH2O")
    for a in d.artefacts:
        console.print(f"[yellow]artefact ({a.kind}):[/yellow] {a.evidence}")
    from rich.table import Table
    t = Table(title="candidates (ranked)", title_justify="left")
    for c in ("effect", "MAE", "improvement", "ΔBIC (eff.)", "signature", "plausible", "earns", "why",
              "fitted parameters"):
        t.add_column(c, justify="left" if c in ("effect", "why", "fitted parameters") else "right")
    for c in d.candidates:
        if c.fit is None:
            t.add_row(c.effect, "-", "-", "-", "-", "no", "no", c.reason[:80], "")
            continue
        own = {n: c.fit.params[n] for n in c.fit.params if n not in d.baseline.params or n in ("R", "C")}
        t.add_row(c.effect, f"{c.mae:.3f}", f"{100 * c.improvement:+.1f} %", f"{c.delta_bic:+.0f}",
                  f"{c.signature:+.2f}", "yes" if c.plausible else "no", "yes" if c.earns else "no",
                  c.reason, params_text(own))
    console.print(t)
    amb = f" (the data cannot separate it from {', '.join(d.ambiguous_with)})" if d.ambiguous_with else ""
    console.print(f"recommended: [bold]{d.recommended}[/bold]{amb}")
    console.print(d.summary())


@cli.command("diagnose")
@click.argument("files", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--model", "model", default="single_compartment", show_default=True, help=MODEL_HELP)
@click.option("--add", "add", multiple=True, metavar="NAME",
              help="Adopt this effect first (model + NAME, refit, before/after), then diagnose the new "
                   "model for the next missing effect. Repeatable.")
@click.option("--chain", "chain", is_flag=True,
              help="Add effects until none earns its parameters (trying the best two first effects, keeping "
                   "the chain that ends best) and report every step.")
@click.option("--report", "report_dir", type=click.Path(file_okay=False), callback=writable_dir("--report"),
              help="Write PNG figures and report.html into this directory.")
@criterion_option
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout and nothing else.")
def diagnose_cmd(files: tuple, model: str, add: tuple, chain: bool, report_dir: str | None, criterion: str,
                 as_json: bool) -> None:
    """Find the physical effect the model is missing: try every effect, refit, rank by evidence
    (error reduction, BIC, plausibility, residual signature); "none" when nothing earns its parameters.

    Several FILES are recordings of one lung: one fit shared across them."""
    from ventctl.identify.diagnose import adopt, candidate_effects, chain_effects, combine_replays, diagnose, \
        diagnose_chain
    from ventctl.physics.effects import effect_class

    lung = resolve_model(model)
    for name in add:
        effect_class(name)
    replay = combine_replays([read_replay(f) for f in files])
    tty = sys.stdout.isatty()
    adoptions = []
    before = None
    for name in add:
        a = adopt(lung, replay, name, before=before, criterion=criterion)
        adoptions.append(a)
        lung, before = a.after.model, a.after
    steps = None
    if chain:
        steps = diagnose_chain(lung, replay, criterion=criterion)
        d = steps[0]
    elif tty and not as_json:
        from rich.progress import Progress

        with Progress(console=_console()[0], transient=True) as bar:
            task = bar.add_task("fitting candidates", total=len(candidate_effects(lung)))
            d = diagnose(lung, replay, progress=lambda name: bar.advance(task), criterion=criterion)
    else:
        d = diagnose(lung, replay, criterion=criterion)
    out = d.to_dict()
    if adoptions:
        out["added"] = [a.to_dict() for a in adoptions]
    if steps is not None:
        out["chain"] = chain_effects(steps)
        out["steps"] = [s.to_dict() for s in steps[1:]]
    if report_dir:
        from ventctl.report.diagnosis import write_report

        out["report"] = str(write_report(report_dir, replay, steps[-1] if steps else d, adoptions))
    if as_json:
        click.echo(json.dumps(out, allow_nan=False))
        return
    console, _ = _console()
    for a in adoptions:
        console.print(f"added {a.effect}: {a.before.model.name} MAE {a.before.mae:.3f} -> {a.after.model.name} "
                      f"MAE {a.after.mae:.3f} cmH2O ({100 * a.improvement:+.1f} %); {params_text(a.after.params)}")
    print_diagnosis(d, console)
    if steps is not None:
        for s in steps[1:]:
            console.print(f"\n[bold]then, on {s.baseline.model.name}[/bold]")
            print_diagnosis(s, console)
        final = steps[-1].baseline if steps[-1].recommended == "none" else steps[-1].best.fit
        console.print(f"chain: {' + '.join([lung.name] + chain_effects(steps))}: MAE {d.baseline.mae:.3f} -> "
                      f"{final.mae:.3f} cmH2O ({100 * (1 - final.mae / d.baseline.mae):+.1f} %)")
    if report_dir:
        console.print(f"report: {out['report']}")
