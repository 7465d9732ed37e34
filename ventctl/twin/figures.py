"""Figures of the twin (PNG, matplotlib Agg): actuators against the data, command reconstruction."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

#: figure resolution, dots per inch
DPI = 90
#: length of the time-trace windows, s
TRACE_S = 3.0


def _save(fig, path: Path) -> Path:
    path = Path(path)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, path)
    return path


def plot_actuators(act, data: list, path, held_out: int = 0) -> Path:
    """Static curves of both valves over the recorded (command, pressure, flow) samples, and the
    flows of one recording predicted by the valves fitted without it (leave-one-test-out).

    Parameters
    ----------
    act : ventctl.physics.actuators.VentilatorActuators
        The valves identified on all of ``data``.
    data : list of ventctl.twin.actuators.ValveData
        The recordings they were identified from.
    held_out : int
        Index of the recording shown in the time traces.
    """
    from ventctl.twin.actuators import fit_valve, predict

    fig, ax = plt.subplots(2, 2, figsize=(12, 8))
    u = np.concatenate([d.u_in for d in data])
    p = np.concatenate([d.pressure for d in data])
    q = np.concatenate([d.q_in for d in data])
    _valve_panel(fig, ax[0, 0], u, q, p, act.inhale, 1.0, "inhale",
                 f"inhale pinch valve: supply {act.inhale.supply_cmh2o:.1f} cmH2O, "
                 f"lag {act.inhale.tau_s * 1e3:.0f} ms + {act.inhale.delay_steps} samples")
    _valve_panel(fig, ax[0, 1], np.concatenate([d.u_ex for d in data]), np.concatenate([d.q_ex for d in data]), p,
                 act.exhale, 0.6, "exhale",
                 f"exhale pinch valve: q ∝ P^{act.exhale.exponent:.2f}, lag {act.exhale.tau_s * 1e3:.0f} ms "
                 f"+ {act.exhale.delay_steps} samples")
    d = data[held_out]
    rest = data[:held_out] + data[held_out + 1:]
    n = min(len(d.pressure), int(round(TRACE_S / d.dt)))
    t = np.arange(n) * d.dt
    name = Path(d.name).name
    for k, a, kind in ((0, ax[1, 0], "inhale"), (1, ax[1, 1], "exhale")):
        base = getattr(act, kind)
        v = fit_valve(kind, rest, delays=(base.delay_steps,), hysteresis=base.hysteresis > 0,
                      with_stderr=False).valve if rest else base
        qm = (d.q_in, d.q_ex)[k]
        qp = predict(v, d, kind)
        a.plot(t, qm[:n], "k", lw=1.2, label="venturi (derived from dp)")
        a.plot(t, qp[:n], "C1", lw=1.0,
               label=f"valve fitted without this test (MAE {np.mean(np.abs(qp - qm)):.3f} L/s)")
        a.set(xlabel="time (s)", ylabel=f"{kind} flow (L/s)", title=f"{name}: {kind} flow, held out")
        a.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def _grid(n: int, sharex: bool = False):
    """A figure of ``n`` recording panels, two columns (one for a single recording), unused cells off:
    ``(fig, panels in reading order, the axes array)``."""
    cols = 2 if n > 1 else 1
    rows = int(np.ceil(n / cols))
    fig, ax = plt.subplots(rows, cols, figsize=(6 * cols, 2.4 * rows), squeeze=False, sharex=sharex)
    flat = list(ax.ravel())
    for a in flat[n:]:
        a.axis("off")
    return fig, flat[:n], ax


def plot_reconstruction(replays: list, recs: list, path) -> Path:
    """Recorded and reconstructed inhale and exhale commands over the first seconds of each recording.

    Parameters
    ----------
    replays : list of Replay
    recs : list of ventctl.control.respiraworks.Reconstruction
    """
    fig, panels, ax = _grid(len(replays), sharex=True)
    for i, (r, rec) in enumerate(zip(replays, recs)):
        a = panels[i]
        m = min(len(r), int(round(TRACE_S / r.dt)))
        t = r.time[:m] - r.time[0]
        a.plot(t, rec.inhale_recorded[:m], "k", lw=2.0, label="recorded inhale")
        a.plot(t, rec.inhale[:m], "C1", lw=1.0, ls="--", label="re-run inhale")
        a.plot(t, rec.exhale_recorded[:m], color="0.5", lw=2.0, label="recorded exhale")
        a.plot(t, rec.exhale[:m], "C0", lw=1.0, ls="--", label="re-run exhale")
        a.set_title(f"{Path(r.path).name}: ki {rec.ki:g}/(kPa·s), median |error| {rec.median_abs_error:.4f}",
                    fontsize=9)
        a.set_ylim(-0.05, 1.05)
        if i == 0:
            a.legend(fontsize=7, loc="upper right")
    for a in ax[-1]:
        a.set_xlabel("time (s)")
    fig.tight_layout()
    return _save(fig, path)


#: breaths shown per recording in the free-run figure
FREE_RUN_BREATHS = 2


def _free_run_title(replay, prediction) -> str:
    sm = prediction.comparison["summary"]
    return (f"{Path(replay.path).name}: MAE {sm['pressure_mae']:.2f} cmH2O, overshoot err "
            f"{sm['overshoot_error_pts']:.1f} pts, rise err {sm['rise_time_error_samples']:.1f} samples")


def ringing_title(replay, prediction) -> str:
    """A free-run panel's title for the ringing comparison: the ring crossings per breath, recorded and twin."""
    sm = prediction.comparison["summary"]
    m = replay.meta
    return (f"{Path(replay.path).name} (R{m.R:g}/C{m.C:g}): crossings/breath {sm['ring_crossings_recorded']:.1f} "
            f"recorded, {sm['ring_crossings_predicted']:.1f} twin; MAE {sm['pressure_mae']:.2f} cmH2O")


