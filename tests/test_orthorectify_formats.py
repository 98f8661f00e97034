"""The orientation files `pipeline orthorectify --orientations` reads besides orthority's CSV (issue 18): a PAT-B
.ori file and OpenSfM's reconstruction.json, against the data set's own conversions and an independent PROJ
pipeline (../shared/data/orthority-ngi-odm)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from conftest import shared_data

from adjustment.rotation import AngleConvention, rotation_from_angles
from pipeline.errors import InputError
from pipeline.orthorectify import _rotation_from_rotvec, read_orientations

ODM_CRS = "EPSG:32651"


def _orthority_csv(path):
    rows = {}
    for ln in path.read_text().splitlines()[1:]:
        p = ln.replace("'", "").split()
        if len(p) >= 7:
            rows[p[0]] = np.array([float(v) for v in p[1:7]])
    return rows


@pytest.mark.shared_data
def test_opensfm_topocentric_positions_reach_the_crs_as_pyproj_puts_them():
    """orthority's odm_xyz_opk.csv holds the frames' GNSS positions in UTM 51N; the reconstruction has the same
    positions in its topocentric frame (gps_position): a reconstruction whose cameras stand there must come out
    at orthority's coordinates."""
    folder = shared_data("orthority-ngi-odm")
    rec = json.loads((folder / "odm" / "opensfm" / "reconstruction.json").read_text())
    for shot in rec[0]["shots"].values():
        R = _rotation_from_rotvec(np.asarray(shot["rotation"], float))
        shot["translation"] = (-R @ np.asarray(shot["gps_position"], float)).tolist()
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "reconstruction.json"
        p.write_text(json.dumps(rec))
        eo = read_orientations(p, ODM_CRS)
    ref = _orthority_csv(folder / "io" / "odm_xyz_opk.csv")
    assert set(eo) == set(ref)
    d = np.array([eo[k][0] - ref[k][:3] for k in ref])
    # a few centimetres: ODM's own conversion of the EXIF positions into gps_position, and the CSV's rounding
    # (the conversion itself is checked to the micrometre below)
    assert np.abs(d).max() < 0.05, d


@pytest.mark.shared_data
def test_opensfm_cameras_project_ground_points_as_opensfm_does():
    """Points in front of every OpenSfM camera, projected by OpenSfM's convention (x_cam = R X + t, x right, y
    down, z forward) and, after an independent PROJ pipeline from its topocentric frame to UTM, by ours with the
    converted orientation: the same normalised image coordinates (the conversion's rotation, meridian
    convergence and translation all enter)."""
    from pyproj import Proj, Transformer

    folder = shared_data("orthority-ngi-odm")
    path = folder / "odm" / "opensfm" / "reconstruction.json"
    rec = json.loads(path.read_text())[0]
    ref = rec["reference_lla"]
    enu_to_utm = Transformer.from_pipeline(
        f"+proj=pipeline +step +inv +proj=topocentric +ellps=WGS84 +lat_0={ref['latitude']} "
        f"+lon_0={ref['longitude']} +h_0={ref['altitude']} +step +inv +proj=cart +ellps=WGS84 "
        f"+step +proj=utm +zone=51 +ellps=WGS84")
    eo = read_orientations(path, ODM_CRS)
    utm_to_geo = Transformer.from_crs(ODM_CRS, "EPSG:4326", always_xy=True)
    rng = np.random.default_rng(0)
    worst = 0.0
    for name, shot in rec["shots"].items():
        R_cw = _rotation_from_rotvec(np.asarray(shot["rotation"], float))
        t = np.asarray(shot["translation"], float)
        C = -R_cw.T @ t
        # points 100-180 m in front of the camera, within its field of view
        dirs = np.column_stack([rng.uniform(-0.5, 0.5, 8), rng.uniform(-0.35, 0.35, 8), np.ones(8)])
        X = C + (dirs * rng.uniform(100, 180, (8, 1))) @ R_cw
        xc = X @ R_cw.T + t
        uv_sfm = xc[:, :2] / xc[:, 2:3]
        e, n, h = enu_to_utm.transform(X[:, 0], X[:, 1], X[:, 2])
        c, R = eo[name]
        # UTM scales distances in east and north by its scale factor k (here 1.00013), not heights: undone about
        # the camera, so that the comparison sees the conversion alone
        lon, lat = utm_to_geo.transform(c[0], c[1])
        k = Proj(ODM_CRS).get_factors(lon, lat).meridional_scale
        g = np.column_stack([c[0] + (e - c[0]) / k, c[1] + (n - c[1]) / k, h])
        q = (g - c) @ R  # R^T (X - C), our camera frame (x right, y up, z back)
        uv_ours = np.column_stack([q[:, 0] / -q[:, 2], -(q[:, 1] / -q[:, 2])])
        worst = max(worst, float(np.abs(uv_ours - uv_sfm).max()))
    # normalised coordinates: 2e-5 is 0.02 px at the frames' 911 px focal length; what is left (6e-6) is the
    # earth's curvature over the 100-180 m to the points, which a map-frame collinearity does not model
    assert worst < 2e-5, worst


def test_a_reconstruction_without_reference_or_shots_is_named(tmp_path):
    p = tmp_path / "reconstruction.json"
    p.write_text(json.dumps([{"cameras": {}, "shots": {"a": {"rotation": [0, 0, 0], "translation": [0, 0, 0]}}}]))
    with pytest.raises(InputError, match="reference_lla"):
        read_orientations(p, ODM_CRS)
    p.write_text(json.dumps([{"cameras": {}}]))
    with pytest.raises(InputError, match="no reconstruction with shots"):
        read_orientations(p, ODM_CRS)


@pytest.mark.shared_data
def test_patb_ori_file_reads_as_orthoritys_csv(tmp_path):
    """The NGI orientations written as a PAT-B .ori (gon, photo numbers named by id_map.csv): the same centres and
    rotations as orthority's CSV read directly."""
    folder = shared_data("orthority-ngi-odm")
    csv_path = folder / "io" / "ngi_xyz_opk.csv"
    ref = read_orientations(csv_path)
    lines, ids = [], ["kind,number,id"]
    for k, (name, (c, R)) in enumerate(sorted(ref.items()), start=1):
        from adjustment.rotation import angles_from_rotation

        phi, omega, kappa = angles_from_rotation(R, conv=AngleConvention.OMEGA_PHI_KAPPA)
        gon = np.array([omega, phi, kappa]) * 200.0 / math.pi
        lines.append(" ".join([str(k)] + [repr(float(v)) for v in (*c, *gon)]))
        ids.append(f"image,{k},{name}")
    (tmp_path / "block.ori").write_text("\n".join(lines) + "\n-99\n")
    (tmp_path / "id_map.csv").write_text("\n".join(ids) + "\n")
    eo = read_orientations(tmp_path / "block.ori")
    assert set(eo) == set(ref)
    for k in ref:
        assert np.allclose(eo[k][0], ref[k][0], atol=1e-6) and np.allclose(eo[k][1], ref[k][1], atol=1e-12)
    (tmp_path / "bad.ori").write_text("1 2 3\n")
    with pytest.raises(InputError, match="7 fields"):
        read_orientations(tmp_path / "bad.ori")
    assert rotation_from_angles(0.0, 0.0, 0.0).shape == (3, 3)
