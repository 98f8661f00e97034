"""Orthorectification of frame images onto a height surface, window by window (pure maths, no file I/O).

For each cell of an output grid window: map position (X, Y) (grid frame, CRS units) and height H from the
surface -> object-frame point (identity, or a ``GroundFrame`` such as the adjustment's local ENU frame) ->
collinearity (seed eq. 1) with pp and distortion (adjustment/camera.py) -> film mm -> scan pixels through the
pixel<->film transformation (a 2x3 affine pixel -> film, or an object with ``film_from_pixel`` /
``pixel_from_film``) -> the scan window those pixels need is read through the image's
``read_window(row0, col0, height, width)`` callable and resampled with cv2.remap. Scans are never read whole.

Scan pixels: (col, row), the centre of the top-left pixel at (0, 0) (docs/formats.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Callable

import cv2
import numpy as np

from adjustment.camera import Camera
from adjustment.imaging import PixelFilm, PixelFilmError, ReadWindow

from .errors import OrthophotoError
from .grid import Grid, Surface


class OrthoError(OrthophotoError):
    """An image, orientation or surface that cannot be orthorectified as asked."""


class Interp(StrEnum):
    """Resampling of the scan."""

    NEAREST = "nearest"
    BILINEAR = "bilinear"
    CUBIC = "cubic"
    LANCZOS = "lanczos"


_CV_INTERP = {Interp.NEAREST: cv2.INTER_NEAREST, Interp.BILINEAR: cv2.INTER_LINEAR, Interp.CUBIC: cv2.INTER_CUBIC,
              Interp.LANCZOS: cv2.INTER_LANCZOS4}
_PAD = {Interp.NEAREST: 1, Interp.BILINEAR: 2, Interp.CUBIC: 3, Interp.LANCZOS: 5}


# ---------------------------------------------------------------------------------------------------------
# pixel <-> film


def affine_pixel_film(matrix) -> PixelFilm:
    """A PixelFilm from a 2x3 affine matrix pixel (col, row, 1) -> film (x, y) mm."""
    m = np.asarray(matrix, float)
    if m.shape != (2, 3) or not np.all(np.isfinite(m)):
        raise OrthoError(f"the pixel->film affine must be a finite 2x3 matrix, got shape {m.shape}")
    try:
        return PixelFilm(m)
    except PixelFilmError as e:
        raise OrthoError(str(e)) from None


def as_pixel_film(t: Any, size_px: tuple[int, int] | None = None) -> PixelFilm:
    """Normalise a pixel<->film transformation (adjustment.imaging.PixelFilm): 2x3 affine, an object with
    film_from_pixel / pixel_from_film (e.g. adjustment.interior.InteriorOrientation) or a pair of callables
    (film_from_pixel, pixel_from_film). A transformation that is exactly affine over the scan (checked at its
    corners and centre) takes the fast affine path."""
    if isinstance(t, PixelFilm):
        return t
    if isinstance(t, np.ndarray) or (isinstance(t, (list, tuple)) and len(t) == 2 and not callable(t[0])):
        return affine_pixel_film(t)
    if not ((hasattr(t, "film_from_pixel") and hasattr(t, "pixel_from_film")) or
            (isinstance(t, (list, tuple)) and len(t) == 2 and all(callable(v) for v in t))):
        raise OrthoError("the pixel<->film transformation must be a 2x3 affine, an object with film_from_pixel "
                         "and pixel_from_film, or a pair of callables (film_from_pixel, pixel_from_film)")
    try:
        return PixelFilm(t, size_px)
    except PixelFilmError as e:
        raise OrthoError(str(e)) from None


# ---------------------------------------------------------------------------------------------------------
# ground frame


@dataclass(frozen=True)
class GroundFrame:
    """How grid positions (X, Y in the CRS, H in the surface's height system) map to the object frame.

    ``object_from_grid(x, y, h) -> (..., 3)`` must be affine in h for fixed (x, y) (true for projected
    coordinates with ellipsoidal or geoid heights into a Cartesian frame); it is evaluated on a lattice
    every ``lattice_cells`` cells and interpolated bilinearly (a smooth map: sub-millimetre). ``grid_from_object``
    is its inverse (used for footprints and nadir points). None for both: the orientations are in the grid
    frame itself (X, Y, H as Cartesian), as for a block adjusted in projected coordinates.
    """

    object_from_grid: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None
    grid_from_object: Callable[[np.ndarray], np.ndarray] | None = None
    lattice_cells: int = 16

    @property
    def identity(self) -> bool:
        """Whether grid and object frame coincide."""
        return self.object_from_grid is None

    def to_object(self, x, y, h) -> np.ndarray:
        """Object-frame points (..., 3) of grid positions and heights."""
        if self.identity:
            return np.stack(np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float), np.asarray(h, float)),
                            axis=-1)
        return np.asarray(self.object_from_grid(x, y, h), float)

    def to_grid(self, xyz) -> np.ndarray:
        """Grid positions and heights (..., 3) of object-frame points."""
        if self.identity:
            return np.asarray(xyz, float)
        if self.grid_from_object is None:
            raise OrthoError("the ground frame has object_from_grid but no grid_from_object; give both")
        return np.asarray(self.grid_from_object(xyz), float)


IDENTITY = GroundFrame()


def local_ground_frame(frame, geoid=None) -> GroundFrame:
    """The GroundFrame of an adjustment.frames.LocalFrame: grid = projected CRS, heights orthometric via geoid."""

    def object_from_grid(x, y, h):
        lat, lon = frame.geodetic_from_projected(x, y)
        hh = np.asarray(h, float) if geoid is None else geoid.ellipsoidal_from_orthometric(h, lat, lon)
        return frame.local_from_geodetic(lat, lon, hh)

    def grid_from_object(xyz):
        lat, lon, hh = frame.geodetic_from_local(xyz)
        x, y = frame.projected_from_geodetic(lat, lon)
        hh = hh if geoid is None else geoid.orthometric_from_ellipsoidal(hh, lat, lon)
        return np.stack([x, y, hh], axis=-1)

    return GroundFrame(object_from_grid, grid_from_object)


# ---------------------------------------------------------------------------------------------------------
# images


@dataclass(frozen=True, kw_only=True, eq=False)
class OrientedImage:
    """One scan ready for rectification: pixels through a window reader, inner and exterior orientation.

    ``read_window(row0, col0, height, width)`` returns (height, width) or (height, width, bands) pixels of a
    window inside the scan; ``size_px`` is the scan's (width, height); ``pixel_film`` any form accepted by
    ``as_pixel_film``; ``center_m`` (3,) and ``R`` (3, 3) camera -> object are the exterior orientation in the
    object frame; ``film_bounds_mm`` (xmin, ymin, xmax, ymax) limits the usable film area (None: whole scan).
    """

    name: str
    read_window: ReadWindow
    size_px: tuple[int, int]
    pixel_film: Any
    camera: Camera
    center_m: np.ndarray
    R: np.ndarray
    film_bounds_mm: tuple[float, float, float, float] | None = None
    _pf: PixelFilm = field(init=False, repr=False)

    def __post_init__(self):
        c = np.asarray(self.center_m, float).reshape(3)
        R = np.asarray(self.R, float)
        if R.shape != (3, 3) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(c))):
            raise OrthoError(f"image {self.name}: the exterior orientation must be a finite centre (3,) and "
                             f"rotation (3, 3); got {c.shape} and {R.shape}: give the adjusted or POS EO")
        if abs(np.linalg.det(R) - 1.0) > 1e-6:
            raise OrthoError(f"image {self.name}: R is not a rotation (det {np.linalg.det(R):.6f}); "
                             "build it with adjustment.rotation.rotation_from_angles")
        w, h = self.size_px
        if int(w) < 2 or int(h) < 2:
            raise OrthoError(f"image {self.name}: scan size {self.size_px} px is empty; give (width, height)")
        object.__setattr__(self, "center_m", c)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "size_px", (int(w), int(h)))
        object.__setattr__(self, "_pf", as_pixel_film(self.pixel_film, self.size_px))

    @property
    def pf(self) -> PixelFilm:
        """The normalised pixel<->film transformation."""
        return self._pf

    def film_outline_mm(self, n_side: int = 16) -> np.ndarray:
        """Film coordinates (k, 2) mm along the usable area's border (film bounds, or the scan's edges)."""
        t = np.linspace(0.0, 1.0, n_side, endpoint=False)
        if self.film_bounds_mm is not None:
            x0, y0, x1, y1 = self.film_bounds_mm
            return np.vstack([np.column_stack([x0 + (x1 - x0) * t, np.full_like(t, y0)]),
                              np.column_stack([np.full_like(t, x1), y0 + (y1 - y0) * t]),
                              np.column_stack([x1 - (x1 - x0) * t, np.full_like(t, y1)]),
                              np.column_stack([np.full_like(t, x0), y1 - (y1 - y0) * t])])
        w, h = self.size_px
        e = np.array([-0.5, w - 0.5]), np.array([-0.5, h - 0.5])
        cr = np.vstack([np.column_stack([e[0][0] + (e[0][1] - e[0][0]) * t, np.full_like(t, e[1][0])]),
                        np.column_stack([np.full_like(t, e[0][1]), e[1][0] + (e[1][1] - e[1][0]) * t]),
                        np.column_stack([e[0][1] - (e[0][1] - e[0][0]) * t, np.full_like(t, e[1][1])]),
                        np.column_stack([np.full_like(t, e[0][0]), e[1][1] - (e[1][1] - e[1][0]) * t])])
        return self.pf.film_from_pixel(cr)


def ground_at_height(image: OrientedImage, xy_film_mm: np.ndarray, z_m: float) -> np.ndarray:
    """Object points (k, 3) where the rays of film points meet the horizontal plane Z = z_m (object frame)."""
    from adjustment.camera import ray_from_film

    d = ray_from_film(np.asarray(xy_film_mm, float), image.R, image.camera)
    if np.any(d[:, 2] >= 0):
        raise OrthoError(f"image {image.name}: some rays do not point down; the photograph is not vertical "
                         "enough for a footprint on a horizontal plane")
    t = (z_m - image.center_m[2]) / d[:, 2]
    return image.center_m + t[:, None] * d


def footprint_bounds(image: OrientedImage, z_range_m: tuple[float, float], frame: GroundFrame = IDENTITY
                     ) -> tuple[float, float, float, float]:
    """Grid bounds (xmin, ymin, xmax, ymax) of the image's usable area on the surface's height range."""
    film = image.film_outline_mm()
    pts = []
    for z in z_range_m:
        if frame.identity:
            pts.append(ground_at_height(image, film, z)[:, :2])
        else:
            # object-frame heights of grid heights near the nadir; then back to grid coordinates
            nadir = frame.to_object(*nadir_grid_xy(image, frame), z)
            g = frame.to_grid(ground_at_height(image, film, float(nadir[2])))
            pts.append(g[:, :2])
    p = np.vstack(pts)
    return float(p[:, 0].min()), float(p[:, 1].min()), float(p[:, 0].max()), float(p[:, 1].max())


def nadir_grid_xy(image: OrientedImage, frame: GroundFrame = IDENTITY) -> tuple[float, float]:
    """Grid position (X, Y) of the image's nadir point (below its perspective centre)."""
    if frame.identity:
        return float(image.center_m[0]), float(image.center_m[1])
    g = frame.to_grid(image.center_m[None])[0]
    return float(g[0]), float(g[1])


