"""Approximate values and point determination: multi-ray space intersection of object points and spatial
resection of near-vertical images, with the full image model (interior corrections, distortion, APs)."""

from __future__ import annotations

import numpy as np

from .additional import APSet, ap_correction_mm, ap_set
from .camera import Camera, distortion_mm
from .errors import AdjustmentInputError
from .jacobians import image_model
from .rotation import AngleConvention, rotation_derivatives, rotation_from_angles
from .solver import aggregator, segment_sum, tmm, tmv


def ideal_from_film_full(xy_film_mm: np.ndarray, camera: Camera, aps: APSet | None = None,
                         ap_um: np.ndarray | None = None, interior_um: np.ndarray | None = None,
                         iterations: int = 10) -> np.ndarray:
    """Ideal coordinates (mm, relative to the principal point) from film mm, inverting distortion and APs."""
    aps = aps if aps is not None else ap_set((), camera.format_mm)
    ap_um = np.zeros(len(aps)) if ap_um is None else np.asarray(ap_um, float)
    interior_um = np.zeros(3) if interior_um is None else np.asarray(interior_um, float)
    target = np.asarray(xy_film_mm, float) - np.asarray(camera.pp_mm) - 1e-3 * interior_um[1:3]
    ideal = target.copy()
    for _ in range(iterations):
        corr = distortion_mm(ideal, camera.radial_k, camera.decentering_p)
        if len(aps):
            corr = corr + ap_correction_mm(aps, ap_um, ideal)
        ideal = target - corr
    return ideal


def intersect_points(image_index: np.ndarray, point_index: np.ndarray, xy_film_mm: np.ndarray,
                     sigma_mm: np.ndarray, n_points: int, centers_m: np.ndarray, angles_rad: np.ndarray,
                     conv: AngleConvention | str, camera: Camera, aps: APSet | None = None,
                     ap_um: np.ndarray | None = None, interior_um: np.ndarray | None = None,
                     refine_iterations: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Multi-ray space intersection of object points (m) from image measurements and fixed orientations.

    A linear least-squares ray intersection, refined by Gauss-Newton on the collinearity equations
    (seed eq. 1) with the full image model. Returns points (n_points, 3) (NaN where fewer than two rays or a
    degenerate geometry) and the number of rays per point.
    """
    ii = np.asarray(image_index, int)
    pp = np.asarray(point_index, int)
    aps = aps if aps is not None else ap_set((), camera.format_mm)
    ap_um = np.zeros(len(aps)) if ap_um is None else np.asarray(ap_um, float)
    interior_um = np.zeros(3) if interior_um is None else np.asarray(interior_um, float)
    R = rotation_from_angles(*np.asarray(angles_rad, float).T, conv=conv)
    f = camera.focal_mm + 1e-3 * interior_um[0]
    ideal = ideal_from_film_full(xy_film_mm, camera, aps, ap_um, interior_um)
    v = np.concatenate([ideal, np.full((len(ii), 1), -f)], axis=1)
    d = np.einsum("nij,nj->ni", R[ii], v)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    w = 1.0 / np.asarray(sigma_mm, float) ** 2
    P = (np.eye(3)[None] - d[:, :, None] * d[:, None, :]) * w[:, None, None]
    agg = aggregator(pp, n_points)
    A = segment_sum(agg, P)
    b = segment_sum(agg, (P @ centers_m[ii][:, :, None])[:, :, 0])
    rays = np.bincount(pp, minlength=n_points)
    ok = rays >= 2
    # a degenerate intersection (near-parallel rays) has a tiny smallest eigenvalue relative to the largest
    ev = np.linalg.eigvalsh(A[ok])
    good = np.zeros(n_points, bool)
    good[np.flatnonzero(ok)] = ev[:, 0] > 1e-6 * ev[:, 2]
    X = np.full((n_points, 3), np.nan)
    X[good] = np.linalg.solve(A[good], b[good][..., None])[..., 0]
    dR = rotation_derivatives(*np.asarray(angles_rad, float).T, conv=conv)
    use = good[pp]
    iu, pu = ii[use], pp[use]
    agg_u = aggregator(pu, n_points)
    wu = w[use][:, None, None]
    Ru, dRu, Cu = R[iu], tuple(x[iu] for x in dR), centers_m[iu]
    for _ in range(refine_iterations):
        J = image_model(camera, aps, ap_um, interior_um, Cu, Ru, dRu, X[pu])
        r = np.asarray(xy_film_mm, float)[use] - J.xy_film_mm
        Jw = J.point * wu
        N = segment_sum(agg_u, tmm(Jw, J.point))
        g = segment_sum(agg_u, tmv(Jw, r))
        # a point the refinement carried onto a camera or its rays' line (a mismatch) becomes degenerate
        evn = np.linalg.eigvalsh(N[good])
        bad = ~(evn[:, 0] > 1e-12 * evn[:, 2])
        if bad.any():
            lost = np.flatnonzero(good)[bad]
            good[lost] = False
            X[lost] = np.nan
        X[good] += np.linalg.solve(N[good], g[good][..., None])[..., 0]
    return X, rays


def resect_vertical(xy_film_mm: np.ndarray, xyz_m: np.ndarray, camera: Camera, conv: AngleConvention | str,
                    iterations: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Spatial resection of a near-vertical image from >= 3 control points: centre (3,) m, angles (3,) rad.

    Starts from a plane similarity between ideal image coordinates and ground XY (kappa, scale, so the
    height is mean Z + scale * f), then refines the six EO elements by Gauss-Newton on seed eq. (1).
    """
    xy = np.asarray(xy_film_mm, float)
    X = np.asarray(xyz_m, float)
    if len(xy) < 3:
        raise AdjustmentInputError(f"resection needs at least 3 control points in the image, got {len(xy)}; "
                                   f"give approximate orientations (Block.approx_centers_m/approx_angles_rad) "
                                   f"or POS")
    ideal = ideal_from_film_full(xy, camera)
    # X = a x - b y + tx, Y = b x + a y + ty
    n = len(xy)
    M = np.zeros((2 * n, 4))
    M[0::2] = np.column_stack([ideal[:, 0], -ideal[:, 1], np.ones(n), np.zeros(n)])
    M[1::2] = np.column_stack([ideal[:, 1], ideal[:, 0], np.zeros(n), np.ones(n)])
    sol, *_ = np.linalg.lstsq(M, X[:, :2].ravel(), rcond=None)
    a, b, tx, ty = sol
    lam = float(np.hypot(a, b))
    kappa = float(np.arctan2(b, a))
    C = np.array([tx, ty, X[:, 2].mean() + lam * camera.focal_mm])
    ang = np.array([0.0, 0.0, kappa])
    aps = ap_set((), camera.format_mm)
    for _ in range(iterations):
        R = rotation_from_angles(*ang, conv=conv)[None].repeat(n, 0)
        dR = tuple(x[None].repeat(n, 0) for x in rotation_derivatives(*ang, conv=conv))
        J = image_model(camera, aps, np.zeros(0), np.zeros(3), np.repeat(C[None], n, 0), R, dR, X)
        A = J.eo.reshape(2 * n, 6)
        r = (xy - J.xy_film_mm).ravel()
        step, *_ = np.linalg.lstsq(A, r, rcond=None)
        C += step[:3]
        ang += step[3:]
        if np.abs(step[:3]).max() < 1e-6 and np.abs(step[3:]).max() < 1e-10:
            break
    return C, ang
