"""``ventctl twin fit``: a twin of a real ventilator from its own logs (lungs + actuators + the
recorded controller), written as YAML.

JSON contract (``--json``): the twin file's content (``ventctl_twin``, ``units``, ``controller`` with
``reconstruction`` per file, ``actuators`` with ``identification`` incl. ``cross_validation``,
``lungs``) plus ``out`` (the path written) and ``figures`` (paths, when ``--figures``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from ventctl.cli.app import cli
from ventctl.io import read_replay


@cli.group("twin")
def twin_group() -> None:
    """A twin of a real ventilator: identified lungs, actuators and the recorded controller."""


@twin_group.command("fit")
@click.argument("files", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False), help="Twin YAML file to write.")
@click.option("--lung-breaths", default=3, show_default=True, type=click.IntRange(min=1),
              help="Breaths of each recording its lung is identified from (the rest are left for scoring).")
@click.option("--figures", "fig_dir", type=click.Path(file_okay=False),
              help="Directory (existing) for actuators.png and reconstruction.png.")
@click.option("--no-cv", is_flag=True, help="Skip the actuators' leave-one-test-out cross-validation.")
@click.option("--no-refine", is_flag=True,
              help="Keep the flow-driven lungs (skip their refinement on the closed-loop free run).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout and nothing else.")
def twin_fit(files, out, lung_breaths, fig_dir, no_cv, no_refine, as_json) -> None:
    """Identify a twin from RespiraWorks Control-Tests recordings (commands + venturi dps).

    Units: pressure cmH2O, flow L/s, commands 0-1, R cmH2O/(L/s), C mL/cmH2O."""
    from ventctl.twin.model import TwinError, check_output_path, fit_twin, write_twin

    out_path = check_output_path(out)
    if fig_dir is not None and not Path(fig_dir).is_dir():
        raise TwinError(f"{fig_dir}: --figures directory does not exist")
    replays = [read_replay(f) for f in files]  # every input read (and checked) before the long work
    say = (lambda s: None) if as_json or not sys.stderr.isatty() else (lambda s: click.echo(s, err=True))
    twin = fit_twin(replays, lung_breaths=lung_breaths, cross_validate=not no_cv, refine=not no_refine,
                    progress=say)
    figures = []
    if fig_dir is not None:
        from ventctl.control.respiraworks import reconstruct_commands
        from ventctl.twin.actuators import ValveData
        from ventctl.twin.figures import plot_actuators, plot_reconstruction

        figures.append(str(plot_actuators(twin.actuators, [ValveData.from_replay(r) for r in replays],
                                          Path(fig_dir) / "actuators.png")))
        figures.append(str(plot_reconstruction(replays, [reconstruct_commands(r) for r in replays],
                                               Path(fig_dir) / "reconstruction.png")))
    write_twin(twin, out_path)
    if as_json:
        click.echo(json.dumps({**twin.to_dict(), "out": str(out_path), "figures": figures}, allow_nan=False))
        return
    click.echo(f"wrote {out_path}: {len(twin.lungs)} lungs, actuators, the RespiraWorks PI controller")
    for e, rec in zip(twin.lungs, twin.reconstruction):
        p = ", ".join(f"{k}={v:.4g}" for k, v in e.model.params.items())
        c = e.labels.get("C")
        ref = e.refinement.get("pressure_mae_cmh2o")
        ref = f", closed-loop free-run MAE {ref[0]:.3f} -> {ref[1]:.3f} cmH2O (refined)" if ref else ""
        click.echo(f"  {Path(e.file).name}: {e.model.name} ({p}; C label {c}), MAE {e.mae:.3f} cmH2O{ref}; "
                   f"command reconstruction median |error| {rec['inhale_median_abs_error']:.4f}")
    for row in twin.identification.get("cross_validation", []):
        click.echo(f"  actuators, {Path(row['name']).name} held out: inhale MAE {row['inhale_mae']:.3f}, "
                   f"exhale MAE {row['exhale_mae']:.3f}, net MAE {row['net_mae']:.3f} L/s")
    for f in figures:
        click.echo(f"  figure {f}")


@twin_group.command("predict")
@click.argument("twin_file", type=click.Path(dir_okay=False))
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout and nothing else.")
def twin_predict(twin_file, file, as_json) -> None:
    """Closed-loop free run of a twin on a recording's set point, compared breath by breath.

    The recorded controller drives the twin's valves (the leave-one-test-out fold that held FILE
    out) into FILE's identified lung; breaths after those the lung was fitted on are scored.
    Units: pressure cmH2O, overshoot % of the PEEP-to-PIP span, rise time s."""
    from ventctl.twin.model import load_twin
    from ventctl.twin.predict import check_replay, predict, score_start

    twin = load_twin(twin_file)
    replay = read_replay(file)
    check_replay(replay)  # every input checked before the free run
    score_start(replay, twin.lung(replay.path).breaths_fitted)
    pred = predict(twin, replay)
    if as_json:
        click.echo(json.dumps(pred.to_dict(), allow_nan=False))
        return
    s = pred.comparison["summary"]
    click.echo(f"{Path(file).name}: closed-loop free run, {s['n_breaths_scored']} breaths scored from "
               f"{pred.score_from * replay.dt:.1f} s ({'cross-validated' if pred.cross_validated else 'self-fit'} "
               f"actuators)")
    click.echo(f"  pressure MAE {s['pressure_mae']:.2f} cmH2O, overshoot error {s['overshoot_error_pts']:.1f} pts, "
               f"rise-time error {s['rise_time_error_s'] * 1e3:.0f} ms ({s['rise_time_error_samples']:.1f} samples), "
               f"ring crossings recorded {s['ring_crossings_recorded']:.1f} / predicted "
               f"{s['ring_crossings_predicted']:.1f} per breath")
