"""Geodetic observations between object points (slope distances, horizontal distances, height differences):
the models against finite differences and pyproj, their weight in the adjustment (no effect at a huge sigma),
the scale they give a block without ground control, their quality control (residuals, redundancy, data
snooping) and the geodetic.csv input through the pipeline."""

from __future__ import annotations

import csv
import json
from dataclasses import replace

import numpy as np
import pyproj
import pytest

from adjustment.bundle import AdjustmentOptions, adjust
from adjustment.frames import LocalFrame
from adjustment.geodetic import GeodeticObservations, geodetic_model
from adjustment.quality import adjust_with_quality
from pipeline.cli import main
from pipeline.errors import InputError
from pipeline.readers import read_geodetic
from sample_data.block import TEST1, simulate_block

KINDS = np.array(["slope_distance", "horizontal_distance", "height_difference"], dtype=object)


# ------------------------------------------------------------------------------------------------ models
@pytest.mark.parametrize("with_frame", [False, True])
def test_jacobians_match_finite_differences(with_frame):
    frame = LocalFrame.from_origin_deg("EPSG:32632", 47.0, 9.0, 400.0) if with_frame else None
    rng = np.random.default_rng(1)
    XA = rng.uniform(-8000, 8000, (3, 3)) * [1, 1, 0.05]
    XB = XA + rng.uniform(-900, 900, (3, 3)) * [1, 1, 0.1]
    _, ja, jb = geodetic_model(KINDS, XA, XB, frame)
    h = 1e-3
    for c in range(3):
        e = np.zeros(3)
        e[c] = h
        num_b = (geodetic_model(KINDS, XA, XB + e, frame)[0] - geodetic_model(KINDS, XA, XB - e, frame)[0]) / (2 * h)
        num_a = (geodetic_model(KINDS, XA + e, XB, frame)[0] - geodetic_model(KINDS, XA - e, XB, frame)[0]) / (2 * h)
        # the normal is held constant in the Jacobian: its turn over 1 km changes a derivative by < 2e-4
        np.testing.assert_allclose(jb[:, c], num_b, atol=2e-4)
        np.testing.assert_allclose(ja[:, c], num_a, atol=2e-4)


def test_heights_and_horizontal_distances_follow_the_ellipsoid():
    """Against pyproj: points at one ellipsoidal height 10 km from the frame origin have no height difference
    (the flat Z differs by centimetres there), and their horizontal distance is the geodesic distance scaled to
    their height."""
    frame = LocalFrame.from_origin_deg("EPSG:32632", 47.0, 9.0, 0.0)
    geod = pyproj.Geod(ellps="WGS84")
    lon_a, lat_a, _ = geod.fwd(9.0, 47.0, 60.0, 10_000.0)
    lon_b, lat_b, _ = geod.fwd(lon_a, lat_a, 150.0, 1_500.0)
    h = 350.0
    XA = frame.local_from_geodetic(np.radians(lat_a), np.radians(lon_a), h)[None]
    XB = frame.local_from_geodetic(np.radians(lat_b), np.radians(lon_b), h)[None]
    assert abs(XB[0, 2] - XA[0, 2]) > 0.1  # the tangent plane falls away from the ellipsoid
    pred, _, _ = geodetic_model(KINDS[1:], np.repeat(XA, 2, 0), np.repeat(XB, 2, 0), frame)
    assert abs(pred[1]) < 1e-6
    _, _, s = geod.inv(lon_a, lat_a, lon_b, lat_b)
    M, N = frame.ellipsoid.radii_m(np.radians(0.5 * (lat_a + lat_b)))
    az = np.radians(150.0)
    r = 1.0 / (np.cos(az) ** 2 / M + np.sin(az) ** 2 / N)  # radius of curvature along the line
    chord = 2 * (r + h) * np.sin(s / (2 * r))  # the straight line between the points, at their height
    assert abs(pred[0] - chord) < 2e-3, pred[0] - chord


# ------------------------------------------------------------------------------------------------ block
@pytest.fixture(scope="module")
def sim():
    s = simulate_block(TEST1)
    g = s.block.ground
    return replace(s, block=replace(s.block, ground=replace(g, is_check=np.zeros(len(g.is_check), bool))))


def _tie_pairs(sim, n_dirs=4):
    """Pairs of tie points (not surveyed) across the block in n_dirs directions, far apart."""
    T = sim.truth.points_m
    b = sim.block
    tie = np.setdiff1d(np.arange(len(b.point_ids)), np.asarray(b.ground.point_index))
    rays = np.bincount(b.observations.point_index, minlength=len(b.point_ids))
    tie = tie[(rays[tie] >= 3) & np.all(np.isfinite(T[tie]), axis=1)]
    c = T[tie, :2].mean(0)
    ang = np.arctan2(T[tie, 1] - c[1], T[tie, 0] - c[0])
    rad = np.linalg.norm(T[tie, :2] - c, axis=1)
    out = []
    for a0 in np.linspace(0, np.pi, n_dirs, endpoint=False):
        score = lambda a: np.abs(np.angle(np.exp(1j * (ang - a)))) - 0.5 * rad / rad.max()  # noqa: E731
        out.append((tie[np.argmin(score(a0))], tie[np.argmin(score(a0 + np.pi))]))
    return np.array(out)


