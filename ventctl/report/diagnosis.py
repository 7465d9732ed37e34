"""Figures and a small self-contained ``report.html`` of a diagnosis (``ventctl diagnose --report DIR``).

Figures (PNG, matplotlib Agg), also embedded in the HTML as base64 so the page stands alone:

- ``overlay.png``: measured pressure and the baseline's and the improved model's (the last adopted
  effect, else the recommended candidate) over a few breaths;
- ``residuals_<model>.png``: the residual views (where in the breath, against flow, volume, dQ/dt and
  pressure, per-breath MAE, autocorrelation and cross-correlation with flow) before and after;
- ``candidates.png``: MAE of every candidate against the baseline and the noise floor.
"""

from __future__ import annotations

import base64
import html
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ventctl.identify.residuals import residual_views  # noqa: E402

#: breaths shown in the overlay
OVERLAY_BREATHS = 3
#: figure resolution, dots per inch
DPI = 90


def _save(fig, path: Path) -> Path:
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, path)
    return path


def plot_overlay(replay, fits: list, path: Path) -> Path:
    """Measured pressure and each fit's prediction over the first ``OVERLAY_BREATHS`` breaths."""
    b = replay.breaths()
    stop = b[min(OVERLAY_BREATHS, len(b)) - 1].stop
    t = replay.time[:stop]
    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True, height_ratios=[3, 1])
    ax[0].plot(t, replay.pressure[:stop], color="k", lw=1.2, label="measured")
    for f in fits:
        ax[0].plot(t, f.prediction[:stop], lw=1.0, label=f"{f.model.name} (MAE {f.mae:.3f})")
        ax[1].plot(t, f.residual[:stop], lw=0.8, label=f.model.name)
    ax[0].set_ylabel("pressure, cmH2O")
    ax[0].legend(fontsize=8)
    ax[1].axhline(0, color="k", lw=0.5)
    ax[1].set_ylabel("residual, cmH2O")
    ax[1].set_xlabel("time, s")
    return _save(fig, path)


def plot_residual_views(views, path: Path, floor: float | None = None) -> Path:
    """The residual views of one fit in one figure (3 x 3 panels), saved to ``path``."""
    return _save(residual_views_figure(views, floor), path)


def residual_views_figure(views, floor: float | None = None):
    """The residual views of one fit (3 x 3 panels). ``floor``: the noise floor of the data, cmH2O (the
    diagnosis's :attr:`~ventctl.identify.diagnose.Diagnosis.noise_floor`, the one value every output
    shows); default: the floor estimated from this fit's own residual."""
    floor = views.noise_floor if floor is None else floor
    fig, ax = plt.subplots(3, 3, figsize=(13, 10))
    a = ax[0, 0]
    a.fill_between(views.phase_t, views.phase_mean - views.phase_std, views.phase_mean + views.phase_std, alpha=0.3)
    a.plot(views.phase_t, views.phase_mean)
    a.set_title("where in the breath (mean ± sd over breaths)")
    a.set_xlabel("time since breath start, s")
    for a, (b, name) in zip([ax[0, 1], ax[0, 2], ax[1, 0], ax[1, 1]],
                            [(views.vs_flow, "flow, L/s"), (views.vs_volume, "volume, L"),
                             (views.vs_dqdt, "dQ/dt, L/s²"), (views.vs_pressure, "pressure, cmH2O")]):
        ok = b.count > 0
        a.errorbar(b.x[ok], b.mean[ok], yerr=b.std[ok], fmt="o-", ms=3, lw=1)
        a.set_xlabel(name)
        a.set_title(f"residual vs {name.split(',')[0]}")
    a = ax[1, 2]
    a.bar(np.arange(len(views.breath_mae)), views.breath_mae)
    a.axhline(floor, color="r", ls="--", label=f"noise floor {floor:.3f} cmH2O")
    a.set_title("per-breath MAE (cmH2O)")
    a.set_xlabel("breath")
    a.legend(fontsize=8)
    a = ax[2, 0]
    a.plot(views.lags_s, views.autocorrelation)
    a.set_title("residual autocorrelation")
    a.set_xlabel("lag, s")
    a = ax[2, 1]
    a.plot(views.lags_s, views.cross_flow)
    a.axvline(0, color="k", lw=0.5)
    a.set_title("cross-correlation residual(t) · flow(t - lag)")
    a.set_xlabel("lag, s")
    ax[2, 2].axis("off")
    ax[2, 2].text(0.0, 0.5, f"{views.model}\nMAE {views.mae:.3f} cmH2O\nnoise floor of the data {floor:.3f} cmH2O",
                  fontsize=11, va="center")
    for a in ax.flat[:8]:
        a.axhline(0, color="k", lw=0.4)
    fig.suptitle(f"residual views: {views.model} (cmH2O)")
    fig.tight_layout()
    return fig


