# Linear MPC on OSQP for the SYNTHETIC QuickLung R20 / C20 replay (data/synthetic/; its lung fit
# recovers the planted effects): the MPC decides the valve flow over a
# 30-sample horizon (it knows the target breath ahead), the valve's inverse maps flow to u_in, and a
# Kalman disturbance estimate keeps the plateau offset-free.
#
# Clinical targets of issue 15 (overshoot <= 10 %, plateau error within +-1 cmH2O, 10-90 % rise <= 0.15 s;
# no phase-margin requirement: the MPC has no linear loop to take margins of). On its identified lung
# (`ventctl evaluate designs/mpc.yaml`): overshoot 2.1 %, rise 0.044 s, plateau error 0.03 cmH2O: all met.
# The same MPC (model: the R20/C20 lung) on the nine labelled QuickLung settings (single compartments,
# noise-free, worst breath):
#   R5  C10: 53.7 %, 0.129 s, +7.7     R5  C20: 29.8 %, 0.235 s, +2.7     R5  C50: 11.7 %, 0.556 s, +1.1
#   R20 C10:  5.2 %, 0.025 s, -4.0     R20 C20:  4.0 %, 0.025 s, -0.1     R20 C50:  3.3 %, 0.026 s, -0.2
#   R50 C10: 138 %, 0.014 s, +2.0      R50 C20: 150 %, 0.014 s, +5.6      R50 C50: 157 %, 0.014 s, +9.2
# Model mismatch (its R and C are the R20/C20 lung's) is the limiting cause off its own lung; at R5/C50
# also actuator saturation (rise). Run on each setting's own model (scripts/compare_mpc_pid.py) it does
# better: see that script's table.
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
  max_plateau_error_cmh2o: 1.0
  max_rise_time_s: 0.15
