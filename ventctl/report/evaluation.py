"""Figures and the HTML report of an :class:`~ventctl.evaluation.Evaluation`, and its output folder
(``results.json``, ``report.html``, PNG figures), every file written atomically.

The figures take what they draw: a :class:`~ventctl.design.Design` (Bode), a design and its
:class:`~ventctl.evaluation.ClosedLoop` (closed-loop breaths), a design and a replay (open loop)."""

from __future__ import annotations

import json
from pathlib import Path

import control
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ventctl.datapaths import BUNDLED_DATA, provenance  # noqa: E402
from ventctl.metrics import plateau_error  # noqa: E402
from ventctl.report.population import add_population_section
from ventctl.report.html import Report, write_atomic  # noqa: E402
from ventctl.sim.openloop import simulate_command_driven, simulate_flow_driven  # noqa: E402

#: breaths shown in the open-loop overlay
OVERLAY_BREATHS = 3
#: frequency grid of the Bode plots, rad/s
BODE_OMEGA = np.logspace(-1, 2.5, 400)
#: the thesis whose open-loop test, L1 loss, 30 ms loop and PID grid ventctl follows
THESIS_CITATION = ('Nimra Nadeem, "Learning to Breathe: Physics v. ML-based Lung Simulations for Control of '
                   'Medical Ventilators", senior thesis, Department of Computer Science, Princeton University, '
                   '2021 (advised by Elad Hazan)')


def results_json(ev) -> str:
    """The evaluation as JSON text: stable key order, deterministic."""
    return json.dumps(ev.to_dict(), indent=2, sort_keys=True, allow_nan=False) + "\n"


# ------------------------------------------------------------------------------------ figures
def fig_open_loop(design, replay):
    """Measured vs the design's model pressure over the first breaths of ``replay``, and the residual."""
    if replay is None:
        return None
    lung = design.lung
    if replay.u_in is not None:
        sim = simulate_command_driven(lung, replay, valve=design.valve, r_exhale=design.spec.r_exhale)
    else:
        sim = simulate_flow_driven(lung, replay)
    starts = replay.breath_starts()
    stop = starts[min(OVERLAY_BREATHS, len(starts) - 1)] if len(starts) > 1 else len(replay)
    t, sl = replay.time[:stop], slice(0, stop)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 5.2), sharex=True, gridspec_kw={"height_ratios": [3, 1.3]})
    a1.plot(t, replay.pressure[sl], color="0.2", lw=1.2, label="measured")
    a1.plot(t, sim.pressure[sl], color="C1", lw=1.2, label=f"model ({sim.mode}-driven)")
    if replay.target is not None:
        a1.plot(t, replay.target[sl], color="C2", lw=0.8, ls="--", label="target")
    a1.set_ylabel("pressure (cmH2O)")
    kind = provenance(replay).split(":")[0].split(" (")[0]
    a1.set_title(f"Open-loop test: {Path(replay.path).name}{f' ({kind})' if kind else ''} - model {lung.name}, "
                 f"MAE {sim.mae:.3f} cmH2O", fontsize=10)
    a1.legend(loc="upper right", fontsize=8)
    a2.plot(t, replay.pressure[sl] - sim.pressure[sl], color="C3", lw=0.9)
    a2.axhline(0, color="0.5", lw=0.6)
    a2.set_ylabel("residual (cmH2O)")
    a2.set_xlabel("time (s)")
    fig.tight_layout()
    return fig


