"""Open-loop simulation of any lung model over a replay (the thesis's open-loop test).

Two modes:

- **flow-driven**: the measured flow into the lung drives the model; the model predicts pressure.
- **command-driven**: the recorded valve command ``u_in`` drives the valve, whose flow drives the lung;
  while the expiratory valve is open (``u_out = 1``) the lung also empties through the exhalation limb,
  a resistance ``r_exhale`` towards PEEP: ``Q = Q_valve(u_in) - u_out (P - PEEP) / r_exhale``.

Breaths are simulated together as a batch (one row per breath, padded), never one Python loop per
breath and sample, on the same :class:`~ventctl.sim.plant.SampledPlant` as the closed loop (same
sample timing, see :mod:`ventctl.sim.plant`):

- **linear models** (every effect linear): the exact backend (``control.c2d``, zoh, the flow at the
  sensor held over each sample; one vectorised update per step);
- **nonlinear models** (Rohrer, nonlinear elastance): the model's CasADi RK4 step
  (:func:`ventctl.sim.rk4.rk4_step`) accumulated over the steps and mapped over the breath batch: one
  CasADi call for the whole replay. In the command-driven form the algebraic loop of the exhalation
  path, ``Q = Q_valve - u_out (P(Q) - PEEP) / r_exhale``, is solved by Newton at each sample (held
  flow), or at every RK4 stage when the exhalation is faster than the sampling
  (``exhalation="continuous"``, chosen automatically, e.g. with a circuit compliance).

A linear proper lung in the held convention runs the command-driven replay compiled when the record is
large (:mod:`ventctl.sim.compiled`: the same step, breath by breath on the flat record, scored in the
same pass; equal to the batch path to rounding). A ``sensor_delay`` shifts the simulated measurement
(the delay line, :mod:`ventctl.sim.delay`).
Each breath starts at its measured initial pressure (the thesis's per-breath reset; in the state that
reads that pressure at the first sample's flow, :meth:`LungModel.state_at_output`), unless
``reset="none"`` runs the record as one continuous trajectory. Valve state (hysteresis, dynamics,
dead time) runs over the whole record, not per breath.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ventctl.errors import ModelError
from ventctl.lazy import lazy_module
from ventctl.metrics import prediction_errors
from ventctl.physics.lung import LungModel, flow_derivative, flow_slope, flow_rate
from ventctl.physics.valve import TanhValve, flow_sequence
from ventctl.replay import Replay
from ventctl.sim.actuator import R_EXHALE_DEFAULT, FlowSource, ValveAndLimb
from ventctl.sim import compiled
from ventctl.sim.delay import shift_delay
# the plant's conventions, importable from here as before
from ventctl.sim.plant import (HELD_MIN_TAU_SAMPLES, SampledPlant, command_phase_systems,  # noqa: F401
                               exhalation_convention, simulate_switched)
from ventctl.sim.rk4 import MAP_THREADS  # noqa: F401
control = lazy_module("control")


@dataclass(frozen=True)
class OpenLoopResult:
    """Simulated pressure over a replay and its error against the measurement.

    Attributes
    ----------
    pressure : ndarray
        Simulated airway pressure, cmH2O, one value per replay sample.
    mode : str
        ``"flow"`` or ``"command"``.
    mae : float
        Mean absolute error over all samples, cmH2O.
    mae_inspiration : float
        Mean absolute error over the inspiratory samples, cmH2O.
    breath_mae : ndarray
        Mean absolute error per breath, cmH2O.
    time : ndarray, optional
        Sample times of the replay, s.
    measured : ndarray, optional
        The replay's measured pressure, cmH2O.
    inputs : dict, optional
        The signals that drove the model (name -> array per sample): ``flow`` (L/s) flow-driven;
        ``u_in`` (%) and ``u_out`` (0/1) command-driven.
    """

    pressure: np.ndarray
    mode: str
    mae: float
    mae_inspiration: float
    breath_mae: np.ndarray
    time: np.ndarray | None = None
    measured: np.ndarray | None = None
    inputs: dict = field(default_factory=dict)

    #: units of the signals of :meth:`to_response`
    UNITS = {"pressure": "cmH2O", "measured": "cmH2O", "flow": "L/s", "u_in": "%", "u_out": "0/1"}

    def to_response(self):
        """The replay as a :class:`control.TimeResponseData`: outputs ``pressure`` (simulated) and
        ``measured`` (cmH2O), inputs as in :attr:`inputs`, ``time`` in s (``to_pandas()`` gives a table)."""
        import control

        if self.time is None:
            raise ValueError("this open-loop result carries no time base (made by the simulate_* functions)")
        names = list(self.inputs)
        outputs = np.stack([self.pressure, self.measured])
        inputs = np.stack([np.asarray(self.inputs[k], dtype=float) for k in names]) if names else None
        return control.TimeResponseData(self.time, outputs, None, inputs, output_labels=["pressure", "measured"],
                                        input_labels=names or None, title=f"ventctl open loop ({self.mode}-driven)",
                                        sysname="open_loop", squeeze=False)


def breath_segments(replay: Replay, reset: str = "breath") -> tuple[np.ndarray, np.ndarray]:
    """``(starts, stops)``: sample ranges of the replay's breaths (``reset="breath"``), or of the whole
    record as one segment (``reset="none"``)."""
    if reset == "none":
        return np.zeros(1, int), np.full(1, len(replay))
    if reset != "breath":
        raise ValueError(f"reset must be 'breath' or 'none', not {reset!r}")
    starts = replay.breath_starts()
    return starts, np.append(starts[1:], len(replay))


def batch_breaths(replay: Replay, reset: str = "breath") -> tuple[np.ndarray, np.ndarray]:
    """Index arrays that lay a replay out as a padded (n_breaths, n_steps) batch.

    Returns ``(idx, valid)``: ``idx[b, t]`` is the replay sample of step t of breath b (padded with the
    breath's last sample) and ``valid[b, t]`` says whether it is a real sample. With ``reset="none"``
    the whole record is one row.
    """
    if reset == "none":
        n = len(replay)
        return np.arange(n)[None, :], np.ones((1, n), bool)
    starts, stops = breath_segments(replay, reset)
    lengths = stops - starts
    steps = np.arange(lengths.max())
    valid = steps[None, :] < lengths[:, None]
    idx = starts[:, None] + np.minimum(steps[None, :], lengths[:, None] - 1)
    return idx, valid


def _method(method: str) -> str:
    if method not in ("auto", "exact", "rk4"):
        raise ValueError(f"method must be 'auto', 'exact' or 'rk4', not {method!r}")
    return method


def flow_driven_batch(lung: LungModel, q: np.ndarray, p_start: np.ndarray, dt: float,
                      method: str = "auto", n_sub: int | None = None, x0: np.ndarray | None = None,
                      sampling: str = "held", q_before: np.ndarray | None = None,
                      end_weight: np.ndarray | None = None, qdot: np.ndarray | None = None,
                      rates: np.ndarray | None = None) -> np.ndarray:
    """Measured pressure (cmH2O) of a lung driven by flows ``q`` (n_batch, n_steps, L/s): each held over
    its sample period (``sampling="held"``, the shared sampled-data convention, :mod:`ventctl.sim.plant`)
    or joined linearly to the next sample (``"linear"``: a sensor's instantaneous samples,
    :func:`ventctl.physics.lung.flow_slope`); ``end_weight`` (same shape as ``q``,
    :meth:`Replay.flow_join`), when given, sets each interval's join instead; ``qdot`` (same
    shape, L/s²) the slope at the samples an inertance reads (default: the backward difference of
    ``q``, :func:`ventctl.physics.lung.flow_derivative`; a measured flow's:
    :func:`ventctl.physics.lung.flow_rate`); ``rates`` (same shape, :meth:`Replay.flow_shape`) the
    flow's curves between samples that a sensor delay reads (default: straight lines).

    Each row starts in the state that reads ``p_start`` (cmH2O, one per row) at its first flow sample
    (:meth:`LungModel.state_at_output`; at rest when that flow is the rest flow); a circuit node passes
    on ``q_before`` (L/s, one per row, :func:`flow_before_start`; default: nothing, a breath from rest).
    ``method``:
    ``"exact"`` (linear models: exact zoh discretisation), ``"rk4"`` (CasADi RK4), ``"auto"`` (exact
    when linear). ``n_sub``: RK4 sub-steps per sample (default from the fastest mode,
    :meth:`LungModel.substeps`). ``x0`` (n_batch, n_states): explicit initial states instead.
    """
    q = np.atleast_2d(np.asarray(q, dtype=float))
    nb, nt = q.shape
    if _method(method) == "exact" and not lung.is_linear:
        raise ModelError(f"model {lung.name} is nonlinear: method='exact' needs a linear model")
    plant = SampledPlant(lung, dt, FlowSource(), backend=method, n_sub=n_sub)
    if not (plant.improper and nt > 1):
        qdot = None
    elif qdot is None:
        qdot = flow_derivative(q, dt, axis=1)
    if x0 is None:
        x0 = lung.state_at_output(np.asarray(p_start, dtype=float) * np.ones(nb), q[:, 0], q_before)
    x0 = np.broadcast_to(np.asarray(x0, dtype=float), (nb, len(lung.state_names)))
    qs = flow_slope(q, dt, sampling, axis=1, end_weight=end_weight) \
        if (sampling != "held" or end_weight is not None) else None
    y = plant.run(plant.from_lung_states(x0), q, qdot=qdot, q_slope=qs)
    return shift_delay(y, lung.delay, dt, rates=rates)


def command_driven_batch(lung: LungModel, q_valve: np.ndarray, u_out: np.ndarray, p_start: np.ndarray,
                         dt: float, peep: float, r_exhale: float = R_EXHALE_DEFAULT,
                         method: str = "auto", x0: np.ndarray | None = None,
                         exhalation: str = "auto") -> np.ndarray:
    """Measured pressure (cmH2O) of a lung fed by valve flows ``q_valve`` (n_batch, n_steps, L/s, held
    over each sample) with the exhalation limb open where ``u_out`` (same shape, 0/1) is 1.

    ``exhalation``: ``"held"`` (the shared convention, :mod:`ventctl.sim.plant`), ``"continuous"``,
    or ``"auto"`` (:func:`exhalation_convention`). ``method``: ``"exact"`` (a linear, proper model),
    ``"rk4"``, or ``"auto"``. Each row starts in the state that reads ``p_start`` with the first
    sample's flow ``Q = Q_valve - u_out (p_start - PEEP)/r_exhale`` (:meth:`LungModel.state_at_output`),
    unless explicit initial states ``x0`` (n_batch, n_states) are given."""
    qv = np.atleast_2d(np.asarray(q_valve, dtype=float))
    nb, nt = qv.shape
    uo = np.broadcast_to(np.asarray(u_out, dtype=float), qv.shape)
    if x0 is None:
        p_start = np.asarray(p_start, dtype=float) * np.ones(nb)
        x0 = lung.state_at_output(p_start, qv[:, 0] - uo[:, 0] * (p_start - peep) / r_exhale)
    x0 = np.broadcast_to(np.asarray(x0, dtype=float), (nb, len(lung.state_names)))
    improper = lung.equations.improper
    backend = _method(method)
    if backend == "auto":
        backend = "exact" if lung.is_linear and not improper else "rk4"
    plant = SampledPlant(lung, dt, ValveAndLimb(None, r_exhale, peep), backend=backend, exhalation=exhalation)
    qdot = flow_derivative(qv, dt, axis=1) if (improper and nt > 1) else None
    y = plant.run(plant.from_lung_states(x0), qv, uo / r_exhale, peep, qdot)
    return shift_delay(y, lung.delay, dt)


def _score(replay: Replay, y: np.ndarray, idx: np.ndarray, valid: np.ndarray, mode: str,
           inputs: dict) -> OpenLoopResult:
    n = len(replay)
    if valid.all() and idx.size == n and idx[0, 0] == 0 and np.all(np.diff(idx.ravel()) == 1):
        p = y.ravel()  # equal-length breaths laid end to end: the batch is the record
    else:
        p = np.empty(n)
        p[idx[valid]] = y[valid]
    e = prediction_errors(replay, p)
    return OpenLoopResult(pressure=p, mode=mode, mae=e["mae"], mae_inspiration=e["mae_inspiration"],
                          breath_mae=e["breath_mae"], time=replay.time, measured=replay.pressure, inputs=inputs)


def flow_before_start(q: np.ndarray, starts: np.ndarray, sampling: str) -> np.ndarray:
    """The measured flow (L/s) just before each breath's first sample ``starts`` of the record's flow
    ``q``, what a circuit node has been passing on to the airway (:meth:`LungModel.state_at_output`):
    the first sample itself when the samples are a continuous flow's (``sampling="linear"``), the
    previous one when each is held over its period (``"held"``: the flow of the interval before); NaN
    (at rest) for a held breath at the record's start, which has nothing before it."""
    starts = np.asarray(starts, dtype=int)
    if sampling == "linear":
        return np.asarray(q, dtype=float)[starts]
    return np.where(starts > 0, np.asarray(q, dtype=float)[np.maximum(starts - 1, 0)], np.nan)


