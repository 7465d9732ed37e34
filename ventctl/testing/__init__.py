"""Testing helpers for ventctl users, and validation of ventctl on data it did not make.

- ``assert_requirements(evaluation)``, ``assert_fits(replay, model, max_mae=...)`` and
  ``assert_diagnoses(replay, effect)`` (in :mod:`ventctl.testing.asserts`) raise AssertionError with the
  measured value, the limit, the unit and the deciding case. The fixtures ``ventctl_design``,
  ``ventctl_replay`` and ``ventctl_lung`` come with the pytest plugin (:mod:`ventctl.pytest_plugin`);
  see docs/pytest.md.
- :mod:`ventctl.testing.reference` is an independent reference simulator (its own equations and
  integrator; it shares no model, integration or sampling code with :mod:`ventctl.physics`,
  :mod:`ventctl.sim`, :mod:`ventctl.identify` or :mod:`ventctl.synth`); :mod:`ventctl.testing.suite` is
  the named validation suite built on it and the measurement harness that scores ventctl's
  identification and diagnosis on that suite (docs/validation.md).

Imports are lazy: importing this package loads nothing heavy.
"""

_ASSERTS = ("assert_requirements", "assert_fits", "assert_diagnoses", "describe_requirement")

__all__ = list(_ASSERTS)


def __getattr__(name):
    if name in _ASSERTS:
        from ventctl.testing import asserts

        return getattr(asserts, name)
    raise AttributeError(f"module 'ventctl.testing' has no attribute {name!r}")
