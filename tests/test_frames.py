"""Frames, heights, attitudes, input sanity checks (adjustment/frames.py) and strips (adjustment/strips.py).

The block: 50 km x 50 km in UTM 32N around (650 000, 5 320 000) (southern Bavaria), points at the corners,
the edge midpoints and the centre, on the ellipsoid and at 2 000 m. Tolerances: 1 mm and 1e-7 rad
(the brief), far above float64 round-off of these conversions (~1e-9 m, ~1e-15 rad).
"""

from __future__ import annotations

import math

import numpy as np
import pyproj
import pytest

from adjustment.frames import (
    BODY_FROM_CAMERA_AERIAL,
    ENU_FROM_NED,
    AngleUnitError,
    AreaOfUseError,
    FrameError,
    Geoid,
    GeoidError,
    LocalFrame,
    SwappedCoordinatesError,
    check_attitude_units,
    check_lat_lon_deg,
    check_projected_xy,
    ecef_from_geodetic,
    geodetic_from_ecef,
    navigation_from_rotation,
    rotation_ned_from_body,
)
from adjustment.rotation import AngleConvention, angles_from_rotation, rotation_from_angles
from adjustment.strips import StripError, detect_strips, strip_reference_times

MM = 1e-3
RAD = 1e-7
CRS_UTM = "EPSG:32632"
X0, Y0, HALF = 650_000.0, 5_320_000.0, 25_000.0


def block_xyh():
    """Projected x, y (m) and ellipsoidal h (m): 3 x 3 grid over 50 km, each at 0 m and 2000 m."""
    g = np.array([-HALF, 0.0, HALF])
    gx, gy = np.meshgrid(X0 + g, Y0 + g)
    x = np.concatenate([gx.ravel(), gx.ravel()])
    y = np.concatenate([gy.ravel(), gy.ravel()])
    h = np.concatenate([np.zeros(9), np.full(9, 2000.0)])
    return x, y, h


@pytest.fixture(scope="module")
def frame():
    x, y, _ = block_xyh()
    return LocalFrame.from_projected_block(CRS_UTM, x, y)


# ------------------------------------------------------------------------------------------------ positions


def test_origin_is_block_centre(frame):
    x, y, h = frame.projected_from_local(np.zeros(3))
    assert abs(x - X0) < MM and abs(y - Y0) < MM and abs(h) < MM
    assert frame.ellipsoid.name == "WGS 84"


def test_geodetic_ecef_round_trip(frame):
    x, y, h = block_xyh()
    lat, lon = frame.geodetic_from_projected(x, y)
    xyz = ecef_from_geodetic(lat, lon, h, frame.ellipsoid)
    lat2, lon2, h2 = geodetic_from_ecef(xyz, frame.ellipsoid)
    # 1e-11 rad is 0.06 mm on the ground
    assert np.abs(lat2 - lat).max() < 1e-11 and np.abs(lon2 - lon).max() < 1e-11
    assert np.abs(h2 - h).max() < MM
    back = ecef_from_geodetic(lat2, lon2, h2, frame.ellipsoid)
    assert np.abs(back - xyz).max() < MM


def test_ecef_against_pyproj(frame):
    x, y, h = block_xyh()
    lat, lon = frame.geodetic_from_projected(x, y)
    to_ecef = pyproj.Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    ex, ey, ez = to_ecef.transform(np.degrees(lon), np.degrees(lat), h)
    ours = ecef_from_geodetic(lat, lon, h, frame.ellipsoid)
    assert np.abs(ours - np.stack([ex, ey, ez], -1)).max() < MM


def test_local_round_trips(frame):
    x, y, h = block_xyh()
    xyz = frame.local_from_projected(x, y, h)
    # the block spans +/-25 km; a corner 35 km from the origin lies ~97 m below the tangent plane
    assert 24_000 < np.abs(xyz[:, 0]).max() < 26_000
    assert xyz[:, 2].min() < -90.0
    x2, y2, h2 = frame.projected_from_local(xyz)
    assert np.abs(x2 - x).max() < MM and np.abs(y2 - y).max() < MM and np.abs(h2 - h).max() < MM
    lat, lon, hh = frame.geodetic_from_local(xyz)
    assert np.abs(frame.local_from_geodetic(lat, lon, hh) - xyz).max() < MM
    assert np.abs(frame.local_from_ecef(frame.ecef_from_local(xyz)) - xyz).max() < MM


