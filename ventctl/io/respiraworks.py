"""RespiraWorks ``.dat`` recordings (``../shared/data/README.md``).

Three ``#`` lines, a whitespace-separated header (``time(sec)`` ...), whitespace-separated numbers,
one CoVent pressure-control test per file (ISO 80601-2-12 Table 201.105), sampled every 10 ms.
Conversions to ventctl units: volume mL -> L, net_flow mL/s -> L/s.

The actuator-command set (``dp_inhale dp_exhale cmd_inh_valve cmd_exh_valve cmd_psol``, the
2020-07-01 Control-Tests) carries no flow column: its flow is **derived** from the two venturi
differential pressures, as the firmware that logged them computed it (Bernoulli across a venturi)::

    Q(dp) = sign(dp) · Cd · A1·A2 / sqrt(A1² − A2²) · sqrt(2 |dp| / rho),   net = Q(dp_inhale) − Q(dp_exhale)

Constants, checked against RespiraWorks/Ventilator at the revision the files name in their header
("Built at revision 8c17f20", commit 8c17f209, 2020-07-01), ``controller/lib/core/sensors.cpp``:
``VENTURI_PORT_DIAM = millimeters(15.05f)``, ``VENTURI_CHOKE_DIAM = millimeters(5.5f)``,
``VENTURI_CORRECTION = 0.97f`` (a discharge coefficient, "ISO recommendations for Reynolds of roughly
10^4", introduced by commit 9a5c941e of 2020-06-09, "Update to new 3/4" Venturi specifications", which
replaced the 14.0 mm port without correction of "Ethan's Alpha Venturi - II"), and
``DENSITY_OF_AIR_KG_PER_CUBIC_METER = 1.225f``; ``PressureDeltaToFlow`` takes ``delta.kPa() * 1000``
(Pa). The logged debug variables are ``dbg_dp_inhale("dp_inhale", "Inhale diff pressure, cmH2O")``
set from ``inflow_delta.cmH2O()`` (same for ``dp_exhale``). On these files the 15.05 mm / 0.97 venturi
gives tidal volumes 0.4-4.6 % above C_label × (plateau − PEEP) on tests 1, 3, 4, 5, 7, 8; the older
14 mm one 3.8-8.1 %.

Units are inferred from the data, never from folder names or dates (upstream logged ``pressure`` in
kPa in some folders although the firmware's variable says cmH2O):

- ``pressure``: kPa or cmH2O, whichever makes the pressure follow ``pc_setpoint`` (cmH2O)
  (:func:`infer_pressure_unit`);
- ``dp_*``: cmH2O or kPa (:func:`infer_dp_unit`): a dp larger than the sensor's full scale in kPa
  rules out kPa; else, when the file is a labelled CoVent test, the unit whose tidal volume matches
  C_label × (plateau − PEEP); else the firmware's unit (cmH2O), and ``meta.extra`` says it was assumed.

The commands (``cmd_inh_valve``, ``cmd_exh_valve``, ``cmd_psol``, 0-1) are kept as extra columns;
``cmd_inh_valve`` is also ``u_in`` (%). The venturi flows are kept as ``flow_inhale`` and
``flow_exhale`` (L/s, derived) and ``meta.extra["derived_columns"]`` lists every derived signal.
"""

from __future__ import annotations

import os
import re

import numpy as np

from ventctl.errors import InputFileError
from ventctl.io import _table, _validate
from ventctl.replay import Replay, ReplayMeta
from ventctl.units import CMH2O_PER_KPA, ML_PER_L, PA_PER_CMH2O, PERCENT_PER_FRACTION

FORMAT = "respiraworks"

#: the known column sets, by the upstream folders that use them
COLUMN_SETS = {
    "setpoint+pressure+volume+net_flow (2020-07-31-UFlow-Performance, 2020-06-21-RunForRecord2-AIR)":
        ("time(sec)", "pc_setpoint", "pressure", "volume", "net_flow"),
    "setpoint+pressure+volume (2020-06-17-covent-tests-QuickLung)":
        ("time(sec)", "pc_setpoint", "pressure", "volume"),
    "setpoint+pressure+venturi dp+actuator commands (2020-07-01-Control-Tests-AIR)":
        ("time(sec)", "pc_setpoint", "pressure", "dp_inhale", "dp_exhale", "cmd_inh_valve", "cmd_exh_valve",
         "cmd_psol"),
}