def _observations(sim, pairs, kinds, sigma_m, seed=3, noise=True):
    T = sim.truth.points_m
    a, b = pairs[:, 0], pairs[:, 1]
    truth, _, _ = geodetic_model(kinds, T[a], T[b])
    rng = np.random.default_rng(seed)
    err = rng.normal(0, sigma_m, a.size) if noise else 0.0
    return GeodeticObservations(kind=kinds, point_a=a, point_b=b, value_m=truth + err,
                                sigma_m=np.full(a.size, sigma_m))


def _with_scale_error(sim, drift_m_s):
    """GNSS positions with a drift along X that alternates with the flight direction: a scale error of the
    trajectory that tie points cannot see and minimal constraints cannot fix without ground control."""
    pos = sim.block.pos
    ant = np.array(pos.antenna_xyz_m, float)
    for s in np.unique(pos.strip):
        r = np.flatnonzero(pos.strip == s)
        C = sim.truth.centers_m[pos.image_index[r]]
        sign = np.sign(C[-1, 0] - C[0, 0])
        ant[r, 0] += sign * drift_m_s * (pos.time_s[r] - pos.time_s[r].mean())
    return replace(sim.block, pos=replace(pos, antenna_xyz_m=ant))


def _scale_ppm(res, sim):
    """Scale of the adjusted check points against the truth (least squares about their centroids), ppm."""
    ids = [res.point_ids.index(i) for i in res.check_ids]
    A = res.points_m[ids, :2] - res.points_m[ids, :2].mean(0)
    B = sim.truth.points_m[ids, :2] - sim.truth.points_m[ids, :2].mean(0)
    return (np.sum(A * B) / np.sum(B * B) - 1.0) * 1e6


def test_a_geodetic_observation_of_huge_sigma_changes_nothing(sim):
    """The links of the points to their copies among the globals leave the adjustment as it was."""
    lever = tuple(sim.truth.lever_arm_m)
    opts = AdjustmentOptions(control_plan="corners4", lever_arm_m=lever)
    pairs = _tie_pairs(sim, 2)
    geo = _observations(sim, pairs, KINDS[[0, 2]], 1e4, noise=False)
    r0 = adjust(sim.block, opts)
    r1 = adjust(replace(sim.block, geodetic=geo), opts)
    assert r1.geodetic_status == ["used", "used"]
    # the same weighted sum of squares (two more observations of no weight: the redundancy is 2 larger)
    assert abs(r1.sigma0**2 * r1.redundancy / (r0.sigma0**2 * r0.redundancy) - 1) < 1e-6
    ok = np.all(np.isfinite(r0.points_m), axis=1)
    np.testing.assert_allclose(r1.points_m[ok], r0.points_m[ok], atol=1e-5)
    np.testing.assert_allclose(r1.sigma_points_m[ok], r0.sigma_points_m[ok], rtol=1e-3, atol=1e-6)
    assert r1.redundancy == r0.redundancy + 2
    assert not any(n.startswith("geodetic_point") for n in r1.summary()["parameters"])


def test_distances_give_a_block_without_control_its_scale(sim):
    """0 GCPs, GNSS trajectory with a 33 ppm scale error: the adjustment cannot see it (the scale is a weak
    combination of alternating drifts held by its prior); four 1 cm distances across the block remove it and
    make that combination estimable."""
    lever = tuple(sim.truth.lever_arm_m)
    block = _with_scale_error(sim, 0.002)
    opts = AdjustmentOptions(control_plan="none", lever_arm_m=lever)
    geo = _observations(sim, _tie_pairs(sim, 4), np.repeat(KINDS[:1], 4), 0.01)
    assert np.all(geo.value_m > 3000)
    r0 = adjust(block, opts)
    r1 = adjust(replace(block, geodetic=geo), opts)
    s0, s1 = _scale_ppm(r0, sim), _scale_ppm(r1, sim)
    assert abs(s0) > 20, s0
    assert abs(s1) < 10 and abs(s1) < abs(s0) / 3, (s0, s1)
    # planimetry with the undetermined common shift removed (the distances carry no position)
    d0, d1 = r0.check_datum(), r1.check_datum()
    assert d1["check_rmse_x_m"] < 0.7 * d0["check_rmse_x_m"], (d0["check_rmse_x_m"], d1["check_rmse_x_m"])
    weak_x_drift = lambda r: [d for d in r.diagnosis if "GNSS X drift alternating" in d.get("combination", "")
                              and d.get("kind") == "weak"]  # noqa: E731
    assert weak_x_drift(r0) and not weak_x_drift(r1)
    assert np.all(np.abs(r1.v_geodetic_m) < 4 * 0.01)


