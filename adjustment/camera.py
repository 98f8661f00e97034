"""Frame-camera model: collinearity (seed eq. 1), principal point and lens distortion, in film millimetres.

Frames: the camera frame has x to the right and y up in the film plane (the fiducial system), z towards
the perspective centre's back, so that object points in front of the camera have negative camera z.
The film coordinate of a ray is ``xy_film = pp + xy_ideal + distortion(xy_ideal)`` with
``xy_ideal = -f * (x_c, y_c) / z_c`` and ``(x_c, y_c, z_c) = R^T (X - X_S)`` (seed eq. 1).
Distortion is that of a calibration report: the displacement of the image point from its ideal
position (positive outwards), Brown's model with radial ``k1..k3`` (mm^-2, mm^-4, mm^-6) and decentering
``p1, p2`` (mm^-1) on the ideal coordinates relative to the principal point.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import AdjustmentInputError


@dataclass(frozen=True, kw_only=True)
class Camera:
    """Interior orientation of a metric frame camera; lengths in mm."""

    name: str = "camera"
    focal_mm: float
    pp_mm: tuple[float, float] = (0.0, 0.0)
    radial_k: tuple[float, float, float] = (0.0, 0.0, 0.0)
    decentering_p: tuple[float, float] = (0.0, 0.0)
    format_mm: tuple[float, float] = (230.0, 230.0)
    fiducial_ids: tuple[str, ...] = ()
    fiducials_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    # digital frame cameras: pixel pitch and sensor size instead of fiducials (None for film)
    pixel_pitch_um: float | None = None
    sensor_px: tuple[int, int] | None = None


def distortion_mm(xy_mm: np.ndarray, radial_k, decentering_p) -> np.ndarray:
    """Lens distortion (n, 2) in mm at ideal coordinates xy_mm (n, 2) relative to the principal point."""
    xy = np.asarray(xy_mm, float)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    k1, k2, k3 = radial_k
    p1, p2 = decentering_p
    radial = k1 * r2 + k2 * r2**2 + k3 * r2**3
    dx = x * radial + p1 * (r2 + 2 * x * x) + 2 * p2 * x * y
    dy = y * radial + p2 * (r2 + 2 * y * y) + 2 * p1 * x * y
    return np.stack([dx, dy], axis=-1)


def radial_k_from_table(radius_mm, distortion_um) -> tuple[float, float, float]:
    """Fit k1..k3 of ``dr = k1 r^3 + k2 r^5 + k3 r^7`` (mm) to a calibration report's radial table (um)."""
    r = np.asarray(radius_mm, float)
    dr = np.asarray(distortion_um, float) * 1e-3
    if r.size < 3:
        raise AdjustmentInputError(f"a radial distortion table needs at least 3 rows to fit k1..k3, got {r.size}")
    # scale the columns so the normal equations are well conditioned
    s = max(float(np.abs(r).max()), 1.0)
    a = np.stack([(r / s) ** 3, (r / s) ** 5, (r / s) ** 7], axis=1)
    coef, *_ = np.linalg.lstsq(a, dr, rcond=None)
    return float(coef[0] / s**3), float(coef[1] / s**5), float(coef[2] / s**7)


def camera_from_object(xyz_m: np.ndarray, center_m: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Camera-frame coordinates R^T (X - X_S), (n, 3), for points and the orientation of each point's image."""
    d = np.asarray(xyz_m, float) - np.asarray(center_m, float)
    return np.einsum("...ji,...j->...i", np.asarray(R, float), d)


def film_from_camera(xyz_cam: np.ndarray, camera: Camera) -> np.ndarray:
    """Film coordinates (n, 2) in mm of camera-frame points (n, 3): seed eq. (1) plus pp and distortion."""
    xyz_cam = np.asarray(xyz_cam, float)
    ideal = -camera.focal_mm * xyz_cam[..., :2] / xyz_cam[..., 2:3]
    return np.asarray(camera.pp_mm) + ideal + distortion_mm(ideal, camera.radial_k, camera.decentering_p)


def project(xyz_m: np.ndarray, center_m: np.ndarray, R: np.ndarray, camera: Camera) -> np.ndarray:
    """Film coordinates (n, 2) in mm of object points seen from centres with rotations (broadcast per row)."""
    return film_from_camera(camera_from_object(xyz_m, center_m, R), camera)


def ideal_from_film(xy_film_mm: np.ndarray, camera: Camera, iterations: int = 8) -> np.ndarray:
    """Invert ``film_from_camera``'s 2-D part: ideal coordinates (mm, relative to pp) from film coordinates."""
    target = np.asarray(xy_film_mm, float) - np.asarray(camera.pp_mm)
    ideal = target.copy()
    for _ in range(iterations):
        ideal = target - distortion_mm(ideal, camera.radial_k, camera.decentering_p)
    return ideal


def ray_from_film(xy_film_mm: np.ndarray, R: np.ndarray, camera: Camera) -> np.ndarray:
    """Unit ray directions (n, 3) in the object frame for film coordinates and the image rotations."""
    ideal = ideal_from_film(xy_film_mm, camera)
    v = np.concatenate([ideal, np.full(ideal.shape[:-1] + (1,), -camera.focal_mm)], axis=-1)
    d = np.einsum("...ij,...j->...i", np.asarray(R, float), v)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)