def simulate_flow_driven(lung, replay: Replay, reset: str = "breath", method: str = "auto",
                         onset_weight: float | None = None) -> OpenLoopResult:
    """Predict pressure from the measured flow (flow-driven open-loop test), any :class:`LungModel`.

    The flow between samples follows the replay's :attr:`~ventctl.replay.Replay.flow_sampling` (joined
    linearly for a sensor's samples, held for ventctl's synthetic data), as in the fit: the exact
    discretisation for linear models, RK4 for nonlinear ones. Each breath (``reset="breath"``) starts at
    its measured initial pressure, a circuit node passing on the flow before it
    (:func:`flow_driven_batch`, :func:`flow_before_start`). ``method``: ``"auto"``, ``"exact"`` or ``"rk4"``.
    ``onset_weight``: the flow's join over each exhalation onset (:meth:`Replay.flow_join`; default:
    linear like every interval), e.g. a fit's :attr:`~ventctl.identify.fit.FitResult.onset_weight`.
    With an ``onset_weight`` a sensor delay reads the pressure between samples along the flow's curves
    (:meth:`Replay.flow_shape`), as the fit does where it estimates that weight; without, along straight
    lines.
    """
    q = replay.flow_or_derived()
    idx, valid = batch_breaths(replay, reset)
    y = flow_driven_batch(lung, q[idx], replay.pressure[idx[:, 0]], replay.dt, method,
                          sampling=replay.flow_sampling,
                          q_before=flow_before_start(q, idx[:, 0], replay.flow_sampling),
                          end_weight=None if onset_weight is None else replay.flow_join(onset_weight)[idx],
                          qdot=flow_rate(replay)[idx], rates=None if onset_weight is None else replay.flow_shape(onset_weight)[idx])
    return _score(replay, y, idx, valid, "flow", {"flow": q})