#: CoVent tests (ISO 80601-2-12 Table 201.105) as run on the QuickLung: labelled C mL/cmH2O,
#: R cmH2O/(L/s) (test 8 asks for R10; the QuickLung has none, R20 was used), RR 1/min, Ti s,
#: PIP and PEEP cmH2O
COVENT_TESTS = {
    1: dict(C=50, R=5, RR=20, Ti=1, PIP=15, PEEP=5),
    2: dict(C=50, R=20, RR=12, Ti=1, PIP=25, PEEP=10),
    3: dict(C=20, R=5, RR=20, Ti=1, PIP=30, PEEP=5),
    4: dict(C=20, R=20, RR=20, Ti=1, PIP=35, PEEP=10),
    5: dict(C=20, R=20, RR=20, Ti=1, PIP=20, PEEP=5),
    6: dict(C=20, R=50, RR=12, Ti=1, PIP=35, PEEP=10),
    7: dict(C=10, R=50, RR=20, Ti=1, PIP=35, PEEP=5),
    8: dict(C=10, R=20, RR=20, Ti=1, PIP=35, PEEP=10),
}
_TEST_RE = re.compile(r"covent_pc_(\d+)\.dat$", re.IGNORECASE)
#: ``meta.extra`` key saying where ``Replay.flow`` came from
FLOW_SOURCE_KEY = "flow_source"
FLOW_DERIVED = "derived: np.gradient(volume, dt)"
FLOW_MEASURED = "measured: net_flow"
FLOW_VENTURI = "derived: venturi Q(dp_inhale) - Q(dp_exhale)"
#: ``meta.extra`` key listing the signals the reader computed rather than read
DERIVED_KEY = "derived_columns"

# -- the venturi flow sensors of the firmware that logged the command files (module docstring) -----
#: venturi port (inlet) diameter, m (sensors.cpp ``VENTURI_PORT_DIAM``, 15.05 mm)
VENTURI_PORT_DIAMETER_M = 15.05e-3
#: venturi choke (throat) diameter, m (sensors.cpp ``VENTURI_CHOKE_DIAM``, 5.5 mm)
VENTURI_CHOKE_DIAMETER_M = 5.5e-3
#: venturi discharge coefficient, dimensionless (sensors.cpp ``VENTURI_CORRECTION``)
VENTURI_DISCHARGE_COEFF = 0.97
#: air density, kg/m³ (sensors.cpp ``DENSITY_OF_AIR_KG_PER_CUBIC_METER``, 15 °C, 1 atm)
AIR_DENSITY_KG_M3 = 1.225
#: largest differential pressure the firmware can report, kPa (MPXV5004DP on a 3.3 V ADC scaled by
#: 5/3.3 kPa/V in sensors.cpp ``ReadPressureSensor``): a larger reading cannot be in kPa
DP_FULL_SCALE_KPA = 5.0
#: relative band in which a pressure/set-point ratio identifies a pressure unit
PRESSURE_UNIT_TOLERANCE = 0.35
#: recognised units of the pressure-like columns, as cmH2O per file unit
PRESSURE_UNITS = {"cmH2O": 1.0, "kPa": CMH2O_PER_KPA}


def covent_test(path: str | os.PathLike) -> int | None:
    """The CoVent test number in a file name ``...covent_pc_<n>.dat``, or None."""
    m = _TEST_RE.search(os.path.basename(os.fspath(path)))
    return int(m.group(1)) if m else None


def column_set(names: list[str]) -> str | None:
    """Name of the known column set ``names`` is (any order), or None."""
    for key, cols in COLUMN_SETS.items():
        if sorted(cols) == sorted(names):
            return key
    return None


def venturi_flow(dp_pa, *, port_m: float = VENTURI_PORT_DIAMETER_M, choke_m: float = VENTURI_CHOKE_DIAMETER_M,
                 cd: float = VENTURI_DISCHARGE_COEFF, rho: float = AIR_DENSITY_KG_M3) -> np.ndarray:
    """Volumetric flow through a venturi from its differential pressure (Bernoulli).

    Parameters
    ----------
    dp_pa : array_like
        Port-to-choke differential pressure, Pa (signed: the flow has its sign).
    port_m, choke_m : float
        Port and choke diameters, m.
    cd : float
        Discharge coefficient, dimensionless.
    rho : float
        Gas density, kg/m³.

    Returns
    -------
    ndarray
        Flow, L/s.
    """
    a1, a2 = np.pi / 4 * port_m ** 2, np.pi / 4 * choke_m ** 2
    k = cd * a1 * a2 / np.sqrt(a1 ** 2 - a2 ** 2)  # m²
    dp = np.asarray(dp_pa, dtype=float)
    return np.sign(dp) * k * np.sqrt(2.0 * np.abs(dp) / rho) * ML_PER_L  # m³/s -> L/s


def _set_point_ratio(pressure: np.ndarray, setpoint: np.ndarray) -> float:
    on = setpoint > 0
    return float(np.median(pressure[on] / setpoint[on])) if np.any(on) else float("nan")