def fig_bode(design):
    """Bode magnitude and phase of the whole plant (valve + every effect of the lung, u_in % -> P cmH2O)
    linearised at each operating point of ``design``, and of the sampled loop with the PID (the loop
    whose margins the report tabulates), with the gain crossover / phase margin and the phase crossover
    / gain margin marked, one label per operating point."""
    spec = design.spec
    fig, (am, ap) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    w_loop = BODE_OMEGA[BODE_OMEGA < np.pi / spec.dt]
    for i, op in enumerate(design.operating_points):
        if op.plant is None:
            continue  # a closed or saturated valve has no linear plant
        c = f"C{i}"
        mag, ph, w = control.frequency_response(op.plant.sys, BODE_OMEGA)
        am.semilogx(w, 20 * np.log10(mag), color=c, lw=1.2, label=bode_label(op))
        ap.semilogx(w, np.degrees(np.unwrap(ph)), color=c, lw=1.2)
        L = op.loop()
        if L is None:
            continue
        ml, pl, wl = control.frequency_response(L, w_loop)
        am.semilogx(wl, 20 * np.log10(ml), color=c, lw=1.0, ls="--")
        ap.semilogx(wl, np.degrees(np.unwrap(pl)), color=c, lw=1.0, ls="--")
        m = op.margins
        if m is not None and np.isfinite(m.crossover_rad_s):
            wc, pm = m.crossover_rad_s, m.phase_margin_deg
            am.plot([wc], [0.0], "o", color=c, ms=5)
            ap.plot([wc], [-180.0 + pm], "o", color=c, ms=5)
            if np.isfinite(m.gain_margin):
                # phase crossover: where the loop's phase passes -180 deg; GM marked as the gap to 0 dB
                ph_l = np.degrees(np.unwrap(pl))
                k = np.flatnonzero(np.diff(np.sign(ph_l + 180.0)))
                # no crossing inside the band: the loop meets -180 deg at the Nyquist frequency (the
                # resistive feed-through of a sampled loop), where its gain is 1/GM
                wp, gdb = (wl[k[-1]], 20 * np.log10(ml[k[-1]])) if len(k) else (np.pi / spec.dt, -m.gain_margin_db)
                am.vlines(wp, gdb, 0.0, color=c, lw=1.5)
                am.plot([wp], [gdb], "s", color=c, ms=4)
    am.axhline(0, color="0.5", lw=0.6)
    ap.axhline(-180, color="0.5", lw=0.6)
    am.set_ylabel("magnitude (dB)")
    ap.set_ylabel("phase (deg)")
    ap.set_xlabel("frequency (rad/s)")
    am.set_title("Linearised plant (solid) and sampled loop (dashed); gain crossover ●, gain margin ■|")
    am.legend(fontsize=8)
    fig.tight_layout()
    return fig


def bode_label(op) -> str:
    """The Bode legend entry of one operating point: u_in, R_eff, and the loop's PM and GM there."""
    text = f"u_in {op.u_in:g} %: R_eff {op.R_eff:.1f} cmH2O/(L/s)"
    m = op.margins
    if m is None:
        return text + ", no loop"
    pm = f"PM {m.phase_margin_deg:.0f} deg" if np.isfinite(m.phase_margin_deg) else "PM inf (no gain crossover)"
    gm = (f"GM {m.gain_margin_db:.1f} dB" if np.isfinite(m.gain_margin_db)
          else "GM inf (phase never reaches -180 deg below Nyquist)")
    return f"{text}; {pm}, {gm}"


def fig_closed_loop(design, closed):
    """One simulated breath per PIP level (of ``closed``, a :class:`~ventctl.evaluation.ClosedLoop`) with
    the target, rise (10-90 %), peak and the 5 % settling band and time marked; the valve command below."""
    res = closed.result
    spec = design.spec
    pb = closed.per_breath
    t = np.arange(res.pressure.shape[1]) * res.dt
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True, gridspec_kw={"height_ratios": [3, 1.3]})
    shown = set()
    for row, b in enumerate(pb):
        pip = b["target_pip"]
        if pip in shown:
            continue
        shown.add(pip)
        c = f"C{len(shown) - 1}"
        a1.plot(t, res.target[row], color=c, lw=0.8, ls="--")
        settle = b.get("settling_5")
        a1.plot(t, res.pressure[row], color=c, lw=1.3,
                label=f"PIP {pip:g}: overshoot {_f(b['overshoot'])} %, "
                      + (f"settled (5 %) at {settle:.2f} s" if settle is not None else "not settled (5 %) in the plateau"))
        span = pip - spec.target.peep
        for frac in (0.1, 0.9):
            a1.axhline(spec.target.peep + frac * span, color=c, lw=0.4, ls=":")
        a1.axhspan(pip - 0.05 * span, pip + 0.05 * span, color=c, alpha=0.06)
        if b.get("rise_time") is not None and b.get("t90") is not None:
            a1.axvspan(b["t90"] - b["rise_time"], b["t90"], color=c, alpha=0.08)
        k = int(np.nanargmax(np.where(res.phase[row] < 0.5, res.pressure[row], -np.inf)))
        a1.plot(t[k], res.pressure[row, k], "v", color=c, ms=6)
        if settle is not None:
            a1.axvline(settle, color=c, lw=1.0, ls="-.")
        a2.plot(t, res.u_in[row], color=c, lw=1.0)
    a1.set_ylabel("pressure (cmH2O)")
    a1.set_title(f"Closed loop ({design.info.type}, {design.info.method}): target dashed, "
                 f"rise shaded, peak ▼, 5 % band shaded, 5 % settling time -.", fontsize=10)
    a1.legend(fontsize=8)
    a2.set_ylabel("u_in (%)")
    a2.set_xlabel("time in breath (s)")
    fig.tight_layout()
    return fig


