"""Observation equations of the POS-supported bundle adjustment and their analytic Jacobians.

Vectorised over all observations of a type (no Python loop per observation). Frames and units:
EO = (X_S, Y_S, Z_S) in the local object frame (m) and three angles (rad) in the adjustment's angle
convention; object points in m; film coordinates in mm; APs and interior corrections in um; lever arm in the
camera frame (m); boresight (phi_I, omega_I, kappa_I) in rad in the POS angle convention; GNSS shift (m) and
drift (m/s); IMU shift (rad) and drift (rad/s).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .additional import APSet, ap_basis
from .camera import Camera, distortion_mm
from .rotation import AngleConvention, angles_from_rotation, rotation_derivatives, rotation_from_angles


@dataclass
class ImageJacobians:
    """Predicted film coordinates (n, 2) mm and d(film)/d(unknowns) for n image observations."""

    xy_film_mm: np.ndarray
    eo: np.ndarray  # (n, 2, 6) w.r.t. (X_S, Y_S, Z_S, phi, omega, kappa)
    point: np.ndarray  # (n, 2, 3) w.r.t. (X, Y, Z)
    ap: np.ndarray  # (n, 2, k) w.r.t. the polynomial APs (um)
    interior: np.ndarray  # (n, 2, 3) w.r.t. (df, dx0, dy0) (um)


def distortion_jacobian(xy_mm: np.ndarray, radial_k, decentering_p) -> np.ndarray:
    """d(distortion)/d(ideal xy), (n, 2, 2), of `camera.distortion_mm` (Brown k1..k3, p1, p2)."""
    xy = np.asarray(xy_mm, float)
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    k1, k2, k3 = radial_k
    p1, p2 = decentering_p
    radial = k1 * r2 + k2 * r2**2 + k3 * r2**3
    dradial_dr2 = k1 + 2 * k2 * r2 + 3 * k3 * r2**2
    out = np.empty((xy.shape[0], 2, 2))
    out[:, 0, 0] = radial + 2 * x * x * dradial_dr2 + 6 * p1 * x + 2 * p2 * y
    out[:, 0, 1] = 2 * x * y * dradial_dr2 + 2 * p1 * y + 2 * p2 * x
    out[:, 1, 0] = 2 * x * y * dradial_dr2 + 2 * p2 * x + 2 * p1 * y
    out[:, 1, 1] = radial + 2 * y * y * dradial_dr2 + 6 * p2 * y + 2 * p1 * x
    return out


CHUNK = 1 << 15  # observations computed at a time: the temporaries stay in the cache (2x faster on 1.7M rays)


def image_model(camera: Camera, aps: APSet, ap_um: np.ndarray, interior_um: np.ndarray, center_m: np.ndarray,
                R: np.ndarray, dR: tuple[np.ndarray, np.ndarray, np.ndarray], xyz_m: np.ndarray
                ) -> ImageJacobians:
    """Collinearity (seed eq. 1) with interior corrections, Brown distortion and APs, with its Jacobians,
    computed in chunks of CHUNK observations (_image_model)."""
    n = np.shape(xyz_m)[0]
    if n <= CHUNK:
        return _image_model(camera, aps, ap_um, interior_um, center_m, R, dR, xyz_m)
    parts = [_image_model(camera, aps, ap_um, interior_um, center_m[s], R[s], tuple(d[s] for d in dR), xyz_m[s])
             for s in (slice(a, a + CHUNK) for a in range(0, n, CHUNK))]
    return ImageJacobians(*(np.concatenate([getattr(q, f) for q in parts]) for f in
                            ("xy_film_mm", "eo", "point", "ap", "interior")))


def _image_model(camera: Camera, aps: APSet, ap_um: np.ndarray, interior_um: np.ndarray, center_m: np.ndarray,
                 R: np.ndarray, dR: tuple[np.ndarray, np.ndarray, np.ndarray], xyz_m: np.ndarray
                 ) -> ImageJacobians:
    """Collinearity (seed eq. 1) with interior corrections, Brown distortion and APs, with its Jacobians.

    ``xy = pp + dpp + ideal + D(ideal) + A(ideal)``, ``ideal = -(f + df) q_xy / q_z``, ``q = R^T (X - X_S)``;
    all arrays are per observation: center_m (n, 3), R (n, 3, 3), dR three (n, 3, 3), xyz_m (n, 3).
    """
    d = np.asarray(xyz_m, float) - np.asarray(center_m, float)
    Rt = R.transpose(0, 2, 1)
    q = (Rt @ d[:, :, None])[:, :, 0]
    f = camera.focal_mm + 1e-3 * float(interior_um[0])
    qz = q[:, 2]
    ideal = -f * q[:, :2] / qz[:, None]
    b, bx, by = ap_basis(aps, ideal)
    ap_um = np.asarray(ap_um, float)
    pred = (np.asarray(camera.pp_mm, float) + 1e-3 * np.asarray(interior_um[1:3], float) + ideal
            + distortion_mm(ideal, camera.radial_k, camera.decentering_p) + b @ ap_um)
    # T = d(film)/d(ideal)
    T = distortion_jacobian(ideal, camera.radial_k, camera.decentering_p)
    T[:, 0, 0] += 1.0
    T[:, 1, 1] += 1.0
    if len(aps):
        T[:, :, 0] += bx @ ap_um
        T[:, :, 1] += by @ ap_um
    n = q.shape[0]
    A = np.zeros((n, 2, 3))  # d(ideal)/dq
    A[:, 0, 0] = A[:, 1, 1] = -f / qz
    A[:, 0, 2] = f * q[:, 0] / qz**2
    A[:, 1, 2] = f * q[:, 1] / qz**2
    TA = T @ A
    j_point = TA @ Rt
    j_eo = np.empty((n, 2, 6))
    j_eo[:, :, :3] = -j_point
    for k in range(3):
        dq = dR[k].transpose(0, 2, 1) @ d[:, :, None]
        j_eo[:, :, 3 + k] = (TA @ dq)[:, :, 0]
    j_int = np.zeros((n, 2, 3))
    j_int[:, :, 0] = 1e-3 * (T @ (ideal / f)[:, :, None])[:, :, 0]
    j_int[:, 0, 1] = 1e-3
    j_int[:, 1, 2] = 1e-3
    return ImageJacobians(pred, j_eo, j_point, b, j_int)


def angles_differential(M: np.ndarray, dM: np.ndarray, conv: AngleConvention | str) -> np.ndarray:
    """Differential (n, 3) of the angles (phi, omega, kappa) of rotations M (n, 3, 3) along dM (n, 3, 3)."""
    conv = AngleConvention(conv)
    out = np.empty(M.shape[:-2] + (3,))
    if conv == AngleConvention.PHI_OMEGA_KAPPA:
        # phi = atan2(-M02, M22), omega = -asin(M12), kappa = atan2(M10, M11)  (seed eq. 5)
        out[..., 0] = (-M[..., 2, 2] * dM[..., 0, 2] + M[..., 0, 2] * dM[..., 2, 2]) / (
            M[..., 0, 2] ** 2 + M[..., 2, 2] ** 2)
        out[..., 1] = -dM[..., 1, 2] / np.sqrt(1.0 - M[..., 1, 2] ** 2)
        out[..., 2] = (M[..., 1, 1] * dM[..., 1, 0] - M[..., 1, 0] * dM[..., 1, 1]) / (
            M[..., 1, 0] ** 2 + M[..., 1, 1] ** 2)
    else:
        # phi = asin(M02), omega = atan2(-M12, M22), kappa = atan2(-M01, M00)
        out[..., 0] = dM[..., 0, 2] / np.sqrt(1.0 - M[..., 0, 2] ** 2)
        out[..., 1] = (-M[..., 2, 2] * dM[..., 1, 2] + M[..., 1, 2] * dM[..., 2, 2]) / (
            M[..., 1, 2] ** 2 + M[..., 2, 2] ** 2)
        out[..., 2] = (-M[..., 0, 0] * dM[..., 0, 1] + M[..., 0, 1] * dM[..., 0, 0]) / (
            M[..., 0, 1] ** 2 + M[..., 0, 0] ** 2)
    return out


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles (rad) wrapped to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, float), 2 * np.pi)


@dataclass
class PosJacobians:
    """Predicted POS observations (m, 3) and their derivatives, per exposure with POS."""

    pred: np.ndarray  # (m, 3) antenna position (m) or IMU angles (rad)
    eo: np.ndarray  # (m, 3, 6)
    system: np.ndarray  # (m, 3, 3) w.r.t. lever arm (GNSS) or boresight (IMU)
    shift: np.ndarray  # (m, 3, 3) w.r.t. the shift of the exposure's group
    drift: np.ndarray  # (m, 3, 3) w.r.t. the drift of the exposure's group


def gnss_model(center_m: np.ndarray, R: np.ndarray, dR, lever_m: np.ndarray, shift_m: np.ndarray,
               drift_m_s: np.ndarray, dt_s: np.ndarray) -> PosJacobians:
    """Antenna position ``X_A = X_S + R (u, v, w) + a + (t - t0) b`` (seed eqs. 3 and 7), per exposure.

    center_m, R, dR, shift_m, drift_m_s and dt_s are per exposure (already indexed by its group).
    """
    lever_m = np.asarray(lever_m, float)
    dt = np.asarray(dt_s, float)
    pred = center_m + R @ lever_m + shift_m + dt[:, None] * drift_m_s
    m = pred.shape[0]
    eye = np.broadcast_to(np.eye(3), (m, 3, 3))
    j_eo = np.empty((m, 3, 6))
    j_eo[:, :, :3] = eye
    for k in range(3):
        j_eo[:, :, 3 + k] = dR[k] @ lever_m
    return PosJacobians(pred, j_eo, R.copy(), eye.copy(), dt[:, None, None] * eye)


def imu_model(R: np.ndarray, dR, boresight_rad: np.ndarray, pos_conv: AngleConvention | str,
              shift_rad: np.ndarray, drift_rad_s: np.ndarray, dt_s: np.ndarray) -> PosJacobians:
    """IMU attitude: angles of ``R R_B^T`` (seed eqs. 4-5) plus shift and drift (seed eq. 8), per exposure.

    The boresight angles and the IMU angles are in the POS convention ``pos_conv``; R is the camera
    rotation (camera -> object) and dR its derivatives w.r.t. the EO angles.
    """
    pos_conv = AngleConvention(pos_conv)
    b = np.asarray(boresight_rad, float)
    RB = rotation_from_angles(b[0], b[1], b[2], conv=pos_conv)
    dRB = rotation_derivatives(b[0], b[1], b[2], conv=pos_conv)
    M = R @ RB.T
    dt = np.asarray(dt_s, float)
    pred = np.stack(angles_from_rotation(M, conv=pos_conv), axis=-1) + shift_rad + dt[:, None] * drift_rad_s
    m = pred.shape[0]
    j_eo = np.zeros((m, 3, 6))
    for k in range(3):
        j_eo[:, :, 3 + k] = angles_differential(M, dR[k] @ RB.T, pos_conv)
    j_b = np.empty((m, 3, 3))
    for k in range(3):
        j_b[:, :, k] = angles_differential(M, R @ dRB[k].T, pos_conv)
    eye = np.broadcast_to(np.eye(3), (m, 3, 3))
    return PosJacobians(pred, j_eo, j_b, eye.copy(), dt[:, None, None] * eye)
