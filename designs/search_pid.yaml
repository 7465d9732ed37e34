# Search tuning: the thesis-style P, I grid over [0, 10] x [0, 10], then a scipy optimiser on
# L1 + overshoot + ringing + effort with a robustness constraint, Ms <= 2, checked on the whole plant
# linearised at the design point (u_in 43.3 %) AND at every operating point (35 / 40 / 45 %); the tuner
# reports infeasible rather than return a violating design. Result (issue 15): kp 0.519 %/cmH2O,
# ki 19.1 %/(cmH2O s), Ms 2.00 at 43.3 % (constraints met), PM 56 / 47 / 45 deg at 35 / 40 / 45 %;
# before, the grid's L1-best corner was returned with its loop at 43.3 % unstable.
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
