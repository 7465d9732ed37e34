# QuickLung R5 / C10: identify the lung (single compartment + orifice resistance + tubing
# compliance) from its bundled SYNTHETIC replay (data/synthetic/, ventctl synth output with both
# effects planted: the fit recovers the planted effects, it is no real lung), tune a PI by SIMC on the lung-plus-valve plant linearised
# at u_in = 40 %, detuned until the whole linearised plant has PM >= 45 deg, behind the valve's inverse.
name: QuickLung R5 C10 - SIMC PI with valve feed-forward
dt: 0.03
lung:
  model: single_compartment
  add: [rohrer_resistance, circuit_compliance]
  fit_from: bundled/synthetic/synth_R05_C10.csv
operating_points: [35, 40, 45]
target: {peep: 5, pip: [15, 25, 35], ti: 1.0, rr: 20, breaths: 2}
controller:
  type: pid
  tuning: {method: simc, operating_point: 40}
  feedforward: true
data: [bundled/synthetic/synth_R05_C10.csv]
requirements:
  max_overshoot_pct: 25
  min_phase_margin_deg: 30
  max_open_loop_mae: 1.0
