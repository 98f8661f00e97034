"""Exchange formats (pipeline/exchange.py): PAT-B and BINGO round trips of the simulated block, their bad-file
errors, and the COLMAP text model read back by pycolmap and projected against our camera model."""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest

from adjustment.camera import project
from adjustment.rotation import AngleConvention, angles_from_rotation, rotation_from_angles
from pipeline.errors import InputError
from pipeline.exchange import (GON_DECIMALS, GON_RAD, IMAGE_DECIMALS, XYZ_DECIMALS, bingo_paths, colmap_camera_params,
                               colmap_px_from_film, export_bingo, export_colmap, export_patb, numeric_ids,
                               patb_paths, read_bingo, read_id_map, read_patb)

# half a unit of the last written decimal (plus float noise): what a round trip may lose
FILM_TOL_MM = 0.5 * 10.0 ** -IMAGE_DECIMALS["mm"] + 1e-9
XYZ_TOL_M = 0.5 * 10.0 ** -XYZ_DECIMALS + 1e-9
# three angles each rounded to half a unit of GON_DECIMALS, then converted between conventions
ANGLE_TOL_RAD = 3 * 0.5 * 10.0 ** -GON_DECIMALS * GON_RAD


def _obs_dict(block):
    o = block.observations
    return {(block.image_ids[i], block.point_ids[p]): (xy, s) for i, p, xy, s in
            zip(o.image_index, o.point_index, o.xy_film_mm, o.sigma_mm)}


def _ground_dict(block):
    g = block.ground
    return {block.point_ids[p]: (xyz, s, c) for p, xyz, s, c in zip(g.point_index, g.xyz_m, g.sigma_xyz_m, g.is_check)}


def assert_same_block(a, b, *, sigma=True):
    """Same images, points, observations (to the written precision) and control."""
    assert b.image_ids == a.image_ids
    assert b.point_ids == a.point_ids
    oa, ob = _obs_dict(a), _obs_dict(b)
    assert oa.keys() == ob.keys()
    for key, (xy, s) in oa.items():
        assert np.all(np.abs(ob[key][0] - xy) <= FILM_TOL_MM), key
        if sigma:
            assert ob[key][1] == pytest.approx(s, rel=1e-5), key
    ga, gb = _ground_dict(a), _ground_dict(b)
    assert ga.keys() == gb.keys()
    for pid, (xyz, s, chk) in ga.items():
        xyz_b, s_b, chk_b = gb[pid]
        assert chk_b == chk, pid
        assert np.array_equal(np.isfinite(xyz_b), np.isfinite(xyz)), pid
        ok = np.isfinite(xyz)
        assert np.all(np.abs(xyz_b[ok] - xyz[ok]) <= XYZ_TOL_M), pid
        if sigma:
            assert np.allclose(s_b, s, rtol=1e-5, atol=0), pid


def _with_sigmas(block):
    """A copy with other sigmas on the ground points' measurements (12.5 um) and one fixed control point."""
    b = copy.deepcopy(block)
    gpts = set(int(p) for p in b.ground.point_index)
    on_ground = np.isin(b.observations.point_index, list(gpts))
    b.observations.sigma_mm = np.where(on_ground, 0.0125, b.observations.sigma_mm)
    ctrl = np.flatnonzero(~b.ground.is_check)
    b.ground.sigma_xyz_m[ctrl[0]] = 0.0
    return b


# ----------------------------------------------------------------------------------------------------------
# numbering


def test_numeric_ids_keep_plain_integers_and_number_the_rest():
    assert numeric_ids(["101", "7", "2003"]) == [101, 7, 2003]
    assert numeric_ids(["s01_0000", "s01_0001"]) == [1, 2]
    assert numeric_ids(["007", "8"]) == [1, 2]  # "007" would read back as "7"
    assert numeric_ids(["0", "1"]) == [1, 2]  # 0 is not a valid photo/point number
    assert numeric_ids(["123456789"]) == [1]


# ----------------------------------------------------------------------------------------------------------
# PAT-B


