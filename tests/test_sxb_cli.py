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

ROOT = Path(__file__).resolve().parents[1]
DBAT_CHECK_RMS_M = 0.421
CHECK_IDS = {"351", "410"}


def _rows(path: Path) -> list[list[str]]:
    return [[c.strip() for c in ln.split(",")] for ln in path.read_text().splitlines()
            if ln.strip() and not ln.lstrip().startswith("#")]


def _write_project(folder: Path) -> Path:
    base = shared_data("dbat-sxb", "script", "sxb")
    images = shared_data("dbat-sxb", "prague2016", "sxb", "images")
    folder.mkdir(parents=True)
    (folder / "scans").symlink_to(images, target_is_directory=True)
    # SOURCE.md: sensor 53.148 x 77.976 mm of 6 um pixels, c = 123.9392 mm, principal point (26.5770, 38.8110) mm
    # from the upper-left corner (x right, y down there), no distortion; ours: from the centre, y up
    x0, y0 = 26.5770 - 53.148 / 2, 77.976 / 2 - 38.8110
    (folder / "camera.toml").write_text(f"""[camera]
name = "SXB (DBAT sxb.xml)"
kind = "digital"
focal_length_mm = 123.9392
ppbs_mm = [{x0:.4f}, {y0:.4f}]

[sensor]
size_px = [8858, 12996]
pixel_pitch_um = 6.0
""")
    lines = ["id,x_m,y_m,z_m,sigma_x_m,sigma_y_m,sigma_z_m,role"]
    for r in _rows(base / "reference" / "sxb-control.txt"):
        lines.append(",".join([r[0], *r[2:8], "check" if r[0] in CHECK_IDS else "control"]))
    (folder / "gcps.csv").write_text("\n".join(lines) + "\n")
    names = {r[0]: Path(r[1]).stem for r in _rows(base / "images" / "images.txt")}
    # DBAT's pixel coordinates start at the upper-left corner of the image; ours at the first pixel's centre
    lines = ["point,image,col_px,row_px,sigma_px"]
    for r in _rows(base / "measurements" / "markpts.txt"):
        lines.append(f"{r[0]},{names[r[1]]},{float(r[2]) - 0.5!r},{float(r[3]) - 0.5!r},0.5")
    (folder / "gcp_image_px.csv").write_text("\n".join(lines) + "\n")
    (folder / "project.toml").write_text("""[project]
name = "sxb"
crs = "EPSG:27561"   # NTF (Paris) / Lambert Nord France, as SOURCE.md suggests (unverified: no POS depends on it)
work_dir = "work"

[inputs]
camera = "camera.toml"
scans = "scans"
gcps = "gcps.csv"
image_points = "gcp_image_px.csv"

[import]
local_frame = "projected"
gcp_heights = "ellipsoidal"

[matching]
level = 2                      # 8858 x 12996 px frames: features at a quarter of the resolution
tile_px = 1024
contrast_threshold = 0.02
lsm_resolution = "measured"    # heavily compressed JPEGs (docs/options.md)
lsm_max_iterations = 50
lsm_tolerance_px = 0.02
lsm_max_shift_px = 8.0
grid = [8, 8]                  # five large frames: more tie points per image than the default 5 x 5 x 4
per_region = 6

[adjustment]
angle_convention = "omega_phi_kappa"
check_rays = "tie"             # DBAT's set-up: the check points' rays are tie observations
vce = false                    # DBAT's weights
""")
    return folder / "project.toml"


@pytest.mark.slow
@pytest.mark.shared_data
def test_sxb_through_the_cli_as_a_digital_camera(tmp_path):
    project = _write_project(tmp_path / "sxb")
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
