"""The control-plan experiment (the seed's Table 2 on the user's block) on a simulated Test 1 block."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from sample_data.block import TEST1, simulate_block

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_control_plans_reproduce_the_seed_pattern(tmp_path):
    from conftest import write_calibration, write_project

    # the seed's Test 1 layout with an uncalibrated GNSS datum offset of metres, as in its Table 2; the
    # GNSS shift and drift self-calibrated per block (seed eq. 7 as a block invariant), the IMU's per strip
    sim = simulate_block(replace(TEST1, seed=3, gnss_block_shift_m=(0.6, -0.5, 3.0), gnss_shift_sigma_m=0.03,
                                 gnss_drift_sigma_m_s=2e-4, n_check=40))
    project = write_project(tmp_path / "t1", sim, extra=f"[adjustment]\ncalibration = \"pos_calibration.toml\"\n"
                                                        f"lever_arm_m = {list(map(float, sim.truth.lever_arm_m))}\n"
                                                        f"gnss_shift = \"block\"\ngnss_drift = \"block\"\n")
    write_calibration(tmp_path / "t1" / "pos_calibration.toml", sim.truth)
    p = subprocess.run([sys.executable, "-m", "pipeline", "--json", "experiment", "control-plans", str(project)],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    out = json.loads(p.stdout)
    table = {(r["gcps"], r["pos"]): r for r in out["table"]}
    # the seed's rows and columns
    assert set(table) == {(n, m) for n in (4, 2, 1, 0) for m in ("calibrated", "uncalibrated")}
    for r in out["table"]:
        for c in ("sigma0_um", "n_check", "check_max_xy_m", "check_max_z_m", "check_rmse_xy_m", "check_rmse_z_m",
                  "theoretical_xy_m", "theoretical_z_m"):
            assert r[c] is not None, (r["gcps"], r["pos"], c)
    # with GCPs, uncalibrated POS + self-calibration shows "no essential difference" from the calibrated POS:
    # the same order (it estimates the boresight, shifts and drifts, so its theoretical accuracy is somewhat
    # lower), against a factor of tens without GCPs
    for n in (4, 2, 1):
        cal, unc = table[(n, "calibrated")], table[(n, "uncalibrated")]
        for c in ("check_rmse_xy_m", "check_rmse_z_m"):
            assert unc[c] <= 2.0 * cal[c] + 0.01, (n, c, unc[c], cal[c])
    # without GCPs the uncalibrated height error is clearly larger (the GNSS datum offset stays in it)
    assert table[(0, "uncalibrated")]["check_rmse_z_m"] > 3 * table[(0, "calibrated")]["check_rmse_z_m"]
    # the table says what each run constrained: without GCPs the block GNSS shift has no datum and is fixed,
    # which the check points show; with it removed the block's shape is as good as with control
    null0 = {c["combination"] for c in table[(0, "uncalibrated")]["constrained"] if c["kind"] == "not estimable"}
    assert {"GNSS X shift (block)", "GNSS Y shift (block)", "GNSS Z shift (block)"} <= null0
    assert not any(c["combination"].startswith("GNSS") and c["kind"] == "not estimable"
                   for c in table[(4, "uncalibrated")]["constrained"])
    dr = table[(0, "uncalibrated")]["check_datum_removed"]
    assert dr is not None and dr["check_rmse_z_m"] < 0.5 * table[(0, "uncalibrated")]["check_rmse_z_m"]
    folder = Path(out["folder"])
    text = (folder / "table.txt").read_text()
    assert "fixed (not estimable): " in text and "GNSS Z shift (block)" in text
    assert "with the undetermined datum removed" in text
    assert (folder / "table.txt").is_file() and (folder / "tolerances.toml").is_file()
    assert len(out["recommendation"]) == 2
    # the experiment runs the stage's adjustment: with the stage set to one of its plans the stage's sigma0 is
    # the experiment's (QC included), and the report of that run holds the experiment's table
    project.write_text(project.read_text().replace("[adjustment]\n", "[adjustment]\ncontrol_plan = \"corners4\"\n"))
    p = subprocess.run([sys.executable, "-m", "pipeline", "--json", "run", str(project)], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    work = Path(json.loads(p.stdout)["work_dir"])
    stage = json.loads((work / "adjustment" / "summary.json").read_text())
    assert stage["sigma0_um"] == pytest.approx(table[(4, "uncalibrated")]["sigma0_um"], rel=1e-6)
    assert stage["check_rmse_z_m"] == pytest.approx(table[(4, "uncalibrated")]["check_rmse_z_m"], rel=1e-6)
    report = (work / "report" / "report.html").read_text()
    assert "<h2>Control-plan experiment</h2>" in report
    assert report.count("<td>corners4</td>") == 2 and report.count("<td>none</td>") == 2
