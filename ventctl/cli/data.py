"""``ventctl data ...``: where the real measurement data are, and fetching them.

:data:`data_dir_option` is the ``--data-dir`` option for every command that looks up real data
(``@data_dir_option`` then pass the value to :func:`ventctl.datapaths.find_data_dir`).
"""

from __future__ import annotations

import json
from pathlib import Path

import click
from rich.console import Console
from rich.table import Table

from ventctl import fetch as fetch_mod
from ventctl import limits
from ventctl.cli.app import cli
from ventctl.cli.options import Bounded, writable_dir
from ventctl.datapaths import DATA_ENV, find_data_dir, respiraworks_dir

#: ``--data-dir DIR`` for any command that reads real data (default: $VENTCTL_DATA, else ../shared/data)
data_dir_option = click.option(
    "--data-dir", type=click.Path(file_okay=False), default=None,
    help=f"Real-data directory (default: ${DATA_ENV}, else ../shared/data beside the project).")


@cli.group("data")
def data() -> None:
    """Real measurement data: list what is found locally, fetch what is not."""


@data.command("list")
@data_dir_option
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout and nothing else.")
def list_cmd(data_dir: str | None, as_json: bool) -> None:
    """List the RespiraWorks recordings found: folder, file, CoVent test, labelled R and C, samples."""
    from ventctl.io import read_replays

    root = find_data_dir(data_dir, required=True)
    rw = respiraworks_dir(root, required=True)
    rows = []
    for r in read_replays(rw):
        rows.append({"path": r.path, "test": r.meta.extra.get("covent_test"), "R": r.meta.R, "C": r.meta.C,
                     "samples": len(r), "duration_s": r.duration, "mode": r.mode})
    if as_json:
        click.echo(json.dumps({"data_dir": str(root), "respiraworks": str(rw), "files": rows}))
        return
    t = Table(title=f"RespiraWorks recordings in {rw} (R cmH2O/(L/s), C mL/cmH2O)", title_justify="left")
    for c in ("folder", "file", "test", "R", "C", "samples", "mode"):
        t.add_column(c, overflow="fold")
    for row in rows:
        p = Path(row["path"])
        t.add_row(p.parent.name, p.name, str(row["test"] or "-"), f"{row['R']:g}" if row["R"] is not None else "-",
                  f"{row['C']:g}" if row["C"] is not None else "-", str(row["samples"]), row["mode"])
    Console().print(t)


@data.command("fetch")
@click.argument("dataset", type=click.Choice(["respiraworks"]))
@click.option("--dest", "--data-dir", "dest", type=click.Path(file_okay=False), default=None, callback=writable_dir("--dest"),
              help=f"Data directory to download into (default: ${DATA_ENV}, else ../shared/data); "
                   "files go to DEST/respiraworks/<folder>/.")
@click.option("--base-url", default=fetch_mod.RESPIRAWORKS_BASE_URL, show_default=True,
              help="Base URL of the upstream software/sample-data tree (a mirror, or a local server).")
@click.option("--timeout", type=Bounded(limits.REQUEST_TIMEOUT), default=fetch_mod.DEFAULT_TIMEOUT, show_default=True,
              help="Seconds to wait for each request.")
def fetch_cmd(dataset: str, dest: str | None, base_url: str, timeout: float) -> None:
    """Download a real data set (DATASET: respiraworks) from its pinned public commit, check every file
    parses, and report what was fetched."""
    res = fetch_mod.fetch_respiraworks(dest, base_url=base_url, timeout=timeout,
                                       progress=lambda f: click.echo(f"  {f.path.parent.name}/{f.path.name}  "
                                                                     f"{f.n_bytes} bytes"))
    click.echo(f"fetched {len(res.files)} RespiraWorks files ({res.n_bytes} bytes) into {res.dest / 'respiraworks'}; "
               f"use --data-dir {res.dest} or {DATA_ENV}={res.dest}")