def test_patb_round_trip_gives_the_same_block(tmp_path, small_sim):
    b, truth = small_sim.block, small_sim.truth
    src = _with_sigmas(b)
    paths = export_patb(tmp_path, src, truth.centers_m, truth.angles_rad)
    assert set(paths) == {"image", "control", "check", "orientation", "id_map"}
    back = read_patb(tmp_path, b.camera)
    assert_same_block(src, back)
    assert back.convention == AngleConvention.PHI_OMEGA_KAPPA
    assert np.all(np.abs(back.approx_centers_m - truth.centers_m) <= XYZ_TOL_M)
    assert np.all(np.abs(back.approx_angles_rad - truth.angles_rad) <= ANGLE_TOL_RAD)
    # the round trip loses something: the tolerance is not vacuous
    assert np.abs(back.observations.xy_film_mm - b.observations.xy_film_mm).max() > 1e-7
    # the fixed control point stays fixed, the check points stay in the check file
    g = back.ground
    assert (g.sigma_xyz_m == 0).all(axis=1).sum() == 1
    check_numbers = {int(line.split()[0]) for line in paths["check"].read_text().splitlines()}
    control_numbers = {int(line.split()[0]) for line in paths["control"].read_text().splitlines()}
    assert len(check_numbers) == int(b.ground.is_check.sum()) and not check_numbers & control_numbers


def test_patb_records_as_documented(tmp_path, small_sim):
    """Photo header with the camera constant, 'point x y' in mm, -99 after each photo; class 3 for full control."""
    b = small_sim.block
    paths = export_patb(tmp_path, b)
    lines = paths["image"].read_text().splitlines()
    assert lines[0].split() == ["1", f"{b.camera.focal_mm:.5f}"]
    first = np.flatnonzero(b.observations.image_index == 0)
    pt_numbers = numeric_ids(b.point_ids)
    for line, k in zip(lines[1:], first):
        num, x, y = line.split()
        assert int(num) == pt_numbers[b.observations.point_index[k]]
        assert x == f"{b.observations.xy_film_mm[k, 0]:.4f}" and y == f"{b.observations.xy_film_mm[k, 1]:.4f}"
    assert lines[1 + first.size].strip() == "-99"
    assert sum(line.strip() == "-99" for line in lines) == len(set(b.observations.image_index.tolist()))
    assert {line.split()[-1] for line in paths["control"].read_text().splitlines()} == {"3"}
    assert "orientation" not in paths and not patb_paths(tmp_path)["orientation"].exists()  # no EO given


def test_patb_orientation_is_omega_phi_kappa_in_gon(tmp_path, small_sim):
    b, truth = small_sim.block, small_sim.truth
    R = rotation_from_angles(*truth.angles_rad.T, conv=AngleConvention.PHI_OMEGA_KAPPA)
    phi, omega, kappa = angles_from_rotation(R, conv=AngleConvention.OMEGA_PHI_KAPPA)
    paths = export_patb(tmp_path, b, truth.centers_m, np.stack([phi, omega, kappa], -1),
                        convention="omega_phi_kappa")
    rows = [line.split() for line in paths["orientation"].read_text().splitlines()]
    assert len(rows) == len(b.image_ids)
    gon = np.array([[float(v) for v in r[4:7]] for r in rows])
    assert np.allclose(gon, np.stack([omega, phi, kappa], -1) / GON_RAD, atol=0.6 * 10.0 ** -GON_DECIMALS, rtol=0)
    # the seed convention written the other way gives the same file
    other = export_patb(tmp_path / "pok", b, truth.centers_m, truth.angles_rad, convention="phi_omega_kappa")
    assert other["orientation"].read_text() == paths["orientation"].read_text()
    back = read_patb(tmp_path, b.camera, convention="omega_phi_kappa")
    assert back.convention == AngleConvention.OMEGA_PHI_KAPPA
    assert np.all(np.abs(back.approx_angles_rad - np.stack([phi, omega, kappa], -1)) <= ANGLE_TOL_RAD)


def test_patb_planimetric_and_height_control(tmp_path, small_sim):
    b = copy.deepcopy(small_sim.block)
    g = b.ground
    ctrl = np.flatnonzero(~g.is_check)
    g.xyz_m[ctrl[0], 2], g.sigma_xyz_m[ctrl[0], 2] = np.nan, np.inf  # planimetric control
    g.xyz_m[ctrl[1], :2], g.sigma_xyz_m[ctrl[1], :2] = np.nan, np.inf  # height control
    paths = export_patb(tmp_path, b)
    pt_numbers = numeric_ids(b.point_ids)
    code = {int(r.split()[0]): r.split()[-1] for r in paths["control"].read_text().splitlines()}
    assert code[pt_numbers[g.point_index[ctrl[0]]]] == "1"
    assert code[pt_numbers[g.point_index[ctrl[1]]]] == "2"
    assert code[pt_numbers[g.point_index[ctrl[2]]]] == "3"
    back = read_patb(tmp_path, b.camera)
    assert_same_block(b, back)
    kb = {int(p): k for k, p in enumerate(back.ground.point_index)}
    assert np.isinf(back.ground.sigma_xyz_m[kb[g.point_index[ctrl[0]]], 2])
    assert np.isinf(back.ground.sigma_xyz_m[kb[g.point_index[ctrl[1]]], :2]).all()


