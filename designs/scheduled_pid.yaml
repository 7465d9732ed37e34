# Gain-scheduled PI: one SIMC design per operating point of the tanh valve (its gain changes > 100x
# over u_in), interpolated on the previous command. Lung identified from the
# bundled SYNTHETIC R20/C20 replay (data/synthetic/; the fit recovers the planted effects).
name: QuickLung R20 C20 - gain-scheduled SIMC PI on u_in
dt: 0.03
lung:
  model: single_compartment
  fit_from: bundled/synthetic/synth_R20_C20.csv
operating_points: [30, 35, 40, 45, 50]
target: {peep: 5, pip: [15, 25, 35], ti: 1.0, rr: 20, breaths: 2}
controller:
  type: scheduled_pid
  tuning: {method: simc}
data: [bundled/synthetic/synth_R20_C20.csv]
requirements:
  min_phase_margin_deg: 30
