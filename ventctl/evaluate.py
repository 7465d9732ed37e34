"""``ventctl evaluate``: the main job, as a pure function returning data (no printing).

First version: the thesis's open-loop test on a set of replays. For every replay, fit the single
compartment's R, C, P0 to the measured flow (linear least squares), then replay the recorded valve
command through the tanh valve into the fitted lung (command-driven; flow-driven when the replay
has no command) and measure how far the simulated pressure is from the recorded one.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from ventctl.datapaths import BUNDLED_DATA
from ventctl.identify.fit import fit_single_compartment
from ventctl.io import read_replays
from ventctl.replay import Replay
from ventctl.sim.openloop import simulate_command_driven, simulate_flow_driven


@dataclass(frozen=True)
class OpenLoopRow:
    """Open-loop test of one replay.

    Attributes
    ----------
    name : str
        File name of the replay.
    R_label, C_label : float or None
        Labelled resistance cmH2O/(L/s) and compliance mL/cmH2O.
    R_fit, C_fit, P0_fit : float
        Identified single-compartment parameters, cmH2O/(L/s), mL/cmH2O, cmH2O.
    fit_mae : float
        MAE of the flow-driven fit, cmH2O.
    mode : str
        How the open-loop replay was driven: ``"command"`` (recorded u_in through the valve) or
        ``"flow"`` (recorded flow).
    mae, mae_inspiration : float
        Open-loop MAE over the whole record and over inspiration, cmH2O.
    breaths : int
        Number of breaths.
    """

    name: str
    R_label: float | None
    C_label: float | None
    R_fit: float
    C_fit: float
    P0_fit: float
    fit_mae: float
    mode: str
    mae: float
    mae_inspiration: float
    breaths: int


@dataclass(frozen=True)
class Evaluation:
    """Result of ``ventctl evaluate``: one open-loop row per replay."""

    source: str
    rows: list

    def to_dict(self) -> dict:
        """Plain JSON-ready dictionary (stable keys)."""
        return {"source": self.source, "open_loop": [asdict(r) for r in self.rows]}


def open_loop_row(replay: Replay) -> OpenLoopRow:
    """Fit the single compartment to ``replay`` and run the open-loop test on it."""
    fit = fit_single_compartment(replay)
    if replay.u_in is not None:
        sim = simulate_command_driven(fit.model, replay)
    else:
        sim = simulate_flow_driven(fit.model, replay)
    return OpenLoopRow(name=Path(replay.path).name if replay.path else replay.meta.source,
                       R_label=replay.meta.R, C_label=replay.meta.C, R_fit=fit.params["R"],
                       C_fit=fit.params["C"], P0_fit=fit.params["P0"], fit_mae=fit.mae, mode=sim.mode,
                       mae=sim.mae, mae_inspiration=sim.mae_inspiration, breaths=len(replay.breaths()))


def evaluate(paths: list | None = None, progress=None) -> Evaluation:
    """Run the open-loop test on replay files or directories (default: the bundled ``data/``).

    Parameters
    ----------
    paths : list of path, optional
        Replay files or directories of them.
    progress : callable, optional
        Called with each replay's name as it is done (for progress bars).
    """
    paths = [Path(p) for p in (paths or [BUNDLED_DATA])]
    replays = [r for p in paths for r in read_replays(p)]
    rows = []
    for r in replays:
        rows.append(open_loop_row(r))
        if progress is not None:
            progress(rows[-1].name)
    return Evaluation(source=", ".join(str(p) for p in paths), rows=rows)