def plot_free_run(replays: list, predictions: list, path, title=_free_run_title) -> Path:
    """Recorded pressure and the twin's closed-loop free run (same set point), the first scored
    breaths of each recording.

    Parameters
    ----------
    replays : list of Replay
    predictions : list of ventctl.twin.predict.Prediction
    title : callable
        ``title(replay, prediction) -> str`` of each panel (default: MAE, overshoot and rise errors;
        :func:`ringing_title`: the ring crossings).
    """
    fig, panels, ax = _grid(len(replays))
    for i, (r, pr) in enumerate(zip(replays, predictions)):
        a = panels[i]
        onsets = [int(round(b["onset_s"] / r.dt)) for b in pr.comparison["breaths"]]
        stop = onsets[FREE_RUN_BREATHS] if len(onsets) > FREE_RUN_BREATHS else len(r)
        s = slice(onsets[0], stop)
        t = r.time[s] - r.time[onsets[0]]
        a.plot(t, r.target[s], color="0.6", lw=1.0, ls=":", label="set point")
        a.plot(t, r.pressure[s], "k", lw=1.6, label="recorded")
        a.plot(t, pr.result.measured[0][s], "C1", lw=1.0, label="twin (free run)")
        a.set_title(title(r, pr), fontsize=8)
        a.set_ylabel("cmH2O")
        if i == 0:
            a.legend(fontsize=7, loc="upper right")
    for a in ax[-1]:
        a.set_xlabel("time from the first scored breath (s)")
    fig.tight_layout()
    return _save(fig, path)


def plot_redesign(designs: list, gains: dict, path) -> Path:
    """Each design's breath on its twin under several fixed gains of the firmware's law, noise-free.

    Parameters
    ----------
    designs : list of ventctl.design.Design
        Twin designs (:func:`ventctl.twin.redesign.case_design`).
    gains : dict
        Legend label -> (kp 1/kPa, ki 1/(kPa·s)).
    """
    from ventctl.twin.redesign import run_gains

    fig, panels, ax = _grid(len(designs))
    labels = list(gains)
    for a, d in zip(panels, designs):
        res = run_gains(d, [gains[k][0] for k in labels], [gains[k][1] for k in labels])
        nb = d.targets.pressure.shape[0]
        t = res.time
        a.plot(t, res.target[0], color="0.6", lw=1.0, ls=":", label="set point")
        for j, k in enumerate(labels):
            a.plot(t, res.pressure[j * nb], lw=1.2, label=k)
        a.set_title(d.spec.name, fontsize=9)
        a.set_ylabel("cmH2O")
    panels[0].legend(fontsize=7, loc="upper right")
    for a in ax[-1]:
        a.set_xlabel("time from the breath onset (s)")
    fig.tight_layout()
    return _save(fig, path)


def _valve_panel(fig, ax, u, q, p, valve, u_max: float, side: str, title: str) -> None:
    """Measured command (0-1) vs flow (L/s), coloured by pressure (cmH2O), with the valve model at three pressures."""
    sc = ax.scatter(u, q, c=p, s=2, cmap="viridis", alpha=0.4, rasterized=True)
    ug = np.linspace(0.05, u_max, 100)
    for pp in (5, 20, 35):
        ax.plot(ug, valve.flow(ug, pp), lw=2, label=f"model at P = {pp} cmH2O")
    ax.set(xlabel=f"{side} command (0-1)", ylabel=f"{side} flow (L/s)", title=title)
    ax.legend(loc="upper left", fontsize=8)
    fig.colorbar(sc, ax=ax, label="pressure (cmH2O)")
