"""Bode and step analysis of a design spec, for scripts and ``ventctl bode`` / ``ventctl step``.

The same stages as :func:`ventctl.evaluate.evaluate` (lung, valve, controller), without the data, the
diagnosis or the report: quick to run on any spec.
"""

from __future__ import annotations

from dataclasses import dataclass


from ventctl.evaluate import build_controller, build_targets, controller_operating_points, identify_lung, make_valve
from ventctl.spec import DesignSpec, load_spec


@dataclass
class Design:
    """A design's lung, valve, controller (and its description) and operating points."""

    spec: DesignSpec
    lung: object
    valve: object
    controller: object
    info: dict
    operating_points: list


def load_design(spec: DesignSpec | str) -> Design:
    """Identify (or build) the lung of ``spec``, tune its controller, linearise at its operating
    points; no diagnosis."""
    spec = spec if isinstance(spec, DesignSpec) else load_spec(spec)
    quiet = spec.model_copy(update={"lung": spec.lung.model_copy(update={"diagnose": False})})
    quiet._path = spec.path
    valve = make_valve(quiet)
    lung, _, _, _ = identify_lung(quiet, valve)
    target, u_out, _ = build_targets(quiet)
    ctrl, info = build_controller(quiet, lung, valve, target, u_out)
    return Design(quiet, lung, valve, ctrl, info, controller_operating_points(quiet, lung, valve, ctrl, info))


def bode_figure(design: Design):
    """Bode plot of the plant linearised at each operating point and of the loop with the design's
    PID (margins marked): the figure of the evaluation report."""
    from ventctl.report.evaluation import fig_bode

    return fig_bode(_as_evaluation(design))


def simulate(design: Design):
    """The design's closed loop on its own lung over the spec's target breaths (noise-free).

    Returns ``(ClosedLoopResult, per-breath metrics as dicts with target_pip)``."""
    from ventctl.metrics import closed_loop_metrics
    from ventctl.sim.closed_loop import simulate_closed_loop

    spec = design.spec
    target, u_out, pips = build_targets(spec)
    res = simulate_closed_loop(design.lung, design.controller, target, u_out, spec.dt, valve=design.valve,
                               peep=spec.target.peep, r_exhale=spec.r_exhale)
    per_breath = [dict(b.to_dict(), target_pip=float(p)) for b, p in zip(closed_loop_metrics(res).breaths(), pips)]
    return res, per_breath


def step_figure(design: Design):
    """Closed-loop breaths of the design on its lung (one per PIP level) with rise, peak and settling
    marked, and the valve command. Returns ``(figure, per-breath metrics)``."""
    from ventctl.report.evaluation import fig_closed_loop

    res, per_breath = simulate(design)
    ev = _as_evaluation(design, closed_loop={"per_breath": per_breath}, res=res)
    return fig_closed_loop(ev), per_breath


def _as_evaluation(design: Design, closed_loop=None, res=None):
    from ventctl.evaluate import Evaluation

    ev = Evaluation(spec_name=design.spec.name, spec_path=design.spec.path, lung={}, diagnosis=None, open_loop=[],
                    operating_points=design.operating_points, controller=design.info,
                    closed_loop=closed_loop or {}, comparison=[], requirements=[])
    ev.artefacts = {"spec": design.spec, "valve": design.valve, "lung": design.lung, "closed_loop": res}
    return ev


def compare_models_figure(replay, chains: list[str], valve=None):
    """Fit each model chain to ``replay`` and overlay measured and model pressure over the first
    breaths, with the residuals: which model explains the recording."""
    import matplotlib.pyplot as plt

    from ventctl.identify.fit import fit
    from ventctl.sim.openloop import simulate_command_driven, simulate_flow_driven

    starts = replay.breath_starts()
    stop = starts[min(3, len(starts) - 1)] if len(starts) > 1 else len(replay)
    t = replay.time[:stop]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True, gridspec_kw={"height_ratios": [3, 1.4]})
    a1.plot(t, replay.pressure[:stop], color="0.15", lw=1.3, label="measured")
    rows = []
    for i, chain in enumerate(chains):
        f = fit(chain, replay, valve=valve)
        sim = (simulate_command_driven(f.model, replay, valve=valve) if replay.u_in is not None
               else simulate_flow_driven(f.model, replay))
        a1.plot(t, sim.pressure[:stop], color=f"C{i}", lw=1.1, label=f"{chain} (open-loop MAE {sim.mae:.3f})")
        a2.plot(t, replay.pressure[:stop] - sim.pressure[:stop], color=f"C{i}", lw=0.9)
        rows.append({"model": chain, "fit_mae": f.mae, "open_loop_mae": sim.mae, "params": dict(f.params)})
    a1.set_ylabel("pressure (cmH2O)")
    a1.legend(fontsize=8)
    a2.axhline(0.0, color="0.5", lw=0.6)
    a2.set_ylabel("residual (cmH2O)")
    a2.set_xlabel("time (s)")
    fig.tight_layout()
    return fig, rows


def margins_table(design: Design) -> list[dict]:
    """One row per operating point: u_in %, valve gain, and the loop's margins (None for an MPC)."""
    out = []
    for op in design.operating_points:
        m = op.get("margins") or {}
        out.append({"u_in": op["u_in"], "valve_gain": op["valve_gain"], "stable": m.get("stable"),
                    "gain_margin_db": m.get("gain_margin_db"), "phase_margin_deg": m.get("phase_margin_deg"),
                    "delay_margin_s": m.get("delay_margin_s"), "ms": m.get("ms")})
    return out


__all__ = ["Design", "bode_figure", "compare_models_figure", "load_design", "margins_table", "simulate", "step_figure"]
