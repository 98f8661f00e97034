"""POS as users have it (issue 18): GNSS positions without attitudes or times, images without POS. Simulated
blocks with known truth: the approximate kappas from the tie points, the adjustment's approximations and POS
error model, the datum from the GNSS alone, the pre-screening of gross two-ray tie points, and the same
through the command line from a pos.csv with positions only."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from conftest import write_project

from adjustment.approximations import tie_point_kappas
from adjustment.block import GroundPoints, PosObservations
from adjustment.bundle import adjust
from adjustment.options import AdjustmentOptions
from adjustment.quality_prescreen import PRESCREEN_K, prescreen_two_ray_points
from pipeline.cli import main
from sample_data.block import BlockParams, simulate_block

P = BlockParams(seed=7, n_strips=3, images_per_strip=6, photo_scale=8000.0, forward_overlap=0.6, side_overlap=0.3,
                n_check=12, points_per_footprint=6, attitude_sigma_deg=2.0)
GNSS_SIGMA_M = 3.0


@pytest.fixture(scope="module")
def sim():
    return simulate_block(P)


def _gnss_only(block, sigma_m=GNSS_SIGMA_M, without=(), seed=1):
    """The block with consumer GNSS positions only (noise sigma_m), no attitudes, no times; `without`: images
    that get no POS row."""
    p = block.pos
    rng = np.random.default_rng(seed)
    keep = ~np.isin(np.asarray(p.image_index), list(without))
    m = int(keep.sum())
    xyz = p.antenna_xyz_m + rng.normal(0.0, sigma_m, p.antenna_xyz_m.shape)
    pos = PosObservations(image_index=p.image_index[keep], time_s=np.full(m, np.nan), strip=p.strip[keep],
                          antenna_xyz_m=xyz[keep], angles_rad=np.full((m, 3), np.nan),
                          sigma_xyz_m=np.full((m, 3), sigma_m), sigma_angles_rad=np.full((m, 3), np.nan),
                          convention=p.convention)
    return replace(block, pos=pos, meta={})


def _wrap_deg(a):
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


@pytest.mark.parametrize("mount_deg", [0.0, 90.0, 180.0])
def test_tie_point_kappas_recover_the_headings_of_both_flight_directions(sim, mount_deg):
    """Strips flown in alternating directions, the camera turned on its mount: every kappa from the tie points
    and the GNSS baselines (3 m noise), to a few degrees."""
    b = sim.block
    t = sim.truth
    turn = np.radians(mount_deg)
    # turning every camera about its axis turns its image coordinates the other way
    c, s_ = np.cos(turn), np.sin(turn)
    xy = b.observations.xy_film_mm @ np.array([[c, -s_], [s_, c]])
    rng = np.random.default_rng(3)
    C = t.centers_m + rng.normal(0.0, GNSS_SIGMA_M, t.centers_m.shape)
    cam = replace(b.camera, radial_k=(0.0, 0.0, 0.0), pp_mm=(0.0, 0.0))
    kappa, fig = tie_point_kappas(b.observations.image_index, b.observations.point_index, xy, cam, C,
                                  np.ones(len(b.image_ids), bool))
    err = _wrap_deg(np.degrees(kappa - (t.angles_rad[:, 2] + turn)))
    assert fig["components"] == 1 and np.all(np.isfinite(kappa))
    assert np.abs(err).max() < 4.0, err  # the random crab of the simulation is 2 deg, the GNSS 3 m over ~900 m
    assert abs(fig["flying_height_m"] - P.photo_scale * P.focal_mm * 1e-3) < 0.05 * P.photo_scale * P.focal_mm * 1e-3


def test_gnss_only_block_with_images_without_pos_converges_to_the_truth(sim):
    b = _gnss_only(sim.block, without=(4, 10))
    r = adjust(b, AdjustmentOptions())
    assert r.converged
    src = b.meta["approximations"]["sources"]
    assert src == {"pos + tie-point kappa": 16, "surveyed-point resection": 2}, src
    said = {d["kind"]: d for d in r.diagnosis}
    assert "IMU" in said["pos_model"]["parameters"][0]
    reasons = " ".join(d.get("reason", "") for d in r.diagnosis if d["kind"] == "pos_model")
    assert "no attitudes" in reasons and "no exposure times" in reasons
    assert not any(n.startswith(("imu_", "boresight")) for n in r.global_free_names)
    assert not any("drift" in n for n in r.global_free_names)
    dC = r.centers_m - sim.truth.centers_m
    dA = _wrap_deg(np.degrees(r.angles_rad - sim.truth.angles_rad))
    assert np.sqrt(np.mean(dC**2)) < 0.5 and np.abs(dA).max() < 0.05, (dC, dA)
    assert np.sqrt(np.mean(r.check_delta_m**2)) < 0.5


def test_without_ground_control_the_gnss_alone_holds_the_datum(sim):
    b = _gnss_only(sim.block, without=(4, 10))
    b = replace(b, ground=GroundPoints(point_index=np.zeros(0, int), xyz_m=np.zeros((0, 3)),
                                       sigma_xyz_m=np.zeros((0, 3)), is_check=np.zeros(0, bool)))
    r = adjust(b, AdjustmentOptions())
    assert r.converged
    assert b.meta["approximations"]["sources"] == {"pos + tie-point kappa": 16, "tie-point resection": 2}
    dC = r.centers_m - sim.truth.centers_m
    # the datum is the mean of 16 GNSS positions of 3 m: the block's shift within 3 sigma of that mean
    assert np.all(np.abs(dC.mean(axis=0)) < 3 * GNSS_SIGMA_M / np.sqrt(16)), dC.mean(axis=0)
    assert np.abs(dC - dC.mean(axis=0)).max() < 2.0


def test_prescreening_finds_the_gross_two_ray_point_and_nothing_else(sim):
    b = sim.block
    o = b.observations
    rays = np.bincount(o.point_index)
    two = np.flatnonzero(rays[o.point_index] == 2)
    assert two.size > 10
    row = int(two[0])
    xy = np.array(o.xy_film_mm, float)
    xy[row, 1] += 2.0  # 2 mm across the flight lines (along them it is parallax): a mismatch far away
    bad = replace(b, observations=replace(o, xy_film_mm=xy))
    pre = prescreen_two_ray_points(bad, AdjustmentOptions(covariance=False))
    assert pre is not None
    pid = o.point_index[row]
    assert set(pre.rows.tolist()) == set(np.flatnonzero(o.point_index == pid).tolist())
    assert pre.normalised.min() > PRESCREEN_K
    clean = prescreen_two_ray_points(b, AdjustmentOptions(covariance=False))
    assert clean is not None and len(clean.rows) == 0


def test_a_pos_file_with_positions_only_goes_through_the_cli(tmp_path, sim, capsys):
    project = write_project(tmp_path / "p", sim)
    d = project.parent
    lines = (d / "pos.csv").read_text().splitlines()
    head = lines[0].split(",")
    keep = [k for k, c in enumerate(head) if c in ("image", "x_m", "y_m", "z_m")]
    rows = [",".join(r.split(",")[k] for k in keep) for r in lines]
    rows = rows[:5] + rows[6:]  # one image without a POS row
    (d / "pos.csv").write_text("\n".join(rows) + "\n")
    (d / "project.toml").write_text((d / "project.toml").read_text() + "default_sigma_xyz_m = 0.5\n")
    code = main(["-q", "run", str(project)])
    err = capsys.readouterr().err
    assert code == 0, err
    imp = json.loads((d / "work" / "import" / "summary.json").read_text())
    assert imp["pos"]["attitudes"] is False and imp["pos"]["times"] is False
    assert imp["pos"]["images_without_pos"] == [sim.block.image_ids[4]]
    s = json.loads((d / "work" / "adjustment" / "summary.json").read_text())
    assert s["converged"] and s["approximations"]["sources"]["pos + tie-point kappa"] == len(sim.block.image_ids) - 1
    dg = json.loads((d / "work" / "dg" / "summary.json").read_text())
    assert "no attitudes" in dg["note"]
    ori = [r.split(",") for r in (d / "work" / "adjustment" / "orientations.csv").read_text().splitlines()
           if not r.startswith("#")]
    k = ori[0].index("kappa_deg")
    kappa = {r[0]: float(r[k]) for r in ori[1:]}
    err_k = _wrap_deg([kappa[im] for im in sim.block.image_ids] - np.degrees(sim.truth.angles_rad[:, 2]))
    assert np.abs(err_k).max() < 0.05, err_k