def test_patb_um_unit(tmp_path, small_sim):
    b = small_sim.block
    paths = export_patb(tmp_path, b, image_unit="um")
    first = paths["image"].read_text().splitlines()[1].split()
    assert float(first[1]) == pytest.approx(b.observations.xy_film_mm[0, 0] * 1e3, abs=0.05)
    assert_same_block(b, read_patb(tmp_path, b.camera, image_unit="um"))
    with pytest.raises(InputError, match="camera constant"):  # um read as mm: 153840 mm is not this camera
        read_patb(tmp_path, b.camera)


def test_patb_without_id_map_uses_the_numbers(tmp_path, small_sim):
    b = small_sim.block
    paths = export_patb(tmp_path, b)
    paths["id_map"].unlink()
    back = read_patb(tmp_path, b.camera)
    assert back.image_ids == [str(n) for n in numeric_ids(b.image_ids)]
    assert set(back.point_ids) == {str(n) for n in numeric_ids(b.point_ids)}  # every point is observed
    assert np.all(back.observations.sigma_mm == 6e-3)
    assert np.all(back.ground.sigma_xyz_m == 0)  # without sigmas, control is fixed (as gcps.csv)
    assert np.all(read_patb(tmp_path, b.camera, sigma_um=2.5, control_sigma_m=(0.1, 0.1, 0.2))
                  .ground.sigma_xyz_m == [0.1, 0.1, 0.2])


def test_patb_keeps_integer_ids(tmp_path, small_sim):
    b = copy.deepcopy(small_sim.block)
    b.image_ids = [str(1001 + i) for i in range(len(b.image_ids))]
    paths = export_patb(tmp_path, b)
    headers = [int(line.split()[0]) for line in paths["image"].read_text().splitlines()
               if len(line.split()) == 2]
    assert headers == list(range(1001, 1001 + len(b.image_ids)))
    paths["id_map"].unlink()
    assert read_patb(tmp_path, b.camera).image_ids == b.image_ids


IM_OK = "  1 153.84\n  5  1.0  2.0\n  6  3.0  4.0\n -99\n"


@pytest.mark.parametrize("name, text, line, message", [
    ("block.im", "  1 153.84\n  5  1.0  abc\n -99\n", 2, "not a number"),
    ("block.im", "  1 153.84\n  5  1.0  2.0\n  6  3.0  4.0\n", 3, "no -99 record"),
    ("block.im", "  1 153.84\n  5  1.0  2.0\n  5  3.0  4.0\n -99\n", 3, "measured twice"),
    ("block.im", "  1 153.84\n  5  1.0  2.0  7.0\n -99\n", 2, "3 fields"),
    ("block.im", IM_OK + "  1 153.84\n  7  1.0  2.0\n -99\n", 5, "appears twice"),
    ("block.im", "  1 120.00\n  5  1.0  2.0\n -99\n", 1, "camera constant"),
    ("block.im", "  x1 153.84\n -99\n", 1, "not an integer"),
    ("block.con", "  5  10.0  20.0  30.0  7\n", 1, "class 7"),
    ("block.con", "  5  10.0  20.0  30.0  3\n  5  10.0  20.0  30.0  3\n", 2, "appears twice"),
    ("block.con", "  5  10.0  20.0\n", 1, "4 or 5 fields"),
    ("block.ori", "  1  10.0  20.0  30.0  0.1  0.2\n", 1, "7 fields"),
    ("block.ori", "  1  10.0  20.0  30.0  0.1  0.2  nan\n", 1, "not a finite number"),
    ("id_map.csv", "kind,number,id\nimage,1,a\nimage,1,b\n", 3, "appears twice"),
    ("id_map.csv", "kind,number,id\nphoto,1,a\n", 2, "'image' or 'point'"),
])
def test_patb_bad_files_name_file_and_line(tmp_path, small_sim, name, text, line, message):
    (tmp_path / "block.im").write_text(IM_OK)
    (tmp_path / name).write_text(text)
    with pytest.raises(InputError, match=message) as e:
        read_patb(tmp_path, small_sim.block.camera)
    assert e.value.path == tmp_path / name
    assert e.value.line == line


