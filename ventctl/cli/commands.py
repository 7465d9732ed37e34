"""ventctl sub-commands."""
from ventctl.cli import info, data  # noqa: F401
from ventctl.cli import evaluate, synth  # noqa: F401
from ventctl.cli import spec  # noqa: F401
from ventctl.cli import metrics, tune  # noqa: F401
from ventctl.cli import fit  # noqa: F401
from ventctl.cli import analysis  # noqa: F401
from ventctl.cli import batch  # noqa: F401