def infer_pressure_unit(pressure: np.ndarray, setpoint_cmh2o: np.ndarray) -> str | None:
    """Unit of a logged airway pressure (``"cmH2O"`` or ``"kPa"``) from how it follows the set point.

    The median of pressure / set point over the samples with a set point is about 1 in cmH2O and
    about 1/10.2 in kPa; None when it is within ``PRESSURE_UNIT_TOLERANCE`` of neither.
    """
    ratio = _set_point_ratio(np.asarray(pressure, float), np.asarray(setpoint_cmh2o, float))
    for unit, scale in PRESSURE_UNITS.items():
        if abs(ratio * scale - 1.0) <= PRESSURE_UNIT_TOLERANCE:
            return unit
    return None


def tidal_volume_ratio(replay_like: dict, c_ml: float) -> float:
    """Median over breaths of the inspired volume (integral of net flow over the set-point-high
    phase, L) over C × (end-inspiratory pressure − pre-breath pressure) (L), dimensionless.

    ``replay_like`` holds ``target`` and ``pressure`` (cmH2O), ``flow`` (L/s) and ``dt`` (s); ``c_ml``
    is the labelled compliance, mL/cmH2O. Near 1 when the flow's unit and scale are right and the
    breaths reach a plateau. NaN without a complete breath.
    """
    tgt, p, q, dt = (replay_like[k] for k in ("target", "pressure", "flow", "dt"))
    hi = tgt > 0.5 * (np.min(tgt) + np.max(tgt))
    edges = np.diff(hi.astype(int))
    on, off = np.flatnonzero(edges == 1) + 1, np.flatnonzero(edges == -1) + 1
    avg = max(1, int(round(0.1 / dt)))  # 100 ms windows
    ratios = []
    for s in on:
        e = off[off > s]
        if len(e) == 0 or s < avg:
            continue
        rise = np.mean(p[e[0] - avg:e[0]]) - np.mean(p[s - avg:s])
        if rise > 0:
            ratios.append(np.sum(q[s:e[0]]) * dt / (c_ml / ML_PER_L * rise))
    return float(np.median(ratios)) if ratios else float("nan")


def infer_dp_unit(dp_inhale: np.ndarray, dp_exhale: np.ndarray, sig: dict, c_ml: float | None) -> tuple[str, str]:
    """Unit of the venturi dp columns, ``"cmH2O"`` or ``"kPa"``, and how it was decided.

    See the module docstring: the sensor's full scale, then the labelled tidal volume, then the
    firmware's unit (cmH2O, an assumption the second return value says).
    """
    peak = float(max(np.max(np.abs(dp_inhale)), np.max(np.abs(dp_exhale))))
    if peak > DP_FULL_SCALE_KPA:
        return "cmH2O", f"|dp| reaches {peak:.3g}, above the {DP_FULL_SCALE_KPA:g} kPa sensor full scale"
    if c_ml is not None:
        ratio = {}
        for unit, scale in PRESSURE_UNITS.items():
            q = _net_venturi_flow(dp_inhale, dp_exhale, scale)
            ratio[unit] = tidal_volume_ratio(dict(sig, flow=q), c_ml)
        if all(np.isfinite(list(ratio.values()))):
            unit = min(ratio, key=lambda u: abs(np.log(ratio[u])))
            return unit, ("tidal volume / (C_label x rise): "
                          + ", ".join(f"{ratio[u]:.3g} if {u}" for u in ratio))
    return "cmH2O", "assumed: the firmware logs dp_inhale/dp_exhale in cmH2O (sensors.cpp)"


def _net_venturi_flow(dp_inhale, dp_exhale, cmh2o_per_unit: float) -> np.ndarray:
    f = cmh2o_per_unit * PA_PER_CMH2O
    return venturi_flow(dp_inhale * f) - venturi_flow(dp_exhale * f)


