"""The click command group every ``ventctl`` sub-command registers on, loading commands lazily."""

from __future__ import annotations

import importlib

import click

from ventctl.cli.commands import COMMANDS


class LazyGroup(click.Group):
    """A group whose sub-commands are imported on first use, from a table name -> (module, short help).

    A module registers its command on this group when imported (``@cli.command(name)``); listing the
    commands (``--help``) reads the table and imports nothing.
    """

    def __init__(self, *args, lazy: dict[str, tuple[str, str]] | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.lazy = dict(lazy or {})

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(set(self.commands) | set(self.lazy))

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in self.commands and cmd_name in self.lazy:
            importlib.import_module(self.lazy[cmd_name][0])
        return self.commands.get(cmd_name)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        names = self.list_commands(ctx)
        if not names:
            return
        limit = formatter.width - 6 - max(map(len, names))
        rows = []
        for name in names:
            if name in self.commands:
                if self.commands[name].hidden:
                    continue
                rows.append((name, self.commands[name].get_short_help_str(limit)))
            else:
                rows.append((name, click.Command(name, help=self.lazy[name][1]).get_short_help_str(limit)))
        with formatter.section("Commands"):
            formatter.write_dl(rows)


@click.group(cls=LazyGroup, lazy=COMMANDS, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="ventctl", prog_name="ventctl")
def cli():
    """ventctl: design and check pressure controllers for mechanical ventilators.

    Units: pressure cmH2O, flow L/s, volume L, time s, R cmH2O/(L/s), C mL/cmH2O.
    """