def simulate_command_driven(lung, replay: Replay, valve=None, r_exhale: float = R_EXHALE_DEFAULT,
                            peep: float | None = None, reset: str = "breath",
                            method: str = "auto", exhalation: str = "auto") -> OpenLoopResult:
    """Predict pressure from the recorded valve command (the thesis's open-loop test).

    Parameters
    ----------
    lung : LungModel
        Any lung model (linear: exact per-phase zoh; nonlinear: CasADi RK4).
    replay : Replay
        Must carry ``u_in``; ``u_out`` is taken from the replay, else from its inspiratory phase.
    valve
        Inspiratory valve (default :class:`~ventctl.physics.valve.TanhValve`); a valve with state
        (:class:`~ventctl.physics.valve.TableValve` hysteresis, :class:`~ventctl.physics.valve.ValveDynamics`)
        runs over the whole record.
    r_exhale : float
        Resistance of the open exhalation limb, cmH2O/(L/s).
    peep : float, optional
        Pressure the exhalation limb empties towards, cmH2O (default: the replay's PEEP).
    method : str
        ``"auto"``, ``"exact"`` or ``"rk4"``.
    exhalation : str
        ``"held"``, ``"continuous"`` or ``"auto"`` (see :func:`command_driven_batch`).
    """
    if replay.u_in is None:
        raise ValueError("command-driven simulation needs u_in")
    valve = valve or TanhValve()
    peep = replay.peep() if peep is None else peep
    u_out = replay.u_out if replay.u_out is not None else (~replay.inspiration()).astype(float)
    inputs = {"u_in": replay.u_in, "u_out": u_out}
    fast = _compiled_command(lung, replay, valve, u_out, peep, r_exhale, reset, method, exhalation, inputs)
    if fast is not None:
        return fast
    idx, valid = batch_breaths(replay, reset)
    qv = flow_sequence(valve, replay.u_in, replay.dt)[idx]
    y = command_driven_batch(lung, qv, u_out[idx], replay.pressure[idx[:, 0]], replay.dt, peep,
                             r_exhale, method, exhalation=exhalation)
    return _score(replay, y, idx, valid, "command", inputs)


