"""The block as the adjustment sees it: observations and approximate values as arrays, in a local
Cartesian object frame (metres) and the film frame (mm). Built by the pipeline's import stage or by the
simulator; consumed by the adjustment. No file I/O here."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .camera import Camera
from .rotation import AngleConvention


@dataclass(kw_only=True)
class ImageObservations:
    """Image coordinates of object points, one row per (point, image) measurement."""

    image_index: np.ndarray  # (n,) int, index into Block.image_ids
    point_index: np.ndarray  # (n,) int, index into Block.point_ids
    xy_film_mm: np.ndarray  # (n, 2) film coordinates, mm
    sigma_mm: np.ndarray  # (n,) a-priori standard deviation per coordinate, mm

    def __len__(self) -> int:
        return int(self.image_index.shape[0])


@dataclass(kw_only=True)
class PosObservations:
    """GNSS antenna positions and IMU attitudes per exposure (seed eqs. 3-5, 7-8)."""

    image_index: np.ndarray  # (m,) int
    time_s: np.ndarray  # (m,) exposure time, s
    strip: np.ndarray  # (m,) int strip number (drift models are per strip or per block)
    antenna_xyz_m: np.ndarray  # (m, 3) antenna phase centre in the local object frame, m
    angles_rad: np.ndarray  # (m, 3) IMU attitude (phi, omega, kappa) of the camera, rad
    sigma_xyz_m: np.ndarray  # (m, 3)
    sigma_angles_rad: np.ndarray  # (m, 3)
    convention: AngleConvention = AngleConvention.PHI_OMEGA_KAPPA


@dataclass(kw_only=True)
class GroundPoints:
    """Surveyed object points: control (enter the adjustment) or check (never enter it)."""

    point_index: np.ndarray  # (k,) int, index into Block.point_ids
    xyz_m: np.ndarray  # (k, 3) local object frame, m
    sigma_xyz_m: np.ndarray  # (k, 3); zeros mean a fixed (error-free) control point
    is_check: np.ndarray  # (k,) bool


@dataclass(kw_only=True)
class Block:
    """Everything the bundle adjustment needs, in one place."""

    camera: Camera
    image_ids: list[str]
    point_ids: list[str]
    observations: ImageObservations
    ground: GroundPoints
    pos: PosObservations | None = None
    convention: AngleConvention = AngleConvention.PHI_OMEGA_KAPPA
    # approximate values (may be filled by the adjustment itself from POS and intersection)
    approx_centers_m: np.ndarray | None = None  # (n_images, 3)
    approx_angles_rad: np.ndarray | None = None  # (n_images, 3) (phi, omega, kappa)
    approx_points_m: np.ndarray | None = None  # (n_points, 3)
    # ground measurements between object points (adjustment.geodetic.GeodeticObservations)
    geodetic: object | None = None
    # the local frame of the coordinates (adjustment.frames.LocalFrame): the earth curvature of the geodetic
    # observations; None: Z is the height and the Z axis the vertical everywhere
    frame: object | None = None
    meta: dict = field(default_factory=dict)
