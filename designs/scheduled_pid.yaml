# Gain-scheduled PI: one SIMC design per operating point of the tanh valve (its gain changes > 100x
# over u_in), interpolated on the previous command. Lung identified from the bundled R20/C20 recording.
#
# Clinical targets of issue 15 (overshoot <= 10 %, plateau error within +-1 cmH2O, 10-90 % rise <= 0.15 s,
# PM >= 45 deg at every operating point): on its identified lung (`ventctl evaluate`) PM 61 deg at every
# point and rise 0.098 s (met), overshoot 20.5 % and plateau +1.75 cmH2O (NOT met). The same controller, unchanged,
# on the nine labelled QuickLung settings (single compartments, noise-free, PIP 15/25/35; worst breath):
#   R5  C10: overshoot 98.6 %, rise 0.131 s, plateau +26.8 cmH2O   R5  C20: 76.2 %, 0.238 s, +20.4
#   R5  C50: 52.8 %, 0.559 s, +7.6                                  R20 C10: 31.2 %, 0.082 s, +2.1
#   R20 C20: 16.5 %, 0.089 s, +1.3                                  R20 C50:  7.0 %, 0.095 s, +1.3
#   R50 C10: 58.1 %, 0.073 s, +0.6   R50 C20: 55.5 %, 0.074 s, +0.5   R50 C50: 54.0 %, 0.075 s, +0.3
# Not met: one schedule on u_in designed on the R20/C20 lung does not meet the targets on any of the nine
# (R20/C50 meets overshoot and rise only). Limiting causes: on the R5 lungs the loop gain is too high
# (overfill that the shut exhalation valve cannot vent: plateau +8 to +27 cmH2O) and at C50 actuator
# saturation bounds the rise (1.72 L/s valve: >= 0.45 s for 10-90 % of a 30 cmH2O step at R5/C50);
# on the R50 lungs the resistive feed-through R Q makes the airway pressure overshoot although the
# alveolar pressure does not. A schedule that met all nine would need R and C in its scheduling variable.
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
  max_overshoot_pct: 10
  max_plateau_error_cmh2o: 1.0
  max_rise_time_s: 0.15
  min_phase_margin_deg: 45