def read(path: str | os.PathLike, text: str | None = None) -> Replay:
    """Read a RespiraWorks ``.dat`` as a replay in ventctl units.

    ``pc_setpoint`` becomes ``target`` (cmH2O); ``volume`` (L) and ``flow`` (L/s) come from the mL
    columns; without ``net_flow`` the flow is ``np.gradient(volume, dt)`` and
    ``meta.extra["flow_source"]`` says so. In the actuator-command set the units of pressure and dp
    are inferred from the data, the flow is derived from the venturi dps (module docstring),
    ``cmd_inh_valve`` becomes ``u_in`` (%), and the raw columns are kept as extra columns in their
    file units (commands 0-1) beside the derived ``flow_inhale``/``flow_exhale`` (L/s). The CoVent
    test number in the file name gives the labelled R, C, PEEP, PIP (RR and Ti go to ``meta.extra``).

    Raises
    ------
    InputFileError
        An unknown column set (naming the columns found and the known sets), a command outside
        [0, 1], a pressure that follows the set point in neither cmH2O nor kPa, and every check of
        the other formats (time, finite numbers, ...).
    """
    p = os.fspath(path)
    text = _table.read_text(p) if text is None else text
    _, hline, header = _table.head(text)
    names = _table.split_names(header, None) if hline else []
    key = column_set(names)
    if key is None:
        known = "; ".join(f"[{' '.join(c)}]" for c in COLUMN_SETS.values())
        raise InputFileError(p, f"unknown .dat column set [{' '.join(names)}]: known sets are {known}",
                             line=hline or None)
    tab = _table.parse(p, text, None, "a RespiraWorks header, e.g. 'time(sec) pc_setpoint pressure volume'")
    col = tab.column
    _validate.check_time(p, col("time(sec)"), tab.lines, column="time(sec)")
    t = col("time(sec)")
    dt = float((t[-1] - t[0]) / (len(t) - 1))  # uniform (checked): the span is the least noisy estimate
    extra = {"column_set": key}
    sig = {"time": col("time(sec)").copy(), "target": col("pc_setpoint").copy()}
    labels = {}
    n = covent_test(p)
    if n in COVENT_TESTS:
        lt = COVENT_TESTS[n]
        labels = dict(R=float(lt["R"]), C=float(lt["C"]), PEEP=float(lt["PEEP"]), PIP=float(lt["PIP"]))
        extra.update(covent_test=str(n), RR=str(lt["RR"]), Ti=str(lt["Ti"]))
    derived = {}
    if tab.has("cmd_inh_valve"):
        for c in ("cmd_inh_valve", "cmd_exh_valve", "cmd_psol"):
            _validate.check_range(p, col(c), tab.lines, c, 0.0, 1.0)
        unit = infer_pressure_unit(col("pressure"), sig["target"])
        if unit is None:
            ratio = _set_point_ratio(col("pressure"), sig["target"])
            raise InputFileError(p, f"pressure does not follow pc_setpoint in cmH2O or kPa (median "
                                 f"pressure/pc_setpoint {ratio:.3g}; valid: about 1 for cmH2O, "
                                 f"{1 / CMH2O_PER_KPA:.3g} for kPa)", column="pressure")
        sig["pressure"] = col("pressure") * PRESSURE_UNITS[unit]
        extra["pressure_unit_in_file"] = unit
        dp_unit, why = infer_dp_unit(col("dp_inhale"), col("dp_exhale"), dict(sig, dt=dt), labels.get("C"))
        extra.update(dp_unit_in_file=dp_unit, dp_unit_evidence=why)
        f = PRESSURE_UNITS[dp_unit] * PA_PER_CMH2O
        derived["flow_inhale"] = venturi_flow(col("dp_inhale") * f)
        derived["flow_exhale"] = venturi_flow(col("dp_exhale") * f)
        sig["flow"] = derived["flow_inhale"] - derived["flow_exhale"]
        extra[FLOW_SOURCE_KEY] = FLOW_VENTURI
        extra[DERIVED_KEY] = "flow, flow_inhale, flow_exhale"
        extra["venturi"] = (f"port {VENTURI_PORT_DIAMETER_M * 1e3:g} mm, choke {VENTURI_CHOKE_DIAMETER_M * 1e3:g} mm, "
                            f"Cd {VENTURI_DISCHARGE_COEFF:g}, air {AIR_DENSITY_KG_M3:g} kg/m3")
        sig["u_in"] = col("cmd_inh_valve") * PERCENT_PER_FRACTION
        used = {"time(sec)", "pc_setpoint", "pressure"}
    else:
        sig["pressure"] = col("pressure").copy()
        sig["volume"] = col("volume") / ML_PER_L
        if tab.has("net_flow"):
            sig["flow"] = col("net_flow") / ML_PER_L
            extra[FLOW_SOURCE_KEY] = FLOW_MEASURED
        else:
            sig["flow"] = np.gradient(sig["volume"], dt)
            extra[FLOW_SOURCE_KEY] = FLOW_DERIVED
            extra[DERIVED_KEY] = "flow"
        used = {"time(sec)", "pc_setpoint", "pressure", "volume", "net_flow"}
    extra_cols = {n: col(n).copy() for n in tab.names if n not in used}
    extra_cols.update(derived)
    folder = os.path.basename(os.path.dirname(os.path.abspath(p)))
    meta = ReplayMeta(dt=dt, source=f"RespiraWorks {folder}/{os.path.basename(p)}", extra=extra, **labels)
    return Replay(meta=meta, extra_columns=extra_cols, path=p, format=FORMAT, **sig)
