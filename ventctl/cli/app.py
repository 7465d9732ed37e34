"""The click command group every ``ventctl`` sub-command registers on."""

from __future__ import annotations

import click

from ventctl import __version__


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="ventctl")
def cli():
    """ventctl: design and check pressure controllers for mechanical ventilators.

    Units: pressure cmH2O, flow L/s, volume L, time s, R cmH2O/(L/s), C mL/cmH2O.
    """