def _compiled_command(lung, replay, valve, u_out, peep, r_exhale, reset, method, exhalation, inputs):
    """The command-driven replay on the compiled path (:func:`ventctl.sim.compiled.command_replay`:
    breaths on the flat record, scored in the same pass), or None when that path does not apply."""
    if not (compiled.worth_compiling(len(replay)) and _method(method) != "rk4" and lung.is_linear
            and not lung.equations.improper):
        return None
    if exhalation == "auto":
        exhalation = exhalation_convention(lung, replay.dt, r_exhale)
    if exhalation != "held":
        return None
    starts, stops = breath_segments(replay, reset)
    out = compiled.command_replay(lung, replay.dt, valve, replay.u_in, u_out, replay.pressure, starts, stops,
                                  peep, r_exhale)
    if out is None:
        return None
    p, seg_err, e_insp, n_insp = out
    if reset != "breath":   # the errors per breath, not per segment
        e = prediction_errors(replay, p)
        mae, mae_insp, breath_mae = e["mae"], e["mae_inspiration"], e["breath_mae"]
    else:
        mae, mae_insp = float(seg_err.sum() / len(p)), (e_insp / n_insp if n_insp else float("nan"))
        breath_mae = seg_err / (stops - starts)
    return OpenLoopResult(pressure=p, mode="command", mae=mae, mae_inspiration=mae_insp, breath_mae=breath_mae,
                          time=replay.time, measured=replay.pressure, inputs=inputs)
