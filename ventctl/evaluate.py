"""Deprecated module name: the evaluation lives in :mod:`ventctl.evaluation` (so that
``ventctl.evaluate`` means one thing, the function). Kept so that older imports still work."""

from ventctl.evaluation import *  # noqa: F401,F403
from ventctl.evaluation import __all__  # noqa: F401
