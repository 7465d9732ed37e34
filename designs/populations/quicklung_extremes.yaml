# A population for `ventctl sweep`: every combination of the QuickLung's R and C extremes, two PIP
# levels and a plant whose resistance is 25 % off the design lung's (units: R cmH2O/(L/s),
# C mL/cmH2O, PIP cmH2O; mismatch factors are dimensionless).
mode: grid
chunk: 2
parameters:
  lung.params.R: [5, 50]
  lung.params.C: [10, 50]
  target.pip: [15, 35]
  mismatch.R: [1.0, 1.25]