# ------------------------------------------------------------------------------------ report
def verdict_text(ev) -> str:
    """The one-line verdict: PASS, or FAIL with the failing requirements."""
    if not ev.requirements:
        return "PASS - the spec states no requirements"
    if ev.passed:
        return f"PASS - all {len(ev.requirements)} requirements met"
    return "FAIL - " + "; ".join(f"{r.name} ({r.where})" for r in ev.failed)


def build_report(ev) -> Report:
    """The HTML report of an evaluation (figures embedded), an overall PASS/FAIL banner on top."""
    design = ev.design
    info = ev.controller
    rep = Report(f"ventctl evaluation - {ev.spec.name}")
    rep.banner(verdict_text(ev), ev.passed)
    rep.text(f"Spec: {ev.spec.path}", css="note")
    rep.heading("Verdict")
    if ev.requirements:
        rep.table(["requirement", "limit", "value", "unit", "result", "decided by"],
                  [[r.name, r.limit, r.value, r.unit, "PASS" if r.passed else "FAIL", r.where] for r in ev.requirements],
                  classes=[[None, None, None, None, "pass" if r.passed else "fail", None] for r in ev.requirements])
        causes = [r for r in ev.requirements if r.cause]
        if causes:
            rep.text("Limiting cause of each failed closed-loop requirement (computed on the design's plant: the "
                     "breath with the valve fully open bounds every controller; the PI frontier scans PI gains "
                     "around the design's):")
            rep.table(["requirement", "limiting cause"], [[r.name, r.cause] for r in causes])
    else:
        rep.text("The spec states no requirements.")
    add_population_section(rep, ev.population)
    rep.heading("Lung model")
    rep.text(lung_source_text(ev))
    units = {p.name: p.unit for p in design.lung.parameters()}
    rep.table(["parameter", "value", "unit", "std. error"],
              [[k, v, units.get(k, ""), ((ev.lung.fit or {}).get("stderr") or {}).get(k)] for k, v in ev.lung.params.items()])
    if ev.diagnosis:
        rep.text(f"Diagnosis: recommended effect {ev.diagnosis.get('recommended')!r} "
                 f"(baseline MAE {ev.diagnosis.get('baseline', {}).get('mae', float('nan')):.3f} cmH2O, "
                 f"noise floor {ev.diagnosis.get('noise_floor', float('nan')):.3f} cmH2O)")
        cands = ev.diagnosis.get("candidates", [])
        if cands:
            rep.table(["effect", "MAE cmH2O", "improvement %", "plausible", "evidence"],
                      [[c["effect"], c["mae"], None if c["improvement"] is None else 100 * c["improvement"],
                        c["plausible"], c["evidence"]] for c in cands])
    replay = design.fit_replay or (ev.replays[0] if ev.replays else None)
    fig = fig_open_loop(design, replay)
    if fig is not None:
        rep.figure("open_loop.png", fig, "Measured and model pressure; residual below.")
    if ev.open_loop:
        rep.heading("Open-loop test on the data")
        rep.text(f"The open-loop test of {THESIS_CITATION}: each replay's recorded valve command (or flow) "
                 "drives the model fitted to it, with no feedback; MAE of the predicted pressure.", css="note")
        for title, note, rows in open_loop_groups(ev):
            rep.heading(title)
            rep.text(note, css="note")
            rep.table(*open_loop_table(rows))
    rep.heading("Operating points and margins")
    rows = []
    for op in ev.operating_points:
        m = op.margins
        rows.append([op.u_in, op.valve_gain, op.R_eff, op.C_eff, m.stable if m else None,
                     m.gain_margin_db if m else None, m.phase_margin_deg if m else None,
                     m.delay_margin_s if m else None, m.ms if m else None])
    rep.table(["u_in %", "valve gain (L/s)/%", "R eff cmH2O/(L/s)", "C eff mL/cmH2O", "stable", "GM dB",
               "PM deg", "delay margin s", "Ms"], rows)
    rep.figure("bode.png", fig_bode(design), "Bode of the plant linearised at each operating point, and of the loop.")
    rep.heading("Controller")
    g = info.gains
    rep.text(f"{info.type} by {info.method}" +
             (f": kp {g['kp']:.4g} %/cmH2O, ki {g['ki']:.4g} %/(cmH2O s), kd {g['kd']:.4g} % s/cmH2O" if g else ""))
    rep.heading("Closed loop (predicted)")
    rep.text("Mean over the breaths at each PIP level; the requirements take the worst breath (the overshoot of "
             "both from ventctl.metrics: peak above PIP in % of PIP - PEEP). Plateau error is PIP - pressure over "
             "the end of the plateau: negative means above target.", css="note")
    worst = {}
    for b in ev.closed_loop.per_breath:
        if b.get("overshoot") is not None:
            worst[b["target_pip"]] = max(worst.get(b["target_pip"], -np.inf), b["overshoot"])
    rep.table(["PIP cmH2O", "rise 10-90 % s", "t90 s", "overshoot % (mean)", "overshoot % (worst breath)",
               "settling 5 % s", "plateau error (p - PIP) cmH2O", "ringing crossings", "L1 cmH2O s"],
              [[p, s["rise_time"], s["t90"], s["overshoot"], worst.get(float(p)), s["settling_5"], plateau_error(s["sse"]),
                s["ring_crossings"], s["l1"]] for p, s in ev.closed_loop.by_pip.items()])
    rep.figure("closed_loop.png", fig_closed_loop(design, ev.closed_loop), "Simulated breaths on the identified plant.")
    if ev.comparison:
        rep.heading("Predicted (this design) vs measured (the recordings' own controller)")
        header, rows = comparison_table(ev.comparison, ev.replays)
        rep.text("Measured: mean over each recording's breaths under the controller that made it. Predicted: this "
                 "design's closed loop on its own target breaths (one prediction, shown once).", css="note")
        rep.table(header, rows)
        for c in ev.comparison:
            rl = c.recorded_loop
            if not rl:
                continue
            rep.heading(f"Closed-loop prediction of the recording's own controller ({c.replay}, {rl['breaths']} breaths)")
            rep.text("Each recorded breath simulated again with the PI gains, bias and excitation that made it, on each "
                     "model; mean absolute error of the predicted per-breath metrics against the measured ones.")
            cols = ["overshoot_mean_abs_error", "rise_time_mean_abs_error", "l1_mean_abs_error", "pressure_mae"]
            rep.table(["model", "overshoot error (points)", "rise time error (s)", "L1 error (cmH2O s)", "pressure MAE (cmH2O)"],
                      [[m] + [v.get(k) for k in cols] for m, v in rl["models"].items()])
    return rep


