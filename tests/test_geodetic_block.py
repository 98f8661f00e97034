"""Issue 7 end to end: the TEST2 block (9 x 20 images, 1:32,000, ~58 x 47 km) placed on the earth, exported as
a GNSS/IMU system and a ground survey deliver it (lat/lon/h + roll/pitch/heading, or UTM + grid angles; UTM
GCPs with orthometric heights), imported by the pipeline and adjusted; the truth carried into the import's
frame through geodetic coordinates."""

from __future__ import annotations

import math

import numpy as np
import pyproj
import pytest

from adjustment.frames import LocalFrame
from adjustment.options import AdjustmentOptions
from adjustment.rotation import rotation_from_angles
from sample_data.block import TEST2, simulate_block
from sample_data.geodetic import (EarthPlacement, MapFrame, compare_frames, export_block, import_project,
                                  transfer_angles, transfer_points, write_geodetic_project)

PLACEMENT = EarthPlacement()
# exported coordinates carry full float precision; 1 mm and 1e-7 rad are the brief's bounds
TOL_M = 1e-3
TOL_RAD = 1e-7
EARTH_RADIUS_M = 6371e3


@pytest.fixture(scope="module")
def sim():
    return simulate_block(TEST2)


def _angle_diff(a, b) -> np.ndarray:
    return np.abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b)))))


def _ground_order(block, sim) -> list[int]:
    """Rows of the imported block's ground points in the order of the simulator's."""
    rows = {block.point_ids[p]: k for k, p in enumerate(block.ground.point_index)}
    return [rows[sim.block.point_ids[p]] for p in sim.block.ground.point_index]


def _enu_from_ecef(lat, lon) -> np.ndarray:
    sp, cp, sl, cl = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return np.array([[-sl, cl, 0.0], [-sp * cl, -sp * sl, cp], [cp * cl, cp * sl, sp]])


def test_placement_is_off_the_central_meridian_and_gcps_match_pyproj(sim):
    """The block sits where grid convergence and map scale matter, and the exported GCPs equal an independent
    pyproj computation (sim ENU -> ECEF -> UTM zone 32 / ellipsoidal h) with H = h - N."""
    exp = export_block(sim, PLACEMENT)
    xyz_utm = np.array([r[1:4] for r in exp.gcp_rows], float)
    # independent path: pyproj's geodetic <-> ECEF (EPSG:4979 / 4978) and UTM, our own ENU rotation
    to_ecef = pyproj.Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    from_ecef = pyproj.Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True)
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", PLACEMENT.crs, always_xy=True)
    o = np.array(to_ecef.transform(PLACEMENT.lon0_deg, PLACEMENT.lat0_deg, PLACEMENT.h0_m))
    R = _enu_from_ecef(math.radians(PLACEMENT.lat0_deg), math.radians(PLACEMENT.lon0_deg))
    ecef = o + sim.block.ground.xyz_m @ R
    lon, lat, h = from_ecef.transform(ecef[:, 0], ecef[:, 1], ecef[:, 2])
    x, y = to_utm.transform(lon, lat)
    np.testing.assert_allclose(xyz_utm, np.column_stack([x, y, np.asarray(h) - PLACEMENT.geoid_undulation_m]),
                               rtol=0, atol=TOL_M)
    # 1.2-1.9 deg east of the central meridian at 42 N: convergence ~1 deg, scale factor clearly not 1
    f = pyproj.Proj(PLACEMENT.crs).get_factors(float(np.mean(lon)), float(np.mean(lat)))
    assert 0.5 < f.meridian_convergence < 2.0
    assert abs(f.meridional_scale - 1.0) > 1e-4
    # the ~50 km extent the check is about
    span = np.ptp(sim.truth.centers_m[:, :2], axis=0)
    assert span.min() > 29e3 and span.max() > 50e3


