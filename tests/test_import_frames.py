"""The import stage's reference frames: topocentric local frame from a projected CRS, geoid handling that is
never a silent no-op, roll/pitch/heading POS, and clear errors for impossible positions."""

from __future__ import annotations

import json

import numpy as np
import pytest

from adjustment.frames import LocalFrame
from pipeline.cli import main
from pipeline.localframe import projected_from_local
from pipeline.artifacts.imported import block_from_film_points, load_normalized


def _topocentric(project, extra: str = ""):
    text = project.read_text()
    text = text.replace('local_frame = "projected"\ngcp_heights = "ellipsoidal"\n', extra)
    project.write_text(text)


def test_topocentric_needs_a_geoid_for_orthometric_heights(sim_project, capsys):
    _topocentric(sim_project)
    assert main(["-q", "run", str(sim_project)]) == 2
    err = capsys.readouterr().err
    assert "orthometric but no geoid" in err and "geoid_undulation_m" in err
    assert not (sim_project.parent / "work").exists()


def test_topocentric_round_trip_and_geoid_constant(sim_project):
    _topocentric(sim_project, "geoid_undulation_m = 47.5\n")
    assert main(["-q", "run", str(sim_project)]) == 0
    imp = sim_project.parent / "work" / "import"
    summary = json.loads((imp / "summary.json").read_text())
    assert summary["geoid"] == "constant N = 47.5 m" or "47.5" in summary["geoid"]
    norm = load_normalized(imp)
    assert norm.frame["kind"] == "topocentric"
    # GCPs back to the project CRS (orthometric through the same geoid) equal the file's values
    gcps = np.loadtxt(sim_project.parent / "gcps.csv", delimiter=",", skiprows=1, usecols=(1, 2, 3))
    local = np.array([[float(r["x_m"]), float(r["y_m"]), float(r["z_m"])] for r in norm.gcps])
    from adjustment.frames import Geoid
    back = projected_from_local(norm.frame, local, Geoid.constant(47.5), "orthometric")
    np.testing.assert_allclose(back, gcps, atol=1e-3)
    # the frame's origin is at the block centre: local coordinates are small
    assert np.abs(local[:, :2]).max() < 5000
    # POS heights are ellipsoidal: a local z differs from the GCP z by about N
    block = block_from_film_points(norm)
    assert block.pos is not None and np.all(np.isfinite(block.pos.antenna_xyz_m))


@pytest.mark.slow
def test_rph_pos_is_converted(sim_project):
    """A POS in roll/pitch/heading gives the same local attitudes as the equivalent grid omega-phi-kappa."""
    _topocentric(sim_project, "geoid_undulation_m = 0.0\n")
    assert main(["-q", "run", str(sim_project)]) == 0
    ref = load_normalized(sim_project.parent / "work" / "import")
    frame = LocalFrame.from_dict(ref.frame["local_frame"])
    pos_lines = (sim_project.parent / "pos.csv").read_text().splitlines()
    header = pos_lines[0].split(",")
    rows = [ln.split(",") for ln in pos_lines[1:]]
    x = np.array([float(r[header.index("x_m")]) for r in rows])
    y = np.array([float(r[header.index("y_m")]) for r in rows])
    lat, lon = frame.geodetic_from_projected(x, y)
    phi, omega, kappa = (np.array([float(r[header.index(c)]) for r in rows]) for c in ("phi_rad", "omega_rad",
                                                                                          "kappa_rad")) \
        if "phi_rad" in header else (np.radians([float(r[header.index(c)]) for r in rows])
                                     for c in ("phi_deg", "omega_deg", "kappa_deg"))
    lphi, lomega, lkappa = frame.local_from_grid_angles(lat, lon, phi, omega, kappa)
    roll, pitch, heading = frame.navigation_from_local_angles(lat, lon, lphi, lomega, lkappa)
    new = ["image,time_s,x_m,y_m,z_m,roll_deg,pitch_deg,heading_deg,strip,sigma_xyz_m,sigma_angle_deg"]
    for i, r in enumerate(rows):
        d = dict(zip(header, r))
        new.append(f"{d['image']},{d['time_s']},{d['x_m']},{d['y_m']},{d['z_m']},{float(np.degrees(roll[i]))!r},"
                   f"{float(np.degrees(pitch[i]))!r},{float(np.degrees(heading[i]))!r},{d['strip']},{d['sigma_xyz_m']},"
                   f"{d['sigma_angle_deg']}")
    (sim_project.parent / "pos.csv").write_text("\n".join(new) + "\n")
    assert main(["-q", "run", str(sim_project)]) == 0
    out = load_normalized(sim_project.parent / "work" / "import")
    a = np.array([[float(r[k]) for k in ("phi_rad", "omega_rad", "kappa_rad")] for r in ref.pos])
    b = np.array([[float(r[k]) for k in ("phi_rad", "omega_rad", "kappa_rad")] for r in out.pos])
    d = np.angle(np.exp(1j * (a - b)))
    assert np.abs(d).max() < 1e-9


