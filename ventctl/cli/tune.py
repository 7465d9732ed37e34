"""``ventctl tune``: tune a PID for a lung (analytic or search) and predict its performance."""

from __future__ import annotations

import json

import click
import numpy as np

from ventctl import limits
from ventctl.cli.app import cli
from ventctl.cli.fmt import gains_text, num
from ventctl.cli.options import Bounded
from ventctl.control.pid import PID
from ventctl.control.search import Scenario, evaluate, grid_search, optimise
from ventctl.control.tuning import U0_DEFAULT_PCT, analyse, design, linearize
from ventctl.errors import SpecError, VentctlError
from ventctl.jsonsafe import jsonable

METHODS = ("imc", "simc", "pole", "grid", "search")


def simulate_gains(R, C, kp, ki, kd, dt, peep, pips, ti=1.0, rr=20.0, feedforward_design=None) -> dict:
    """Nonlinear closed-loop metrics (means over the breaths) of one gain set; an unstable loop is
    reported with ``stable`` False."""
    sc = Scenario(R=R, C=C, peep=peep, pips=tuple(pips), ti=ti, rr=rr, dt=dt)
    s = evaluate(sc, [kp], [ki], [kd])
    row = s.row(0)
    return {"stable": row["stable"], "l1": row["l1"], "overshoot": row["overshoot"],
            "ring_crossings": row["ring_crossings"], "rise_time": row["rise_time"], "effort": row["effort"]}


def tune_doc(R: float, C: float, method: str, dt: float, peep: float, pips, u0: float, ti: float, rr: float,
             tau: float | None = None, gains: dict | None = None) -> dict:
    """The JSON document of ``ventctl tune``."""
    if method not in METHODS:
        raise VentctlError(f"--method {method!r} is not one of {', '.join(METHODS)}")
    plant = linearize(R, C, u0, dt)
    extra = {}
    if gains is not None:
        kp, ki, kd = gains["kp"], gains["ki"], gains["kd"]
        PID(kp=kp, ki=ki, kd=kd, dt=dt)  # validates: InvalidGainsError (exit 2)
        method = "given"
    elif method in ("imc", "simc", "pole"):
        kw = {}
        if tau is not None:
            kw = {"imc": {"lam": tau}, "simc": {"tau_c": tau}, "pole": {"w": 1.0 / tau}}[method]
        d = design(method, plant, **kw)
        kp, ki, kd = d.kp, d.ki, d.kd
        extra = {"design": d.params, "predicted_linear": d.predicted}
    else:
        sc = Scenario(R=R, C=C, peep=peep, pips=tuple(pips), ti=ti, rr=rr, dt=dt)
        g = grid_search(sc, u0=u0)
        res = g if method == "grid" else optimise(sc, grid=g, u0=u0)
        kp, ki, kd = res.best["kp"], res.best["ki"], res.best["kd"]
        extra = {"evaluations": res.evaluations, "constraints_met": res.constraints_met}
        if res.grid_best is not None:
            extra["grid_best"] = res.grid_best
    m, pred = analyse(kp, ki, kd, plant)
    sim = simulate_gains(R, C, kp, ki, kd, dt, peep, pips, ti, rr)
    metrics = dict(sim)
    metrics["predicted_linear"] = pred
    doc = {"method": method, "gains": {"kp": kp, "ki": ki, "kd": kd},
           "margins": dict(m.to_dict(), operating_point_pct=u0, valve_gain_lps_per_pct=plant.g),
           "metrics": metrics,
           "plant": {"R": R, "C": C, "dt": dt, "peep": peep, "pip": list(pips), "u0": u0}}
    doc.update(extra)
    return jsonable(doc)


def _needs_design(path: str) -> bool:
    """Specs beyond the single compartment with given R and C (a fitted lung, effects, an MPC, a
    schedule) are tuned through the design pipeline (:func:`ventctl.analysis.load_design`)."""
    from ventctl.spec import load_spec

    sp = load_spec(path)
    return (sp.lung.fit_from is not None or sp.lung.model != "single_compartment" or bool(sp.lung.add)
            or sp.controller.type != "pid")