# ---------------------------------------------------------------------------------------------------------
# the maps


def _ground_object_offsets(win: Grid, heights: np.ndarray, center_m: np.ndarray, frame: GroundFrame):
    """Object-frame vectors (X - X_S) as three float32 (h, w) arrays for the cells of a window."""
    h, w = heights.shape
    if frame.identity:
        dx = (win.x_of_col(np.arange(w)) - center_m[0]).astype(np.float32)[None, :]
        dy = (win.y_of_row(np.arange(h)) - center_m[1]).astype(np.float32)[:, None]
        dz = heights - np.float32(center_m[2])
        return dx, dy, dz
    L = max(int(frame.lattice_cells), 1)
    lc = np.unique(np.r_[np.arange(0, w, L), w - 1])
    lr = np.unique(np.r_[np.arange(0, h, L), h - 1])
    gx, gy = np.meshgrid(win.x_of_col(lc), win.y_of_row(lr))
    a = frame.to_object(gx, gy, np.zeros_like(gx)) - center_m
    b = frame.to_object(gx, gy, np.full_like(gx, 1000.0)) - center_m
    slope = ((b - a) / 1000.0).astype(np.float32)
    a = a.astype(np.float32)
    # exact separable bilinear interpolation of the lattice at every cell (cv2.remap would quantise to 1/32)
    fx = np.interp(np.arange(w), lc, np.arange(lc.size))
    fy = np.interp(np.arange(h), lr, np.arange(lr.size))
    jx = np.minimum(np.floor(fx).astype(int), lc.size - 2) if lc.size > 1 else np.zeros(w, int)
    iy = np.minimum(np.floor(fy).astype(int), lr.size - 2) if lr.size > 1 else np.zeros(h, int)
    tx = (fx - jx).astype(np.float32)[None, :, None]
    ty = (fy - iy).astype(np.float32)[:, None, None]

    def interp(v):
        if lc.size == 1:
            rows_v = np.repeat(v[:, :1], w, axis=1)
        else:
            rows_v = v[:, jx] * (1 - tx[0]) + v[:, np.minimum(jx + 1, lc.size - 1)] * tx[0]
        if lr.size == 1:
            return np.repeat(rows_v[:1], h, axis=0)
        return rows_v[iy] * (1 - ty) + rows_v[np.minimum(iy + 1, lr.size - 1)] * ty

    a_full, s_full = interp(a), interp(slope)
    return tuple(a_full[..., k] + heights * s_full[..., k] for k in range(3))


