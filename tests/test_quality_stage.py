"""The adjustment stage's quality-control outputs: rejected.csv, reliability.csv and the summary's "quality"
section, on a small simulated film-mm project with two blunders; the QC options come from the project file."""

from __future__ import annotations

import csv
import json
from dataclasses import replace

import numpy as np

from pipeline.cli import main


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _blundered(sim):
    """The small block with one image point off by 60 um (10 sigma) and one GNSS position off by 1 m."""
    b = sim.block
    obs = b.observations
    counts = np.bincount(obs.point_index)
    tie = [k for k in range(len(obs)) if b.point_ids[obs.point_index[k]].startswith("T")
           and counts[obs.point_index[k]] >= 4]
    k = tie[len(tie) // 2]
    xy = obs.xy_film_mm.copy()
    xy[k] += (0.036, -0.048)
    ant = b.pos.antenna_xyz_m.copy()
    ant[5] += (0.6, 0.0, -0.8)
    bad = replace(b, observations=replace(obs, xy_film_mm=xy), pos=replace(b.pos, antenna_xyz_m=ant))
    return replace(sim, block=bad), k


def test_stage_writes_the_rejections_reliability_and_variance_components(tmp_path, small_sim):
    from conftest import write_project

    sim, k = _blundered(small_sim)
    project = write_project(tmp_path / "p", sim)
    assert main(["-q", "run", str(project)]) == 0
    out = tmp_path / "p" / "work" / "adjustment"
    b = sim.block
    rej = _rows(out / "rejected.csv")
    label = f"{b.point_ids[b.observations.point_index[k]]} @ {b.image_ids[b.observations.image_index[k]]}"
    got = {(r["group"], r["observation"]) for r in rej}
    assert ("image", label) in got and ("gnss", b.image_ids[5]) in got, got
    for r in rej:
        assert r["reason"] and r["unit"] and r["w_at_rejection"] and float(r["v_final"]) == float(r["v_final"])
    # the rejected image point stays in residuals.csv with its residual
    res = {(r["point"], r["image"]): r for r in _rows(out / "residuals.csv")}
    r = res[tuple(label.split(" @ "))]
    v = np.array([float(r["vx_um"]), float(r["vy_um"])])
    along = -v @ np.array([36.0, -48.0]) / 60.0  # the predicted residual shows the 60 um blunder (sign: v = -b)
    assert 36.0 < along < 84.0, v
    # reliability.csv: one row per coordinate of every image point, GNSS, IMU and ground point
    rel = _rows(out / "reliability.csv")
    n_expected = 2 * len(b.observations) + 6 * len(b.pos.image_index) + 3 * len(b.ground.point_index)
    assert len([r for r in rel if r["group"] != "prior"]) == n_expected
    used = [r for r in rel if r["status"] == "used" and r["group"] == "image"]
    red = np.array([float(r["redundancy"]) for r in used])
    assert np.all((red > -1e-9) & (red < 1 + 1e-9))
    assert {r["status"] for r in rel if r["group"] == "gcp"} >= {"used", "check point"}
    s = json.loads((out / "summary.json").read_text())
    q = s["quality"]
    assert q["groups"]["image"]["n_rejected"] >= 1 and q["groups"]["gnss"]["n_rejected"] == 1
    assert {v["group"] for v in q["variance_components"]} == {"image", "image control", "gnss", "imu", "gcp"}
    assert "inner_orientation" in q["fiducials"]
    assert abs(q["redundancy_sum"] - s["redundancy"]) < 1e-6
    for key in ("sigma0_um", "check_rmse_xy_m", "parameters", "observations"):  # the stage's own keys stay
        assert key in s


def test_quality_options_come_from_the_project_file(tmp_path, small_sim):
    from conftest import write_project

    sim, _ = _blundered(small_sim)
    project = write_project(tmp_path / "p", sim, extra="[adjustment]\nsnooping = false\nvce = false\n"
                                                      "snooping_alpha = 0.01\n")
    assert main(["-q", "run", str(project)]) == 0
    out = tmp_path / "p" / "work" / "adjustment"
    assert _rows(out / "rejected.csv") == []
    q = json.loads((out / "summary.json").read_text())["quality"]
    assert q["settings"]["snooping"] is False and q["settings"]["vce"] is False and q["settings"]["alpha"] == 0.01
    # without snooping the blundered GNSS position still shows in reliability.csv: its w fails
    rel = [r for r in _rows(out / "reliability.csv") if r["group"] == "gnss" and r["image"] == sim.block.image_ids[5]]
    assert max(abs(float(r["w"])) for r in rel) > q["critical_w"]
    (tmp_path / "p" / "project.toml").write_text(project.read_text().replace("snooping_alpha", "snoping_alpha"))
    assert main(["-q", "run", str(project)]) == 2  # a typo is an error that lists the known options