@pytest.mark.parametrize("pos_format", ["geodetic", "projected"])
def test_topocentric_import_equals_truth_in_its_frame(sim, tmp_path, pos_format):
    """Imported POS and GCP coordinates equal the simulator's carried into the import's frame (1 mm); imported
    attitudes equal the simulator's IMU attitudes turned into that frame (1e-7 rad)."""
    block, frame_json = import_project(write_geodetic_project(tmp_path / pos_format, sim, PLACEMENT,
                                                              pos_format=pos_format))
    assert frame_json["kind"] == "topocentric" and frame_json["geoid"] == "constant N = 47.3 m"
    src, dst = PLACEMENT.sim_frame(), LocalFrame.from_dict(frame_json["local_frame"])
    # the import's origin is the block centre, ~30 km from the simulator's origin (its south-west corner)
    centre = transfer_points(dst, src, np.zeros(3))
    assert np.hypot(*centre[:2]) > 20e3
    assert np.abs(block.pos.antenna_xyz_m[:, :2]).max() < 35e3
    sp = sim.block.pos
    assert block.image_ids == sim.block.image_ids
    np.testing.assert_array_equal(block.pos.strip, sp.strip + 1)
    np.testing.assert_allclose(block.pos.antenna_xyz_m, transfer_points(src, dst, sp.antenna_xyz_m), rtol=0,
                               atol=TOL_M)
    assert _angle_diff(block.pos.angles_rad, transfer_angles(src, dst, sp.angles_rad)).max() < TOL_RAD
    # the curvature between the two frames is real: the attitudes differ by milliradians, not by nothing
    assert _angle_diff(block.pos.angles_rad, sp.angles_rad)[:, :2].max() > 2e-3
    g = sim.block.ground
    order = _ground_order(block, sim)
    np.testing.assert_allclose(block.ground.xyz_m[order], transfer_points(src, dst, g.xyz_m), rtol=0, atol=TOL_M)
    np.testing.assert_array_equal(block.ground.is_check[order], g.is_check)
    np.testing.assert_allclose(block.observations.xy_film_mm, sim.block.observations.xy_film_mm, atol=1e-12)


def test_naive_projected_import_is_the_map_plane(sim, tmp_path):
    """The naive import keeps the map plane and the heights as written: its GCPs are the truth's UTM x/y minus
    the origin with orthometric z, its POS z ellipsoidal, its attitudes the grid angles."""
    block, frame_json = import_project(write_geodetic_project(tmp_path / "naive", sim, PLACEMENT,
                                                              pos_format="projected", local_frame="projected",
                                                              apply_geoid=False))
    assert frame_json["kind"] == "projected" and frame_json["geoid"].startswith("none")
    src = PLACEMENT.sim_frame()
    origin = np.asarray(frame_json["origin_m"], float)
    ground_map = MapFrame(src, origin, PLACEMENT.geoid_undulation_m)
    g = sim.block.ground
    order = _ground_order(block, sim)
    np.testing.assert_allclose(block.ground.xyz_m[order], ground_map.map_from_sim(src, g.xyz_m), rtol=0,
                               atol=TOL_M)
    np.testing.assert_allclose(ground_map.sim_from_map(src, block.ground.xyz_m[order]), g.xyz_m, rtol=0,
                               atol=TOL_M)
    sp = sim.block.pos
    pos_map = MapFrame(src, origin, 0.0)  # GNSS heights are ellipsoidal
    np.testing.assert_allclose(block.pos.antenna_xyz_m, pos_map.map_from_sim(src, sp.antenna_xyz_m), rtol=0,
                               atol=TOL_M)
    lat, lon, _ = src.geodetic_from_local(sp.antenna_xyz_m)
    grid = np.column_stack(src.grid_from_local_angles(lat, lon, *sp.angles_rad.T))
    assert _angle_diff(block.pos.angles_rad, grid).max() < TOL_RAD
    # the grid kappa differs from the simulator's by about the meridian convergence (~1 deg)
    dk = _angle_diff(block.pos.angles_rad[:, 2], sp.angles_rad[:, 2])
    assert 0.5 * math.pi / 180 < np.median(dk) < 2.0 * math.pi / 180
    R = rotation_from_angles(*block.pos.angles_rad.T)
    assert np.all(R[:, 2, 2] > 0.99)  # still near-nadir cameras


# ------------------------------------------------------------------------------------------- adjustment


@pytest.fixture(scope="module")
def runs(sim, tmp_path_factory):
    """Flat, topocentric and naive projected adjustments of TEST2: POS uncalibrated (lever arm known; boresight
    and per-strip GNSS/IMU shifts and drifts self-calibrated), 4 corner GCPs (seed Table 2)."""
    options = AdjustmentOptions(control_plan="corners4", lever_arm_m=tuple(float(v) for v in sim.truth.lever_arm_m))
    return compare_frames(sim, tmp_path_factory.mktemp("frames"), options, PLACEMENT)


