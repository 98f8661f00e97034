"""Reference frames of the adjustment: geodetic, ECEF, local East-North-Up, the project's projected CRS;
heights (orthometric <-> ellipsoidal through an explicit geoid); attitudes in the projected (grid) frame,
the local frame and the navigation frame (roll, pitch, heading). Pure maths on arrays; pyproj only for
the map projection. No file reads. Every axis convention is tabulated in docs/frames.md.

Frames (all right-handed, metres and radians):

* geodetic: latitude, longitude (rad, Greenwich), ellipsoidal height h (m) on the ellipsoid of the
  project CRS's datum (WGS84, GRS80, Bessel, ...);
* ECEF: earth-centred, earth-fixed, x to (0 N, 0 E), y to (0 N, 90 E), z to the north pole;
* local: the topocentric East-North-Up tangent frame at a geodetic origin (the block centre), x east,
  y north, z along the ellipsoid normal at the origin; this is the frame the adjustment works in;
* grid (projected, "mapping frame"): at a point, x grid east, y grid north, z up along the ellipsoid
  normal; it is the point's ENU frame turned about the vertical by the meridian convergence;
* NED navigation frame at a point: x true north, y east, z down (ellipsoid normal);
* IMU body frame: x forward, y right wing, z down.

Rotations R map camera-frame vectors to the named frame (``R_local_from_camera``), as in
``adjustment/rotation.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pyproj

from .errors import AdjustmentError
from .rotation import AngleConvention, angles_from_rotation, rotation_from_angles


class FrameError(AdjustmentError):
    """A position, height or attitude that cannot be converted as given."""


class AreaOfUseError(FrameError):
    """Positions outside the area of use of the CRS they are declared in."""


class SwappedCoordinatesError(FrameError):
    """Two coordinate columns (lat/lon or x/y) look exchanged."""


class AngleUnitError(FrameError):
    """Angle values that contradict the unit their column declares."""


class GeoidError(FrameError):
    """A geoid undulation that cannot be provided (outside the grid, no data, bad grid)."""


# ---------------------------------------------------------------------------------------------------
# ellipsoid, ECEF, ENU


@dataclass(frozen=True)
class Ellipsoid:
    """A reference ellipsoid: semi-major axis a (m) and flattening f (0 for a sphere)."""

    a_m: float
    f: float
    name: str = ""

    @property
    def e2(self) -> float:
        """First eccentricity squared."""
        return self.f * (2.0 - self.f)

    @classmethod
    def from_crs(cls, crs) -> "Ellipsoid":
        """The ellipsoid of a CRS's geodetic datum (any pyproj CRS input)."""
        crs = pyproj.CRS.from_user_input(crs)
        ell = crs.ellipsoid
        if ell is None:
            raise FrameError(f"the CRS {crs.name!r} has no ellipsoid; give a geodetic or projected CRS")
        inv_f = ell.inverse_flattening
        return cls(a_m=float(ell.semi_major_metre), f=0.0 if not inv_f else 1.0 / float(inv_f), name=ell.name)

    def radii_m(self, lat_rad) -> tuple[np.ndarray, np.ndarray]:
        """Meridian radius M and prime-vertical radius N (m) at geodetic latitudes (rad)."""
        s2 = np.sin(np.asarray(lat_rad, float)) ** 2
        w = np.sqrt(1.0 - self.e2 * s2)
        return self.a_m * (1.0 - self.e2) / w**3, self.a_m / w


WGS84 = Ellipsoid(a_m=6378137.0, f=1.0 / 298.257223563, name="WGS 84")


def ecef_from_geodetic(lat_rad, lon_rad, h_m, ellipsoid: Ellipsoid = WGS84) -> np.ndarray:
    """ECEF coordinates (..., 3) in m from geodetic latitude, longitude (rad) and ellipsoidal height (m)."""
    lat, lon, h = np.broadcast_arrays(np.asarray(lat_rad, float), np.asarray(lon_rad, float),
                                      np.asarray(h_m, float))
    _, n = ellipsoid.radii_m(lat)
    cl = np.cos(lat)
    return np.stack([(n + h) * cl * np.cos(lon), (n + h) * cl * np.sin(lon),
                     (n * (1.0 - ellipsoid.e2) + h) * np.sin(lat)], axis=-1)