def plot_candidates(diagnosis, path: Path) -> Path:
    """MAE per candidate, the baseline's and the noise floor."""
    cands = [c for c in diagnosis.candidates if c.fit is not None]
    fig, ax = plt.subplots(figsize=(9, 4))
    colors = ["tab:green" if c.earns else ("tab:gray" if c.plausible else "tab:red") for c in cands]
    ax.bar([c.effect for c in cands], [c.mae for c in cands], color=colors)
    ax.axhline(diagnosis.baseline.mae, color="k", label=f"baseline {diagnosis.baseline.model.name}")
    ax.axhline(diagnosis.noise_floor, color="r", ls="--", label=f"noise floor {diagnosis.noise_floor:.3f} cmH2O")
    ax.set_ylabel("MAE, cmH2O")
    ax.set_title(f"candidates (green: earns its parameters; red: implausible) - recommended: {diagnosis.recommended}")
    ax.tick_params(axis="x", rotation=30)
    ax.legend(fontsize=8)
    return _save(fig, path)


def _img(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(path.name)}" src="data:image/png;base64,{data}" style="max-width:100%">'


def _table(rows: list[list[str]], header: list[str]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def write_report(directory, replay, diagnosis, adoptions=()) -> Path:
    """Write the figures and ``report.html`` into ``directory``; returns the HTML path."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    before = adoptions[0].before if adoptions else diagnosis.baseline
    after = adoptions[-1].after if adoptions else (diagnosis.best.fit if diagnosis.best else None)
    fits = [before] + ([after] if after is not None and after is not before else [])
    figs = [plot_overlay(replay, fits, d / "overlay.png"), plot_candidates(diagnosis, d / "candidates.png")]
    for f in fits:
        figs.append(plot_residual_views(residual_views(replay, f), d / f"residuals_{f.model.name.replace('+', '_')}.png",
                                        floor=diagnosis.noise_floor))
    err_rows = [[f.model.name, f"{f.mae:.3f}", f"{f.rmse:.3f}", f"{f.mae_inspiration:.3f}", f"{f.bic:.1f}",
                 ", ".join(f"{k}={v:.4g}" for k, v in f.params.items())] for f in fits]
    cand_rows = [[c.effect, "-" if c.fit is None else f"{c.mae:.3f}",
                  "-" if c.fit is None else f"{100 * c.improvement:+.1f} %", "yes" if c.plausible else "no",
                  "yes" if c.earns else "no", c.reason, c.meaning, c.evidence] for c in diagnosis.candidates]
    name = html.escape(Path(replay.path).name if replay.path else replay.meta.source or "replay")
    page = f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>ventctl diagnosis - {name}</title>
<style>body{{font-family:sans-serif;max-width:1200px;margin:auto}} table{{border-collapse:collapse;font-size:13px}}
td,th{{border:1px solid #ccc;padding:3px 6px;text-align:left}}</style></head><body>
<h1>Diagnosis of {name}</h1>
<p><b>Recommended: {html.escape(diagnosis.recommended)}</b>. {html.escape(diagnosis.summary())}</p>
{"".join(f"<p><b>Measurement artefact ({html.escape(a.kind)})</b>: {html.escape(a.evidence)}</p>" for a in diagnosis.artefacts)}
<p>Noise floor (white residual, robust second differences): {diagnosis.noise_floor:.3f} cmH2O.
Units: pressure and errors cmH2O, R cmH2O/(L/s), C mL/cmH2O.</p>
<h2>Errors before and after</h2>
{_table(err_rows, ["model", "MAE", "RMSE", "MAE insp.", "BIC", "parameters"])}
<h2>Measured and modelled pressure</h2>
{_img(figs[0])}
<h2>Candidates</h2>
{_table(cand_rows, ["effect", "MAE", "improvement", "plausible", "earns", "why", "physical meaning", "evidence"])}
{_img(figs[1])}
<h2>Residual views</h2>
{"".join(_img(f) for f in figs[2:])}
</body></html>
"""
    out = d / "report.html"
    tmp = out.with_suffix(".tmp")
    tmp.write_text(page, encoding="utf-8")
    os.replace(tmp, out)
    return out
