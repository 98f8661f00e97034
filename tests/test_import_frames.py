"""The import stage's reference frames: topocentric local frame from a projected CRS, geoid handling that is
never a silent no-op, roll/pitch/heading POS, and clear errors for impossible positions."""

from __future__ import annotations

import json

import numpy as np
import pytest

from adjustment.frames import LocalFrame
from pipeline.cli import main
from pipeline.localframe import projected_from_local
from pipeline.normalized import block_from_film_points, load_normalized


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
