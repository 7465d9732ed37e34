"""The CLI reference (docs/cli.md), generated from the commands' own help:
``python -m ventctl.cli.reference > docs/cli.md``."""

from __future__ import annotations

import click

from ventctl.cli import cli


def _walk(cmd: click.Command, path: list[str]):
    yield path, cmd
    if isinstance(cmd, click.Group):
        ctx = click.Context(cmd, **cli.context_settings)
        for name in sorted(cmd.list_commands(ctx)):
            yield from _walk(cmd.get_command(ctx, name), path + [name])


def cli_reference_markdown() -> str:
    """Every command's usage and help text, as Markdown."""
    lines = ["# CLI reference", "",
             "Generated from the commands' help (`python -m ventctl.cli.reference > docs/cli.md`). Exit codes: "
             "0 success, 1 a requirement failed, 2 bad input (one line on stderr, nothing written). Bounded options "
             "show their valid range (`FLOAT 0.001..0.1`; the bounds and their units are in `ventctl/limits.py`); "
             "output paths are checked writable before any work starts.", ""]
    for path, cmd in _walk(cli, ["ventctl"]):
        name = " ".join(path)
        ctx = click.Context(cmd, info_name=name, terminal_width=100, max_content_width=100, **cli.context_settings)
        lines += [f"## `{name}`", "", "```text", cmd.get_help(ctx).rstrip(), "```", ""]
    return "\n".join(lines).rstrip() + "\n"


if __name__ == "__main__":
    print(cli_reference_markdown(), end="")