def test_patb_missing_file_and_missing_orientations(tmp_path, small_sim):
    with pytest.raises(InputError, match="file not found") as e:
        read_patb(tmp_path, small_sim.block.camera)
    assert e.value.path == tmp_path / "block.im"
    (tmp_path / "block.im").write_text(IM_OK + "  2 153.84\n  5  1.5  2.5\n -99\n")
    (tmp_path / "block.ori").write_text("  1  10.0  20.0  30.0  0.1  0.2  0.3\n")
    with pytest.raises(InputError, match="no orientation for 1 photo"):
        read_patb(tmp_path, small_sim.block.camera)


# ----------------------------------------------------------------------------------------------------------
# BINGO


def test_bingo_round_trip_gives_the_same_block(tmp_path, small_sim):
    src = _with_sigmas(small_sim.block)
    paths = export_bingo(tmp_path, src)
    keys = [line.split()[0] for line in paths["control"].read_text().splitlines()]
    assert keys.count("CHCK") == int(src.ground.is_check.sum())
    assert keys.count("CONT") == int((~src.ground.is_check).sum())
    header = paths["image"].read_text().splitlines()[0].split()
    assert header == ["1", "RC30-sim"]
    assert_same_block(src, read_bingo(tmp_path, src.camera))


def test_bingo_reads_other_records_and_comments(tmp_path, small_sim):
    b = small_sim.block
    paths = export_bingo(tmp_path, b)
    geoin = paths["control"].read_text()
    paths["control"].write_text("* camera and eccentricity records are not ours\nC a comment\n"
                                "CAPA 1 RC30 153.84 0.008 -0.011\nECCA 1 0.0 0.0 0.0\n" + geoin + "END\n")
    assert_same_block(b, read_bingo(tmp_path, b.camera))


def test_bingo_planimetric_and_height_control(tmp_path, small_sim):
    b = copy.deepcopy(small_sim.block)
    g = b.ground
    ctrl = np.flatnonzero(~g.is_check)
    g.xyz_m[ctrl[0], 2], g.sigma_xyz_m[ctrl[0], 2] = np.nan, np.inf
    g.xyz_m[ctrl[1], :2], g.sigma_xyz_m[ctrl[1], :2] = np.nan, np.inf
    paths = export_bingo(tmp_path, b)
    rows = {r.split()[1]: r.split() for r in paths["control"].read_text().splitlines()}
    pt_numbers = numeric_ids(b.point_ids)
    assert rows[str(pt_numbers[g.point_index[ctrl[0]]])][0] == "HORI"
    assert len(rows[str(pt_numbers[g.point_index[ctrl[0]]])]) == 4
    assert rows[str(pt_numbers[g.point_index[ctrl[1]]])][0] == "VERT"
    assert len(rows[str(pt_numbers[g.point_index[ctrl[1]]])]) == 3
    assert_same_block(b, read_bingo(tmp_path, b.camera))


@pytest.mark.parametrize("name, text, line, message", [
    ("geoin.dat", "CONT 5 10.0 20.0\n", 1, "5 fields"),
    ("geoin.dat", "5 10.0 20.0 30.0\n", 1, "keyword record"),
    ("geoin.dat", "CONT 5 10.0 20.0 30.0\nCHCK 5 10.0 20.0 30.0\n", 2, "appears twice"),
    ("image.dat", "  1 RC30\n  5  1.0\n -99\n", 2, "3 fields"),
    ("image.dat", "  1 RC30\n  5  1.0  2.0\n", 2, "no -99 record"),
])
def test_bingo_bad_files_name_file_and_line(tmp_path, small_sim, name, text, line, message):
    (tmp_path / "image.dat").write_text("  1 RC30\n  5  1.0  2.0\n -99\n")
    (tmp_path / name).write_text(text)
    with pytest.raises(InputError, match=message) as e:
        read_bingo(tmp_path, small_sim.block.camera)
    assert e.value.path == bingo_paths(tmp_path)[name.split(".")[0].replace("geoin", "control")]
    assert e.value.line == line


# ----------------------------------------------------------------------------------------------------------
# COLMAP


def _cameras(cam):
    return {"OPENCV": cam,  # the simulated camera: k1, k2
            "PINHOLE": dataclasses.replace(cam, radial_k=(0.0, 0.0, 0.0), decentering_p=(0.0, 0.0)),
            "FULL_OPENCV": dataclasses.replace(cam, radial_k=(-3e-9, 2e-13, 4e-18), decentering_p=(2e-6, -3e-6))}


