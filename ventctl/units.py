"""Named physical constants and unit conversions.

ventctl's internal units: pressure cmH2O, flow L/s, volume L, time s, resistance cmH2O/(L/s),
compliance L/cmH2O. User-facing compliance (specs, CLI, reports, replay metadata) is mL/cmH2O;
convert only at the edges with :func:`compliance_to_internal` / :func:`compliance_to_user`.
"""

from __future__ import annotations

#: millilitres per litre (mL/L)
ML_PER_L = 1000.0
#: cmH2O per kPa (1 kPa = 10.1972 cmH2O at standard gravity)
CMH2O_PER_KPA = 10.197162
#: pascal per cmH2O (98.0665 Pa at standard gravity)
PA_PER_CMH2O = 98.0665
#: seconds per minute
S_PER_MIN = 60.0
#: percent per unit fraction (a 0-1 valve command -> %)
PERCENT_PER_FRACTION = 100.0


def compliance_to_internal(c_ml_per_cmh2o):
    """Compliance mL/cmH2O -> L/cmH2O."""
    return c_ml_per_cmh2o / ML_PER_L


def compliance_to_user(c_l_per_cmh2o):
    """Compliance L/cmH2O -> mL/cmH2O."""
    return c_l_per_cmh2o * ML_PER_L