def test_positions_outside_the_crs_area(sim_project, capsys):
    _topocentric(sim_project, "geoid_undulation_m = 0.0\n")
    text = sim_project.read_text().replace('"EPSG:32632"', '"EPSG:2193"')  # New Zealand TM
    sim_project.write_text(text)
    assert main(["-q", "run", str(sim_project)]) == 2
    err = capsys.readouterr().err
    assert "pos.csv columns x_m/y_m" in err and "area of use" in err


def test_swapped_xy_columns(sim_project, capsys):
    _topocentric(sim_project, "geoid_undulation_m = 0.0\n")
    pos = sim_project.parent / "pos.csv"
    lines = pos.read_text().splitlines()
    lines[0] = lines[0].replace("x_m,y_m", "y_m,x_m")
    pos.write_text("\n".join(lines) + "\n")
    assert main(["-q", "run", str(sim_project)]) == 2
    err = capsys.readouterr().err
    assert "swapped" in err and "pos.csv" in err


@pytest.mark.slow
def test_eo_export_pos_equals_the_csv(sim_project):
    """A POS post-processing EO export (whitespace table, header line, preamble) imports like the CSV."""
    _topocentric(sim_project, "geoid_undulation_m = 0.0\n")
    assert main(["-q", "run", str(sim_project)]) == 0
    ref = load_normalized(sim_project.parent / "work" / "import")
    lines = (sim_project.parent / "pos.csv").read_text().splitlines()
    header = lines[0].split(",")
    out = ["POSPac MMS  Exterior orientation export", "Mapping frame: UTM 32N", "",
           "EVENT  TIME(s)  EASTING  NORTHING  ELLIPSOID_HEIGHT  OMEGA  PHI  KAPPA"]
    for ln in lines[1:]:
        d = dict(zip(header, ln.split(",")))
        out.append(f"{d['image']}  {d['time_s']}  {d['x_m']}  {d['y_m']}  {d['z_m']}  {d['omega_deg']}  "
                   f"{d['phi_deg']}  {d['kappa_deg']}")
    (sim_project.parent / "eo.txt").write_text("\n".join(out) + "\n")
    text = sim_project.read_text().replace('pos = "pos.csv"', 'pos = "eo.txt"')
    text = text.replace("[import]\n", "[import]\npos_format = \"eo_export\"\n")
    sim_project.write_text(text)
    assert main(["-q", "run", str(sim_project)]) == 0
    new = load_normalized(sim_project.parent / "work" / "import")
    for a, b in zip(ref.pos, new.pos):
        for k in ("x_m", "y_m", "z_m", "phi_rad", "omega_rad", "kappa_rad", "time_s"):
            assert abs(float(a[k]) - float(b[k])) < 1e-9, k
    # no strip column in an EO export: the strips are found from the flight and reported
    s = json.loads((sim_project.parent / "work" / "import" / "summary.json").read_text())
    assert s["n_strips"] == 3 and s["strips"]["from"].startswith("time gaps")


def test_camera_from_a_calibration_report(tmp_path):
    from conftest import shared_data

    src = shared_data("nagap-94v3", "camera_model_intrinsics.csv")
    out = tmp_path / "camera.toml"
    assert main(["-q", "camera", str(src), "--format-mm", "230", "230", "--out", str(out)]) == 0
    text = out.read_text() + '\n'
    text = text.replace("[fiducials]\n", '[fiducials]\nmark = { shape = "dot", diameter_mm = 1.0 }\n')
    out.write_text(text)
    from pipeline.readers import read_camera

    cam = read_camera(out).camera
    assert abs(cam.focal_mm - 152.299) < 1e-9 and len(cam.fiducial_ids) == 8
