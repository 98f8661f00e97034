"""Normalised (epipolar) image pairs of stereo models, and triangulation from their disparities (pure maths).

A model's normalised frame (adjustment/stereo.py) has x along the base; both normalised images are central
projections into its x-y plane at focal length f_n (mm) from their own perspective centres, so that
homologous points share the same row. Normalised image pixels (col, row) of side s (left/right) sit at
``x_n = x0_s + col * pixel_mm``, ``y_n = y0 - row * pixel_mm`` (mm). The disparity ``d = col_left - col_right``
gives the x-parallax ``p = x0_left - x0_right + d * pixel_mm`` and the point
``X = O_left + R_normal * (B / p) * (x_left, y_n, -f_n)`` (normal case).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from adjustment.camera import distortion_mm, ideal_from_film
from adjustment.stereo import StereoModel

from .rectify import Interp, OrientedImage, OrthoError, sample_scan


@dataclass(frozen=True)
class EpipolarGeometry:
    """Pixel grids of the two normalised images of a model (mm in the normalised image plane)."""

    model: StereoModel
    focal_mm: float
    pixel_mm: float
    x0_left_mm: float  # x_n of column 0 of the left image
    x0_right_mm: float
    y0_mm: float  # y_n of row 0 (both images)
    width: int
    height: int

    def to_dict(self, image_ids: list[str] | None = None) -> dict:
        """The geometry as plain JSON: model, focal, pixel, grid origins, size, and the triangulation rule."""
        d = self.model.to_dict(image_ids)
        d.update(focal_mm=self.focal_mm, pixel_mm=self.pixel_mm, x0_left_mm=self.x0_left_mm,
                 x0_right_mm=self.x0_right_mm, y0_mm=self.y0_mm, width_px=self.width, height_px=self.height,
                 convention="x_n = x0 + col * pixel_mm, y_n = y0 - row * pixel_mm; disparity d = col_left - "
                            "col_right; X = O_left + R_normal (B / p) (x_left, y_n, -f), p = x0_left - x0_right"
                            " + d pixel_mm")
        return d


def _normal_from_film(image: OrientedImage, xy_film_mm: np.ndarray, model: StereoModel, f: float) -> np.ndarray:
    """Normalised image coordinates (k, 2) mm of film points of one image of the model."""
    ideal = ideal_from_film(xy_film_mm, image.camera)
    v = np.concatenate([ideal, np.full((len(ideal), 1), -image.camera.focal_mm)], axis=1) @ image.R.T
    vn = v @ model.R_normal
    return -f * vn[:, :2] / vn[:, 2:3]


def epipolar_geometry(model: StereoModel, left: OrientedImage, right: OrientedImage, z_ref_m: float,
                      pixel_mm: float | None = None, max_pixels: int | None = None) -> EpipolarGeometry:
    """Grids of the normalised pair covering the overlap of the two images, disparity ~0 at height z_ref_m.

    ``pixel_mm`` defaults to the left scan's pixel; with ``max_pixels`` the pixel grows (by powers of two)
    until each normalised image has at most that many pixels (dense matching of full-resolution film scans
    needs a pyramid level: StereoSGBM's memory grows with pixels times disparities).
    """
    f = float(left.camera.focal_mm)
    for im, c in ((left, model.center_left_m), (right, model.center_right_m)):
        if not np.allclose(im.center_m, c, atol=1e-6):
            raise OrthoError(f"image {im.name}: its orientation differs from the model {model.name}'s; "
                             "build the model from the same orientations")
    if pixel_mm is None:
        pixel_mm = scan_pixel_mm(left)
    nl = _normal_from_film(left, left.film_outline_mm(), model, f)
    nr = _normal_from_film(right, right.film_outline_mm(), model, f)
    # x-parallax of the reference point below the middle of the base
    mid = 0.5 * (model.center_left_m + model.center_right_m)
    p_ref = np.array([mid[0], mid[1], z_ref_m])
    pn = []
    for c in (model.center_left_m, model.center_right_m):
        v = (p_ref - c) @ model.R_normal
        pn.append(-f * v[:2] / v[2])
    p_bar = float(pn[0][0] - pn[1][0])
    x_lo = max(nl[:, 0].min(), nr[:, 0].min() + p_bar)
    x_hi = min(nl[:, 0].max(), nr[:, 0].max() + p_bar)
    y_lo = max(nl[:, 1].min(), nr[:, 1].min())
    y_hi = min(nl[:, 1].max(), nr[:, 1].max())
    if not (x_hi > x_lo and y_hi > y_lo):
        raise OrthoError(f"model {model.name}: the two images do not overlap at height {z_ref_m:.1f} m")
    if max_pixels is not None:
        while ((x_hi - x_lo) / pixel_mm + 1) * ((y_hi - y_lo) / pixel_mm + 1) > max_pixels:
            pixel_mm *= 2.0
    width = int(np.floor((x_hi - x_lo) / pixel_mm)) + 1
    height = int(np.floor((y_hi - y_lo) / pixel_mm)) + 1
    return EpipolarGeometry(model, f, float(pixel_mm), float(x_lo), float(x_lo - p_bar), float(y_hi), width, height)


def _exact_maps(geom: EpipolarGeometry, image: OrientedImage, side: str, cols: np.ndarray, rows: np.ndarray
                ) -> np.ndarray:
    """(film x, film y, scan col, scan row, c_z) (len(rows), len(cols), 5) of normalised pixels, collinearity."""
    x0 = geom.x0_left_mm if side == "left" else geom.x0_right_mm
    R_cam = geom.model.R_left if side == "left" else geom.model.R_right
    xn = (x0 + geom.pixel_mm * np.asarray(cols, float))[None, :]
    yn = (geom.y0_mm - geom.pixel_mm * np.asarray(rows, float))[:, None]
    # ray in the normal frame -> camera frame: c = R_cam^T R_normal (x_n, y_n, -f)
    M = (R_cam.T @ geom.model.R_normal).astype(np.float64)
    f = geom.focal_mm
    cx = M[0, 0] * xn + M[0, 1] * yn - M[0, 2] * f
    cy = M[1, 0] * xn + M[1, 1] * yn - M[1, 2] * f
    cz = M[2, 0] * xn + M[2, 1] * yn - M[2, 2] * f
    cam = image.camera
    ideal = np.stack([-cam.focal_mm * cx / cz, -cam.focal_mm * cy / cz], axis=-1)
    film = np.asarray(cam.pp_mm) + ideal + distortion_mm(ideal, cam.radial_k, cam.decentering_p)
    cr = image.pf.pixel_from_film(film.reshape(-1, 2)).reshape(film.shape)
    return np.concatenate([film, cr, cz[..., None]], axis=-1)


def epipolar_maps(geom: EpipolarGeometry, image: OrientedImage, side: str, row0: int, height: int,
                  lattice_px: int = 16) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scan (col, row) float32 maps and validity of normalised rows row0..row0+height of one side.

    The collinearity maps are exact on a lattice every ``lattice_px`` normalised pixels (with one node of
    margin beyond every edge) and bilinear between (a smooth map: a few thousandths of a scan pixel for
    film-camera distortion; 1 = exact everywhere)."""
    if side not in ("left", "right"):
        raise OrthoError(f"side must be 'left' or 'right', got {side!r}")
    if lattice_px <= 1:
        m = _exact_maps(geom, image, side, np.arange(geom.width), np.arange(row0, row0 + height))
    else:
        # lattice node j at pixel (j + 0.5) L - 0.5 - L, so that cv2.resize's bilinear upsampling by L puts
        # the nodes where they belong; one node of margin on each side (no clamping at the edges)
        L = int(lattice_px)
        nc, nr = -(-geom.width // L) + 2, -(-height // L) + 2
        ex = _exact_maps(geom, image, side, (np.arange(nc) - 0.5) * L - 0.5, row0 + (np.arange(nr) - 0.5) * L - 0.5)
        ex = ex.astype(np.float32)
        m = np.stack([cv2.resize(ex[..., k], (nc * L, nr * L), interpolation=cv2.INTER_LINEAR)
                      [L:L + height, L:L + geom.width] for k in range(5)], axis=-1)
    film_x, film_y, col, row, cz = (m[..., k] for k in range(5))
    valid = cz < 0
    if image.film_bounds_mm is not None:
        a, b, c, d = image.film_bounds_mm
        valid &= (film_x >= a) & (film_x <= c) & (film_y >= b) & (film_y <= d)
    w, h = image.size_px
    col, row = col.astype(np.float32), row.astype(np.float32)
    valid &= (col >= -0.5) & (col <= w - 0.5) & (row >= -0.5) & (row <= h - 0.5)
    return col, row, valid


def scan_pixel_mm(image: OrientedImage) -> float:
    """Side (film mm) of a scan pixel of the image."""
    if image.pf.affine is not None:
        return float(np.sqrt(abs(np.linalg.det(image.pf.affine[:, :2]))))
    return float(np.linalg.norm(image.pf.film_from_pixel(np.array([[1.0, 0.0]])) -
                                image.pf.film_from_pixel(np.array([[0.0, 0.0]]))))


def oversampling_for(geom: EpipolarGeometry, image: OrientedImage, most: int = 4) -> int:
    """Sub-samples per normalised pixel side that bring them to about the scan's pixel (1..most)."""
    return int(np.clip(np.round(geom.pixel_mm / scan_pixel_mm(image)), 1, most))


def _finer(geom: EpipolarGeometry, k: int) -> EpipolarGeometry:
    """The geometry with k x k sub-pixels per pixel, whose k x k means fall on the pixel centres."""
    from dataclasses import replace

    q = geom.pixel_mm / k
    h = 0.5 * (k - 1) * q
    return replace(geom, pixel_mm=q, x0_left_mm=geom.x0_left_mm - h, x0_right_mm=geom.x0_right_mm - h,
                   y0_mm=geom.y0_mm + h, width=geom.width * k, height=geom.height * k)


def epipolar_bands(geom: EpipolarGeometry, image: OrientedImage, side: str, interp: Interp | str = Interp.CUBIC,
                   band_rows: int = 256, nodata: float = 0, oversample: int = 1):
    """(row0, band (h, width[, bands]), validity (h, width)) of the normalised image of one side, row band by
    row band from the top; bands that see no part of the scan are left out (all nodata).

    Memory: one band and its scan window, so a writer can stream a normalised image of any size.
    ``oversample`` k > 1 resamples k x k sub-pixels per normalised pixel and averages them (a box prefilter:
    normalised pixels coarser than the scan's are not aliased); a pixel is valid when all its sub-pixels are.
    """
    interp = Interp(interp)
    k = int(oversample)
    if k < 1:
        raise OrthoError(f"oversample must be a positive integer, got {oversample!r}")
    fine = _finer(geom, k) if k > 1 else geom
    band_rows = max(band_rows // k, 1)
    for r0 in range(0, geom.height, band_rows):
        hh = min(band_rows, geom.height - r0)
        col, row, valid = epipolar_maps(fine, image, side, r0 * k, hh * k)
        if not valid.any():
            continue
        band = sample_scan(image, col, row, valid, interp, nodata)
        if k > 1:
            dt = band.dtype
            band = cv2.resize(band.astype(np.float32), (geom.width, hh), interpolation=cv2.INTER_AREA)
            valid = cv2.resize(valid.astype(np.float32), (geom.width, hh), interpolation=cv2.INTER_AREA) > 0.999
            if dt.kind in "ui":
                info = np.iinfo(dt)
                band = np.clip(np.rint(band), info.min, info.max)
            band = band.astype(dt)
            band[~valid] = nodata
        yield r0, band, valid


def epipolar_image(geom: EpipolarGeometry, image: OrientedImage, side: str, interp: Interp | str = Interp.CUBIC,
                   band_rows: int = 256, nodata: float = 0, oversample: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The normalised image (height, width[, bands]) of one side and its validity, resampled in row bands
    (epipolar_bands, whose ``oversample`` box-filters normalised pixels coarser than the scan's)."""
    out, valid_all = None, np.zeros((geom.height, geom.width), bool)
    for r0, band, valid in epipolar_bands(geom, image, side, interp, band_rows, nodata, oversample):
        if out is None:
            out = np.full((geom.height, geom.width) + band.shape[2:], nodata, band.dtype)
        out[r0:r0 + band.shape[0]] = band
        valid_all[r0:r0 + band.shape[0]] = valid
    if out is None:
        raise OrthoError(f"image {image.name}: its normalised image in model {geom.model.name} is empty")
    return out, valid_all


def triangulate_disparity(geom: EpipolarGeometry, disparity_px: np.ndarray, valid: np.ndarray | None = None
                          ) -> np.ndarray:
    """Object points (k, 3) m of the valid left pixels with disparity d = col_left - col_right (normal case)."""
    d = np.asarray(disparity_px, np.float64)
    ok = np.isfinite(d) if valid is None else (np.asarray(valid, bool) & np.isfinite(d))
    rows, cols = np.nonzero(ok)
    dd = d[rows, cols]
    xl = geom.x0_left_mm + geom.pixel_mm * cols
    yn = geom.y0_mm - geom.pixel_mm * rows
    p = geom.x0_left_mm - geom.x0_right_mm + geom.pixel_mm * dd
    keep = p > 1e-9
    s = geom.model.base_m / p[keep]
    v = np.column_stack([xl[keep] * s, yn[keep] * s, -geom.focal_mm * s])
    return geom.model.center_left_m + v @ geom.model.R_normal.T


def disparity_of_height(geom: EpipolarGeometry, z_m: float) -> float:
    """Disparity (normalised px) of the object point at height z_m below the middle of the base.

    Normal case: the depth along the normal frame's -z is D = B f / p, so p = B f / D and
    d = (p - (x0_left - x0_right)) / pixel_mm (the inverse of triangulate_disparity's rule)."""
    m = geom.model
    mid = 0.5 * (m.center_left_m + m.center_right_m)
    v = (np.array([mid[0], mid[1], z_m]) - m.center_left_m) @ m.R_normal
    if not v[2] < 0:
        raise OrthoError(f"model {m.name}: height {z_m:.1f} m is not below the cameras")
    p = m.base_m * geom.focal_mm / -v[2]
    return float((p - (geom.x0_left_mm - geom.x0_right_mm)) / geom.pixel_mm)