def design_doc(spec, R, C, method, peep, pips, dt) -> dict:
    """Tune through the design pipeline (any lung, PID tunings, scheduled PID or MPC) and simulate its
    closed loop: ``{"method", "gains", "margins", "metrics", ...}``."""
    from ventctl.analysis import load_design, simulate
    from ventctl.spec import DesignSpec, load_spec
    from pydantic import ValidationError

    if spec is not None:
        sp = load_spec(spec)
        d = sp.model_dump()
    else:
        if R is None or C is None:
            raise click.UsageError("give a SPEC file or both --R and --C")
        d = {"name": f"tune R{R:g} C{C:g}", "lung": {"model": "single_compartment", "params": {"R": R, "C": C, "P0": peep or 5.0}},
             "controller": {"type": "pid", "tuning": {"method": "simc"}}}
    if method == "mpc":
        d["controller"] = {"type": "mpc", "horizon": d["controller"].get("horizon", 30)}
    elif method is not None:
        d["controller"]["tuning"] = {**(d["controller"].get("tuning") or {}), "method": method}
        d["controller"]["gains"] = None
    if peep is not None:
        d.setdefault("target", {})["peep"] = peep
    if pips:
        d.setdefault("target", {})["pip"] = list(pips)
    if dt is not None:
        d["dt"] = dt
    try:
        sp2 = DesignSpec.model_validate(d)
    except ValidationError as e:  # options that make the spec invalid (e.g. --pip below its PEEP)
        msgs = [f"tune: {'.'.join(map(str, er['loc']))}: {er['msg'].removeprefix('Value error, ')}" for er in e.errors()]
        raise SpecError("; ".join(msgs), msgs) from None
    if spec is not None:
        sp2._path = sp.path
    design = load_design(sp2)
    res, breaths = simulate(design)
    ops = design.operating_points
    def mean(k):
        vals = [b[k] for b in breaths if b.get(k) is not None]
        return float(np.mean(vals)) if vals else None

    metrics = {k: mean(k) for k in ("l1", "overshoot", "rise_time", "settling_5", "ring_crossings", "sse")}
    metrics["stable"] = bool(res.stable.all())
    return jsonable({"method": "mpc" if design.info["type"] == "mpc" else design.info.get("method"),
                   "gains": design.info.get("gains"),
                   "margins": {f"{op['u_in']:g}": op.get("margins") for op in ops},
                   "metrics": metrics, "lung": design.lung.name, "params": dict(design.lung.params)})


def _print_design_doc(doc: dict, as_json: bool) -> None:
    if as_json:
        click.echo(json.dumps(doc, allow_nan=False))
        return
    click.echo(f"method {doc['method']} on {doc['lung']}" + (f": {gains_text(doc['gains'])}" if doc["gains"] else ""))
    for u, m in doc["margins"].items():
        if m:
            click.echo(f"margins at u_in {u} %: {'stable' if m['stable'] else 'UNSTABLE'}, PM {num(m['phase_margin_deg'], 'deg')}, "
                       f"GM {num(m['gain_margin_db'], 'dB')}, Ms {num(m['ms'])}")
    mt = doc["metrics"]
    click.echo(f"closed loop: {_closed_loop_text(mt)}")


def _closed_loop_text(mt: dict) -> str:
    """Means over the scored breaths ('-': no breath has the metric)."""
    return (f"{'stable' if mt['stable'] else 'UNSTABLE'}, L1 {num(mt['l1'], 'cmH2O s')}, overshoot {num(mt['overshoot'], '%')}, "
            f"rise {num(mt['rise_time'], 's', none='- (no breath reaches 90 %)')}, ringing {num(mt['ring_crossings'], 'crossings', 2)}")


def _from_spec(path: str) -> dict:
    from ventctl.spec import load_spec

    sp = load_spec(path)
    if sp.lung.fit_from is not None:
        raise SpecError(f"{path}: lung.fit_from: tuning on a fitted lung is not supported by 'ventctl tune' yet; "
                        f"give lung.params R and C")
    if not sp.lung.model.startswith("single_compartment"):
        raise SpecError(f"{path}: lung.model: 'ventctl tune' designs on the single compartment; "
                        f"got {sp.lung.model!r}")
    ctl = sp.controller
    out = {"R": sp.lung.params["R"], "C": sp.lung.params["C"], "dt": sp.dt, "peep": sp.target.peep,
           "pips": list(sp.target.pip), "ti": sp.target.ti, "rr": sp.target.rr,
           "u0": sp.operating_points[0] if sp.operating_points else U0_DEFAULT_PCT}
    if ctl.gains is not None:
        out["gains"] = {"kp": ctl.gains.kp, "ki": ctl.gains.ki, "kd": ctl.gains.kd}
    if ctl.tuning is not None:
        if ctl.tuning.method == "mpc":
            raise SpecError(f"{path}: controller.tuning.method: 'mpc' is not a PID tuning method")
        out["method"] = ctl.tuning.method
        out["tau"] = ctl.tuning.closed_loop_time_constant
        if ctl.tuning.operating_point is not None:
            out["u0"] = ctl.tuning.operating_point
    return out


def _check_options(R, C, pips) -> None:
    """Bounds of --R, --C (the lung parameters') and of the number of --pip levels, before any work."""
    from ventctl.physics.effects import PARAMS

    for name, v in (("R", R), ("C", C)):
        if v is not None:
            PARAMS[name].check(v, f"tune --{name}")
    if pips:
        limits.PIP_LEVELS.check(len(pips), "tune --pip (number of levels)")