def test_local_against_pyproj_topocentric(frame):
    """Local ENU from our formulas against PROJ's cart + topocentric pipeline from the UTM coordinates."""
    x, y, h = block_xyh()
    lat0, lon0 = math.degrees(frame.lat0_rad), math.degrees(frame.lon0_rad)
    pipe = pyproj.Transformer.from_pipeline(
        "+proj=pipeline +step +inv +proj=utm +zone=32 +ellps=WGS84 "
        "+step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={lat0!r} +lon_0={lon0!r} +h_0=0")
    e, n, u = pipe.transform(x, y, h)
    ours = frame.local_from_projected(x, y, h)
    assert np.abs(ours - np.stack([e, n, u], -1)).max() < MM


def test_local_frame_origin_height_and_dict(frame):
    f2 = LocalFrame.from_dict({**frame.to_dict(), "h0_m": 500.0})
    x, y, h = block_xyh()
    d = f2.local_from_projected(x, y, h) - frame.local_from_projected(x, y, h)
    assert np.abs(d - [0.0, 0.0, -500.0]).max() < MM


@pytest.mark.parametrize("crs, x, y", [
    ("EPSG:31468", 4_468_000.0, 5_333_000.0),  # Gauss-Krueger zone 4, Bessel ellipsoid (DHDN)
    ("EPSG:27572", 600_000.0, 2_200_000.0),  # Lambert II etendu: NTF, Clarke 1880, Paris meridian, grads
    ("EPSG:2056", 2_600_000.0, 1_200_000.0),  # Swiss LV95 (oblique Mercator, Bessel)
    ("EPSG:25832+5783", 650_000.0, 5_320_000.0),  # compound: ETRS89 / UTM 32N + DHHN2016 height
])
def test_round_trip_other_crs(crs, x, y):
    g = np.array([-HALF, HALF])
    gx, gy = np.meshgrid(x + g, y + g)
    xs, ys = gx.ravel(), gy.ravel()
    f = LocalFrame.from_projected_block(crs, xs, ys)
    xyz = f.local_from_projected(xs, ys, np.full(4, 2000.0))
    x2, y2, h2 = f.projected_from_local(xyz)
    assert np.abs(x2 - xs).max() < MM and np.abs(y2 - ys).max() < MM and np.abs(h2 - 2000.0).max() < MM
    assert np.abs(xyz[:, :2]).max() < 30_000.0  # the origin is the block centre


def test_paris_meridian_and_grads():
    """NTF Lambert II: longitudes must come out from Greenwich, in radians, on the Clarke 1880 ellipsoid."""
    f = LocalFrame.from_origin_deg("EPSG:27572", 46.8, 2.3)
    lat, lon = f.geodetic_from_projected(600_000.0, 2_200_000.0)
    # (600 000, 2 200 000) is the projection centre: 52 gon N on the Paris meridian (2.5969213 gon E)
    assert abs(math.degrees(lat) - 46.8) < 1e-9
    assert abs(math.degrees(lon) - 2.5969213 * 0.9) < 1e-9
    assert f.ellipsoid.name.startswith("Clarke 1880")


def test_geographic_crs_as_project_crs():
    f = LocalFrame.from_origin_deg("EPSG:4326", 48.0, 11.0)
    xyz = f.local_from_projected(np.array([11.0, 11.1]), np.array([48.0, 48.0]), np.array([0.0, 0.0]))
    assert abs(xyz[0]).max() < MM
    assert 7_400 < xyz[1, 0] < 7_500  # 0.1 deg of longitude at 48 N is 7.46 km
    assert np.all(f.meridian_convergence_rad(np.radians(48.0), np.radians([11.0, 11.1])) == 0.0)


# ------------------------------------------------------------------------------------------------ directions


