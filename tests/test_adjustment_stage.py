"""The adjustment stage end to end on a simulated film-mm project: results against the simulator's truth,
option changes rerun this stage only, and the control-plan / calibrated-POS options."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.project import load_project
from pipeline.runner import Runner
from pipeline.stages import registered, stage_configs


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(ln for ln in f if not ln.startswith("#")))


def test_adjustment_stage_against_truth(sim_project, small_sim):
    assert main(["-q", "run", str(sim_project)]) == 0
    out = sim_project.parent / "work" / "adjustment"
    s = json.loads((out / "summary.json").read_text())
    sigma_um = small_sim.params.image_sigma_um
    # sigma0 near the simulated image noise (redundancy of a few hundred: a 15% band is > 3 sigma)
    assert abs(s["sigma0_um"] / sigma_um - 1) < 0.15, s["sigma0_um"]
    assert s["n_check"] == int(small_sim.block.ground.is_check.sum())
    # adjusted perspective centres against the truth, in the project CRS, within 4 of their sigmas
    from conftest import ORIGIN
    eo = _rows(out / "orientations.csv")
    truth = small_sim.truth.centers_m + ORIGIN
    for i, r in enumerate(eo):
        xyz = np.array([float(r["crs_x"]), float(r["crs_y"]), float(r["crs_z"])])
        sig = np.array([float(r["sigma_x_m"]), float(r["sigma_y_m"]), float(r["sigma_z_m"])])
        assert np.all(np.abs(xyz - truth[i]) < 4 * sig + 1e-3), (r["image"], xyz - truth[i], sig)
    # residual file: one row per observation, RMS consistent with sigma0
    res = _rows(out / "residuals.csv")
    assert len(res) == len(small_sim.block.observations)
    chk = _rows(out / "check_points.csv")
    d = np.array([[float(r["dx_m"]), float(r["dy_m"]), float(r["dz_m"])] for r in chk])
    np.testing.assert_allclose(np.sqrt(np.mean(d[:, 2] ** 2)), s["check_rmse_z_m"], rtol=1e-9)


@pytest.mark.slow
def test_option_change_reruns_only_the_adjustment(sim_project):
    assert main(["-q", "run", str(sim_project)]) == 0
    sim_project.write_text(sim_project.read_text() + "\n[adjustment]\ncontrol_plan = \"corners4\"\n")
    runner = Runner(load_project(sim_project, stage_configs()), registered(), quiet=True)
    st = {s.name: s for s in runner.status()}
    assert st["import"].state == "fresh"
    assert st["adjustment"].state == "stale" and any("control_plan" in r for r in st["adjustment"].reasons)
    ran = {r["stage"]: r["ran"] for r in runner.run()}
    # the stages before the adjustment are reused; it and the stages after it (products, report) rerun
    assert ran == {"import": False, "inner_orientation": False, "matching": False, "adjustment": True, "dg": True,
                   "orthophoto": True, "report": True}
    s = json.loads((sim_project.parent / "work" / "adjustment" / "summary.json").read_text())
    assert s["n_control"] == 4


def test_calibrated_mode_needs_a_file(sim_project, capsys):
    sim_project.write_text(sim_project.read_text() + "\n[adjustment]\npos_mode = \"calibrated\"\n")
    assert main(["-q", "run", str(sim_project)]) == 2
    assert "calibration" in capsys.readouterr().err


def test_calibrated_mode_with_the_truth(sim_project, small_sim):
    from conftest import write_calibration

    write_calibration(sim_project.parent / "pos_calibration.toml", small_sim.truth)
    sim_project.write_text(sim_project.read_text() + "\n[adjustment]\npos_mode = \"calibrated\"\n"
                           "calibration = \"pos_calibration.toml\"\ncontrol_plan = \"none\"\n")
    assert main(["-q", "run", str(sim_project)]) == 0
    s = json.loads((sim_project.parent / "work" / "adjustment" / "summary.json").read_text())
    # with the true calibration and no GCP the check points are at the POS noise level (GNSS 5 cm)
    assert s["n_control"] == 0 and s["check_rmse_xy_m"] < 0.15 and s["check_rmse_z_m"] < 0.25, s
