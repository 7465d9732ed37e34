"""Where the linear join between samples misses the volume, per kind of interval, on the independent
reference simulator's noise-free truth (SYNTHETIC recordings; docs/validation.md, issue 12's targets).

The reference integrates the measured net flow at its fine step (``truth["delivered_volume"]``); each
sample interval's miss is that volume less the trapezoid of the two flow samples, shown as pressure
through the elastance (cmH2O). Intervals are grouped: the breath's first inspiratory interval, the
other inspiratory ones, the intervals about each exhalation's first sample, the detected exhalation
onsets (``Replay.exhale_onsets``, whose join the fit estimates) and the rest of expiration.

    python scripts/join_error.py "null R5C10 dt33;circuit_compliance Ct=3 R50C10 dt10"
"""
import sys, numpy as np
from ventctl.testing.suite import suite_cases
from ventctl.testing import reference as ref
NAMES = "null R5C10 dt33;null R20C20 dt33;inertance I=0.03 R10C20 dt33;circuit_compliance Ct=3 R50C10 dt10;circuit_compliance Ct=3 R50C10 dt33"
for name in (sys.argv[1] if len(sys.argv) > 1 else NAMES).split(";"):
    c = next(c for c in suite_cases() if c.name == name)
    rec = ref.simulate(c.config.with_(sensors={"pressure_noise": 0.0, "flow_noise": 0.0}))
    r, T = rec.replay, rec.truth
    q, vd, dt = T["flow"], T["delivered_volume"], r.dt
    n = len(q)
    dv_true = np.diff(vd)
    dv_lin = 0.5 * (q[1:] + q[:-1]) * dt
    err = dv_true - dv_lin                      # L per interval, the linear join's miss
    ins = r.inspiration()
    starts = set(r.breath_starts().tolist())
    exp_first = np.flatnonzero(~ins[1:] & ins[:-1]) + 1
    ons = set(r.exhale_onsets().tolist())
    cat = np.full(n - 1, "exp rest", dtype=object)
    for k in range(n - 1):
        if ins[k] and ins[k + 1]:
            cat[k] = "insp first" if k in starts else "insp rest"
    for f in exp_first:
        for j, lab in ((-1, "onset-1"), (0, "onset"), (1, "onset+1"), (2, "onset+2")):
            if 0 <= f + j < n - 1:
                cat[f + j] = lab
    for o in ons:
        cat[o] = "onset(detected)"
    E = 1000.0 / c.config.lung.C    # cmH2O per L
    tot = np.abs(err).sum()
    print(name, f"total |volume miss| {E * tot:.3f} cmH2O·intervals")
    for lab in ("insp first", "insp rest", "onset-1", "onset(detected)", "onset", "onset+1", "onset+2", "exp rest"):
        m = cat == lab
        if m.any():
            print(f"   {lab:16s} n={m.sum():4d} share {np.abs(err[m]).sum() / tot:.2f}  mean signed {E * err[m].mean():+.4f} cmH2O")
