# The bundled default design: what `ventctl evaluate` runs with no argument.
# The lung is identified from a REAL recording bundled with ventctl: RespiraWorks ventilator on an
# IngMar QuickLung, CoVent test 4 (labelled R20 / C20, PIP 35 / PEEP 10 cmH2O, dt 0.01 s, flow
# measured; data/respiraworks/, Apache-2.0, source and commit in data/respiraworks/NOTICE). On it
# `ventctl diagnose` recommends one effect, the orifice resistor rohrer_resistance (MAE 0.710 -> 0.662
# cmH2O, noise floor 0.227 cmH2O); with it added (`--add rohrer_resistance`) no further effect earns its
# parameters (circuit_compliance makes the MAE worse), so the model is single_compartment +
# rohrer_resistance: C 20.1 mL/cmH2O, K1 11.7 cmH2O/(L/s), K2 3.75 cmH2O/(L/s)^2.
# The PI runs behind the valve's inverse. The open-loop test runs on the three real bundled recordings
# and, in a separately labelled table, on the nine SYNTHETIC replays of data/synthetic/ (ventctl synth
# output with two planted effects; the design's one-effect model does not recover the planted
# circuit compliance there).
#
# NOTE (issue 15): the controller paragraph below was written for the lung identified from the
# synthetic synth_R20_C20.csv. On the real lung the same gains give R_eff 14.4 / 17.0 / 20.3
# cmH2O/(L/s) and PM 66 / 74 / 83 deg at u_in 35 / 40 / 45 %, and the closed loop overshoots 25.8 %
# (PIP 15) with a 10-90 % rise of 0.27 s: `ventctl evaluate` FAILs max_overshoot_pct, max_rise_time_s,
# max_l1_loss and max_open_loop_mae (see README) until the controller is re-tuned on this lung.
#
# Re-tuned for the corrected linearisation (issue 11): the plant is linearised at its own quasi-static
# rise, so the Rohrer resistance is K1 + 2 K2 |Q_aw| at each operating point (R_eff 22 / 37 / 55
# cmH2O/(L/s) at u_in 35 / 40 / 45 %) and the margins differ by point. The search-tuned PI of the
# previous default (kp 0.301, ki 4.18 at u_in 40 %) had PM 67 / 55 / 35 deg there. These gains (flow
# domain 0.025 (L/s)/cmH2O and 0.27 (L/s)/(cmH2O s), i.e. times the valve gain at u_in 35 %) come from
# a scan on the identified lung for the fastest PI with PM >= 45 deg at every operating point:
# PM 74 / 67 / 47 deg. Run `ventctl bode designs/default.yaml` to see them.
#
# Clinical targets of issue 15 this design does NOT meet (nominal lung, PIP 15 / 25 / 35 cmH2O):
#   overshoot <= 10 %          -> 21 / 14 / 10 %
#   plateau error within +-1    -> pressure 1.9 / 2.6 / 2.9 cmH2O above target
#   10-90 % rise <= 0.15 s     -> 0.19 / 0.17 / 0.11 s
# Limiting cause: during inspiration the exhalation valve is shut and the inspiratory valve cannot take
# gas out, so any volume delivered beyond C (PIP - PEEP) stays as plateau error; a faster PI overfills
# more, and the resistive feed-through (R_eff 55 cmH2O/(L/s) at u_in 45 %) with the one-sample delay caps
# the loop gain at PM 45 deg. Meeting them needs a controller that knows the step ahead (the MPC,
# designs/mpc.yaml) or an expiratory valve that acts during inspiration.
name: default - QuickLung R20 C20, PI with PM >= 45 deg at every operating point of the identified lung
description: >
  Identify the lung (with its missing effects added) from a bundled recording, check a PI behind the
  valve inverse on the identified nonlinear lung (margins at every operating point, the closed loop on
  three PIP levels), and run the open-loop test on every bundled replay.
dt: 0.03
lung:
  model: single_compartment
  add: [rohrer_resistance]
  fit_from: bundled/respiraworks/2020-06-21-RunForRecord2-AIR/covent_pc_4.dat
valve: {type: tanh}
operating_points: [35, 40, 45]
target: {peep: 5, pip: [15, 25, 35], ti: 1.0, rr: 20, breaths: 2}
controller:
  type: pid
  gains: {kp: 0.466, ki: 5.03}
  feedforward: true
data: [bundled/respiraworks/, bundled/synthetic/]
requirements:
  max_overshoot_pct: 25
  max_l1_loss: 4.0
  max_rise_time_s: 0.25
  min_phase_margin_deg: 45
  max_open_loop_mae: 0.5
