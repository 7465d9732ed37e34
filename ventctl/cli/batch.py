"""``ventctl batch diagnose``, ``ventctl sweep`` and ``ventctl batch synth-kaggle``: batch jobs on
dask.distributed (thin: build the tasks, start or join the cluster, draw the progress bar and the
summary; the work is :mod:`ventctl.batch`)."""

from __future__ import annotations

import sys
from collections import Counter

import click
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from ventctl import limits
from ventctl.batch.items import KAGGLE_BREATHS_PER_ITEM
from ventctl.cli.app import cli
from ventctl.cli.options import Bounded

#: error records listed in the summary (the rest are counted)
SHOWN_ERRORS = 10


def cluster_options(fn):
    """--out, --scheduler, --workers, --resume, --progress: every batch job's options."""
    opts = [
        click.option("--out", "out", required=True, type=click.Path(dir_okay=False),
                     help="Results file, JSON Lines: one record per item, appended as items complete."),
        click.option("--scheduler", default=None, metavar="ADDRESS",
                     help="Run on an existing Dask cluster (e.g. tcp://127.0.0.1:8786). Default: an embedded "
                          "LocalCluster of one worker process per CPU."),
        click.option("--workers", type=int, default=None, help="Worker processes of the embedded cluster."),
        click.option("--resume", is_flag=True, help="Skip the items already in --out and append the others."),
        click.option("--progress/--no-progress", "show_progress", default=None,
                     help="Progress bar on stderr (default: when stderr is a terminal)."),
    ]
    for o in reversed(opts):
        fn = o(fn)
    return fn


def _execute(tasks, out, scheduler, workers, resume, show_progress, kind) -> None:
    from ventctl.batch import connect, run

    err = Console(stderr=True)
    if show_progress is None:
        show_progress = sys.stderr.isatty()
    total = sum(len(t.keys) for t in tasks)
    try:
        with connect(scheduler, workers) as client:
            if show_progress:
                with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                              TimeRemainingColumn(), console=err) as bar:
                    bar_task = bar.add_task(kind, total=total)

                    def advance(records, stats):
                        bar.update(bar_task, completed=stats.skipped + stats.written,
                                   description=f"{kind} ({stats.errors} errors)")
                    stats = run(tasks, out, client, kind=kind, resume=resume, progress=advance)
                    bar.update(bar_task, completed=stats.skipped + stats.written)
            else:
                stats = run(tasks, out, client, kind=kind, resume=resume)
    except KeyboardInterrupt:
        err.print(f"interrupted: the records written so far are in {out}; run the same command with --resume "
                  f"to do the rest")
        raise click.Abort() from None
    _summary(out, stats, kind)


def _summary(out, stats, kind) -> None:
    from ventctl.batch import read_records

    records = read_records(out)
    console = Console(width=None if sys.stdout.isatty() else 160)
    t = Table(title=f"{kind}: {out}", title_justify="left")
    for c in ("items", "skipped (resume)", "ok", "errors", "tasks run", "workers", "wall s", "items/s"):
        t.add_column(c, justify="right")
    rate = stats.written / stats.seconds if stats.seconds > 0 else float("nan")
    t.add_row(str(stats.items), str(stats.skipped), str(sum(r["status"] == "ok" for r in records)),
              str(sum(r["status"] != "ok" for r in records)), str(stats.tasks), str(stats.workers),
              f"{stats.seconds:.1f}", f"{rate:.3g}")
    console.print(t)
    ok = [r for r in records if r["status"] == "ok"]
    if kind == "diagnose" and ok:
        counts = Counter(r["result"]["recommended"] for r in ok)
        t = Table(title="recommended effect", title_justify="left")
        t.add_column("effect")
        t.add_column("items", justify="right")
        for name, n in counts.most_common():
            t.add_row(name, str(n))
        console.print(t)
    if kind == "sweep" and ok:
        passed = sum(bool(r["result"]["passed"]) for r in ok)
        console.print(f"{passed} of {len(ok)} design points pass every requirement")
    bad = [r for r in records if r["status"] != "ok"]
    for r in bad[:SHOWN_ERRORS]:
        console.print(f"[red]error[/red] {r['key']}: {r['error']}")
    if len(bad) > SHOWN_ERRORS:
        console.print(f"... and {len(bad) - SHOWN_ERRORS} more error records in {out}")


@cli.group("batch")
def batch() -> None:
    """Batch jobs on dask.distributed: many recordings at once, and Kaggle-shaped synthetic files."""


@batch.command("diagnose")
@click.argument("paths", nargs=-1, required=True)
@click.option("--analysis", type=click.Choice(["diagnose", "fit"]), default="diagnose", show_default=True,
              help="diagnose: the missing-effect diagnosis of every item; fit: only the model's fit (fast).")
@click.option("--model", default="single_compartment", show_default=True,
              help="Model chain to diagnose or fit, e.g. single_compartment+rohrer_resistance.")
@click.option("--kaggle-breaths", type=Bounded(limits.KAGGLE_ITEM_BREATHS), default=KAGGLE_BREATHS_PER_ITEM,
              show_default=True, help="Breaths of one (R, C) setting per item of a Kaggle file (larger items "
              "need more memory per worker).")
@cluster_options
def diagnose_cmd(paths, analysis, model, kaggle_breaths, out, scheduler, workers, resume, show_progress) -> None:
    """Diagnose (or fit) every recording in PATHS (files, folders, glob patterns) on a Dask cluster.

    A Kaggle-format CSV is split by breath_id into groups of breaths of one (R, C) setting, each
    read from its byte range only. Every item gives one JSON record in --out (status ok with the
    result, or error with the message); a summary table follows."""
    from ventctl.batch import diagnosis_tasks
    from ventctl.batch.output import check_output

    check_output(out, resume)  # before the Kaggle scans and the cluster
    tasks = diagnosis_tasks(paths, analysis=analysis, model=model, kaggle_breaths=kaggle_breaths)
    _execute(tasks, out, scheduler, workers, resume, show_progress, analysis)


@batch.command("synth-kaggle")
@click.argument("n_breaths", type=int)
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Output CSV file.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")
def synth_kaggle_cmd(n_breaths, out, seed) -> None:
    """Write a SYNTHETIC Kaggle-shaped CSV of N_BREATHS breaths (80 rows each, R in {5, 20, 50},
    C in {10, 20, 50}; labelled synthetic in its first line), in chunks."""
    from ventctl.synth_kaggle import write_kaggle_synthetic

    click.echo(f"wrote {write_kaggle_synthetic(out, n_breaths, seed=seed)} (synthetic, {n_breaths} breaths)")


@cli.command("sweep")
@click.argument("spec", type=click.Path(dir_okay=False))
@click.option("--over", "over", required=True, type=click.Path(dir_okay=False),
              help="Population file (YAML): a grid or random draws of spec fields and plant mismatches.")
@click.option("--chunk", type=int, default=None, help="Design points per task (default: the file's chunk, else 4).")
@cluster_options
def sweep_cmd(spec, over, chunk, out, scheduler, workers, resume, show_progress) -> None:
    """Evaluate the design SPEC at every point of a population (--over) on a Dask cluster: one
    JSON record per point in --out (verdict, requirements, gains, closed-loop means, and the
    closed loop on the mismatched plant), then a summary."""
    from ventctl.batch import sweep_tasks
    from ventctl.batch.output import check_output

    check_output(out, resume)
    tasks = sweep_tasks(spec, over, chunk)
    _execute(tasks, out, scheduler, workers, resume, show_progress, "sweep")
