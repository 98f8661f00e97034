"""The DBAT SXB block through the command line as a digital frame camera (issue 18): a project written from the
data set's documented files only (docs/formats.md: camera.toml with a [sensor] table, gcps.csv, the manual
marks as gcp_image_px.csv, the JPEG frames as scans), run by `pipeline run --until adjustment`: the inner
orientation is the sensor's pixel grid, the matching stage makes the tie points, the adjustment has DBAT's
set-up (14 control, check points 351 and 410 whose rays are tie observations, no POS). The criterion: the
check-point RMS within 10 % of DBAT's 0.421 m (../shared/data/dbat-sxb/SOURCE.md)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_data

from benchmarks.sxb import CHECK_IDS, DBAT_CHECK_RMS_M, write_sxb_project

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.shared_data
def test_sxb_through_the_cli_as_a_digital_camera(tmp_path):
    shared_data("dbat-sxb")
    project = write_sxb_project(tmp_path / "sxb")
    p = subprocess.run([sys.executable, "-m", "pipeline", "--json", "run", str(project), "--until", "adjustment"],
                       cwd=ROOT, capture_output=True, text=True, timeout=1200)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout)
    stages = {s["stage"]: s["summary"] for s in out["stages"]}
    io = stages["inner_orientation"]
    assert io["n_ok"] == 5 and io["model"] == "pixel grid" and io["rms_um"] < 1e-6
    m = stages["matching"]
    assert m["n_tie_points"] > 200 and m["share_3_or_more_rays"] > 0.3, m
    a = stages["adjustment"]
    work = Path(out["work_dir"])
    rows = [r.split(",") for r in (work / "adjustment" / "check_points.csv").read_text().splitlines()[1:]]
    delta = {r[0]: np.array([float(v) for v in r[1:4]]) for r in rows}
    assert set(delta) == CHECK_IDS
    rms = float(np.sqrt(np.mean([np.sum(d**2) for d in delta.values()])))
    print(f"\nSXB through the CLI: {m['n_tie_points']} tie points, sigma0 {a['sigma0_um']:.2f} um; check deltas "
          + ", ".join(f"{k}: {np.round(v, 3).tolist()}" for k, v in sorted(delta.items()))
          + f"; RMS {rms:.3f} m (DBAT {DBAT_CHECK_RMS_M} m)")
    assert abs(rms - DBAT_CHECK_RMS_M) <= 0.1 * DBAT_CHECK_RMS_M or rms < DBAT_CHECK_RMS_M, rms