@pytest.mark.parametrize("model", ["OPENCV", "PINHOLE", "FULL_OPENCV"])
def test_colmap_projection_equals_our_film_coordinates(tmp_path, small_sim, model):
    import pycolmap

    b = copy.deepcopy(small_sim.block)
    b.camera = _cameras(b.camera)[model]
    t = small_sim.truth
    folder = export_colmap(tmp_path / "model", b, t.centers_m, t.angles_rad, t.points_m, pixel_um=10.0)
    rec = pycolmap.Reconstruction(str(folder))
    cam = rec.camera(1)
    assert cam.model_name == model and (cam.width, cam.height) == (23000, 23000)
    R = rotation_from_angles(*t.angles_rad.T)
    ids = {int(r.split(",")[1]): r.split(",")[2] for r in (folder / "id_map.csv").read_text().splitlines()[1:]
           if r.startswith("point")}
    pidx = {pid: i for i, pid in enumerate(b.point_ids)}
    errors = []
    for image in rec.images.values():
        i = b.image_ids.index(image.name)
        linked = [(j, p2.point3D_id) for j, p2 in enumerate(image.points2D) if p2.has_point3D()]
        X = np.array([rec.point3D(pid).xyz for _, pid in linked])
        px = cam.img_from_cam(image.cam_from_world() * X)
        ours = project(t.points_m[[pidx[ids[pid]] for _, pid in linked]], t.centers_m[i], R[i], b.camera)
        errors.append(np.abs(px - colmap_px_from_film(ours, b.camera, 10.0)))
    errors = np.concatenate(errors)
    assert len(errors) == len(b.observations)
    assert np.all(errors < 1e-6), np.nanmax(errors)  # NaN (a point behind the camera) fails too
    # and the measured keypoints are our observations in pixels (noise, not the projection)
    o = b.observations
    kp = np.concatenate([[p2.xy for p2 in rec.image(i + 1).points2D] for i in range(len(b.image_ids))])
    order = np.argsort(o.image_index, kind="stable")
    assert np.allclose(kp, colmap_px_from_film(o.xy_film_mm[order], b.camera, 10.0), atol=1e-9, rtol=0)


def test_colmap_model_has_the_same_cameras_images_and_points(tmp_path, small_sim):
    import pycolmap

    b, t = small_sim.block, small_sim.truth
    pts = t.points_m.copy()
    pts[0] = np.nan  # an undetermined point is left out, its measurements unlinked
    folder = export_colmap(tmp_path, b, t.centers_m, t.angles_rad, pts, pixel_um=12.5)
    rec = pycolmap.Reconstruction(str(folder))
    model, params, w, h = colmap_camera_params(b.camera, 12.5)
    assert rec.num_cameras() == 1 and rec.camera(1).model_name == model
    assert np.allclose(rec.camera(1).params, params, rtol=1e-15, atol=0) and (w, h) == (18400, 18400)
    assert sorted(im.name for im in rec.images.values()) == sorted(b.image_ids)
    R = rotation_from_angles(*t.angles_rad.T)
    for image in rec.images.values():
        i = b.image_ids.index(image.name)
        assert np.allclose(image.projection_center(), t.centers_m[i], atol=1e-9, rtol=0)
        # COLMAP looks along +z_colmap = our -z: down for a near-vertical photograph
        assert np.allclose(image.viewing_direction(), -R[i][:, 2], atol=1e-12)
        assert image.viewing_direction()[2] < -0.99
    id_map = read_id_map(folder / "id_map.csv")
    assert set(id_map.points.values()) == set(b.point_ids[1:])
    assert rec.num_points3D() == len(b.point_ids) - 1
    o = b.observations
    for pid, point in rec.points3D.items():
        p = b.point_ids.index(id_map.points[pid])
        assert np.allclose(point.xyz, t.points_m[p], atol=1e-9, rtol=0)
        track = {(id_map.images[e.image_id], e.point2D_idx) for e in point.track.elements}
        assert {name for name, _ in track} == {b.image_ids[i] for i in o.image_index[o.point_index == p]}
    unlinked = sum(not p2.has_point3D() for im in rec.images.values() for p2 in im.points2D)
    assert unlinked == int((o.point_index == 0).sum()) > 0


def test_colmap_rejects_bad_arrays(tmp_path, small_sim):
    b, t = small_sim.block, small_sim.truth
    with pytest.raises(ValueError, match="shape"):
        export_colmap(tmp_path, b, t.centers_m[:-1], t.angles_rad, t.points_m)
    c = t.centers_m.copy()
    c[3, 0] = math.nan
    with pytest.raises(ValueError, match="finite orientation"):
        export_colmap(tmp_path, b, c, t.angles_rad, t.points_m)