@pytest.mark.slow
def test_quality_control_rejects_a_blundered_distance(sim):
    """Residuals, redundancy numbers, w-tests and MDBs of the geodetic group; a 30 cm blunder in one of eight
    observations is found by the data snooping, the others pass; the redundancy numbers add up to n - u."""
    lever = tuple(sim.truth.lever_arm_m)
    pairs = np.r_[_tie_pairs(sim, 4), _tie_pairs(sim, 4)[:, ::-1]]
    kinds = np.array(["slope_distance"] * 4 + ["height_difference"] * 2 + ["horizontal_distance"] * 2,
                     dtype=object)
    geo = _observations(sim, pairs, kinds, 0.01)
    geo.value_m[1] += 0.30
    res = adjust_with_quality(replace(sim.block, geodetic=geo),
                              AdjustmentOptions(control_plan="corners4", lever_arm_m=lever))
    g = res.quality.groups["geodetic"]
    assert list(g.status).count("rejected") == 1 and g.status[1] == "rejected", list(g.status)
    used = g.status == "used"
    # 1 cm height differences are far better than the photogrammetric heights: hardly controlled (r ~ 0.01)
    assert np.all((g.redundancy[used, 0] > 0.005) & (g.redundancy[used, 0] < 1))
    assert np.all(g.redundancy[2:4, 0] > 0.3)  # long slope distances between points of a controlled block
    assert np.all(np.abs(g.w[used, 0]) < res.quality.critical_w)
    assert np.all(np.isfinite(g.mdb[used, 0])) and np.all(g.mdb[used, 0] > 0.01)
    assert abs(g.v[1, 0] + 0.30) < 0.05  # the rejected one keeps its residual: about minus the blunder
    assert abs(res.quality.redundancy_sum - res.redundancy) < 0.01 * res.redundancy
    assert res.geodetic_status[1] == "rejected"


def test_check_points_never_take_part(sim):
    lever = tuple(sim.truth.lever_arm_m)
    gi = np.asarray(sim.block.ground.point_index)
    pairs = np.array([[gi[0], gi[1]]])
    geo = _observations(sim, pairs, KINDS[:1], 0.01)
    res = adjust(replace(sim.block, geodetic=geo), AdjustmentOptions(control_plan="none", lever_arm_m=lever))
    assert res.geodetic_status == ["check point"] and np.isnan(res.v_geodetic_m[0])


# ------------------------------------------------------------------------------------------------ input
def test_reader_names_the_bad_line(tmp_path):
    p = tmp_path / "geodetic.csv"
    p.write_text("kind,from,to,value_m,sigma_m\nslope_distance,A,B,120.5,0.005\nslope_dist,A,C,80,0.005\n")
    with pytest.raises(InputError, match="kind must be one of") as e:
        read_geodetic(p)
    assert ":3" in str(e.value) or "line 3" in str(e.value)
    p.write_text("kind,from,to,value_m,sigma_m\nheight_difference,A,B,-3.2,0\n")
    with pytest.raises(InputError, match="sigma_m must be a positive"):
        read_geodetic(p)
    p.write_text("kind,from,to,value_m,sigma_m\nhorizontal_distance,A,A,10,0.01\n")
    with pytest.raises(InputError, match="two different points"):
        read_geodetic(p)
    p.write_text("kind,from,to,value_m,sigma_m\nheight_difference,A,B,-3.2,0.002\n")
    t = read_geodetic(p)
    assert t.kinds == ["height_difference"] and t.value_m[0] == -3.2


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_geodetic_csv_through_the_pipeline(tmp_path, small_sim, capsys):
    from conftest import write_project

    proj = write_project(tmp_path / "proj", small_sim)
    pairs = _tie_pairs(small_sim, 2)
    b = small_sim.block
    T = small_sim.truth.points_m
    d = np.linalg.norm(T[pairs[:, 1]] - T[pairs[:, 0]], axis=1)
    text = "kind,from,to,value_m,sigma_m\n" + "".join(
        f"slope_distance,{b.point_ids[a]},{b.point_ids[c]},{float(v)!r},0.01\n" for (a, c), v in zip(pairs, d))
    (proj.parent / "geodetic.csv").write_text(text + "slope_distance,nowhere,P1,10,0.01\n")
    proj.write_text(proj.read_text().replace('film_points = "observations_film.csv"\n',
                                             'film_points = "observations_film.csv"\ngeodetic = "geodetic.csv"\n'))
    assert main(["-q", "run", "--only", "import", str(proj)]) != 0
    err = capsys.readouterr().err
    assert "geodetic.csv" in err and "'nowhere'" in err and "4" in err  # file, point and line
    (proj.parent / "geodetic.csv").write_text(text)
    assert main(["-q", "run", "--from", "import", str(proj)]) == 0
    out = proj.parent / "work" / "adjustment"
    rows = _rows(out / "geodetic_residuals.csv")
    assert [r["status"] for r in rows] == ["used", "used"]
    assert all(abs(float(r["v_m"])) < 0.05 for r in rows)
    s = json.loads((out / "summary.json").read_text())
    assert s["n_geodetic"] == 2 and "geodetic" in s["quality"]["groups"]
    assert not any(r["parameter"].startswith("geodetic_point") for r in _rows(out / "parameters.csv"))
