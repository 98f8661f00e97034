"""POS systematic-error model: groups (per strip or per block), reference times t0, known calibrations,
and approximate exterior orientation from the POS (direct georeferencing). Seed eqs. (3)-(5), (7)-(8)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from .block import PosObservations
from .errors import AdjustmentInputError
from .rotation import AngleConvention, angles_from_rotation, rotation_from_angles


class Grouping(StrEnum):
    """How a POS shift or drift is shared: one per strip, one for the block, or not estimated."""

    NONE = "none"
    STRIP = "strip"
    BLOCK = "block"


@dataclass(frozen=True)
class PosGroups:
    """Group index of every POS exposure and the group's reference time t0 (first exposure, seed eq. 7)."""

    grouping: Grouping
    index: np.ndarray  # (m,) group of each POS row
    labels: list[str]  # one per group, e.g. "strip 3" or "block"
    t0_s: np.ndarray  # (n_groups,)
    dt_s: np.ndarray  # (m,) t - t0 of each POS row

    @property
    def n(self) -> int:
        """Number of groups."""
        return len(self.labels)


def pos_groups(pos: PosObservations, grouping: Grouping | str) -> PosGroups:
    """Groups of the POS rows for a shift/drift model; t0 is the first exposure time of each group."""
    grouping = Grouping(grouping)
    m = len(pos.image_index)
    if grouping == Grouping.NONE:
        return PosGroups(grouping, np.zeros(m, int), [], np.zeros(0), np.zeros(m))
    if grouping == Grouping.BLOCK:
        index = np.zeros(m, int)
        labels = ["block"]
    else:
        strips, index = np.unique(np.asarray(pos.strip), return_inverse=True)
        labels = [f"strip {int(s)}" for s in strips]
    t = np.asarray(pos.time_s, float)
    t = np.where(np.isfinite(t), t, 0.0)  # no times (positions only): shifts need none, drifts are not formed
    t0 = np.array([t[index == g].min() for g in range(len(labels))])
    return PosGroups(grouping, index, labels, t0, t - t0[index])


@dataclass(frozen=True, kw_only=True)
class PosCalibration:
    """Known POS corrections (from a calibration field, or the truth of a simulation).

    Shifts and drifts are indexed like ``np.unique(pos.strip)`` when ``grouping`` is "strip" (one row per
    strip) or have one row for "block". Angles in rad in the POS angle convention.
    """

    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    boresight_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    grouping: Grouping = Grouping.STRIP
    gnss_shift_m: np.ndarray | None = None  # (n_groups, 3)
    gnss_drift_m_s: np.ndarray | None = None
    imu_shift_rad: np.ndarray | None = None
    imu_drift_rad_s: np.ndarray | None = None


def apply_pos_calibration(pos: PosObservations, cal: PosCalibration) -> PosObservations:
    """POS observations with known shifts and drifts removed (seed eqs. 7-8); lever and boresight stay."""
    groups = pos_groups(pos, cal.grouping)
    xyz = np.array(pos.antenna_xyz_m, float)
    ang = np.array(pos.angles_rad, float)
    for name, arr, target, per_s in (("gnss_shift_m", cal.gnss_shift_m, xyz, False),
                                     ("gnss_drift_m_s", cal.gnss_drift_m_s, xyz, True),
                                     ("imu_shift_rad", cal.imu_shift_rad, ang, False),
                                     ("imu_drift_rad_s", cal.imu_drift_rad_s, ang, True)):
        if arr is None:
            continue
        arr = np.asarray(arr, float)
        if arr.shape != (groups.n, 3):
            raise AdjustmentInputError(
                f"PosCalibration.{name} has shape {arr.shape}; it needs one row of 3 values per "
                f"{cal.grouping.value} group ({groups.n} groups: {', '.join(groups.labels[:4])}...)")
        corr = arr[groups.index] * (groups.dt_s[:, None] if per_s else 1.0)
        target -= corr
    return replace(pos, antenna_xyz_m=xyz, angles_rad=ang)


def eo_from_pos(pos: PosObservations, n_images: int, lever_arm_m, boresight_rad, conv: AngleConvention | str
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Direct georeferencing: centres X_S = X_A - R L and angles of R = R_IMU R_B (seed eqs. 3-4).

    Returns centres (n_images, 3) m, angles (n_images, 3) rad in convention ``conv`` and a mask of the
    images that have POS.
    """
    conv = AngleConvention(conv)
    pc = AngleConvention(pos.convention)
    R_imu = rotation_from_angles(*np.asarray(pos.angles_rad, float).T, conv=pc)
    RB = rotation_from_angles(*np.asarray(boresight_rad, float), conv=pc)
    R = R_imu @ RB
    C = np.asarray(pos.antenna_xyz_m, float) - R @ np.asarray(lever_arm_m, float)
    centers = np.full((n_images, 3), np.nan)
    angles = np.full((n_images, 3), np.nan)
    has = np.zeros(n_images, bool)
    idx = np.asarray(pos.image_index, int)
    centers[idx] = C
    angles[idx] = np.stack(angles_from_rotation(R, conv=conv), axis=-1)
    has[idx] = True
    return centers, angles, has
