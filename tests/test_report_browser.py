"""report.html in a real browser: headless Chromium opens it without errors and its screenshot shows
the figures (matplotlib's blue and orange lines). Runs where Chromium is installed (.ci/run installs it)."""

import shutil
import subprocess

import numpy as np
import pytest

from ventctl.evaluation import evaluate
from ventctl.report.evaluation import write_outputs

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--hide-scrollbars", "--enable-logging=stderr", "--v=0"]


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed (apt-get install chromium)")
def test_report_renders_with_figures(tmp_path):
    out = write_outputs(evaluate(), tmp_path / "report")
    shot = tmp_path / "shot.png"
    proc = subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}",
                           "--window-size=1200,4200", (out / "report.html").as_uri()],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    console_errors = [ln for ln in proc.stderr.splitlines() if "CONSOLE" in ln and "rror" in ln]
    assert not console_errors, console_errors
    import matplotlib.image

    img = matplotlib.image.imread(shot)[..., :3]
    rgb = (img * 255).astype(int)

    def share(color, tol=40):
        return float(np.mean(np.all(np.abs(rgb - np.array(color)) < tol, axis=-1)))

    assert share((31, 119, 180)) > 1e-4, "no matplotlib-blue line pixels: figures not rendered"
    assert share((255, 127, 14)) > 1e-4, "no matplotlib-orange line pixels: figures not rendered"
    assert share((255, 255, 255), tol=3) < 0.97, "page is blank"