def test_meridian_convergence_against_get_factors(frame):
    x, y, _ = block_xyh()
    lat, lon = frame.geodetic_from_projected(x, y)
    ours = frame.meridian_convergence_rad(lat, lon)
    proj = pyproj.Proj(CRS_UTM).get_factors(np.degrees(lon), np.degrees(lat))
    assert np.abs(ours - np.radians(proj.meridian_convergence)).max() < RAD
    # east of the central meridian 9 E in the north, grid north lies east of true north, ~ dlon sin(lat)
    assert np.all(ours > 0) and abs(ours[4] - math.radians((math.degrees(lon[4]) - 9) * math.sin(lat[4]))) < 1e-3


def test_meridian_convergence_gauss_krueger():
    f = LocalFrame.from_origin_deg("EPSG:31468", 48.0, 11.0)
    lat, lon = np.radians([47.5, 48.0, 48.5]), np.radians([11.0, 12.0, 13.2])
    proj = pyproj.Proj("EPSG:31468").get_factors(np.degrees(lon), np.degrees(lat))
    assert np.abs(f.meridian_convergence_rad(lat, lon) - np.radians(proj.meridian_convergence)).max() < RAD


def test_grid_axes_follow_the_projection(frame):
    """R_local_from_grid maps grid east/north/up to the local displacement of a step along that grid axis."""
    x, y, h = block_xyh()
    lat, lon = frame.geodetic_from_projected(x, y)
    R = frame.rotation_local_from_grid(lat, lon)
    ds = 1.0
    steps = {0: (ds, 0.0, 0.0), 1: (0.0, ds, 0.0), 2: (0.0, 0.0, ds)}
    for axis, (dx, dy, dh) in steps.items():
        d = frame.local_from_projected(x + dx, y + dy, h + dh) - frame.local_from_projected(x - dx, y - dy, h - dh)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        assert np.abs(d - R[:, :, axis]).max() < RAD, axis


def test_curvature_tilt(frame):
    x, y, h = block_xyh()
    lat, lon = frame.geodetic_from_projected(x, y)
    R = frame.rotation_local_from_enu(lat, lon)
    tilt = np.arccos(np.clip(R[:, 2, 2], -1, 1))
    dist = np.hypot(*frame.local_from_projected(x, y, 0 * h)[:, :2].T)
    # the normal turns by distance / radius: 1 mrad per 6.4 km
    assert np.abs(tilt - dist / 6.37e6).max() < 0.01 * tilt.max()
    assert tilt.max() > 5e-3


def test_grid_local_angle_round_trip(frame):
    rng = np.random.default_rng(7)
    x, y, h = block_xyh()
    lat, lon = frame.geodetic_from_projected(x, y)
    phi, omega = rng.uniform(-0.1, 0.1, (2, x.size))
    kappa = rng.uniform(-np.pi, np.pi, x.size)
    for conv in AngleConvention:
        loc = frame.local_from_grid_angles(lat, lon, phi, omega, kappa, conv)
        back = frame.grid_from_local_angles(lat, lon, *loc, conv)
        for a, b in zip(back, (phi, omega, kappa)):
            assert np.abs(np.angle(np.exp(1j * (a - b)))).max() < RAD
        # a level camera's kappa turns by minus the grid convergence at the camera plus the azimuth turn of
        # the tangent frames, (lon - lon0) sin(lat0) (2 to 3e-2 and up to 4e-3 rad here)
        g = frame.meridian_convergence_rad(lat, lon)
        level = frame.local_from_grid_angles(lat, lon, 0 * phi, 0 * omega, kappa, conv)
        dk = np.angle(np.exp(1j * (level[2] - kappa)))
        expected = -g + (lon - frame.lon0_rad) * np.sin(frame.lat0_rad)
        assert np.abs(dk - expected).max() < 1e-4
        assert np.abs(dk + g).max() > 3e-3  # the tangent-frame term matters at the block edges


def test_local_frame_from_geodetic_block_across_the_antimeridian():
    lat = np.radians([-16.9, -17.1, -17.0])
    lon = np.radians([179.9, -179.9, 179.95])
    f = LocalFrame.from_geodetic_block("EPSG:4326", lat, lon)
    assert abs(abs(math.degrees(f.lon0_rad)) - 180.0) < 1e-9 and abs(math.degrees(f.lat0_rad) + 17.0) < 1e-9
    xyz = f.local_from_geodetic(lat, lon, np.zeros(3))
    assert np.abs(xyz[:, 0]).max() < 11_000  # +/-0.1 deg of longitude, not 360 deg


