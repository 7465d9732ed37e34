"""``ventctl tune``: tune a controller for a lung (analytic, search or MPC) and predict its performance.

A thin command over the design factory: the SPEC file, or ``--R``/``--C`` for a single compartment,
plus the option overrides become one :class:`~ventctl.spec.DesignSpec` (:func:`tune_spec`), which
:func:`ventctl.design.build_design` turns into a design; the closed loop is simulated on its lung
(noise-free) and the margins are those of the whole plant linearised at the design point and at each
operating point.
"""

from __future__ import annotations

import json

import click
import numpy as np

from ventctl import limits
from ventctl.cli.app import cli
from ventctl.cli.fmt import gains_text, num
from ventctl.metrics import plateau_error
from ventctl.cli.options import Bounded
from ventctl.physics.valve import TANH_U_MID_PCT as U0_DEFAULT_PCT  # the tuning default (control.tuning), without its imports
from ventctl.defaults import DT_S, PEEP_CMH2O

METHODS = ("imc", "simc", "pole", "grid", "search")
#: PIP levels scored when neither the spec nor --pip gives them, cmH2O
TUNE_PIPS_CMH2O = tuple(np.linspace(15.0, 35.0, 5))


def tune_spec(spec=None, R=None, C=None, method=None, peep=None, pips=(), dt=None, u0=None, tau=None,
              gains=None):
    """The :class:`~ventctl.spec.DesignSpec` ``ventctl tune`` designs: the SPEC file's, or a single
    compartment with ``R`` cmH2O/(L/s) and ``C`` mL/cmH2O, with the options as overrides.

    Raises
    ------
    SpecError
        An override that makes the spec invalid (named by its field), or neither SPEC nor R and C.
    """
    from ventctl.errors import SpecError
    from ventctl.spec import load_spec, validate_spec

    if spec is not None:
        sp = load_spec(spec)
        d, path = sp.model_dump(), sp.path
        if R is not None or C is not None:
            raise SpecError(f"{spec}: give a SPEC file or --R/--C, not both")
    else:
        if R is None or C is None:
            raise SpecError("ventctl tune: give a SPEC file or both --R and --C")
        path = ""
        d = {"name": f"tune R{R:g} C{C:g}",
             "lung": {"model": "single_compartment",
                      "params": {"R": R, "C": C, "P0": PEEP_CMH2O if peep is None else peep}},
             "operating_points": [U0_DEFAULT_PCT if u0 is None else u0],
             "target": {"pip": list(TUNE_PIPS_CMH2O), "breaths": 1},
             "controller": {"type": "pid", "tuning": {"method": "simc"}}}
    ctl = d["controller"]
    if method == "mpc":
        d["controller"] = {"type": "mpc", "horizon": ctl.get("horizon", 30)}
    elif gains is not None:
        d["controller"] = {**ctl, "type": "pid", "gains": gains, "tuning": None}
    elif method is not None or tau is not None or u0 is not None:
        t = dict(ctl.get("tuning") or {"method": "simc"})
        t.update({k: v for k, v in (("method", method), ("closed_loop_time_constant", tau),
                                    ("operating_point", u0)) if v is not None})
        d["controller"] = {**ctl, "gains": None, "tuning": t}
    if peep is not None:
        d["target"] = {**d.get("target", {}), "peep": peep}
    if pips:
        d["target"] = {**d.get("target", {}), "pip": list(pips)}
    if dt is not None:
        d["dt"] = dt
    return validate_spec(d, path or "ventctl tune")


def tune_doc(design) -> dict:
    """The JSON document of ``ventctl tune`` for a built design: method, gains, margins at the design
    point (and per operating point), the noise-free closed-loop metrics (means over the breaths) and
    the linear prediction."""
    from ventctl.control.tuning import analyse
    from ventctl.evaluation import closed_loop_section
    from ventctl.jsonsafe import jsonable

    info, lp = design.info, design.linear
    closed = closed_loop_section(design, noise_std=0.0)

    def mean(k):
        vals = [b[k] for b in closed.per_breath if b.get(k) is not None]
        return float(np.mean(vals)) if vals else None

    metrics = {k: mean(k) for k in ("l1", "overshoot", "rise_time", "settling_5", "ring_crossings", "sse")}
    metrics["stable"] = closed.stable
    doc = {"method": info.method, "gains": info.gains, "lung": design.lung.name, "params": dict(design.lung.params),
           "plant": {"R_eff": lp.R, "C_eff": lp.C, "dt": design.spec.dt, "peep": design.spec.target.peep,
                     "pip": list(design.spec.target.pip), "u0": lp.u0},
           "operating_points": {f"{op.u_in:.4g}": op.margins.to_dict() if op.margins else None
                                for op in design.operating_points},
           "metrics": metrics, "margins": None}
    if info.gains is not None:
        g = info.gains
        m, pred = analyse(g["kp"], g["ki"], g["kd"], lp)
        doc["margins"] = dict(m.to_dict(), operating_point_pct=lp.u0, valve_gain_lps_per_pct=lp.g)
        metrics["predicted_linear"] = pred
    if "design" in info.details:
        doc["design"] = info.details["design"]["params"]
    if "search" in info.details:
        s = info.details["search"]
        doc.update({"evaluations": s["evaluations"], "constraints_met": s["constraints_met"]})
        if s["grid_best"] is not None:
            doc["grid_best"] = s["grid_best"]
    return jsonable(doc)


