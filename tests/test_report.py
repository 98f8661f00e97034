"""The HTML report as a user sees it: headless Chromium opens it offline, every embedded plot decodes, and no
resource is requested from the network (everything is embedded)."""

from __future__ import annotations

import csv
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.fail("chromium is missing: `make test` installs Debian's chromium; run it through make")
    return exe


@pytest.mark.slow
def test_report_renders_offline_with_every_plot(sim_project, tmp_path):
    p = subprocess.run([sys.executable, "-m", "pipeline", "-q", "report", str(sim_project)], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    report = sim_project.parent / "work" / "report" / "report.html"
    text = report.read_text()
    # self-contained: no external resource at all
    assert not re.search(r"""(src|href)\s*=\s*["'](?!data:|#)""", text), "external resource in the report"
    n_img = text.count("<img ")
    assert n_img >= 3  # coverage chart and the two residual sketches at least
    for section in ("Block overview", "Bundle block adjustment", "Table 2", "Stages"):
        assert section in text
    # the uncalibrated POS leaves the common IMU kappa shift to the boresight: the report says what was done
    assert "Constrained combinations" in text and "IMU kappa shift" in text and "not estimable" in text
    # the systematic parameters in a photogrammetrist's units: degrees and degrees per minute, not radians
    assert "imu_shift_kappa_deg[strip 1]" in text and "imu_drift_kappa_deg_min[strip 1]" in text
    assert "_rad[" not in text and "_rad_s[" not in text
    summary = json.loads((sim_project.parent / "work" / "adjustment" / "summary.json").read_text())
    rad = summary["parameters"]["imu_drift_kappa_rad_s[strip 1]"]["value"]
    cell = re.search(r"<td>imu_drift_kappa_deg_min\[strip 1\]</td><td>([^<]+)</td><td>deg/min</td>"
                     r"<td>([^<]+)</td><td>\u2033/min</td>", text)
    assert float(cell.group(1)) == pytest.approx(np.degrees(rad) * 60.0, rel=5e-3, abs=1e-9)
    sigma = summary["parameters"]["imu_drift_kappa_rad_s[strip 1]"]["sigma"]
    assert float(cell.group(2)) == pytest.approx(np.degrees(sigma) * 3600.0 * 60.0, rel=5e-3)  # arc seconds/min
    # the exterior orientations: angles in degrees, their sigmas in arc seconds
    assert "Exterior orientations" in text
    with open(sim_project.parent / "work" / "adjustment" / "orientations.csv") as f:
        row = next(r for r in csv.DictReader(x for x in f if not x.startswith("#")))
    cells = re.search(rf"<td>{row['image']}</td>((?:<td>[^<]*</td>){{12}})", text).group(1)
    values = [float(v) for v in re.findall(r"<td>([^<]*)</td>", cells)]
    assert values[6] == pytest.approx(float(row["phi_deg"]), abs=1e-5)
    assert values[9] == pytest.approx(float(row["sigma_phi_deg"]) * 3600.0, abs=0.06)
    exe = _chromium()
    profile = tmp_path / "profile"
    dom = subprocess.run([exe, *FLAGS, f"--user-data-dir={profile}", "--virtual-time-budget=5000", "--dump-dom",
                          report.as_uri()], capture_output=True, text=True, timeout=120)
    m = re.search(r'data-images-loaded="(\d+)/(\d+)"', dom.stdout)
    assert m, dom.stderr[-2000:]
    assert m.group(1) == m.group(2) == str(n_img)
    shot = tmp_path / "report.png"
    subprocess.run([exe, *FLAGS, f"--user-data-dir={profile}", "--window-size=1200,2000",
                    f"--screenshot={shot}", report.as_uri()], capture_output=True, text=True, timeout=120)
    import cv2

    img = cv2.imread(str(shot), cv2.IMREAD_GRAYSCALE)
    assert img is not None and img.shape[1] == 1200
    assert float(np.std(img)) > 10  # not a blank page