# ------------------------------------------------------------------------------------------------ navigation


def test_navigation_level_flight(frame):
    lat0, lon0 = frame.lat0_rad, frame.lon0_rad
    # level, heading true north: camera x = north, camera y = west (= -right wing), camera z = up
    R = frame.local_rotation_from_navigation(lat0, lon0, 0.0, 0.0, 0.0)
    assert np.abs(R - [[0, -1, 0], [1, 0, 0], [0, 0, 1]]).max() < 1e-12
    phi, omega, kappa = frame.local_angles_from_navigation(lat0, lon0, 0.0, 0.0, 0.0, "omega_phi_kappa")
    assert abs(phi) < 1e-12 and abs(omega) < 1e-12 and abs(kappa - math.pi / 2) < 1e-12
    # heading east: camera x along local east, kappa 0
    _, _, kappa_e = frame.local_angles_from_navigation(lat0, lon0, 0.0, 0.0, math.pi / 2, "omega_phi_kappa")
    assert abs(kappa_e) < 1e-12
    # nose up by 2 deg: the flight axis (camera x) climbs
    R = frame.local_rotation_from_navigation(lat0, lon0, 0.0, math.radians(2.0), 0.0)
    assert abs(R[2, 0] - math.sin(math.radians(2.0))) < 1e-12
    # right wing down by 3 deg (positive roll): camera y (the left wing) rises
    R = frame.local_rotation_from_navigation(lat0, lon0, math.radians(3.0), 0.0, 0.0)
    assert abs(R[2, 1] - math.sin(math.radians(3.0))) < 1e-12


def test_navigation_level_far_from_origin(frame):
    """A level camera 35 km from the origin looks along its own vertical, not the origin's."""
    lat, lon = frame.geodetic_from_projected(X0 + HALF, Y0 + HALF)
    R = frame.local_rotation_from_navigation(lat, lon, 0.0, 0.0, 1.0)
    up = frame.local_from_geodetic(lat, lon, 1.0) - frame.local_from_geodetic(lat, lon, 0.0)
    assert np.abs(R[:, 2] - up).max() < RAD
    assert np.arccos(up[2]) > 5e-3


def test_navigation_round_trips(frame):
    rng = np.random.default_rng(3)
    x, y, h = block_xyh()
    lat, lon = frame.geodetic_from_projected(x, y)
    roll, pitch = rng.uniform(-0.08, 0.08, (2, x.size))
    heading = rng.uniform(0.0, 2 * np.pi, x.size)
    R = rotation_ned_from_body(roll, pitch, heading)
    for a, b in zip(navigation_from_rotation(R), (roll, pitch, heading)):
        assert np.abs(np.angle(np.exp(1j * (a - b)))).max() < 1e-12
    for conv in AngleConvention:
        for ref in ("true", "grid"):
            opk = frame.local_angles_from_navigation(lat, lon, roll, pitch, heading, conv, heading_reference=ref)
            back = frame.navigation_from_local_angles(lat, lon, *opk, conv, heading_reference=ref)
            for a, b in zip(back, (roll, pitch, heading)):
                assert np.abs(np.angle(np.exp(1j * (a - b)))).max() < RAD
    # a grid heading is the true heading minus the convergence
    g = frame.meridian_convergence_rad(lat, lon)
    Rt = frame.local_rotation_from_navigation(lat, lon, roll, pitch, heading, heading_reference="true")
    Rg = frame.local_rotation_from_navigation(lat, lon, roll, pitch, heading - g, heading_reference="grid")
    assert np.abs(Rt - Rg).max() < 1e-12


