"""Defaults shared by the specs, the CLI and the library: one home for each (units in the names).

Every default a user can meet more than once lives here; modules import it from here and never
repeat the number.
"""

from __future__ import annotations

#: control / sample period of the designs, s (the thesis's 30 ms loop)
DT_S = 0.03
#: PEEP of the target breaths, cmH2O
PEEP_CMH2O = 5.0
#: resistance of the open exhalation limb, cmH2O/(L/s)
R_EXHALE_CMH2O_S_PER_L = 5.0
#: inspiratory time of the target breaths, s
TI_S = 1.0
#: respiratory rate of the target breaths, breaths/min
RR_PER_MIN = 20.0
#: valve commands a design is linearised at, %
OPERATING_POINTS_PCT = (35.0, 40.0, 45.0)
