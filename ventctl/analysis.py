"""Bode and step analysis of a design spec, for scripts and ``ventctl bode`` / ``ventctl step``.

The design comes from the factory (:func:`ventctl.design.build_design`, without the diagnosis); the
figures are the evaluation report's own (:mod:`ventctl.report.evaluation`), so ``ventctl step`` prints
the same numbers as ``ventctl evaluate`` (the same seeded closed loop).
"""

from __future__ import annotations

from pathlib import Path

from ventctl.design import Design, build_design, margins_table
from ventctl.spec import DesignSpec


def load_design(spec: DesignSpec | str | Path) -> Design:
    """The design of ``spec`` (lung built or identified, controller tuned, margins at its operating
    points), without the missing-effect diagnosis."""
    return build_design(spec, diagnose=False)


def bode_figure(design: Design):
    """Bode plot of the plant linearised at each operating point and of the loop with the design's
    PID (margins marked): the figure of the evaluation report."""
    from ventctl.report.evaluation import fig_bode

    return fig_bode(design)


def simulate(design: Design):
    """The design's closed loop on its own lung over the spec's target breaths, as ``ventctl evaluate``
    runs it (seeded sensor noise). Returns a :class:`~ventctl.evaluation.ClosedLoop`."""
    from ventctl.evaluation import closed_loop_section

    return closed_loop_section(design)


def step_figure(design: Design):
    """Closed-loop breaths of the design on its lung (one per PIP level) with rise, peak and settling
    marked, and the valve command. Returns ``(figure, ClosedLoop)``."""
    from ventctl.report.evaluation import fig_closed_loop

    closed = simulate(design)
    return fig_closed_loop(design, closed), closed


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


def _num(x, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def format_margins_row(row: dict) -> str:
    """One operating point's margins, with units and sensible precision."""
    if row["stable"] is None:
        return f"u_in {row['u_in']:g} %: R_eff {_num(row['R_eff'], '.1f')} cmH2O/(L/s), no PID loop"
    gm = row["gain_margin_db"]
    return (f"u_in {row['u_in']:g} %: R_eff {_num(row['R_eff'], '.1f')} cmH2O/(L/s), "
            f"{'stable' if row['stable'] else 'UNSTABLE'}, PM {_num(row['phase_margin_deg'], '.1f')} deg, "
            f"GM {'inf' if gm == float('inf') else _num(gm, '.1f')} dB, Ms {_num(row['ms'], '.2f')}")


__all__ = ["bode_figure", "compare_models_figure", "format_margins_row", "load_design", "margins_table", "simulate", "step_figure"]