@pytest.mark.slow
def test_topocentric_adjustment_equals_the_flat_one(runs):
    """The earth-placed block imported into the topocentric frame is the flat block up to a rigid motion: its
    check-point RMSE against the truth (carried back through geodetic coordinates) and its reported RMSE
    equal the flat run's within 5 %."""
    flat, topo = runs["flat"], runs["topocentric"]
    assert topo.check_ids == flat.check_ids and len(flat.check_ids) >= 25
    assert flat.summary["n_control"] == topo.summary["n_control"] == 4
    np.testing.assert_allclose(topo.rmse_m, flat.rmse_m, rtol=0.05)
    for k in ("x", "y", "z"):
        assert topo.summary[f"check_rmse_{k}_m"] == pytest.approx(flat.summary[f"check_rmse_{k}_m"], rel=0.05)
    assert topo.summary["sigma0_um"] == pytest.approx(flat.summary["sigma0_um"], rel=0.01)
    # and the flat run is at noise level: within its own expected check-point accuracy (seed eqs. 9-10)
    for k in ("x", "y", "z"):
        assert flat.summary[f"check_rmse_{k}_m"] < 1.5 * flat.summary[f"check_expected_{k}_m"]


def test_naive_projected_adjustment_is_clearly_worse(runs, sim):
    """The map plane with heights as is bends the block: a straight ray in the map frame is a curve, by up to
    the earth-curvature sagitta W^2 / 8R over the block's short side W (43 m for TEST2). With four corner
    GCPs and the GNSS heights pulling, a large part of it stays in the check-point heights: at least 10 % of
    the sagitta, and at least 5 times the expected (noise-level) height accuracy of the flat run."""
    flat, naive = runs["flat"], runs["projected"]
    assert naive.check_ids == flat.check_ids
    x0, y0, x1, y1 = sim.extent_m
    sagitta_m = min(x1 - x0, y1 - y0) ** 2 / (8.0 * EARTH_RADIUS_M)
    margin_m = max(0.1 * sagitta_m, 5.0 * flat.summary["check_expected_z_m"])
    assert naive.rmse_m[2] > margin_m, (naive.rmse_m, margin_m)
    assert naive.summary["check_rmse_z_m"] > margin_m
    # the heights, not the planimetry, carry it; the constant 47.3 m datum offset between GNSS and GCP
    # heights is absorbed by the per-strip GNSS shifts and is not the cause
    assert naive.rmse_xy_m < 3.0 * flat.rmse_xy_m
    assert naive.summary["sigma0_um"] > flat.summary["sigma0_um"]


def test_radial_self_calibration_absorbs_the_curvature(runs, sim, tmp_path):
    """Why the naive error needs a frame and not only more parameters to explain it: in the map plane the earth
    curvature moves every image point towards the nadir by dr = r^3 H / (2 R f^2) (H the flying height above
    the ground, R the earth radius), which is Brown's radial k1 term. Self-calibrating Brown's APs, the naive
    run's radial curve minus the flat run's equals dr within 20 % of its value at the edge of the measured
    format, and the naive height error collapses. (Control fixed: the weighted-GCP adjustment with APs does
    not converge yet.) The weakly determined POS combinations are estimated as they are: the map plane bends
    the block by tens of metres, far beyond the nominal sizes that the default priors along them assume, and
    they must be free to take up what the radial terms do not."""
    options = AdjustmentOptions(control_plan="corners4", gcp_mode="fixed", additional_parameters=("brown",),
                                lever_arm_m=tuple(float(v) for v in sim.truth.lever_arm_m),
                                weak_parameters="estimate")
    ap = compare_frames(sim, tmp_path, options, PLACEMENT, runs=("flat", "projected"))
    p = sim.params
    s_mm = 0.5 * p.format_mm  # Brown's normalising length (adjustment/additional.py)
    rho = np.linspace(0.2, (0.5 * p.format_mm - p.frame_margin_mm) / s_mm, 30)

    def radial_um(run):
        k = [run.summary["parameters"][f"brown_k{i}_um"]["value"] for i in (1, 2, 3)]
        return k[0] * rho**3 + k[1] * rho**5 + k[2] * rho**7

    frame = PLACEMENT.sim_frame()
    m, n = frame.ellipsoid.radii_m(frame.lat0_rad)
    radius_m = math.sqrt(float(m) * float(n))
    flying_height_m = p.focal_mm * 1e-3 * p.photo_scale
    expected_um = -1e3 * (rho * s_mm) ** 3 * flying_height_m / (2.0 * radius_m * p.focal_mm**2)  # towards nadir
    fitted_um = radial_um(ap["projected"]) - radial_um(ap["flat"])
    assert np.abs(fitted_um - expected_um).max() < 0.2 * abs(expected_um[-1]), (fitted_um, expected_um)
    assert ap["projected"].rmse_m[2] < 0.2 * runs["projected"].rmse_m[2]
