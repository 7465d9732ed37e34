# The bundled default design: what `ventctl evaluate` runs with no argument.
# The lung is identified from a bundled QuickLung R20/C20 recording as a single compartment plus the
# two effects the diagnosis finds in it (an orifice resistor: rohrer_resistance; tubing compliance:
# circuit_compliance), the PI is tuned by search (the thesis's P, I grid, then an optimiser) on that
# identified nonlinear lung and runs behind the valve's inverse, and every bundled replay gets the open-loop test with the same model structure.
name: default - QuickLung R20 C20, PI tuned by search on the identified lung
description: >
  Identify the lung (with its missing effects added) from a bundled recording, tune a PI by search on
  the identified nonlinear lung, check the closed loop on three PIP levels, and run the
  open-loop test on every bundled replay.
dt: 0.03
lung:
  model: single_compartment
  add: [rohrer_resistance, circuit_compliance]
  fit_from: bundled/quicklung_R20_C20.csv
valve: {type: tanh}
operating_points: [35, 40, 45]
target: {peep: 5, pip: [15, 25, 35], ti: 1.0, rr: 20, breaths: 2}
controller:
  type: pid
  tuning: {method: search, operating_point: 40}
  feedforward: true
data: [bundled/]
requirements:
  max_overshoot_pct: 35
  max_l1_loss: 4.0
  max_rise_time_s: 0.5
  min_phase_margin_deg: 30
  max_open_loop_mae: 0.5
