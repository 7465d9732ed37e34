"""``ventctl spec``: the design-spec schema, and checking a spec file."""

from __future__ import annotations

import json

import click

from ventctl.cli.app import cli
from ventctl.spec import json_schema, load_spec, reference_markdown


@cli.group("spec", invoke_without_command=True)
@click.option("--schema", is_flag=True, help="Print the JSON schema of a design spec (units in the descriptions).")
@click.option("--markdown", is_flag=True, help="Print the spec reference as Markdown (docs/spec.md).")
@click.pass_context
def spec(ctx, schema: bool, markdown: bool) -> None:
    """YAML design specs: print the schema or its reference, or check a spec file."""
    if schema:
        click.echo(json.dumps(json_schema(), indent=2))
    elif markdown:
        click.echo(reference_markdown(), nl=False)
    elif ctx.invoked_subcommand is None:
        click.echo(ctx.get_help())


@spec.command("check")
@click.argument("file", type=click.Path(dir_okay=False))
def check(file: str) -> None:
    """Validate the design spec FILE: exit 0 when valid, 2 with one line per bad field."""
    s = load_spec(file)
    click.echo(f"{file}: valid design spec '{s.name}' ({s.controller.type} controller, lung {s.lung.model})")
