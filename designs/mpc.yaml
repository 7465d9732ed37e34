# Linear MPC on OSQP for the SYNTHETIC QuickLung R20 / C20 replay (data/synthetic/; its lung fit
# recovers the planted effects): the MPC decides the valve flow over a
# 30-sample horizon (it knows the target breath ahead), the valve's inverse maps flow to u_in, and a
# Kalman disturbance estimate keeps the plateau offset-free.
name: QuickLung R20 C20 - MPC (OSQP)
dt: 0.03
lung:
  model: single_compartment
  fit_from: bundled/synthetic/synth_R20_C20.csv
target: {peep: 5, pip: [15, 25, 35], ti: 1.0, rr: 20, breaths: 2}
controller:
  type: mpc
  horizon: 30
  pressure_limit_margin: 2.0
data: [bundled/synthetic/synth_R20_C20.csv]
requirements:
  max_overshoot_pct: 10
  max_rise_time_s: 0.5
