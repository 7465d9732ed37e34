"""Synthetic recordings: a reference lung under a PI controller, like the thesis's PID-grid recordings.

The reference lung is the single compartment (R, C) plus optional physical effects (``effects`` and
their parameters), simulated in closed loop by the same model code as everything else
(:func:`ventctl.sim.closed_loop.simulate_closed_loop`). The recorded file never says which effects
were present; it does carry each breath's controller (:data:`CONTROLLER_COLUMNS`), as a real test log
would, so that a model's closed-loop prediction can be checked breath by breath.

Each breath runs its own PI controller (random gains around a stable range), its own PIP target, and a
random piecewise-constant excitation on the valve command, so that resistance and compliance are
both excited. Sensor noise is added to the recorded pressure and flow, and both are quantised to a
sensor resolution. Everything is drawn from one seeded generator: the same arguments give the same
replay, sample for sample.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ventctl.control.pid import PID
from ventctl.physics.effects import effect_class
from ventctl.physics.lung import LungModel, SingleCompartment
from ventctl.replay import FLOW_SAMPLING_KEY, Replay, ReplayMeta
from ventctl.sim.closed_loop import simulate_closed_loop
from ventctl.sim.openloop import R_EXHALE_DEFAULT
from ventctl.sim.waveform import BreathTarget, target_batch

#: QuickLung resistor settings, cmH2O/(L/s)
QUICKLUNG_R = (5.0, 20.0, 50.0)
#: QuickLung compliance settings, mL/cmH2O
QUICKLUNG_C = (10.0, 20.0, 50.0)
#: resistance that sets how the synthetic PI gains shrink with R, cmH2O/(L/s)
GAIN_SCALE_R = 5.0
#: extra columns naming each breath's PI controller: kp %/cmH2O, ki %/(cmH2O s), bias %, and the
#: command excitation added to its output during inspiration, %
CONTROLLER_COLUMNS = ("pi_kp", "pi_ki", "pi_bias", "u_excitation")
#: decimals the recorded pressure is rounded to (sensor resolution 0.001 cmH2O)
PRESSURE_DECIMALS = 3
#: decimals the recorded flow is rounded to (sensor resolution 0.0001 L/s)
FLOW_DECIMALS = 4
#: circuit compliance of a QuickLung's tubing in the bundled set, mL/cmH2O
BUNDLED_CT = 1.0
#: effects planted in every bundled synthetic replay (what a real QuickLung shows; listed in each file's header)
BUNDLED_EFFECTS = ("rohrer_resistance", "circuit_compliance")
#: decimals the recorded valve command is rounded to (0.001 %)
COMMAND_DECIMALS = 3


@dataclass(frozen=True)
class SynthConfig:
    """What to synthesise.

    Attributes
    ----------
    R : float
        Reference lung resistance, cmH2O/(L/s).
    C : float
        Reference lung compliance, mL/cmH2O.
    peep : float
        PEEP, cmH2O (the lung rests at PEEP: P0 = PEEP).
    pip_range : (float, float)
        PIP of each breath is drawn uniformly from this range, cmH2O.
    ti : float
        Inspiratory time, s.
    rr : float
        Respiratory rate, 1/min.
    dt : float
        Sample period, s.
    breaths : int
        Number of breaths.
    kp_range, ki_range : (float, float)
        Ranges of the PI gains drawn per breath, %/cmH2O and %/(cmH2O s), for a 5 cmH2O/(L/s) lung;
        they are scaled by ``GAIN_SCALE_R / (R + GAIN_SCALE_R)`` x 2, since the loop gain grows with R
        (the valve's flow acts on the airway resistance at once).
    bias_range : (float, float)
        Range of the constant command feed-forward per breath, % (the tanh valve opens near 25 %).
    excitation_std : float
        Standard deviation of the random command excitation during inspiration, %.
    excitation_hold : float
        Hold time of each excitation level, s.
    pressure_noise : float
        Pressure sensor noise standard deviation, cmH2O.
    flow_noise : float
        Flow sensor noise standard deviation, L/s.
    r_exhale : float
        Exhalation-limb resistance, cmH2O/(L/s).
    seed : int
        Random seed.
    with_flow : bool
        Write the flow column (False: a command-driven recording with u_in only).
    effects : tuple of str
        Hidden physical effects of the reference lung (chain names of :data:`ventctl.physics.effects.EFFECTS`).
    effect_params : dict
        Their parameter values, user units (e.g. ``{"K2": 30.0}``, ``{"Ct": 2.0}``); omitted ones take
        the effect's default, or what the effect derives from the labels R and C
        (:meth:`~ventctl.physics.effects.Component.from_labels`: ``rohrer_resistance`` splits R into K1
        and K2).
    """

    R: float
    C: float
    peep: float = 5.0
    pip_range: tuple[float, float] = (15.0, 35.0)
    ti: float = 1.0
    rr: float = 20.0
    dt: float = 0.03
    breaths: int = 30
    kp_range: tuple[float, float] = (0.5, 2.0)
    ki_range: tuple[float, float] = (5.0, 30.0)
    bias_range: tuple[float, float] = (25.0, 35.0)
    excitation_std: float = 2.0
    excitation_hold: float = 0.15
    pressure_noise: float = 0.1
    flow_noise: float = 0.005
    r_exhale: float = R_EXHALE_DEFAULT
    seed: int = 0
    with_flow: bool = True
    effects: tuple = ()
    effect_params: dict = field(default_factory=dict)

    def validate(self) -> None:
        """Raise ValueError naming the first field that is out of its valid range."""
        checks = [("R", self.R > 0, "> 0"), ("C", self.C > 0, "> 0"), ("dt", self.dt > 0, "> 0"),
                  ("breaths", self.breaths >= 1, ">= 1"), ("ti", 0 < self.ti < 60.0 / self.rr, "in (0, 60/rr)"),
                  ("rr", self.rr > 0, "> 0"), ("pressure_noise", self.pressure_noise >= 0, ">= 0"),
                  ("flow_noise", self.flow_noise >= 0, ">= 0"), ("r_exhale", self.r_exhale > 0, "> 0")]
        for name, ok, valid in checks:
            if not ok:
                raise ValueError(f"{name}={getattr(self, name)!r} is not valid: must be {valid}")

    def lung(self) -> LungModel:
        """The reference lung: single compartment (R, C, P0 = PEEP) plus the hidden effects.

        Raises
        ------
        ModelError
            Unknown effect or parameter name, or a value outside its bounds.
        """
        params = {"R": self.R, "C": self.C, "P0": self.peep, **self.effect_params}
        for name in self.effects:
            params = effect_class(name).from_labels(params)
        return LungModel("single_compartment", tuple(self.effects), params)


def synthesize(cfg: SynthConfig, lung=None) -> Replay:
    """Synthesise a canonical replay from a reference lung under PI control.

    Parameters
    ----------
    cfg : SynthConfig
        What to synthesise.
    lung : optional
        Reference lung model; default the single compartment (cfg.R, cfg.C, P0 = cfg.peep).
    """
    cfg.validate()
    rng = np.random.default_rng(cfg.seed)
    if lung is None:
        lung = cfg.lung() if cfg.effects or cfg.effect_params else SingleCompartment(R=cfg.R, C=cfg.C, P0=cfg.peep)
    n = BreathTarget(peep=cfg.peep, ti=cfg.ti, rr=cfg.rr).n_steps(cfg.dt)
    nb = cfg.breaths
    pip = rng.uniform(*cfg.pip_range, size=nb)
    target, u_out = target_batch(cfg.peep, pip, cfg.ti, 0.0, n, cfg.dt)
    gain_scale = 2.0 * GAIN_SCALE_R / (cfg.R + GAIN_SCALE_R)
    pid = PID(kp=gain_scale * rng.uniform(*cfg.kp_range, size=nb), ki=gain_scale * rng.uniform(*cfg.ki_range, size=nb),
              kd=np.zeros(nb), dt=cfg.dt, bias=rng.uniform(*cfg.bias_range, size=nb))
    hold = max(1, int(round(cfg.excitation_hold / cfg.dt)))
    levels = rng.normal(0.0, cfg.excitation_std, size=(nb, -(-n // hold)))
    excitation = np.repeat(levels, hold, axis=1)[:, :n]
    res = simulate_closed_loop(lung, pid, target, u_out, cfg.dt, peep=cfg.peep, r_exhale=cfg.r_exhale,
                               u_excitation=excitation, noise_std=cfg.pressure_noise, rng=rng)
    if not res.stable.all():
        raise ValueError("the synthetic closed loop diverged; narrow kp_range/ki_range")
    flow_noise = rng.normal(0.0, cfg.flow_noise, size=res.flow.shape)
    total = nb * n
    meta = ReplayMeta(dt=cfg.dt, R=cfg.R, C=cfg.C, PEEP=cfg.peep, PIP=float(np.mean(cfg.pip_range)),
                      source=f"SYNTHETIC: ventctl synth R={cfg.R:g} C={cfg.C:g} seed={cfg.seed}, not a recording",
                      extra={"synthetic": "true", "planted_effects": planted_effects_text(cfg),
                             # the simulator's flow is the valve's, held over each sample period
                             FLOW_SAMPLING_KEY: "held"})
    return Replay(
        time=np.round(np.arange(total) * cfg.dt, 9),
        pressure=np.round(res.measured, PRESSURE_DECIMALS).ravel(),
        flow=np.round(res.flow + flow_noise, FLOW_DECIMALS).ravel() if cfg.with_flow else None,
        target=np.round(target, 6).ravel(),
        u_in=np.round(res.u_in, COMMAND_DECIMALS).ravel(),
        u_out=u_out.ravel(),
        breath_id=np.repeat(np.arange(nb), n),
        # the controller that made each breath: with these a closed-loop prediction replays the
        # recording's own loop (:func:`ventctl.evaluation.recorded_loop_comparison`)
        extra_columns={CONTROLLER_COLUMNS[0]: np.repeat(np.round(pid.kp, 6), n),
                       CONTROLLER_COLUMNS[1]: np.repeat(np.round(pid.ki, 6), n),
                       CONTROLLER_COLUMNS[2]: np.repeat(np.round(pid.bias, 6), n),
                       CONTROLLER_COLUMNS[3]: np.round(excitation, COMMAND_DECIMALS).ravel()},
        meta=meta, format="canonical",
    )


def planted_effects_text(cfg: SynthConfig) -> str:
    """The effects planted in a synthetic recording, as written in its header (``# planted_effects:``),
    e.g. ``rohrer_resistance, circuit_compliance (Ct=1 mL/cmH2O)``; ``none`` without effects."""
    if not cfg.effects:
        return "none"
    params = ", ".join(f"{k}={v:g}" for k, v in sorted(cfg.effect_params.items()))
    return ", ".join(cfg.effects) + (f" ({params}, user units)" if params else "")


#: folder of the bundled synthetic set, relative to the bundled data directory
BUNDLED_SYNTHETIC_DIR = "synthetic"


def bundled_configs() -> list[tuple[str, SynthConfig]]:
    """The bundled SYNTHETIC data set: the 9 QuickLung settings, one seeded synthetic replay each
    (file name relative to the bundled data directory, config).

    Each reference lung has two planted effects, what a real QuickLung shows: an orifice resistor
    (``rohrer_resistance``, K1/K2 split of the labelled R) and tubing compliance
    (``circuit_compliance``, ``BUNDLED_CT``). The file header says SYNTHETIC and lists them; no
    identification or diagnosis reads the header.
    """
    out = []
    for i, R in enumerate(QUICKLUNG_R):
        for j, C in enumerate(QUICKLUNG_C):
            out.append((f"{BUNDLED_SYNTHETIC_DIR}/synth_R{R:02.0f}_C{C:02.0f}.csv",
                        SynthConfig(R=R, C=C, seed=100 + 3 * i + j, effects=BUNDLED_EFFECTS,
                                    effect_params={"Ct": BUNDLED_CT})))
    return out