def geodetic_from_ecef(xyz_ecef_m, ellipsoid: Ellipsoid = WGS84) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Geodetic latitude, longitude (rad) and ellipsoidal height (m) from ECEF coordinates (..., 3) in m."""
    xyz = np.asarray(xyz_ecef_m, float)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    e2, a = ellipsoid.e2, ellipsoid.a_m
    p = np.hypot(x, y)
    lon = np.arctan2(y, x)
    lat = np.arctan2(z, p * (1.0 - e2))
    for _ in range(8):  # converges to < 1e-15 rad within 5 iterations for |h| < 100 km
        s, c = np.sin(lat), np.cos(lat)
        n = a / np.sqrt(1.0 - e2 * s * s)
        h = p * c + z * s - a * np.sqrt(1.0 - e2 * s * s)
        lat = np.arctan2(z, p * (1.0 - e2 * n / (n + h)))
    s, c = np.sin(lat), np.cos(lat)
    h = p * c + z * s - a * np.sqrt(1.0 - e2 * s * s)
    return lat, lon, h


def rotation_enu_from_ecef(lat_rad, lon_rad) -> np.ndarray:
    """Rotation (..., 3, 3) taking ECEF vector components to East-North-Up components at (lat, lon) in rad."""
    lat, lon = np.broadcast_arrays(np.asarray(lat_rad, float), np.asarray(lon_rad, float))
    sp, cp, sl, cl = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    zero = np.zeros_like(lat)
    return np.stack([-sl, cl, zero,
                     -sp * cl, -sp * sl, cp,
                     cp * cl, cp * sl, sp], axis=-1).reshape(lat.shape + (3, 3))


# the navigation frame North-East-Down and the ENU frame at the same point share their axes
ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# the common aerial mounting: camera x = body x (along flight), camera y = -body y, camera z = -body z
BODY_FROM_CAMERA_AERIAL = np.diag([1.0, -1.0, -1.0])


def rotation_ned_from_body(roll_rad, pitch_rad, heading_rad) -> np.ndarray:
    """Rotation (..., 3, 3) IMU body (x fwd, y right, z down) -> NED: Rz(heading) Ry(pitch) Rx(roll), rad."""
    r, p, y = np.broadcast_arrays(np.asarray(roll_rad, float), np.asarray(pitch_rad, float),
                                  np.asarray(heading_rad, float))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
                     sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
                     -sp, cp * sr, cp * cr], axis=-1).reshape(r.shape + (3, 3))


def navigation_from_rotation(R_ned_from_body) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roll, pitch (in [-pi/2, pi/2]) and heading (in [0, 2 pi)) in rad from rotations body -> NED (..., 3, 3)."""
    R = np.asarray(R_ned_from_body, float)
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    pitch = -np.arcsin(np.clip(R[..., 2, 0], -1.0, 1.0))
    heading = np.mod(np.arctan2(R[..., 1, 0], R[..., 0, 0]), 2.0 * np.pi)
    return roll, pitch, heading


def _check_rotation(R: np.ndarray, what: str) -> np.ndarray:
    R = np.asarray(R, float)
    if R.shape[-2:] != (3, 3):
        raise FrameError(f"{what} must be a 3x3 rotation matrix, got shape {R.shape}")
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max()
    if err > 1e-6 or np.any(np.linalg.det(R) < 0):
        raise FrameError(f"{what} is not a proper rotation (R^T R deviates by {err:.2g} from I or det < 0); "
                         f"a mirror such as diag(1, 1, -1) is no axis convention, use e.g. diag(1, -1, -1)")
    return R


# ---------------------------------------------------------------------------------------------------
# the local frame


def _horizontal_crs(crs: pyproj.CRS) -> pyproj.CRS:
    h = crs.sub_crs_list[0] if crs.is_compound else crs
    if h.is_geocentric:
        raise FrameError(f"the project CRS {crs.name!r} is geocentric; give a projected or geographic CRS "
                         f"(x/y or lon/lat plus a height)")
    if not (h.is_projected or h.is_geographic):
        raise FrameError(f"the project CRS {crs.name!r} is neither projected nor geographic")
    return h


