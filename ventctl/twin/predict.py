"""The twin's closed-loop free run (``ventctl twin predict``), scored against the recording.

One recording is predicted from its set point alone: the recorded controller
(:class:`~ventctl.control.respiraworks.RespiraWorksPI`, ki scheduled from the recording's PIP/PEEP)
drives the identified valves (:class:`~ventctl.physics.actuators.VentilatorActuators`, as the
sampled plant's actuator) into the recording's identified lung, through ventctl's one closed-loop
driver (:func:`ventctl.sim.closed_loop.simulate_closed_loop`). No recorded command or pressure is fed
in: the loop starts at rest at the first set-point sample with the integrator reset.

Cross-validation, not self-fit: the valves are those of the leave-one-test-out fold that held the
recording out (when the twin file has the folds), and only the breaths after the ones the lung was
identified from are scored (:func:`ventctl.twin.compare.compare_breaths` with ``score_from``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ventctl.sim.closed_loop import ClosedLoopResult, simulate_closed_loop
from ventctl.twin.compare import compare_breaths
from ventctl.twin.model import Twin, TwinError

#: median absolute deviation -> standard deviation of a normal distribution
MAD_TO_SD = 1.4826
#: seed of the simulated sensor noise (a prediction is reproducible)
NOISE_SEED = 0


@dataclass(frozen=True)
class Prediction:
    """A free run and its comparison.

    Attributes
    ----------
    file : str
    result : ClosedLoopResult
        The closed loop (batch of one): pressure cmH2O, inhale command %, exhale command 0-1.
    comparison : dict
        :func:`~ventctl.twin.compare.compare_breaths` output (``breaths``, ``summary``).
    score_from : int
        First scored sample (the end of the breaths the lung was fitted on).
    cross_validated : bool
        The valves were fitted without this recording.
    """

    file: str
    result: ClosedLoopResult
    comparison: dict
    score_from: int
    cross_validated: bool

    @property
    def pressure(self) -> np.ndarray:
        """Predicted airway pressure, cmH2O."""
        return self.result.pressure[0]

    def to_dict(self) -> dict:
        return {"file": self.file, "cross_validated_actuators": self.cross_validated,
                "score_from_s": self.score_from * self.result.dt, **self.comparison}


def score_start(replay, breaths_fitted: int) -> int:
    """First scored sample: the onset of the first metric breath (:func:`ventctl.metrics.replay_windows`)
    after the ``breaths_fitted`` complete breaths the lung was identified from (the two breath
    segmentations may differ by a few samples at a boundary)."""
    from ventctl.metrics import replay_windows

    complete = replay.complete_breaths()
    onsets = replay_windows(replay)[0]
    last_fitted = complete[min(breaths_fitted, len(complete)) - 1].start if complete else -1
    later = [int(o) for o in onsets if o > last_fitted]
    if not later:
        raise TwinError(f"{replay.path or 'replay'}: no complete breath left to score after the {breaths_fitted} "
                        "the lung was identified from")
    return later[0]


def check_replay(replay) -> None:
    """A recording the twin can be run against: a set point (the free run's only input)."""
    if replay.target is None:
        raise TwinError(f"{replay.path or 'replay'}: the free run is driven by the set point; the recording has "
                        "none (valid: RespiraWorks .dat files with a pc_setpoint column)")


def sensor_noise_std(replay) -> float:
    """The pressure sensor's noise, cmH2O: a robust (MAD) standard deviation of the recording's second
    differences, which for white noise have variance 6 sigma² (the breath's own steps are outliers
    the median ignores)."""
    d2 = np.diff(np.asarray(replay.pressure, float), 2)
    return float(MAD_TO_SD * np.median(np.abs(d2 - np.median(d2))) / np.sqrt(6.0))


def free_run(twin: Twin | None, replay, *, actuators=None, lung=None, controller=None, noise_std=None,
             seed: int = NOISE_SEED, n_batch: int = 1) -> ClosedLoopResult:
    """Closed-loop free run of the twin over a recording's set point (module docstring).

    Parameters
    ----------
    twin : Twin or None
        None when ``actuators``, ``lung`` and ``controller`` are all given.
    replay : Replay
        Gives the set point, its phases and the sample period only.
    actuators : VentilatorActuators, optional
        Default: the fold that held this recording out, else the twin's valves.
    lung : LungModel, optional
        Default: the twin's lung of this recording.
    controller : optional
        Default: the recorded controller at the recording's settings. Any batch-first controller
        (``always_on`` / ``commands_exhale`` as :mod:`ventctl.sim.closed_loop` describes).
    noise_std : float, optional
        Sensor noise the controller sees, cmH2O (default: :func:`sensor_noise_std` of the recording;
        0 for none). ``result.measured`` is the sensor reading, ``result.pressure`` the noise-free one.
    seed : int
        Seed of the noise.
    n_batch : int
        Loops run side by side on the same set point (e.g. a controller with gain arrays (n_batch,)).
    """
    check_replay(replay)
    entry = twin.lung(replay.path) if lung is None or controller is None else None
    act = (actuators if actuators is not None else twin.actuators_for(replay.path)[0]).for_driver()
    ctl = controller if controller is not None else entry.controller(dt=replay.dt)
    model = lung if lung is not None else entry.model
    def batch(x):
        return np.repeat(np.asarray(x, float)[None, :], n_batch, axis=0)
    target = batch(replay.target)
    u_out = batch(replay.u_out if replay.u_out is not None else ~replay.inspiration())
    sd = sensor_noise_std(replay) if noise_std is None else float(noise_std)
    return simulate_closed_loop(model, ctl, target, u_out, replay.dt, actuator=act, noise_std=sd,
                                rng=np.random.default_rng(seed))


def predict(twin: Twin, replay) -> Prediction:
    """Free run of the recorded controller on the twin, scored on the breaths the lung did not see.

    Raises
    ------
    TwinError
        No set point, no lung for this recording in the twin, no breath left to score, or a
        diverged run.
    """
    check_replay(replay)
    entry = twin.lung(replay.path)
    start = score_start(replay, entry.breaths_fitted)
    act, cv = twin.actuators_for(replay.path)
    return scored(replay, free_run(twin, replay, actuators=act), start, cv)


def scored(replay, res: ClosedLoopResult, start: int, cross_validated: bool) -> Prediction:
    """A free run ``res`` of ``replay`` compared breath by breath from sample ``start`` on
    (:func:`~ventctl.twin.compare.compare_breaths`, the predicted sensor reading beside the recorded one).

    Raises
    ------
    TwinError
        The run diverged.
    """
    if not res.stable[0]:
        raise TwinError(f"{Path(replay.path or 'replay').name}: the twin's free run diverged")
    cmp = compare_breaths(replay, res.pressure[0], score_from=start, predicted_measured=res.measured[0])
    return Prediction(file=replay.path, result=res, comparison=cmp, score_from=start,
                      cross_validated=cross_validated)
