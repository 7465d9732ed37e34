"""Tools for testing and validating ventctl on data it did not make.

:mod:`ventctl.testing.reference` is an independent reference simulator (its own equations and
integrator; it shares no model, integration or sampling code with :mod:`ventctl.physics`,
:mod:`ventctl.sim`, :mod:`ventctl.identify` or :mod:`ventctl.synth`); :mod:`ventctl.testing.suite` is
the named validation suite built on it and the measurement harness that scores ventctl's
identification and diagnosis on that suite.
"""