@dataclass(frozen=True, eq=False)
class LocalFrame:
    """The topocentric ENU frame at a geodetic origin (rad, m) on the ellipsoid of a project CRS's datum."""

    crs_input: str  # the project CRS as the user gave it (anything pyproj accepts)
    lat0_rad: float
    lon0_rad: float
    h0_m: float = 0.0
    crs: pyproj.CRS = field(init=False, repr=False)
    ellipsoid: Ellipsoid = field(init=False, repr=False)
    _to_geo: pyproj.Transformer = field(init=False, repr=False)
    _from_geo: pyproj.Transformer = field(init=False, repr=False)
    _geo_unit_rad: float = field(init=False, repr=False)
    _pm_rad: float = field(init=False, repr=False)
    _r0: np.ndarray = field(init=False, repr=False)
    _origin_ecef: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        try:
            crs = pyproj.CRS.from_user_input(self.crs_input)
        except pyproj.exceptions.CRSError as e:
            raise FrameError(f"unknown CRS {self.crs_input!r} ({e}); give e.g. 'EPSG:32632'") from None
        if not (math.isfinite(self.lat0_rad) and abs(self.lat0_rad) <= math.pi / 2 + 1e-12
                and math.isfinite(self.lon0_rad) and math.isfinite(self.h0_m)):
            raise FrameError(f"local-frame origin lat {self.lat0_rad!r} rad, lon {self.lon0_rad!r} rad, "
                             f"h {self.h0_m!r} m is not a geodetic position (radians expected)")
        horizontal = _horizontal_crs(crs)
        geo = horizontal.geodetic_crs
        set_ = object.__setattr__
        set_(self, "crs", crs)
        set_(self, "ellipsoid", Ellipsoid.from_crs(geo))
        set_(self, "_to_geo", pyproj.Transformer.from_crs(horizontal, geo, always_xy=True))
        set_(self, "_from_geo", pyproj.Transformer.from_crs(geo, horizontal, always_xy=True))
        set_(self, "_geo_unit_rad", float(geo.axis_info[0].unit_conversion_factor))
        pm = geo.prime_meridian
        set_(self, "_pm_rad", float(pm.longitude) * float(pm.unit_conversion_factor))
        set_(self, "_r0", rotation_enu_from_ecef(self.lat0_rad, self.lon0_rad))
        set_(self, "_origin_ecef", ecef_from_geodetic(self.lat0_rad, self.lon0_rad, self.h0_m, self.ellipsoid))

    # --- construction and description

    @classmethod
    def from_origin_deg(cls, crs, lat0_deg: float, lon0_deg: float, h0_m: float = 0.0) -> "LocalFrame":
        """A local frame at an origin given in degrees (Greenwich) and ellipsoidal metres."""
        return cls(crs_input=_crs_text(crs), lat0_rad=math.radians(lat0_deg), lon0_rad=math.radians(lon0_deg),
                   h0_m=float(h0_m))

    @classmethod
    def from_projected_block(cls, crs, x_crs, y_crs, h0_m: float = 0.0) -> "LocalFrame":
        """A local frame at the centre of the bounding box of projected positions (CRS units), at height h0_m."""
        x, y = np.asarray(x_crs, float).ravel(), np.asarray(y_crs, float).ravel()
        if x.size == 0 or x.shape != y.shape or not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise FrameError("the block positions must be non-empty, equally long, finite arrays of x and y")
        probe = cls(crs_input=_crs_text(crs), lat0_rad=0.0, lon0_rad=0.0, h0_m=0.0)
        lat, lon = probe.geodetic_from_projected(0.5 * (x.min() + x.max()), 0.5 * (y.min() + y.max()))
        if not (np.isfinite(lat) and np.isfinite(lon)):
            raise FrameError(f"the block centre ({0.5 * (x.min() + x.max()):.3f}, {0.5 * (y.min() + y.max()):.3f})"
                             f" cannot be converted from {probe.crs.name!r} to geodetic; check the CRS and x/y")
        return cls(crs_input=probe.crs_input, lat0_rad=float(lat), lon0_rad=float(lon), h0_m=float(h0_m))

    @classmethod
    def from_geodetic_block(cls, crs, lat_rad, lon_rad, h0_m: float = 0.0) -> "LocalFrame":
        """A local frame at the centre of the lat/lon bounding box (rad) of a block, at height h0_m."""
        lat, lon = np.asarray(lat_rad, float).ravel(), np.asarray(lon_rad, float).ravel()
        if lat.size == 0 or lat.shape != lon.shape or not (np.all(np.isfinite(lat)) and np.all(np.isfinite(lon))):
            raise FrameError("the block positions must be non-empty, equally long, finite lat/lon arrays")
        ref = lon[0]
        lon_u = ref + np.angle(np.exp(1j * (lon - ref)))  # unwrap across the antimeridian
        lon0 = float(np.angle(np.exp(1j * 0.5 * (lon_u.min() + lon_u.max()))))
        return cls(crs_input=_crs_text(crs), lat0_rad=0.5 * float(lat.min() + lat.max()), lon0_rad=lon0,
                   h0_m=float(h0_m))

    def to_dict(self) -> dict:
        """A plain description (CRS text, origin in degrees and m) that ``from_dict`` restores."""
        return {"crs": self.crs_input, "lat0_deg": math.degrees(self.lat0_rad),
                "lon0_deg": math.degrees(self.lon0_rad), "h0_m": self.h0_m, "ellipsoid": self.ellipsoid.name}

    @classmethod
    def from_dict(cls, d: dict) -> "LocalFrame":
        """Inverse of ``to_dict``."""
        return cls.from_origin_deg(d["crs"], d["lat0_deg"], d["lon0_deg"], d.get("h0_m", 0.0))

    # --- positions

    def ecef_from_local(self, xyz_local_m) -> np.ndarray:
        """ECEF coordinates (..., 3) in m from local ENU coordinates (..., 3) in m."""
        return self._origin_ecef + np.asarray(xyz_local_m, float) @ self._r0

    def local_from_ecef(self, xyz_ecef_m) -> np.ndarray:
        """Local ENU coordinates (..., 3) in m from ECEF coordinates (..., 3) in m."""
        return (np.asarray(xyz_ecef_m, float) - self._origin_ecef) @ self._r0.T

    def local_from_geodetic(self, lat_rad, lon_rad, h_m) -> np.ndarray:
        """Local ENU coordinates (..., 3) in m from geodetic lat, lon (rad) and ellipsoidal height (m)."""
        return self.local_from_ecef(ecef_from_geodetic(lat_rad, lon_rad, h_m, self.ellipsoid))

    def geodetic_from_local(self, xyz_local_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Geodetic lat, lon (rad) and ellipsoidal height (m) from local ENU coordinates (..., 3) in m."""
        return geodetic_from_ecef(self.ecef_from_local(xyz_local_m), self.ellipsoid)

    def geodetic_from_projected(self, x_crs, y_crs) -> tuple[np.ndarray, np.ndarray]:
        """Geodetic lat, lon (rad, Greenwich) on the CRS's datum from projected x, y in the CRS's units."""
        x, y = np.broadcast_arrays(np.asarray(x_crs, float), np.asarray(y_crs, float))
        lon_u, lat_u = _transform(self._to_geo, x, y)
        return lat_u * self._geo_unit_rad, lon_u * self._geo_unit_rad + self._pm_rad

    def projected_from_geodetic(self, lat_rad, lon_rad) -> tuple[np.ndarray, np.ndarray]:
        """Projected x, y in the CRS's units from geodetic lat, lon (rad, Greenwich) on the CRS's datum."""
        lat, lon = np.broadcast_arrays(np.asarray(lat_rad, float), np.asarray(lon_rad, float))
        return _transform(self._from_geo, (lon - self._pm_rad) / self._geo_unit_rad, lat / self._geo_unit_rad)

    def local_from_projected(self, x_crs, y_crs, h_ellipsoidal_m) -> np.ndarray:
        """Local ENU coordinates (..., 3) in m from projected x, y (CRS units) and ellipsoidal height (m)."""
        lat, lon = self.geodetic_from_projected(x_crs, y_crs)
        return self.local_from_geodetic(lat, lon, h_ellipsoidal_m)

    def projected_from_local(self, xyz_local_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Projected x, y (CRS units) and ellipsoidal height (m) from local ENU coordinates (..., 3) in m."""
        lat, lon, h = self.geodetic_from_local(xyz_local_m)
        x, y = self.projected_from_geodetic(lat, lon)
        return x, y, h

    # --- directions

    def meridian_convergence_rad(self, lat_rad, lon_rad, step_rad: float = 1e-6) -> np.ndarray:
        """Angle (rad) from true north clockwise to grid north at geodetic points, from the projection's Jacobian."""
        lat, lon = np.broadcast_arrays(np.asarray(lat_rad, float), np.asarray(lon_rad, float))
        if _horizontal_crs(self.crs).is_geographic:
            return np.zeros(lat.shape)
        m, n = self.ellipsoid.radii_m(lat)
        xe1, _ = self.projected_from_geodetic(lat, lon + step_rad)
        xe0, _ = self.projected_from_geodetic(lat, lon - step_rad)
        xn1, _ = self.projected_from_geodetic(lat + step_rad, lon)
        xn0, _ = self.projected_from_geodetic(lat - step_rad, lon)
        dx_de = (xe1 - xe0) / (2.0 * step_rad * n * np.cos(lat))
        dx_dn = (xn1 - xn0) / (2.0 * step_rad * m)
        # grid north is the direction in which x stays constant: v = J^-1 (0, 1) ~ (-dx/dN, dx/dE) in (E, N)
        return np.arctan2(-dx_dn, dx_de)

    def rotation_enu_from_grid(self, lat_rad, lon_rad) -> np.ndarray:
        """Rotation (..., 3, 3) grid (grid east, grid north, up) -> ENU at geodetic points (rad)."""
        g = self.meridian_convergence_rad(lat_rad, lon_rad)
        c, s, zero, one = np.cos(g), np.sin(g), np.zeros_like(g), np.ones_like(g)
        return np.stack([c, s, zero, -s, c, zero, zero, zero, one], axis=-1).reshape(g.shape + (3, 3))

    def rotation_local_from_enu(self, lat_rad, lon_rad) -> np.ndarray:
        """Rotation (..., 3, 3) ENU at geodetic points (rad) -> the local frame: the earth-curvature tilt."""
        return self._r0 @ np.swapaxes(rotation_enu_from_ecef(lat_rad, lon_rad), -1, -2)

    def rotation_local_from_grid(self, lat_rad, lon_rad) -> np.ndarray:
        """Rotation (..., 3, 3) grid frame at geodetic points (rad) -> local frame (convergence and curvature)."""
        return self.rotation_local_from_enu(lat_rad, lon_rad) @ self.rotation_enu_from_grid(lat_rad, lon_rad)

    # --- attitudes

    def local_from_grid_angles(self, lat_rad, lon_rad, phi_rad, omega_rad, kappa_rad,
                               conv: AngleConvention | str = AngleConvention.PHI_OMEGA_KAPPA
                               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera angles (phi, omega, kappa) in rad in the local frame from those in the grid frame at the camera."""
        R_grid = rotation_from_angles(phi_rad, omega_rad, kappa_rad, conv)
        return angles_from_rotation(self.rotation_local_from_grid(lat_rad, lon_rad) @ R_grid, conv)

    def grid_from_local_angles(self, lat_rad, lon_rad, phi_rad, omega_rad, kappa_rad,
                               conv: AngleConvention | str = AngleConvention.PHI_OMEGA_KAPPA
                               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera angles (phi, omega, kappa) in rad in the grid frame at the camera from those in the local frame."""
        R_local = rotation_from_angles(phi_rad, omega_rad, kappa_rad, conv)
        R_grid = np.swapaxes(self.rotation_local_from_grid(lat_rad, lon_rad), -1, -2) @ R_local
        return angles_from_rotation(R_grid, conv)

    def local_rotation_from_navigation(self, lat_rad, lon_rad, roll_rad, pitch_rad, heading_rad,
                                       body_from_camera=BODY_FROM_CAMERA_AERIAL,
                                       heading_reference: str = "true") -> np.ndarray:
        """R_local_from_camera (..., 3, 3) from IMU roll, pitch, heading (rad; NED at the camera)."""
        heading = self._true_heading(lat_rad, lon_rad, heading_rad, heading_reference)
        b = _check_rotation(body_from_camera, "body_from_camera")
        R_enu = ENU_FROM_NED @ rotation_ned_from_body(roll_rad, pitch_rad, heading) @ b
        return self.rotation_local_from_enu(lat_rad, lon_rad) @ R_enu

    def navigation_from_local_rotation(self, lat_rad, lon_rad, R_local_from_camera,
                                       body_from_camera=BODY_FROM_CAMERA_AERIAL,
                                       heading_reference: str = "true"
                                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """IMU roll, pitch, heading (rad; NED at the camera) from R_local_from_camera (..., 3, 3)."""
        b = _check_rotation(body_from_camera, "body_from_camera")
        R_enu = np.swapaxes(self.rotation_local_from_enu(lat_rad, lon_rad), -1, -2) @ np.asarray(
            R_local_from_camera, float)
        roll, pitch, heading = navigation_from_rotation(ENU_FROM_NED.T @ R_enu @ b.T)
        if heading_reference == "grid":
            heading = np.mod(heading - self.meridian_convergence_rad(lat_rad, lon_rad), 2.0 * np.pi)
        return roll, pitch, heading

    def local_angles_from_navigation(self, lat_rad, lon_rad, roll_rad, pitch_rad, heading_rad,
                                     conv: AngleConvention | str = AngleConvention.PHI_OMEGA_KAPPA,
                                     body_from_camera=BODY_FROM_CAMERA_AERIAL, heading_reference: str = "true"
                                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera angles (phi, omega, kappa) in rad in the local frame from IMU roll, pitch, heading (rad)."""
        R = self.local_rotation_from_navigation(lat_rad, lon_rad, roll_rad, pitch_rad, heading_rad,
                                                body_from_camera, heading_reference)
        return angles_from_rotation(R, conv)

    def navigation_from_local_angles(self, lat_rad, lon_rad, phi_rad, omega_rad, kappa_rad,
                                     conv: AngleConvention | str = AngleConvention.PHI_OMEGA_KAPPA,
                                     body_from_camera=BODY_FROM_CAMERA_AERIAL, heading_reference: str = "true"
                                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """IMU roll, pitch, heading (rad) from camera angles (phi, omega, kappa) in rad in the local frame."""
        return self.navigation_from_local_rotation(lat_rad, lon_rad,
                                                   rotation_from_angles(phi_rad, omega_rad, kappa_rad, conv),
                                                   body_from_camera, heading_reference)

    def _true_heading(self, lat_rad, lon_rad, heading_rad, heading_reference: str):
        if heading_reference == "true":
            return np.asarray(heading_rad, float)
        if heading_reference == "grid":
            return np.asarray(heading_rad, float) + self.meridian_convergence_rad(lat_rad, lon_rad)
        raise FrameError(f"heading_reference must be 'true' or 'grid', got {heading_reference!r}")


def _transform(transformer: pyproj.Transformer, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply a 2-D transformer to equally shaped arrays of any shape (pyproj wants scalars or flat arrays)."""
    if a.size == 1:
        p, q = transformer.transform(float(a.ravel()[0]), float(b.ravel()[0]), errcheck=False)
        return np.full(a.shape, p, float), np.full(a.shape, q, float)
    p, q = transformer.transform(np.ascontiguousarray(a.ravel()), np.ascontiguousarray(b.ravel()), errcheck=False)
    return np.asarray(p, float).reshape(a.shape), np.asarray(q, float).reshape(a.shape)


def _crs_text(crs) -> str:
    if isinstance(crs, pyproj.CRS):
        auth = crs.to_authority()
        return f"{auth[0]}:{auth[1]}" if auth else crs.to_wkt()
    return str(crs)


# ---------------------------------------------------------------------------------------------------
# heights


@dataclass(frozen=True, eq=False)
class Geoid:
    """Geoid undulation N (m) for h_ellipsoidal = H_orthometric + N: none, a constant, or a lat/lon grid."""

    kind: str  # "none" | "constant" | "grid"
    constant_m: float = 0.0
    grid_m: np.ndarray | None = None  # (rows, cols) undulations, m
    # rasterio affine (a, b, c, d, e, f) of the grid: lon_deg = a*col + b*row + c, lat_deg = d*col + e*row + f,
    # with (col, row) = (0, 0) the top-left corner of the top-left cell (GDAL/rasterio convention)
    affine: tuple[float, float, float, float, float, float] | None = None
    name: str = ""

    def __post_init__(self):
        if self.kind not in ("none", "constant", "grid"):
            raise GeoidError(f"geoid kind must be 'none', 'constant' or 'grid', got {self.kind!r}")
        if self.kind == "constant" and not (math.isfinite(self.constant_m) and abs(self.constant_m) < 200.0):
            raise GeoidError(f"a geoid undulation of {self.constant_m!r} m is impossible (|N| < 110 m on Earth); "
                             f"give N in metres")
        if self.kind == "grid":
            g = np.asarray(self.grid_m, float) if self.grid_m is not None else None
            if g is None or g.ndim != 2 or min(g.shape) < 2:
                raise GeoidError(f"geoid grid {self.name!r} must be a 2-D array of at least 2 x 2 cells")
            if self.affine is None or len(self.affine) < 6:
                raise GeoidError(f"geoid grid {self.name!r} needs its affine transform (a, b, c, d, e, f)")
            a, b, c, d, e, f = (float(v) for v in tuple(self.affine)[:6])
            if abs(b) > 1e-12 or abs(d) > 1e-12 or a == 0 or e == 0:
                raise GeoidError(f"geoid grid {self.name!r} must be north-up without rotation (b = d = 0), "
                                 f"got affine {tuple(self.affine)[:6]}")
            finite = g[np.isfinite(g)]
            if finite.size and np.abs(finite).max() > 200.0:
                raise GeoidError(f"geoid grid {self.name!r} has values up to {np.abs(finite).max():.1f}: "
                                 f"not undulations in metres (nodata not masked, or a scale factor missing?)")
            object.__setattr__(self, "grid_m", g)
            object.__setattr__(self, "affine", (a, b, c, d, e, f))

    @classmethod
    def none(cls) -> "Geoid":
        """Heights are already ellipsoidal: N = 0 on purpose."""
        return cls(kind="none")

    @classmethod
    def constant(cls, undulation_m: float) -> "Geoid":
        """One undulation N (m) for the whole block."""
        return cls(kind="constant", constant_m=float(undulation_m))

    @classmethod
    def from_grid(cls, grid_m, affine, name: str, nodata: float | None = None) -> "Geoid":
        """A grid of undulations (m) on a lat/lon raster with a rasterio affine (degrees); nodata cells masked."""
        g = np.array(grid_m, float)
        if nodata is not None:
            g[g == nodata] = np.nan
        return cls(kind="grid", grid_m=g, affine=tuple(affine)[:6], name=str(name))

    @property
    def description(self) -> str:
        """What was used, for reports: 'none (...)', 'constant N = 47.3 m' or 'grid <name> (...)'."""
        if self.kind == "none":
            return "none (heights are ellipsoidal)"
        if self.kind == "constant":
            return f"constant N = {self.constant_m:g} m"
        rows, cols = self.grid_m.shape
        return f"grid {self.name} ({rows} x {cols} cells, bilinear)"

    def undulation_m(self, lat_rad, lon_rad) -> np.ndarray:
        """Geoid undulation N (m) at geodetic lat, lon (rad)."""
        lat = np.asarray(lat_rad, float)
        lon = np.asarray(lon_rad, float)
        shape = np.broadcast_shapes(lat.shape, lon.shape)
        if self.kind == "none":
            return np.zeros(shape)
        if self.kind == "constant":
            return np.full(shape, self.constant_m)
        return self._bilinear(np.broadcast_to(np.degrees(lat), shape), np.broadcast_to(np.degrees(lon), shape))

    def ellipsoidal_from_orthometric(self, H_m, lat_rad, lon_rad) -> np.ndarray:
        """Ellipsoidal height h = H + N (m) from orthometric height H (m) at lat, lon (rad)."""
        return np.asarray(H_m, float) + self.undulation_m(lat_rad, lon_rad)

    def orthometric_from_ellipsoidal(self, h_m, lat_rad, lon_rad) -> np.ndarray:
        """Orthometric height H = h - N (m) from ellipsoidal height h (m) at lat, lon (rad)."""
        return np.asarray(h_m, float) - self.undulation_m(lat_rad, lon_rad)

    def _bilinear(self, lat_deg: np.ndarray, lon_deg: np.ndarray) -> np.ndarray:
        g = self.grid_m
        rows, cols = g.shape
        a, _, c, _, e, f = self.affine
        span_deg = abs(a) * cols
        wraps = abs(span_deg - 360.0) < 1e-6 * 360.0
        lon_min = min(c, c + a * cols)
        # bring longitudes into the grid's range (grids may use -180..180 or 0..360)
        lon = lon_min + np.mod(lon_deg - lon_min, 360.0)
        u = (lon - c) / a - 0.5  # column of cell centres
        v = (lat_deg - f) / e - 0.5  # row of cell centres
        if wraps:
            u = np.mod(u, cols)
            ok_u = np.ones(u.shape, bool)
        else:
            ok_u = (u >= -0.5 - 1e-9) & (u <= cols - 0.5 + 1e-9)
            u = np.clip(u, 0.0, cols - 1.0)
        ok_v = (v >= -0.5 - 1e-9) & (v <= rows - 0.5 + 1e-9)
        bad = ~(ok_u & ok_v) | ~np.isfinite(u) | ~np.isfinite(v)
        if np.any(bad):
            k = int(np.flatnonzero(bad.ravel())[0])
            lat_lo, lat_hi = sorted((f, f + e * rows))
            raise GeoidError(f"geoid grid {self.name!r} covers lat {lat_lo:g}..{lat_hi:g}, lon {lon_min:g}.."
                             f"{lon_min + span_deg:g} deg; point lat {lat_deg.ravel()[k]:.6f}, lon "
                             f"{lon_deg.ravel()[k]:.6f} deg ({int(bad.sum())} points) is outside: use a grid "
                             f"that covers the block")
        v = np.clip(v, 0.0, rows - 1.0)
        j0 = np.floor(u).astype(int)
        i0 = np.minimum(np.floor(v).astype(int), rows - 2)
        du, dv = u - j0, v - i0
        j1 = (j0 + 1) % cols if wraps else np.minimum(j0 + 1, cols - 1)
        j0 = np.minimum(j0, cols - 1)
        if not wraps:
            du = np.where(j0 == cols - 1, 0.0, du)
        n00, n01, n10, n11 = g[i0, j0], g[i0, j1], g[i0 + 1, j0], g[i0 + 1, j1]
        val = (1 - dv) * ((1 - du) * n00 + du * n01) + dv * ((1 - du) * n10 + du * n11)
        if not np.all(np.isfinite(val)):
            k = int(np.flatnonzero(~np.isfinite(val).ravel())[0])
            raise GeoidError(f"geoid grid {self.name!r} has no data around lat {lat_deg.ravel()[k]:.6f}, lon "
                             f"{lon_deg.ravel()[k]:.6f} deg: fill the grid or use another one")
        return val


# ---------------------------------------------------------------------------------------------------
# sanity checks of user input


def _area_bounds(crs: pyproj.CRS):
    area = crs.area_of_use
    if area is None and crs.is_compound:
        area = crs.sub_crs_list[0].area_of_use
    return area


def _inside(area, lat_deg: np.ndarray, lon_deg: np.ndarray, margin_deg: float) -> np.ndarray:
    w, s, e, n = area.west, area.south, area.east, area.north
    lon = (np.asarray(lon_deg, float) + 180.0) % 360.0 - 180.0
    ok_lat = (lat_deg >= s - margin_deg) & (lat_deg <= n + margin_deg)
    if e - w >= 360.0 - 1e-9:
        ok_lon = np.ones(lon.shape, bool)
    elif w <= e:
        ok_lon = (lon >= w - margin_deg) & (lon <= e + margin_deg)
    else:  # crosses the antimeridian
        ok_lon = (lon >= w - margin_deg) | (lon <= e + margin_deg)
    return ok_lat & ok_lon & np.isfinite(lat_deg) & np.isfinite(lon_deg)


def _area_text(area) -> str:
    return f"{area.name.rstrip('.')} (lon {area.west:g}..{area.east:g}, lat {area.south:g}..{area.north:g} deg)"


def check_lat_lon_deg(lat_deg, lon_deg, source: str, crs=None, margin_deg: float = 0.5) -> str:
    """Raise if latitudes/longitudes (deg) are impossible, swapped, or outside the CRS's area; say what was checked."""
    lat = np.atleast_1d(np.asarray(lat_deg, float))
    lon = np.atleast_1d(np.asarray(lon_deg, float))
    if lat.shape != lon.shape:
        raise FrameError(f"{source}: latitude and longitude columns have different lengths")
    if not (np.all(np.isfinite(lat)) and np.all(np.isfinite(lon))):
        raise FrameError(f"{source}: latitude/longitude contain empty or non-numeric values")
    if np.any(np.abs(lat) > 90.0):
        worst = float(lat[np.argmax(np.abs(lat))])
        if np.all(np.abs(lon) <= 90.0):
            raise SwappedCoordinatesError(
                f"{source}: latitude {worst:g} deg is beyond +/-90 while every longitude is within +/-90: the "
                f"latitude and longitude columns look swapped; exchange them")
        raise FrameError(f"{source}: latitude {worst:g} deg is beyond +/-90; latitudes must be in degrees")
    if np.any(lon < -180.0) or np.any(lon > 360.0):
        raise FrameError(f"{source}: longitude {float(lon[np.argmax(np.abs(lon))]):g} deg is beyond -180..360; "
                         f"longitudes must be in degrees")
    if crs is None:
        return "latitude/longitude within their ranges (no CRS area checked)"
    crs = pyproj.CRS.from_user_input(crs)
    area = _area_bounds(crs)
    if area is None:
        return f"latitude/longitude within their ranges; CRS {crs.name!r} has no area of use: not checked"
    inside = _inside(area, lat, lon, margin_deg)
    if not np.all(inside):
        if np.all(np.abs(lon) <= 90.0) and np.all(_inside(area, lon, lat, margin_deg)):
            raise SwappedCoordinatesError(
                f"{source}: positions fall outside the area of use of {crs.name!r}, {_area_text(area)}, but "
                f"would fall inside with latitude and longitude exchanged: the columns look swapped")
        k = int(np.flatnonzero(~inside)[0])
        raise AreaOfUseError(
            f"{source}: {int((~inside).sum())} of {lat.size} positions (first: lat {lat[k]:g}, lon {lon[k]:g} deg) "
            f"are outside the area of use of {crs.name!r}, {_area_text(area)}: check the CRS and the columns")
    return f"within the area of use of {crs.name!r} (+/-{margin_deg:g} deg)"


def check_projected_xy(crs, x_crs, y_crs, source: str, margin_deg: float = 0.5) -> str:
    """Raise if projected positions (CRS units) are swapped or outside the CRS's area of use; say what was checked."""
    crs = pyproj.CRS.from_user_input(crs)
    frame = LocalFrame(crs_input=_crs_text(crs), lat0_rad=0.0, lon0_rad=0.0)
    x = np.atleast_1d(np.asarray(x_crs, float))
    y = np.atleast_1d(np.asarray(y_crs, float))
    if x.shape != y.shape:
        raise FrameError(f"{source}: x and y columns have different lengths")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise FrameError(f"{source}: x/y contain empty or non-numeric values")
    lat, lon = (np.degrees(v) for v in frame.geodetic_from_projected(x, y))
    area = _area_bounds(crs)
    if area is None:
        if not (np.all(np.isfinite(lat)) and np.all(np.isfinite(lon))):
            raise FrameError(f"{source}: some x/y cannot be converted from {crs.name!r} to lat/lon: check the CRS")
        return f"x/y convertible; CRS {crs.name!r} has no area of use: not checked"
    inside = _inside(area, lat, lon, margin_deg)
    if np.all(inside):
        return f"within the area of use of {crs.name!r} (+/-{margin_deg:g} deg)"
    lat_s, lon_s = (np.degrees(v) for v in frame.geodetic_from_projected(y, x))
    if np.all(_inside(area, lat_s, lon_s, margin_deg)):
        raise SwappedCoordinatesError(
            f"{source}: positions fall outside the area of use of {crs.name!r}, {_area_text(area)}, but would "
            f"fall inside with x and y exchanged: the x (easting) and y (northing) columns look swapped")
    k = int(np.flatnonzero(~inside)[0])
    where = (f"lat {lat[k]:.4f}, lon {lon[k]:.4f} deg" if np.isfinite(lat[k]) and np.isfinite(lon[k])
             else "not convertible")
    raise AreaOfUseError(
        f"{source}: {int((~inside).sum())} of {x.size} positions (first: x {x[k]:.3f}, y {y[k]:.3f} -> {where}) "
        f"are outside the area of use of {crs.name!r}, {_area_text(area)}: is this the right CRS (zone)?")


_RAD_PER_UNIT = {"rad": 1.0, "deg": math.pi / 180.0, "gon": math.pi / 200.0}


def check_attitude_units(tilt1, tilt2, rotation, unit: str, source: str, max_tilt_deg: float | None = 15.0
                         ) -> str:
    """Raise if attitude values contradict their unit ('rad', 'deg', 'gon'); tilts are phi/omega or roll/pitch."""
    if unit not in _RAD_PER_UNIT:
        raise AngleUnitError(f"{source}: unknown angle unit {unit!r}; use rad, deg or gon")
    cols = [np.atleast_1d(np.asarray(v, float)) for v in (tilt1, tilt2, rotation)]
    for v in cols:
        if not np.all(np.isfinite(v)):
            raise AngleUnitError(f"{source}: attitude angles contain empty or non-numeric values")
    full_turn = {"rad": 2.0 * math.pi, "deg": 360.0, "gon": 400.0}[unit]
    biggest = max(float(np.abs(v).max()) for v in cols)
    if biggest > full_turn + 1e-9:
        hint = ("the values look like degrees or gon: name the column _deg or _gon" if unit == "rad"
                else "the values are not angles in this unit: check the column")
        raise AngleUnitError(f"{source}: |angle| up to {biggest:g} exceeds a full turn ({full_turn:g} {unit}); "
                             f"{hint}")
    if max_tilt_deg is None:
        return f"angles within a full turn ({unit}); tilt not checked"
    tilt_deg = np.degrees(np.maximum(np.abs(cols[0]), np.abs(cols[1])) * _RAD_PER_UNIT[unit])
    worst = float(tilt_deg.max())
    if worst > max_tilt_deg:
        hints = []
        if unit == "rad" and worst / 57.29577951308232 <= 90.0:
            hints.append(f"read as degrees the tilt would be {worst / 57.29577951308232:.3g} deg: the column is "
                         f"probably in degrees, name it _deg")
        if abs(worst - 180.0) < max_tilt_deg:
            hints.append("a tilt near 180 deg also results from a camera frame with z looking down (computer-"
                         "vision convention); ours has z towards the back of the camera (docs/frames.md)")
        hints.append("check the unit and the angle order, or pass max_tilt_deg=None for oblique images")
        raise AngleUnitError(f"{source}: a tilt of {worst:.1f} deg is implausible for a vertical aerial photograph "
                             f"(limit {max_tilt_deg:g} deg): " + "; ".join(hints))
    return f"angles within a full turn ({unit}), tilts below {max_tilt_deg:g} deg"
