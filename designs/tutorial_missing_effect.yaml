# The missing-effect tutorial (docs/tutorial.md): a SYNTHETIC QuickLung-like R50/C20 replay (ventctl
# synth output, data/synthetic/) with two planted effects: its resistor is an orifice and its tubing
# holds gas. The single compartment fails on it; the diagnosis recovers the planted effects (the tubing
# compliance, then the orifice); with both added, the model predicts the replay's own closed loop
# breath by breath, and the PI is tuned by search on that model.
name: tutorial - QuickLung R50 C20 with its missing effects added
dt: 0.03
lung:
  model: single_compartment
  add: [circuit_compliance, rohrer_resistance]
  fit_from: bundled/synthetic/synth_R50_C20.csv
operating_points: [35, 40, 45]
target: {peep: 5, pip: [15, 25, 35], ti: 1.0, rr: 20, breaths: 2}
controller:
  type: pid
  tuning: {method: search, operating_point: 40}
  feedforward: true
data: [bundled/synthetic/synth_R50_C20.csv]
requirements:
  max_open_loop_mae: 0.5
  max_l1_loss: 5.0