def _f(v) -> str:
    return "-" if v is None else f"{v:.3g}"


#: unit of each compared summary metric (:data:`ventctl.evaluation.COMPARED_METRICS`)
_METRIC_UNITS = {"rise_time": "s", "overshoot": "%", "settling_5": "s", "ring_crossings": "crossings",
                 "l1": "cmH2O s", "sse": "cmH2O"}


def comparison_table(comparison, replays=()) -> tuple[list, list]:
    """Header and rows of predicted vs measured: one row per recording (measured), then the design's
    prediction once (it does not depend on the recording). Replays named like one of ``replays`` are
    shown by their path under the bundled data (two recordings may share a file name)."""
    labels: dict = {}
    for r in replays:
        if r.path:
            labels.setdefault(Path(r.path).name, []).append(_replay_label(r, None))
    keys = list(comparison[0].measured)
    header = ["", "replay"] + [f"{k} {_METRIC_UNITS.get(k, '')}".strip() for k in keys]
    rows = [["measured", (labels.get(c.replay) or [c.replay]).pop(0)] + [c.measured[k] for k in keys]
            for c in comparison]
    rows.append(["predicted", "this design (its target breaths)"] + [comparison[0].predicted[k] for k in keys])
    return header, rows


def _replay_label(replay, row) -> str:
    if replay is None or not replay.path:
        return row.name
    p = Path(replay.path)
    try:
        return str(p.resolve().relative_to(BUNDLED_DATA.resolve()))
    except ValueError:
        return p.name


