# A design for sweeps (`ventctl sweep designs/sweep_pid.yaml --over designs/populations/quicklung_extremes.yaml`):
# a given single-compartment lung (no fit, so one point evaluates in about a second), a SIMC PI behind
# the valve's inverse, one breath per PIP level.
name: sweep - SIMC PI on a given lung
dt: 0.03
lung: {model: single_compartment, params: {R: 20, C: 20, P0: 5}}
operating_points: [40]
target: {peep: 5, pip: [25], ti: 1.0, rr: 20, breaths: 1}
controller:
  type: pid
  tuning: {method: simc, operating_point: 40}
  feedforward: true
requirements:
  max_overshoot_pct: 25
  max_rise_time_s: 0.5
  min_phase_margin_deg: 30
