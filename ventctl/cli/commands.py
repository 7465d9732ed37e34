"""ventctl sub-commands."""
from ventctl.cli import info, data  # noqa: F401