def open_loop_groups(ev) -> list[tuple[str, str, list]]:
    """The open-loop rows split into real recordings, SYNTHETIC replays and others, each as (title, note,
    [(label, row)]); labels are paths under the bundled data directory (two files may share a name)."""
    replays = ev.replays if len(ev.replays) == len(ev.open_loop) else [None] * len(ev.open_loop)
    groups = {"real": [], "synthetic": [], "other": []}
    for replay, row in zip(replays, ev.open_loop):
        where = provenance(replay) if replay is not None else ""
        kind = "real" if where.startswith("real") else "synthetic" if where.startswith("SYNTHETIC") else "other"
        groups[kind].append((_replay_label(replay, row), row, where))
    out = []
    if groups["real"]:
        srcs = sorted({w for _, _, w in groups["real"]})
        out.append(("Real recordings", "Measured on an IngMar QuickLung; " + "; ".join(srcs) + ".", groups["real"]))
    if groups["synthetic"]:
        planted = sorted({(rp.meta.extra or {}).get("planted_effects", "not listed")
                          for rp in replays if rp is not None and provenance(rp).startswith("SYNTHETIC")})
        out.append(("SYNTHETIC replays (ventctl synth output, not recordings)",
                    "Made by ventctl synth from known lungs with planted effects (" + "; ".join(planted) + "): "
                    "a model with those effects recovers the planted effects; a row here is no evidence "
                    "about a real lung.", groups["synthetic"]))
    if groups["other"]:
        out.append(("Other replays", "Source not recorded in the files.", groups["other"]))
    return out


def open_loop_table(rows) -> tuple[list, list]:
    """Header and rows of one open-loop group; the header names the model the MAEs come from."""
    models = sorted({r.model for _, r, _ in rows})
    model = models[0] if len(models) == 1 else "the design's model"
    header = ["replay", "R label cmH2O/(L/s)", "R fit cmH2O/(L/s) (single compartment)", "C label mL/cmH2O",
              "C fit mL/cmH2O (single compartment)", "fit MAE cmH2O (single compartment)",
              f"C mL/cmH2O ({model})", "mode", f"open-loop MAE cmH2O ({model})", f"MAE insp. cmH2O ({model})"]
    body = [[label, r.R_label, r.R_fit, r.C_label, r.C_fit, r.fit_mae, r.C_model, r.mode, r.mae, r.mae_inspiration]
            for label, r, _ in rows]
    return header, body


def lung_source_text(ev) -> str:
    """Which model, identified from what (a real recording with its source and licence, or a synthetic
    replay with its planted effects), or given in the spec."""
    text = f"{ev.lung.model} ({ev.lung.source})"
    replay = ev.design.fit_replay
    if replay is None:
        return text + ": lung given in the spec, not identified from data."
    where = provenance(replay)
    name = _replay_label(replay, None) if replay.path else ev.lung.source
    if where.startswith("real"):
        return f"{text}: identified from a REAL recording, {name} ({where})."
    if where.startswith("SYNTHETIC"):
        return f"{text}: identified from a SYNTHETIC replay, {name} - {where}; it recovers the planted effects."
    return f"{text}: identified from {name}."


def write_outputs(ev, out_dir: str | Path) -> Path:
    """Write ``results.json``, ``report.html`` and the PNG figures into ``out_dir``."""
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    rep = build_report(ev)
    rep.write(d)
    write_atomic(d / "results.json", results_json(ev).encode("utf-8"))
    return d
