# The bundled default design: what `ventctl evaluate` runs with no argument.
# The lung is identified from a bundled QuickLung R20/C20 recording (and diagnosed), the PID is
# tuned by SIMC on the plant linearised at u_in = 40 %, and every bundled replay gets the open-loop test.
name: default - QuickLung R20 C20, SIMC PID on the identified lung
description: >
  Identify the lung from a bundled recording, tune a PI by SIMC on the linearised lung-plus-valve
  plant, check the closed loop on three PIP levels, and run the open-loop test on every bundled replay.
dt: 0.03
lung:
  model: single_compartment
  fit_from: bundled/quicklung_R20_C20.csv
valve: {type: tanh}
operating_points: [35, 40, 45]
target: {peep: 5, pip: [15, 25, 35], ti: 1.0, rr: 20, breaths: 2}
controller:
  type: pid
  tuning: {method: simc, operating_point: 40}
  feedforward: true
data: [bundled/]
requirements:
  max_overshoot_pct: 20
  max_rise_time_s: 0.5
  min_phase_margin_deg: 30
  max_open_loop_mae: 4.0