def _pixel_maps_projective(image: OrientedImage, win: Grid, heights: np.ndarray, frame: GroundFrame
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """pixel_maps for an affine pixel<->film transformation and a camera without distortion.

    Collinearity (seed eq. 1) followed by the affine film -> pixel is a ratio of two linear forms of
    d = X - X_S: col = (u . d) / (w . d), row = (v . d) / (w . d), with w = R[:, 2] (the camera z_c) and u, v
    the rows of the film -> pixel affine applied to -f R[:, 0:2] and the principal point. With the identity
    ground frame, u . d = u_x dX(col) + u_y dY(row) + u_z dZ: an outer sum of a row and a column vector plus
    u_z times the heights, so each map costs a few array operations (exact, not interpolated).
    """
    R = image.R
    f = float(image.camera.focal_mm)
    m = image.pf.affine_inverse  # (col, row) = m @ (x, y, 1), film mm
    ppx, ppy = (float(v) for v in image.camera.pp_mm)
    # x = -f Xc / zc + ppx, y = -f Yc / zc + ppy  ->  col = (m00 (-f Xc + ppx zc) + m01 (...) + m02 zc) / zc
    lin = np.array([[-f * m[0, 0], -f * m[0, 1], m[0, 0] * ppx + m[0, 1] * ppy + m[0, 2]],
                    [-f * m[1, 0], -f * m[1, 1], m[1, 0] * ppx + m[1, 1] * ppy + m[1, 2]]])
    # coefficient vectors in the object frame: u = R @ lin[0] (u . d = lin[0] . (R^T d)), v likewise, w = R[:, 2]
    coef = np.stack([R @ lin[0], R @ lin[1], R[:, 2]])  # (3 forms, 3 object axes)
    h, w = heights.shape
    if frame.identity:
        dx = win.x_of_col(np.arange(w)) - image.center_m[0]
        dy = win.y_of_row(np.arange(h)) - image.center_m[1]
        forms, hc = [], np.ascontiguousarray(heights)
        for k in range(3):  # float64 vectors, one float32 outer sum, plus the heights' term (in place)
            base = np.add.outer((coef[k, 1] * dy - coef[k, 2] * image.center_m[2]).astype(np.float32),
                                (coef[k, 0] * dx).astype(np.float32))
            forms.append(cv2.scaleAdd(hc, float(coef[k, 2]), base, dst=base))
    else:
        dX, dY, dZ = _ground_object_offsets(win, heights, image.center_m, frame)
        forms = [(np.float32(coef[k, 0]) * dX + np.float32(coef[k, 1]) * dY + np.float32(coef[k, 2]) * dZ)
                 for k in range(3)]
    num_c, num_r, zc = forms
    with np.errstate(divide="ignore", invalid="ignore"):
        col = cv2.divide(num_c, zc, dst=num_c)  # the numerators are not needed after
        row = cv2.divide(num_r, zc, dst=num_r)
    ws, hs = image.size_px
    # NaN heights give NaN maps, which fail every comparison: invalid without a separate test
    valid = (zc < 0) & (col >= -0.5) & (col <= ws - 0.5) & (row >= -0.5) & (row <= hs - 0.5)
    if image.film_bounds_mm is not None:
        a = image.pf.affine.astype(np.float32)
        x = a[0, 0] * col + a[0, 1] * row + a[0, 2]
        y = a[1, 0] * col + a[1, 1] * row + a[1, 2]
        fx0, fy0, fx1, fy1 = image.film_bounds_mm
        valid &= (x >= fx0) & (x <= fx1) & (y >= fy0) & (y <= fy1)
    return col, row, valid


def pixel_maps(image: OrientedImage, win: Grid, heights: np.ndarray, frame: GroundFrame = IDENTITY
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scan (col, row) float32 maps (h, w) of the cells of a grid window at the given heights, and validity.

    Valid: finite height, in front of the camera, inside the usable film area and inside the scan.
    """
    heights = np.asarray(heights, np.float32)
    cam = image.camera
    if image.pf.affine_inverse is not None and not (any(cam.radial_k) or any(cam.decentering_p)):
        return _pixel_maps_projective(image, win, heights, frame)
    dx, dy, dz = _ground_object_offsets(win, heights, image.center_m, frame)
    R = image.R.astype(np.float32)
    # camera frame: (x_c, y_c, z_c) = R^T (X - X_S); z_c < 0 in front of the camera
    zc = R[0, 2] * dx + R[1, 2] * dy + R[2, 2] * dz
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.float32(-cam.focal_mm) / zc
    x = (R[0, 0] * dx + R[1, 0] * dy + R[2, 0] * dz) * scale
    y = (R[0, 1] * dx + R[1, 1] * dy + R[2, 1] * dz) * scale
    valid = np.isfinite(heights) & (zc < 0)
    k1, k2, k3 = (np.float32(v) for v in cam.radial_k)
    p1, p2 = (np.float32(v) for v in cam.decentering_p)
    if k1 or k2 or k3 or p1 or p2:
        r2 = x * x + y * y
        radial = r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x + x * radial
        yd = y + y * radial
        if p1 or p2:
            xy2 = np.float32(2) * x * y
            xd += p1 * (r2 + np.float32(2) * x * x) + p2 * xy2
            yd += p2 * (r2 + np.float32(2) * y * y) + p1 * xy2
        x, y = xd, yd
    x += np.float32(cam.pp_mm[0])
    y += np.float32(cam.pp_mm[1])
    if image.film_bounds_mm is not None:
        fx0, fy0, fx1, fy1 = image.film_bounds_mm
        valid &= (x >= fx0) & (x <= fx1) & (y >= fy0) & (y <= fy1)
    pf = image.pf
    if pf.affine_inverse is not None:
        m = pf.affine_inverse.astype(np.float32)
        col = m[0, 0] * x + m[0, 1] * y + m[0, 2]
        row = m[1, 0] * x + m[1, 1] * y + m[1, 2]
    else:
        xy = np.stack([x, y], axis=-1).astype(float)
        cr = np.asarray(pf.pixel_from_film(np.where(np.isfinite(xy), xy, 0.0)), float)
        col, row = cr[..., 0].astype(np.float32), cr[..., 1].astype(np.float32)
    w, h = image.size_px
    valid &= (col >= -0.5) & (col <= w - 0.5) & (row >= -0.5) & (row <= h - 0.5)
    return col, row, valid


_REMAP_TYPES = (np.uint8, np.uint16, np.int16, np.float32, np.float64)  # what cv2.remap takes as it is
_EDGE_STRIP_ROWS = 64  # rows per strip of a partly valid window (its valid cells' box is resampled)
MAX_SOURCE_PX = 4096 * 4096  # largest scan window one resampling call reads; larger needs are split


def sample_scan(image: OrientedImage, col: np.ndarray, row: np.ndarray, valid: np.ndarray,
                interp: Interp | str = Interp.CUBIC, nodata: float = 0, max_source_px: int = MAX_SOURCE_PX
                ) -> np.ndarray:
    """Scan pixels at float32 (col, row) maps (h, w) where valid, nodata elsewhere: (h, w[, bands]).

    Reads only the scan window the valid maps need; a window above ``max_source_px`` is split. Where the
    maps step by k >= 2 scan pixels per output cell, the window is first averaged down by k (INTER_AREA), so
    that a coarse product from a fine scan is not aliased.
    """
    interp = Interp(interp)
    pad = _PAD[interp]
    w, h = image.size_px
    vmask = np.asarray(valid, bool).view(np.uint8)
    # scan pixels per output cell along the map's rows and columns (median over the valid cells)
    step = 1.0
    if col.shape[1] > 1 and col.shape[0] > 1:
        dcol = np.hypot(np.diff(col[:, :2], axis=1), np.diff(row[:, :2], axis=1))
        drow = np.hypot(np.diff(col[:2, :], axis=0), np.diff(row[:2, :], axis=0))
        both = np.concatenate([dcol[np.isfinite(dcol)], drow[np.isfinite(drow)]])
        step = float(np.median(both)) if both.size else 1.0
    k = max(int(np.floor(step)), 1)
    whole = getattr(image.read_window, "pixels", None)  # a scan held in memory (pipeline.rasters._WholeScan)
    if k == 1 and whole is not None and whole.shape[:2] == (h, w) and max(w, h) < 32767 \
            and whole.dtype in _REMAP_TYPES:
        # the whole scan is the source: no window to find, and the maps are used as they are (the window's
        # taps would be the same pixels)
        return _resampled(whole, col, row, valid, vmask, 0, 0, 1, interp, nodata, image.name)
    cmin, cmax = cv2.minMaxLoc(col, vmask)[:2]  # one pass each, no copy of the valid values
    rmin, rmax = cv2.minMaxLoc(row, vmask)[:2]
    c0 = max(int(np.floor(cmin)) - pad, 0)
    r0 = max(int(np.floor(rmin)) - pad, 0)
    c1 = min(int(np.ceil(cmax)) + pad + 1, w)
    r1 = min(int(np.ceil(rmax)) + pad + 1, h)
    if k > 1:  # decimation blocks on a lattice common to every window: results do not depend on the split
        c0, r0 = (c0 // k) * k, (r0 // k) * k
        c1, r1 = min(-(-c1 // k) * k, w), min(-(-r1 // k) * k, h)
    else:  # an even origin: OpenCV's nearest rounds halves to even, so the pixel taken does not depend on it
        c0, r0 = c0 - c0 % 2, r0 - r0 % 2
    if (c1 - c0) * (r1 - r0) > max_source_px * k * k and min(col.shape) > 8:
        # split the output along its longer side and resample the halves separately
        out = None
        if col.shape[0] >= col.shape[1]:
            halves = [(slice(0, col.shape[0] // 2), slice(None)), (slice(col.shape[0] // 2, None), slice(None))]
        else:
            halves = [(slice(None), slice(0, col.shape[1] // 2)), (slice(None), slice(col.shape[1] // 2, None))]
        for sl in halves:
            v = valid[sl]
            if not v.any():
                continue
            part = sample_scan(image, col[sl], row[sl], v, interp, nodata, max_source_px)
            if out is None:
                out = np.full(col.shape + part.shape[2:], nodata, part.dtype)
            out[sl] = part
        return out
    if c1 - c0 >= 32767 * k or r1 - r0 >= 32767 * k:
        raise OrthoError(f"image {image.name}: one output window needs {c1 - c0} x {r1 - r0} scan pixels, more "
                         "than OpenCV's remap takes; use a smaller window")
    src = np.asarray(image.read_window(r0, c0, r1 - r0, c1 - c0))
    if src.shape[:2] != (r1 - r0, c1 - c0):
        raise OrthoError(f"image {image.name}: read_window({r0}, {c0}, {r1 - r0}, {c1 - c0}) returned "
                         f"{src.shape}; it must return (height, width[, bands]) pixels")
    return _resampled(src, col, row, valid, vmask, c0, r0, k, interp, nodata, image.name)


def _resampled(src: np.ndarray, col: np.ndarray, row: np.ndarray, valid: np.ndarray, vmask: np.ndarray,
               c0: int, r0: int, k: int, interp: Interp, nodata: float, name: str = "") -> np.ndarray:
    """sample_scan's resampling of the scan window ``src`` (whose first pixel is scan (c0, r0)), averaged
    down by k first when k > 1."""
    if src.ndim == 3 and src.shape[2] > 4:
        raise OrthoError(f"image {name}: {src.shape[2]} bands; at most 4 bands per read")
    if src.dtype in (np.int64, np.uint32, np.int8, bool):
        src = src.astype(np.float32)
    invalid = None if valid.all() else ~valid
    if c0 or r0 or k > 1 or invalid is not None:  # new maps (the caller's are not changed)
        mx = col - np.float32(c0)
        my = row - np.float32(r0)
    else:
        mx, my = col, row
    if k > 1:  # average down by k: decimated pixel i covers scan pixels k i .. k i + k - 1
        hh, ww = (src.shape[0] // k) * k, (src.shape[1] // k) * k
        if hh >= k and ww >= k:
            dst = cv2.resize(src[:hh, :ww], (ww // k, hh // k), interpolation=cv2.INTER_AREA)
            src = dst.reshape(dst.shape[:2] + src.shape[2:])
            mx = (mx - np.float32(0.5 * (k - 1))) / np.float32(k)
            my = (my - np.float32(0.5 * (k - 1))) / np.float32(k)
    if invalid is not None:  # far outside the window (any finite value would do: the cells are masked below)
        np.copyto(mx, -10.0, where=invalid)
        np.copyto(my, -10.0, where=invalid)
    flags = dict(interpolation=_CV_INTERP[interp], borderMode=cv2.BORDER_REPLICATE)
    bands = src.shape[2:] if src.ndim == 3 else ()
    if invalid is None:
        return cv2.remap(src, mx, my, **flags).reshape(mx.shape + bands)
    if not bands or bands[0] > 4:
        out = cv2.remap(src, mx, my, **flags).reshape(mx.shape + bands)
        out[invalid] = nodata
        return out
    # partly valid (the edge of the footprint): per strip of rows, only the valid cells' bounding box is
    # resampled, then copied onto nodata through the mask (OpenCV's masked copy)
    out = np.full(mx.shape + bands, nodata, src.dtype)
    for r in range(0, mx.shape[0], _EDGE_STRIP_ROWS):
        v = valid[r:r + _EDGE_STRIP_ROWS]
        cols = np.flatnonzero(v.any(axis=0))
        if cols.size == 0:
            continue
        rows = np.flatnonzero(v.any(axis=1))
        a, b, c, d = r + rows[0], r + rows[-1] + 1, cols[0], cols[-1] + 1
        part = cv2.remap(src, mx[a:b, c:d], my[a:b, c:d], **flags)
        cv2.copyTo(part, vmask[a:b, c:d], out[a:b, c:d])
    return out


def rectify_window(image: OrientedImage, win: Grid, heights: np.ndarray, interp: Interp | str = Interp.CUBIC,
                   frame: GroundFrame = IDENTITY, nodata: float = 0) -> tuple[np.ndarray | None, np.ndarray]:
    """Orthorectified pixels of one grid window (h, w[, bands]) and their validity; (None, all False) if the
    image does not see the window. Only the scan window the maps need is read."""
    col, row, valid = pixel_maps(image, win, heights, frame)
    if not valid.any():
        return None, valid
    return sample_scan(image, col, row, valid, interp, nodata), valid


_CV_LOCK = __import__("threading").Lock()
_CV_STATE = {"depth": 0, "saved": None}


class single_threaded_opencv:
    """Context: OpenCV's own thread pool off (1 thread) while this package parallelises windows or images
    itself; OpenCV's pool otherwise spends CPU time spinning. Re-entrant across threads; the outermost exit
    restores the previous setting."""

    def __enter__(self):
        with _CV_LOCK:
            if _CV_STATE["depth"] == 0:
                _CV_STATE["saved"] = cv2.getNumThreads()
                cv2.setNumThreads(1)
            _CV_STATE["depth"] += 1
        return self

    def __exit__(self, *exc):
        with _CV_LOCK:
            _CV_STATE["depth"] -= 1
            if _CV_STATE["depth"] == 0:
                cv2.setNumThreads(_CV_STATE["saved"])
        return False


def parallel_map(fn, items, workers: int = 1, lookahead: int = 2):
    """fn over items in order, in ``workers`` threads (numpy, OpenCV and rasterio release the GIL), with at
    most workers * lookahead results pending so that memory stays bounded."""
    items = iter(items)
    if workers <= 1:
        for it in items:
            yield fn(it)
        return
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    with single_threaded_opencv(), ThreadPoolExecutor(max_workers=workers) as ex:
        pending = deque()
        for it in items:
            pending.append(ex.submit(fn, it))
            if len(pending) >= workers * lookahead:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


def rectify_image(image: OrientedImage, grid: Grid, surface: Surface, interp: Interp | str = Interp.CUBIC,
                  frame: GroundFrame = IDENTITY, window_cells: int = 512, nodata: float = 0, workers: int = 1):
    """Yield ((row0, col0, height, width), pixels, valid) for every window of ``grid`` that the image sees."""
    x0, y0, x1, y1 = footprint_bounds(image, surface.height_range_m(), frame)

    def one(w):
        r0, c0, hh, ww = w
        win = grid.window(r0, c0, hh, ww)
        out, valid = rectify_window(image, win, surface.sample_grid(win), interp, frame, nodata)
        return w, out, valid

    def seen(w):
        b = grid.window(*w).bounds
        return b[0] <= x1 and b[2] >= x0 and b[1] <= y1 and b[3] >= y0

    for w, out, valid in parallel_map(one, (w for w in grid.windows(window_cells) if seen(w)), workers):
        if out is not None:
            yield w, out, valid


def orthophoto_grid(images: list[OrientedImage], surface: Surface, cell_m: float | None = None,
                    frame: GroundFrame = IDENTITY) -> Grid:
    """The grid covering the images' footprints on the surface; cell_m defaults to the mean ground pixel."""
    if not images:
        raise OrthoError("no images to build an orthophoto grid for")
    zr = surface.height_range_m()
    b = np.array([footprint_bounds(im, zr, frame) for im in images])
    bounds = (b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max())
    if cell_m is None:
        cell_m = float(np.mean([ground_pixel_m(im, 0.5 * sum(zr), frame) for im in images]))
    return Grid.covering(bounds, cell_m)


def ground_pixel_m(image: OrientedImage, z_m: float, frame: GroundFrame = IDENTITY) -> float:
    """Mean ground size (grid units) of a scan pixel at the image centre, on the height z_m."""
    w, h = image.size_px
    cr = np.array([[0.5 * w - 0.5, 0.5 * h - 0.5], [0.5 * w + 0.5, 0.5 * h - 0.5], [0.5 * w - 0.5, 0.5 * h + 0.5]])
    g = ground_at_height(image, image.pf.film_from_pixel(cr), z_m)
    if not frame.identity:
        g = frame.to_grid(g)
    return float(0.5 * (np.linalg.norm(g[1, :2] - g[0, :2]) + np.linalg.norm(g[2, :2] - g[0, :2])))
