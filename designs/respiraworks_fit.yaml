# A lung identified from a real recording: RespiraWorks ventilator on an IngMar QuickLung, CoVent
# test 4 (labelled R20 / C20, PIP 35 / PEEP 10), 2020-07-31 UFlow set (flow measured, 10 ms samples).
# Needs the real data (../shared/data, $VENTCTL_DATA, or `ventctl data fetch respiraworks`).
name: RespiraWorks CoVent 4 (QuickLung R20 C20) - identified lung, SIMC PI
dt: 0.01
lung:
  model: single_compartment
  fit_from: realdata/respiraworks/2020-07-31-UFlow-Performance/covent_pc_4.dat
operating_points: [35, 40, 45]
target: {peep: 10, pip: [35], ti: 1.0, rr: 20, breaths: 3}
controller:
  type: pid
  tuning: {method: simc, operating_point: 40}
  feedforward: true
data: [realdata/respiraworks/2020-07-31-UFlow-Performance/covent_pc_4.dat]
requirements:
  min_phase_margin_deg: 30