def _check_options(R, C, pips) -> None:
    """Bounds of --R, --C (the lung parameters') and of the number of --pip levels, before any work."""
    from ventctl.physics.effects import PARAMS

    for name, v in (("R", R), ("C", C)):
        if v is not None:
            PARAMS[name].check(v, f"tune --{name}")
    if pips:
        limits.PIP_LEVELS.check(len(pips), "tune --pip (number of levels)")


def _print(doc: dict) -> None:
    g = doc["gains"]
    click.echo(f"method {doc['method']} on {doc['lung']}" + (f": {gains_text(g)}" if g else ""))
    m = doc["margins"]
    if m and not m["stable"]:
        click.echo(f"margins at u0 = {num(m['operating_point_pct'], '%')}: UNSTABLE linearised loop (no stability margins)")
    elif m:
        click.echo(f"margins at u0 = {num(m['operating_point_pct'], '%')}: stable, "
                   f"GM {num(m['gain_margin_db'], 'dB')}, PM {num(m['phase_margin_deg'], 'deg')}, "
                   f"delay margin {num(m['delay_margin_s'], 's')}, disk margin {num(m['disk_margin'])}, "
                   f"Ms {num(m['ms'])}")
    for u, om in doc["operating_points"].items():
        if om and not om["stable"]:
            click.echo(f"  at u_in {u} %: UNSTABLE linearised loop (no stability margins)")
        elif om:
            click.echo(f"  at u_in {u} %: PM {num(om['phase_margin_deg'], 'deg')}, "
                       f"GM {num(om['gain_margin_db'], 'dB')}, Ms {num(om['ms'])}")
    mt = doc["metrics"]
    click.echo(f"nonlinear closed loop: {'stable' if mt['stable'] else 'UNSTABLE'}, L1 {num(mt['l1'], 'cmH2O s')}, "
               f"overshoot {num(mt['overshoot'], '%')}, rise {num(mt['rise_time'], 's', none='- (no breath reaches 90 %)')}, "
               f"plateau error (p - PIP) {num(plateau_error(mt['sse']), 'cmH2O', signed=True)}, ringing {num(mt['ring_crossings'], 'crossings', 2)}")


@cli.command("tune")
@click.argument("spec", required=False, type=click.Path(dir_okay=False))
@click.option("--R", "R", type=float, default=None, help="Resistance, cmH2O/(L/s).")
@click.option("--C", "C", type=float, default=None, help="Compliance, mL/cmH2O.")
@click.option("--method", type=click.Choice((*METHODS, "mpc")), default=None,
              help="Tuning method (default simc); mpc: the OSQP MPC instead of a PID.")
@click.option("--peep", type=float, default=None, help=f"PEEP, cmH2O (default {PEEP_CMH2O:g}).")
@click.option("--pip", "pip", type=float, multiple=True, help="PIP of the scored breaths, cmH2O (repeatable; default 15..35).")
@click.option("--dt", type=Bounded(limits.DT), default=None, help=f"Control period, s (default {DT_S:g}).")
@click.option("--u0", type=click.FloatRange(0.0, 100.0), default=None, help=f"Operating point to linearise at, % (default {U0_DEFAULT_PCT:.1f}).")
@click.option("--tau", type=float, default=None, help="Design time constant (IMC lambda, SIMC tau_c, 1/w for pole), s.")
@click.option("--kp", type=float, default=None, help="Analyse these gains instead of tuning (%/cmH2O) ...")
@click.option("--ki", type=float, default=None, help="... %/(cmH2O s) ...")
@click.option("--kd", type=float, default=None, help="... % s/cmH2O.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout and nothing else.")
def tune(spec, R, C, method, peep, pip, dt, u0, tau, kp, ki, kd, as_json):
    """Tune a controller for the lung of SPEC (a YAML design spec: any lung, fitted or given, PID
    tunings, scheduled PID or MPC) or of a single compartment (--R/--C) behind the tanh valve, and print
    gains, margins of the whole plant linearised at u0 and at each operating point (gain, phase, delay,
    disk, Ms) and metrics: the linear prediction and the nonlinear closed loop over the scored breaths.
    With --kp/--ki/--kd the given gains are analysed; an unstable gain set is reported as unstable."""
    from ventctl.design import build_design

    _check_options(R, C, pip)
    gains = None
    if any(g is not None for g in (kp, ki, kd)):
        gains = {"kp": kp or 0.0, "ki": ki or 0.0, "kd": kd or 0.0}
    sp = tune_spec(spec, R, C, method, peep, pip, dt, u0, tau, gains)
    doc = tune_doc(build_design(sp, diagnose=False))
    if as_json:
        click.echo(json.dumps(doc, allow_nan=False))
    else:
        _print(doc)
