"""The inner orientation stage on the rendered sample: bad scans are reported by name and excluded (or stop
the run, as the user chooses), manual fiducials override detection, and nothing is silently accepted."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rasterio

ROOT = Path(__file__).resolve().parents[1]


def _copy_sample(sample_project: Path, dest: Path, keep: int = 7) -> Path:
    """A copy of the sample with its first strip only (fast), work folder inside the copy."""
    src = sample_project.parent
    shutil.copytree(src, dest, ignore=shutil.ignore_patterns("s02_*.tif", "s03_*.tif"))
    text = (dest / "project.toml").read_text()
    # the copy keeps one strip: the three-strip POS calibration of the sample does not apply to it
    lines = [ln if not ln.startswith("work_dir") else 'work_dir = "work"' for ln in text.splitlines()
             if not ln.startswith("calibration")]
    (dest / "project.toml").write_text("\n".join(lines) + "\n")
    # keep only the first strip's rows in the tables that list images
    for name in ("pos.csv", "observations_film.csv", "gcp_image_px.csv"):
        rows = (dest / name).read_text().splitlines()
        (dest / name).write_text("\n".join(r for r in rows if "s02_" not in r and "s03_" not in r) + "\n")
    return dest / "project.toml"


def _run(project: Path, *extra: str):
    return subprocess.run([sys.executable, "-m", "pipeline", "--json", "run", str(project), *extra], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_bad_scans_are_excluded_by_name_and_the_block_continues(sample_project, tmp_path):
    project = _copy_sample(sample_project, tmp_path / "s")
    scans = project.parent / "scans"
    # a truncated file, and a blank frame of the right size
    data = (scans / "s01_0001.tif").read_bytes()
    (scans / "s01_0001.tif").write_bytes(data[: len(data) // 3])
    with rasterio.open(scans / "s01_0002.tif", "r+") as ds:
        ds.write(np.full((ds.height, ds.width), 40, np.uint8), 1)
    p = _run(project, "--until", "adjustment")  # the products add nothing here
    assert p.returncode == 0, p.stderr[-2000:]
    stages = {s["stage"]: s["summary"] for s in json.loads(p.stdout)["stages"]}
    io = stages["inner_orientation"]
    assert io["n_ok"] == 5 and sorted(io["excluded"]) == ["s01_0001", "s01_0002"]
    assert "unreadable" in io["failed"]["s01_0001"] and "failed" in io["failed"]["s01_0002"]
    assert stages["import"]["unreadable_scans"].keys() == {"s01_0001"}
    # the console says so at the import, and why (not GDAL's "see previous exception")
    warned = [ln for ln in p.stderr.splitlines() if "WARNING pipeline.import" in ln]
    assert len(warned) == 1 and "s01_0001" in warned[0] and "truncated or damaged" in warned[0], p.stderr[-2000:]
    # the adjustment went on with the other scans' measurements
    adj = stages["adjustment"]
    assert adj["observations"]["scan_pixel_unused"] > 0 and adj["observations"]["scan_pixel_measurements"] > 0

    # the user can choose to stop instead: exit 1, the image named, the stage not written
    project.write_text(project.read_text() + "\n[inner_orientation]\non_failure = \"stop\"\n"
                       if "[inner_orientation]" not in project.read_text() else
                       project.read_text().replace("[inner_orientation]", "[inner_orientation]\non_failure = \"stop\""))
    p = _run(project, "--until", "inner_orientation")
    assert p.returncode == 1 and "s01_0001" in p.stderr and "on_failure" in p.stderr


@pytest.mark.slow
def test_manual_fiducials_override_detection(sample_project, tmp_path):
    project = _copy_sample(sample_project, tmp_path / "m")
    truth = (project.parent / "truth" / "truth_fiducials.csv").read_text().splitlines()
    header = [h for h in truth if not h.startswith("#")][0].split(",")
    rows = [dict(zip(header, r.split(","))) for r in truth if not r.startswith("#")][1:]
    manual = ["image,fiducial,col_px,row_px"]
    for r in rows:
        if r["image"] == "s01_0003":
            manual.append(f"s01_0003,{r['fiducial']},{float(r['col_px']) + 0.1},{float(r['row_px']) - 0.1}")
    (project.parent / "fiducials_manual.csv").write_text("\n".join(manual) + "\n")
    text = project.read_text().replace("[inputs]\n", "[inputs]\nfiducials = \"fiducials_manual.csv\"\n")
    project.write_text(text)
    p = _run(project, "--until", "inner_orientation")
    assert p.returncode == 0, p.stderr[-2000:]
    io = {s["stage"]: s["summary"] for s in json.loads(p.stdout)["stages"]}["inner_orientation"]
    assert io["images"]["s01_0003"]["source"] == "manual"
    assert io["images"]["s01_0004"]["source"] == "detection"
    # a constant 0.1 px offset of every mark leaves no residual: the fit is exact to the manual values
    assert io["images"]["s01_0003"]["rms_um"] < 0.05


def test_a_digital_frame_is_oriented_by_its_pixel_grid():
    """Issue 18: [camera] kind = "digital": the image corners on the sensor corners (pixel centres at integers),
    a downsampled copy with the pitch scaled, a turned image named."""
    from dataclasses import replace

    from adjustment.camera import Camera
    from pipeline.stages.inner_orientation import pixel_grid

    cam = Camera(name="sxb", focal_mm=123.94, format_mm=(53.148, 77.976), pixel_pitch_um=6.0, sensor_px=(8858, 12996))
    r = pixel_grid("a", 8858, 12996, cam)
    assert r["status"] == "ok" and r["io"].rms_um < 1e-9
    xy = r["io"].film_from_pixel(np.array([[0.0, 0.0], [4428.5, 6497.5], [8857.0, 12995.0]]))
    np.testing.assert_allclose(xy, [[-26.571, 38.985], [0.0, 0.0], [26.571, -38.985]], atol=1e-9)
    half = pixel_grid("b", 4429, 6498, cam)  # a half-size export: 12 um pixels
    np.testing.assert_allclose(half["io"].summary()["scale_x_um_per_px"], 12.0, rtol=1e-9)
    turned = pixel_grid("c", 12996, 8858, cam)
    assert turned["status"].startswith("failed:") and "rotated by 90 deg" in turned["status"]
    other = pixel_grid("d", 8000, 8000, replace(cam))
    assert other["status"].startswith("failed:") and "neither the sensor's" in other["status"]
