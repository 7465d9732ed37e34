# Search tuning: the thesis-style P, I grid over [0, 10] x [0, 10], then a scipy optimiser on
# L1 + overshoot + ringing + effort with a robustness (Ms) constraint from the linearisation.
# Lung identified from the bundled SYNTHETIC R50/C10 replay (data/synthetic/; it recovers the planted
# effects).
name: QuickLung R50 C10 - PI by search (grid, then optimiser)
dt: 0.03
lung:
  model: single_compartment
  fit_from: bundled/synthetic/synth_R50_C10.csv
target: {peep: 5, pip: [15, 25, 35], ti: 1.0, rr: 20, breaths: 2}
controller:
  type: pid
  tuning: {method: search, operating_point: 43.3}
data: [bundled/synthetic/synth_R50_C10.csv]
requirements:
  max_overshoot_pct: 30