def test_navigation_and_grid_attitudes_agree(frame):
    """Roll/pitch/heading and the grid angles of the same camera give the same local rotation."""
    lat, lon = frame.geodetic_from_projected(X0 - HALF, Y0 + HALF)
    roll, pitch, heading = 0.01, -0.02, 2.0
    R_nav = frame.local_rotation_from_navigation(lat, lon, roll, pitch, heading)
    # the same camera in the grid frame: ENU at the camera from NED, then grid from ENU
    R_enu = ENU_FROM_NED @ rotation_ned_from_body(roll, pitch, heading) @ BODY_FROM_CAMERA_AERIAL
    R_grid = frame.rotation_enu_from_grid(lat, lon).T @ R_enu
    loc = frame.local_from_grid_angles(lat, lon, *angles_from_rotation(R_grid, "phi_omega_kappa"))
    assert np.abs(rotation_from_angles(*loc) - R_nav).max() < 1e-12


def test_body_from_camera_must_be_a_rotation(frame):
    with pytest.raises(FrameError, match="proper rotation"):
        frame.local_rotation_from_navigation(frame.lat0_rad, frame.lon0_rad, 0, 0, 0,
                                             body_from_camera=np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(FrameError, match="heading_reference"):
        frame.local_rotation_from_navigation(frame.lat0_rad, frame.lon0_rad, 0, 0, 0, heading_reference="magnetic")


# ------------------------------------------------------------------------------------------------ heights


def test_geoid_none_and_constant():
    lat, lon = np.radians([48.0, 48.1]), np.radians([11.0, 11.2])
    none = Geoid.none()
    assert np.all(none.ellipsoidal_from_orthometric([500.0, 600.0], lat, lon) == [500.0, 600.0])
    assert none.description == "none (heights are ellipsoidal)"
    c = Geoid.constant(47.3)
    assert c.description == "constant N = 47.3 m"
    h = c.ellipsoidal_from_orthometric([500.0, 600.0], lat, lon)
    assert np.allclose(h, [547.3, 647.3])
    assert np.allclose(c.orthometric_from_ellipsoidal(h, lat, lon), [500.0, 600.0])
    with pytest.raises(GeoidError, match="impossible"):
        Geoid.constant(4730.0)
    with pytest.raises(GeoidError, match="kind"):
        Geoid(kind="egm96")


def planar_grid(lon_w=5.0, lat_n=55.0, step=0.25, rows=41, cols=41, fn=lambda lat, lon: 40 + 0.5 * lat - 0.2 * lon):
    cols_c = lon_w + step * (np.arange(cols) + 0.5)
    rows_c = lat_n - step * (np.arange(rows) + 0.5)
    la, lo = np.meshgrid(rows_c, cols_c, indexing="ij")
    return fn(la, lo), (step, 0.0, lon_w, 0.0, -step, lat_n)


def test_geoid_grid_bilinear_is_exact_for_a_plane():
    g, aff = planar_grid()
    geoid = Geoid.from_grid(g, aff, "egm.tif")
    assert geoid.description == "grid egm.tif (41 x 41 cells, bilinear)"
    rng = np.random.default_rng(1)
    lat = rng.uniform(45.2, 54.8, 200)
    lon = rng.uniform(5.2, 15.0, 200)
    n = geoid.undulation_m(np.radians(lat), np.radians(lon))
    assert np.abs(n - (40 + 0.5 * lat - 0.2 * lon)).max() < 1e-9
    H = rng.uniform(0, 3000, 200)
    h = geoid.ellipsoidal_from_orthometric(H, np.radians(lat), np.radians(lon))
    assert np.abs(geoid.orthometric_from_ellipsoidal(h, np.radians(lat), np.radians(lon)) - H).max() < 1e-9


def test_geoid_grid_errors():
    g, aff = planar_grid()
    geoid = Geoid.from_grid(g, aff, "egm.tif")
    with pytest.raises(GeoidError, match="outside"):
        geoid.undulation_m(np.radians(60.0), np.radians(10.0))
    g2 = g.copy()
    g2[20, 20] = -9999.0
    holey = Geoid.from_grid(g2, aff, "holes.tif", nodata=-9999.0)
    lat_c, lon_c = 55.0 - 0.25 * 20.5, 5.0 + 0.25 * 20.5
    with pytest.raises(GeoidError, match="no data"):
        holey.undulation_m(np.radians(lat_c + 0.1), np.radians(lon_c))
    with pytest.raises(GeoidError, match="not undulations"):
        Geoid.from_grid(g2, aff, "unmasked.tif")  # -9999 left in the grid
    with pytest.raises(GeoidError, match="north-up"):
        Geoid.from_grid(g, (0.25, 0.1, 5.0, 0.0, -0.25, 55.0), "rotated.tif")


def test_geoid_global_grid_wraps_longitude():
    fn = lambda lat, lon: 10.0 * np.cos(np.radians(lon)) + 0.1 * lat  # noqa: E731  periodic in lon
    g, aff = planar_grid(lon_w=0.0, lat_n=90.0, step=1.0, rows=180, cols=360, fn=fn)
    geoid = Geoid.from_grid(g, aff, "global_0_360.tif")
    lat = np.array([10.0, 10.0, 10.0, -20.0])
    lon = np.array([-0.2, 359.8, 0.2, -170.0])  # across the seam, and a negative longitude
    n = geoid.undulation_m(np.radians(lat), np.radians(lon))
    assert np.abs(n - fn(lat, lon)).max() < 0.01  # bilinear error of a cosine on a 1 deg grid
    assert abs(n[0] - n[1]) < 1e-9


# ------------------------------------------------------------------------------------------------ bad input


def test_swapped_lat_lon():
    with pytest.raises(SwappedCoordinatesError, match="pos.csv column lat_deg.*swapped"):
        check_lat_lon_deg([95.0, 48.1], [11.2, 11.3], "pos.csv column lat_deg")
    # within +/-90 both ways, but only the swapped block lies in UTM 32N's area (6..12 E)
    with pytest.raises(SwappedCoordinatesError, match="exchanged"):
        check_lat_lon_deg([11.2, 11.3], [48.0, 48.1], "gcps.csv columns lat_deg/lon_deg", crs=CRS_UTM)
    assert "within the area of use" in check_lat_lon_deg([48.0, 48.1], [11.2, 11.3], "gcps.csv", crs=CRS_UTM)
    with pytest.raises(FrameError, match="beyond"):
        check_lat_lon_deg([95.0], [120.0], "pos.csv")


def test_outside_area_of_use():
    with pytest.raises(AreaOfUseError, match=r"pos.csv columns x_m/y_m.*DHDN / 3-degree Gauss-Kruger zone 3"):
        # UTM coordinates declared as Gauss-Krueger zone 3 (false easting 3 500 000 m)
        check_projected_xy("EPSG:31467", [X0, X0 + 1000.0], [Y0, Y0], "pos.csv columns x_m/y_m")
    with pytest.raises(AreaOfUseError, match="outside the area of use"):
        check_lat_lon_deg([48.0], [20.0], "gcps.csv", crs=CRS_UTM)
    assert "within the area of use" in check_projected_xy(CRS_UTM, [X0], [Y0], "pos.csv")
    assert "not checked" in check_projected_xy("+proj=tmerc +lon_0=9 +ellps=GRS80", [X0], [Y0], "pos.csv")


def test_swapped_x_y():
    with pytest.raises(SwappedCoordinatesError, match="x .easting. and y .northing. columns look swapped"):
        check_projected_xy(CRS_UTM, [Y0, Y0 + 500.0], [X0, X0], "pos.csv columns x_m/y_m")


def test_angle_units():
    src = "pos.csv column kappa_rad"
    with pytest.raises(AngleUnitError, match=r"pos.csv column kappa_rad.*look like degrees"):
        check_attitude_units([0.01], [0.002], [95.3], "rad", src)
    with pytest.raises(AngleUnitError, match="probably in degrees"):
        check_attitude_units([1.2, -0.4], [0.5, 2.0], [1.0, 1.1], "rad", "pos.csv columns phi_rad/omega_rad")
    with pytest.raises(AngleUnitError, match="full turn"):
        check_attitude_units([0.5], [0.1], [412.0], "deg", "pos.csv column kappa_deg")
    with pytest.raises(AngleUnitError, match="z looking down"):
        check_attitude_units([179.0], [0.5], [12.0], "deg", "pos.csv column omega_deg")
    assert "tilts below" in check_attitude_units([0.01], [-0.02], [3.0], "rad", src)
    assert "tilt not checked" in check_attitude_units([40.0], [0.0], [3.0], "deg", src, max_tilt_deg=None)
    with pytest.raises(AngleUnitError, match="unknown angle unit"):
        check_attitude_units([0.0], [0.0], [0.0], "grad", src)


def test_bad_crs():
    with pytest.raises(FrameError, match="unknown CRS"):
        LocalFrame.from_origin_deg("EPSG:99999999", 48.0, 11.0)
    with pytest.raises(FrameError, match="geocentric"):
        LocalFrame.from_origin_deg("EPSG:4978", 48.0, 11.0)
    with pytest.raises(FrameError, match="radians expected"):
        LocalFrame(crs_input=CRS_UTM, lat0_rad=48.0, lon0_rad=11.0)


# ------------------------------------------------------------------------------------------------ strips


def simulated_flight(n_strips=3, per_strip=12, dt=10.0, turn_s=180.0, seed=5):
    """Serpentine flight: strips 2 km apart flown east/west, 800 m base, crab and jitter."""
    rng = np.random.default_rng(seed)
    t, xy, heading, strip = [], [], [], []
    clock = 0.0
    for s in range(n_strips):
        direction = 1.0 if s % 2 == 0 else -1.0
        for k in range(per_strip):
            along = 800.0 * (k if direction > 0 else per_strip - 1 - k)
            xy.append((X0 + along + rng.normal(0, 5), Y0 + 2000.0 * s + rng.normal(0, 5)))
            heading.append((np.pi / 2 if direction > 0 else 3 * np.pi / 2) + rng.normal(0, 0.05))
            t.append(clock + rng.normal(0, 0.2))
            strip.append(s + 1)
            clock += dt
        clock += turn_s
    return np.array(t), np.array(xy), np.mod(np.array(heading), 2 * np.pi), np.array(strip)


def test_detect_strips_from_time_and_course():
    t, xy, heading, truth = simulated_flight()
    strip, report = detect_strips(t, xy)
    assert np.array_equal(strip, truth)
    assert report["n_strips"] == 3 and [s["n_images"] for s in report["strips"]] == [12, 12, 12]
    assert all("time gap" in b["reason"] for b in report["breaks"])
    assert abs(report["strips"][0]["course_deg"] - 90.0) < 2.0 and abs(report["strips"][1]["course_deg"] - 270) < 2
    assert report["single_image_strips"] == []


def test_detect_strips_by_heading_only():
    t, xy, heading, truth = simulated_flight(turn_s=0.0)  # no time gap: only the turns separate strips
    strip, report = detect_strips(t, xy, max_gap_s=1e6)
    assert np.array_equal(strip, truth), report["breaks"]
    assert all("turn" in b["reason"] for b in report["breaks"])
    strip_h, report_h = detect_strips(None, xy, heading_rad=heading)
    assert np.array_equal(strip_h, truth) and report_h["heading_source"] == "given headings"


def test_detect_strips_shuffled_input_and_t0():
    t, xy, heading, truth = simulated_flight()
    perm = np.random.default_rng(0).permutation(t.size)
    strip, _ = detect_strips(t[perm], xy[perm], heading_rad=heading[perm])
    assert np.array_equal(strip, truth[perm])
    t0 = strip_reference_times(strip, t[perm])
    for s in (1, 2, 3):
        assert np.all(t0[strip == s] == t[truth == s].min())
    assert np.all(t[perm] - t0 >= 0) and (t[perm] - t0).max() < 12 * 10.0 + 1


def test_detect_strips_errors():
    t, xy, _, _ = simulated_flight()
    t[5] = t[4]
    with pytest.raises(StripError, match="same time"):
        detect_strips(t, xy, source="pos.csv column time_s")
    with pytest.raises(StripError, match="exceeds 2 pi"):
        detect_strips(None, xy, heading_rad=np.full(len(xy), 270.0))
    with pytest.raises(StripError, match="no exposures"):
        detect_strips([], np.zeros((0, 2)))
    with pytest.raises(StripError, match="differ in length"):
        strip_reference_times([1, 1, 2], [0.0, 1.0])
