# QuickLung R50 / C10: identify the lung (single compartment + orifice resistance + tubing
# compliance) from its bundled SYNTHETIC replay (data/synthetic/, ventctl synth output: the fit
# recovers the planted effects, it is no real lung); a PI behind the valve's inverse (feed-forward), gains and
# set-point weight b from a scan (kp 0.05-2 %/cmH2O x ki 0.5-40 %/(cmH2O s) x b in (0.5, 1), 128
# candidates, one batch of the closed-loop driver on the identified nonlinear lung, PIP 15/25/35 cmH2O)
# for the candidate closest to the clinical targets of issue 15 among those with PM >= 45 deg at every
# operating point (u_in 35 / 40 / 45 %). Measured in the scan (noise-free): overshoot 14.1 %,
# rise 0.491 s, plateau error +0.32, +0.36, +0.26 cmH2O, lowest PM 60 deg.
# Targets NOT met (the requirements below stay at the targets and FAIL):
#   overshoot <= 10 %: 14.1 % (worst PIP)
#   10-90 % rise <= 0.15 s: 0.491 s
# Limiting cause: computed by `ventctl evaluate` for every failed closed-loop requirement
#   (ventctl.feasibility: the breath with the valve fully open, and a scan of 72 PIs around these
#   gains with PM >= 45 deg at every operating point); see the report's limiting-cause table.
name: QuickLung R50 C10 - PI behind the valve inverse, PM >= 45 deg at every operating point
dt: 0.03
lung:
  model: single_compartment
  add: [rohrer_resistance, circuit_compliance]
  fit_from: bundled/synthetic/synth_R50_C10.csv
operating_points: [40, 35, 45]   # the first is the design point: the gains are times the valve gain there
target: {peep: 5, pip: [15, 25, 35], ti: 1.0, rr: 20, breaths: 2}
controller:
  type: pid
  gains: {kp: 0.243, ki: 0.5}
  feedforward: true
  setpoint_weight: 1
data: [bundled/synthetic/synth_R50_C10.csv]
requirements:
  max_overshoot_pct: 10
  max_plateau_error_cmh2o: 1.0
  max_rise_time_s: 0.15
  min_phase_margin_deg: 45
  max_open_loop_mae: 1.0
