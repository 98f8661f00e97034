"""Rotation matrices of photogrammetry, vectorised over images.

Conventions (all angles in radians; R maps camera-frame vectors to object-frame vectors, so that
``X - X_S = lambda * R @ (x, y, -f)``):

* ``phi_omega_kappa`` (the seed paper, eq. 2): ``R = R_phi(Y) @ R_omega(X) @ R_kappa(Z)`` with
  ``R_phi = [[cos, 0, -sin], [0, 1, 0], [sin, 0, cos]]``,
  ``R_omega = [[1, 0, 0], [0, cos, -sin], [0, sin, cos]]``,
  ``R_kappa = [[cos, -sin, 0], [sin, cos, 0], [0, 0, 1]]``.
  The angles are recovered with seed eq. (5): ``phi = -atan(a3/c3)``, ``omega = -asin(b3)``,
  ``kappa = atan(b1/b2)``.
* ``omega_phi_kappa`` (most western software, DBAT, PATB, orthority): ``R = Rx(omega) @ Ry(phi) @ Rz(kappa)``
  with the right-handed elementary rotations ``Rx = [[1,0,0],[0,c,-s],[0,s,c]]``,
  ``Ry = [[c,0,s],[0,1,0],[-s,0,c]]``, ``Rz = [[c,-s,0],[s,c,0],[0,0,1]]``.

Angles arrays are given in the order named by the convention's *physical* angles:
every function takes ``(phi, omega, kappa)`` so that callers never have to remember a permutation.
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np


class AngleConvention(StrEnum):
    """Which sequence of elementary rotations builds R from the three attitude angles."""

    PHI_OMEGA_KAPPA = "phi_omega_kappa"
    OMEGA_PHI_KAPPA = "omega_phi_kappa"


def _elementary(phi: np.ndarray, omega: np.ndarray, kappa: np.ndarray, conv: AngleConvention):
    """Elementary rotations (..., 3, 3) for phi (about Y), omega (about X), kappa (about Z)."""
    phi, omega, kappa = np.broadcast_arrays(np.asarray(phi, float), np.asarray(omega, float),
                                            np.asarray(kappa, float))
    shape = phi.shape + (3, 3)
    cp, sp = np.cos(phi), np.sin(phi)
    co, so = np.cos(omega), np.sin(omega)
    ck, sk = np.cos(kappa), np.sin(kappa)
    one, zero = np.ones_like(phi), np.zeros_like(phi)
    sign = -1.0 if conv == AngleConvention.PHI_OMEGA_KAPPA else 1.0
    r_phi = np.stack([cp, zero, sign * sp, zero, one, zero, -sign * sp, zero, cp], -1).reshape(shape)
    r_omega = np.stack([one, zero, zero, zero, co, -so, zero, so, co], -1).reshape(shape)
    r_kappa = np.stack([ck, -sk, zero, sk, ck, zero, zero, zero, one], -1).reshape(shape)
    return r_phi, r_omega, r_kappa


def rotation_from_angles(phi, omega, kappa, conv: AngleConvention | str = AngleConvention.PHI_OMEGA_KAPPA
                         ) -> np.ndarray:
    """Rotation matrices camera -> object, shape (..., 3, 3), from angles in rad (seed eq. 2 by default)."""
    conv = AngleConvention(conv)
    r_phi, r_omega, r_kappa = _elementary(phi, omega, kappa, conv)
    if conv == AngleConvention.PHI_OMEGA_KAPPA:
        return r_phi @ r_omega @ r_kappa
    return r_omega @ r_phi @ r_kappa


def angles_from_rotation(R: np.ndarray, conv: AngleConvention | str = AngleConvention.PHI_OMEGA_KAPPA
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Angles (phi, omega, kappa) in rad from rotation matrices (..., 3, 3); seed eq. (5) by default.

    ``atan2`` replaces the paper's ``arctg`` so that every quadrant of kappa is recovered; phi and omega
    lie in (-pi/2, pi/2) as for any aerial photograph.
    """
    conv = AngleConvention(conv)
    R = np.asarray(R, float)
    if conv == AngleConvention.PHI_OMEGA_KAPPA:
        # a3 = R[0,2] = -sin(phi) cos(omega); b3 = R[1,2] = -sin(omega); c3 = R[2,2] = cos(phi) cos(omega)
        # b1 = R[1,0] = cos(omega) sin(kappa); b2 = R[1,1] = cos(omega) cos(kappa)
        phi = np.arctan2(-R[..., 0, 2], R[..., 2, 2])
        omega = -np.arcsin(np.clip(R[..., 1, 2], -1.0, 1.0))
        kappa = np.arctan2(R[..., 1, 0], R[..., 1, 1])
    else:
        # R = Rx(w) Ry(p) Rz(k): R[0,2] = sin(p); R[1,2] = -sin(w) cos(p); R[2,2] = cos(w) cos(p)
        # R[0,0] = cos(p) cos(k); R[0,1] = -cos(p) sin(k)
        phi = np.arcsin(np.clip(R[..., 0, 2], -1.0, 1.0))
        omega = np.arctan2(-R[..., 1, 2], R[..., 2, 2])
        kappa = np.arctan2(-R[..., 0, 1], R[..., 0, 0])
    return phi, omega, kappa


def rotation_derivatives(phi, omega, kappa, conv: AngleConvention | str = AngleConvention.PHI_OMEGA_KAPPA
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Partial derivatives dR/dphi, dR/domega, dR/dkappa, each (..., 3, 3), for the Jacobians."""
    conv = AngleConvention(conv)
    r_phi, r_omega, r_kappa = _elementary(phi, omega, kappa, conv)
    # d/dt of an elementary rotation about axis a is K_a @ R_a, with K_a the cross-product matrix of the
    # rotation axis (sign included in the axis direction used by _elementary).
    ky = np.array([[0, 0, 1], [0, 0, 0], [-1, 0, 0]], float)
    if conv == AngleConvention.PHI_OMEGA_KAPPA:
        ky = -ky
    kx = np.array([[0, 0, 0], [0, 0, -1], [0, 1, 0]], float)
    kz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 0]], float)
    d_phi_el, d_omega_el, d_kappa_el = ky @ r_phi, kx @ r_omega, kz @ r_kappa
    if conv == AngleConvention.PHI_OMEGA_KAPPA:
        return (d_phi_el @ r_omega @ r_kappa, r_phi @ d_omega_el @ r_kappa, r_phi @ r_omega @ d_kappa_el)
    return (r_omega @ d_phi_el @ r_kappa, d_omega_el @ r_phi @ r_kappa, r_omega @ r_phi @ d_kappa_el)


def small_rotation(angles: np.ndarray) -> np.ndarray:
    """Rotation (..., 3, 3) from a rotation vector (rad), Rodrigues' formula; exact for any size."""
    angles = np.asarray(angles, float)
    theta = np.linalg.norm(angles, axis=-1)[..., None, None]
    k = np.zeros(angles.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2] = -angles[..., 2], angles[..., 1]
    k[..., 1, 0], k[..., 1, 2] = angles[..., 2], -angles[..., 0]
    k[..., 2, 0], k[..., 2, 1] = -angles[..., 1], angles[..., 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(theta > 1e-12, np.sin(theta) / theta, 1.0)
        b = np.where(theta > 1e-12, (1 - np.cos(theta)) / theta**2, 0.5)
    return np.eye(3) + a * k + b * (k @ k)