@cli.command("tune")
@click.argument("spec", required=False, type=click.Path(dir_okay=False))
@click.option("--R", "R", type=float, default=None, help="Resistance, cmH2O/(L/s).")
@click.option("--C", "C", type=float, default=None, help="Compliance, mL/cmH2O.")
@click.option("--method", type=click.Choice((*METHODS, "mpc")), default=None,
              help="Tuning method (default simc); mpc: the OSQP MPC instead of a PID.")
@click.option("--peep", type=float, default=None, help="PEEP, cmH2O (default 5).")
@click.option("--pip", "pip", type=float, multiple=True, help="PIP of the scored breaths, cmH2O (repeatable; default 15..35).")
@click.option("--dt", type=Bounded(limits.DT), default=None, help="Control period, s (default 0.03).")
@click.option("--u0", type=click.FloatRange(0.0, 100.0), default=None, help=f"Operating point to linearise at, % (default {U0_DEFAULT_PCT:.1f}).")
@click.option("--tau", type=float, default=None, help="Design time constant (IMC lambda, SIMC tau_c, 1/w for pole), s.")
@click.option("--kp", type=float, default=None, help="Analyse these gains instead of tuning (%/cmH2O) ...")
@click.option("--ki", type=float, default=None, help="... %/(cmH2O s) ...")
@click.option("--kd", type=float, default=None, help="... % s/cmH2O.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout and nothing else.")
def tune(spec, R, C, method, peep, pip, dt, u0, tau, kp, ki, kd, as_json):
    """Tune a PID for a single-compartment lung behind the tanh valve (SPEC: a YAML design spec, or
    --R/--C) and print gains, margins of the loop linearised at u0 (gain, phase, delay, disk, Ms) and
    metrics: the linear prediction and the nonlinear closed loop over the scored breaths. With
    --kp/--ki/--kd the given gains are analysed; an unstable gain set is reported as unstable."""
    _check_options(R, C, pip)
    if method == "mpc" or (spec is not None and _needs_design(spec)):
        doc = design_doc(spec, R, C, method, peep, pip, dt)
        _print_design_doc(doc, as_json)
        return
    cfg = {"R": None, "C": None, "dt": 0.03, "peep": 5.0, "pips": list(np.linspace(15.0, 35.0, 5)), "ti": 1.0,
           "rr": 20.0, "u0": U0_DEFAULT_PCT, "method": "simc", "tau": None}
    if spec is not None:
        cfg.update(_from_spec(spec))
    for k, v in (("R", R), ("C", C), ("dt", dt), ("peep", peep), ("u0", u0), ("method", method), ("tau", tau)):
        if v is not None:
            cfg[k] = v
    if pip:
        cfg["pips"] = list(pip)
    if cfg["R"] is None or cfg["C"] is None:
        raise click.UsageError("give a SPEC file or both --R and --C")
    if any(g is not None for g in (kp, ki, kd)):
        cfg["gains"] = {"kp": kp or 0.0, "ki": ki or 0.0, "kd": kd or 0.0}
    if any(p <= cfg["peep"] for p in cfg["pips"]):
        raise VentctlError(f"every --pip must exceed PEEP ({cfg['peep']:g} cmH2O)")
    if tau is not None and not tau > 0:
        raise VentctlError(f"--tau must be > 0 s, got {tau:g}")
    rows = len(cfg["pips"]) * (limits.GRID_CANDIDATES if cfg["method"] in ("grid", "search") else 1)
    limits.check_batch(rows, cfg["rr"], cfg["dt"], f"tune --method {cfg['method']}", "fewer --pip levels")
    doc = tune_doc(cfg["R"], cfg["C"], cfg["method"], cfg["dt"], cfg["peep"], cfg["pips"], cfg["u0"],
                   cfg["ti"], cfg["rr"], cfg["tau"], cfg.get("gains"))
    if as_json:
        click.echo(json.dumps(doc, allow_nan=False))
        return
    m = doc["margins"]
    click.echo(f"method {doc['method']}: {gains_text(doc['gains'])}")
    if m["stable"]:
        click.echo(f"margins at u0 = {num(m['operating_point_pct'], '%')}: stable, GM {num(m['gain_margin'])} "
                   f"({num(m['gain_margin_db'], 'dB')}), PM {num(m['phase_margin_deg'], 'deg')}, delay margin "
                   f"{num(m['delay_margin_s'], 's')}, disk margin {num(m['disk_margin'])}, Ms {num(m['ms'])}")
    else:
        click.echo(f"margins at u0 = {num(m['operating_point_pct'], '%')}: UNSTABLE linearised loop (no stability margins)")
    click.echo(f"nonlinear closed loop: {_closed_loop_text(doc['metrics'])}")
