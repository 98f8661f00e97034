"""Dense matching of normalised pairs (OpenCV StereoSGBM) into a fused DSM (pure maths, no file I/O).

Per model: semi-global matching of the normalised pair (left-right consistency checked), triangulation
of every matched left pixel (orthophoto/epipolar.py), binning into the DSM grid (mean per cell). Over the
models: per-cell median and count of contributing models; holes filled from their surroundings.

``dense_model`` does one model's whole chain from the two oriented scans and returns only the window of
the DSM grid the model covers (a picklable result, small beside the images: one job of an executor);
``fuse_windows`` fuses such windows tile by tile: memory is the models' windows (about the DSM times the
models per cell) plus one tile's stack.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .epipolar import (EpipolarGeometry, disparity_of_height, epipolar_image, oversampling_for,
                       triangulate_disparity)
from .grid import Grid, GridError, Surface, fill_from_reference, fill_holes, median_fuse
from .rectify import GroundFrame, IDENTITY, OrientedImage


@dataclass(frozen=True, kw_only=True)
class SgbmOptions:
    """StereoSGBM settings; disparities in normalised pixels around the reference height's zero."""

    disparity_range_px: int = 64  # searched range, centred on 0 (rounded up to a multiple of 16)
    block_size: int = 5
    uniqueness_ratio: int = 10
    speckle_window: int = 100
    speckle_range: int = 2
    lr_tolerance_px: float = 1.0  # left-right check: |d_left - d_right| above this is rejected
    mode: str = "sgbm_3way"  # "sgbm", "sgbm_3way" or "hh"
    refine: bool = True  # sub-pixel refinement after SGBM (dense_model; refine_disparity)
    refine_max_sigma_px: float = 0.1  # refined disparities less precise than this are dropped


_MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
          "hh": cv2.STEREO_SGBM_MODE_HH}


def _grey(a: np.ndarray) -> np.ndarray:
    """One band of an image (RGB -> grey), its own dtype."""
    a = np.asarray(a)
    if a.ndim == 3:
        a = cv2.cvtColor(a[..., :3], cv2.COLOR_RGB2GRAY) if a.shape[2] >= 3 else a[..., 0]
    return a


def _grey_pair(left: np.ndarray, right: np.ndarray, valid_left: np.ndarray | None = None,
               valid_right: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Both images of a pair as uint8 grey with ONE grey mapping: 8-bit images as they are; others stretched
    from the 0.1 and 99.9 percentiles of their valid pixels together (each image stretched on its own min and
    max would change the contrast between the two, and one hot pixel would flatten a whole image)."""
    L, R = _grey(left), _grey(right)
    if L.dtype == np.uint8 and R.dtype == np.uint8:
        return L, R
    vl = np.ones(L.shape, bool) if valid_left is None else valid_left
    vr = np.ones(R.shape, bool) if valid_right is None else valid_right
    vals = np.concatenate([L[vl].ravel(), R[vr].ravel()]).astype(np.float64)
    vals = vals[np.isfinite(vals)]
    lo, hi = np.percentile(vals, [0.1, 99.9]) if vals.size else (0.0, 1.0)
    scale = 255.0 / max(hi - lo, 1e-12)
    return tuple(np.clip((np.nan_to_num(a.astype(np.float64), nan=lo) - lo) * scale, 0, 255).astype(np.uint8)
                 for a in (L, R))


def match_pair(left: np.ndarray, right: np.ndarray, valid_left: np.ndarray, valid_right: np.ndarray,
               opts: SgbmOptions = SgbmOptions()) -> np.ndarray:
    """Disparity (float32, NaN where unmatched) d = col_left - col_right of every left pixel."""
    if opts.mode not in _MODES:
        raise GridError(f"SGBM mode {opts.mode!r} unknown; choose one of {sorted(_MODES)}")
    L, Rr = _grey_pair(left, right, valid_left, valid_right)
    n = int(np.ceil(max(opts.disparity_range_px, 16) / 16.0)) * 16
    bs = opts.block_size
    kw = dict(numDisparities=n, blockSize=bs, P1=8 * bs * bs, P2=32 * bs * bs, disp12MaxDiff=-1,
              uniquenessRatio=opts.uniqueness_ratio, speckleWindowSize=opts.speckle_window,
              speckleRange=opts.speckle_range, mode=_MODES[opts.mode])
    # disparities may be negative around the reference height: the right image moves left by n/2 columns,
    # Rs[:, j] = R[:, j + shift], so that SGBM's d_s = d + shift >= 0
    shift = n // 2
    Rs = np.zeros_like(Rr)
    Rs[:, :Rr.shape[1] - shift] = Rr[:, shift:]
    m = cv2.StereoSGBM_create(minDisparity=0, **kw)
    dl = m.compute(L, Rs).astype(np.float32) / 16.0
    ok = (dl >= 0) & valid_left
    # right-to-left matching on the mirrored pair for the consistency check
    mr = cv2.StereoSGBM_create(minDisparity=0, **kw)
    dr = mr.compute(np.ascontiguousarray(Rs[:, ::-1]), np.ascontiguousarray(L[:, ::-1])).astype(np.float32) / 16.0
    dr = dr[:, ::-1]
    rows, cols = np.nonzero(ok)
    cr = np.round(cols - dl[rows, cols]).astype(int)
    inside = (cr >= 0) & (cr < L.shape[1])
    good = np.zeros_like(ok)
    r_i, c_i, cr_i = rows[inside], cols[inside], cr[inside]
    back = dr[r_i, cr_i]
    agree = (back >= 0) & (np.abs(back - dl[r_i, c_i]) <= opts.lr_tolerance_px)
    vr_cols = cr_i + shift
    agree &= (vr_cols >= 0) & (vr_cols < valid_right.shape[1])
    agree[agree] &= valid_right[r_i[agree], vr_cols[agree]]
    good[r_i[agree], c_i[agree]] = True
    out = np.full(L.shape, np.nan, np.float32)
    out[good] = dl[good] - shift
    return out


def refine_disparity(left: np.ndarray, right: np.ndarray, disparity_px: np.ndarray, valid_left: np.ndarray,
                     valid_right: np.ndarray, window_px: int = 9, iterations: int = 3, max_step_px: float = 1.0,
                     max_sigma_px: float = 0.1, return_sigma: bool = False):
    """Sub-pixel refinement of disparities (d = col_left - col_right) by windowed 1-D least-squares matching.

    SGBM's parabola fit on its aggregated costs locks disparities towards whole pixels (height errors in
    bands along the contour lines). Here the right image is warped by the disparities, I_r(col - d)
    (bicubic), and a disparity step s, a brightness offset b and a gain k are fitted per pixel over a
    Gaussian window of ``window_px``: ``min sum w (I_r(col - d) - I_l - g s - b - k (I_l - m))^2``, g the
    warped image's column gradient, m the left image's mean grey; ``iterations`` times, the disparities averaged over
    the window after each (the fit's model). The fit's own precision, sigma_s = sqrt(var(residual) (N^-1)_ss
    / N_eff) with N_eff = 1 / sum w^2 the window's effective pixel count, rejects what it cannot resolve
    (aliased periodic texture, no texture): pixels with sigma_s above ``max_sigma_px`` or a total change
    above 1.5 px become NaN. Non-8-bit pairs share one grey mapping (_grey_pair). With ``return_sigma`` also
    sigma_s (px)."""
    L, Rr = (a.astype(np.float32) for a in _grey_pair(left, right, valid_left, valid_right))
    d0 = np.asarray(disparity_px, np.float32)
    ok = np.isfinite(d0) & valid_left
    d = np.where(ok, d0, 0).astype(np.float32)
    rows, cols = np.indices(L.shape, dtype=np.float32)
    sigma_w = window_px / 4.0
    k1 = cv2.getGaussianKernel(window_px, sigma_w)
    n_eff = 1.0 / float(np.sum(k1 ** 2)) ** 2  # effective pixel count of the (truncated) window

    def wsum(a):  # Gaussian-weighted window mean (the kernel sums to one)
        return cv2.GaussianBlur(a, (window_px, window_px), sigma_w)

    okf = ok.astype(np.float32)
    m_left = float(L[ok].mean()) if ok.any() else 0.0

    vr = valid_right.astype(np.float32)

    def fit(d):
        mx = cols - d
        rw = cv2.remap(Rr, mx, rows, cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        vw = cv2.remap(vr, mx, rows, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0.999
        g = cv2.Sobel(rw, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        w = (ok & vw).astype(np.float32)
        e = rw - L
        # e = g s + b + k (I_l - m): step s, offset b and gain k (on the left image, which unlike the warped
        # right one does not hold the step itself; about its mean grey m, one constant), per pixel over its
        # window; normal equations from the windowed sums (the kernel sums to one)
        s_1 = wsum(w)
        s1 = np.maximum(s_1, 1e-6)
        q = L - m_left
        gw, qw = g * w, q * w
        # the symmetric normal matrix [[a, b, c], [b, d, e], [c, e, f]] and right-hand side, per pixel
        a_, b_, c_ = wsum(gw * g), wsum(gw), wsum(gw * q)
        d_, e_, f_ = s_1, wsum(qw), wsum(qw * q)
        r0, r1, r2 = wsum(gw * e), wsum(e * w), wsum(qw * e)
        s_ee = wsum(e * e * w)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            # equilibrated (unit diagonal) and solved by the adjugate: closed form, whole images at once
            sa, sd, sf = (np.sqrt(np.maximum(v, 1e-12)) for v in (a_, d_, f_))
            b, c, e2 = b_ / (sa * sd), c_ / (sa * sf), e_ / (sd * sf)
            A, B, C = 1 - e2 * e2, c * e2 - b, b * e2 - c
            D, E, F = 1 - c * c, b * c - e2, 1 - b * b
            det = A + b * B + c * C
            # (and texture: a flat window has no gradient, nor grey variance for the gain)
            good = (det > 1e-6) & (s_1 > 0.5) & (a_ > 1e-4 * s1) & (f_ > 1e-4 * s1)
            y0, y1, y2 = r0 / sa, r1 / sd, r2 / sf
            x0 = (A * y0 + B * y1 + C * y2) / det / sa
            x1 = (B * y0 + D * y1 + E * y2) / det / sd
            x2 = (C * y0 + E * y1 + F * y2) / det / sf
            step = x0
            # weighted mean of the squared residual after the fit, and the step's precision
            res = (s_ee - x0 * r0 - x1 * r1 - x2 * r2) / s1
            q_ss = A / det / (sa * sa)
            sig = np.sqrt(np.maximum(res, 0) * q_ss * s1 / n_eff)
        good &= np.isfinite(step) & np.isfinite(sig)
        return np.where(good, step, 0).astype(np.float32), np.where(good, sig, np.inf), good

    for _ in range(iterations):
        step, sig, good = fit(d)
        d = d + np.clip(step, -max_step_px, max_step_px)
        # the fit takes the disparity as constant over its window: so must the next warp, or the neighbours'
        # own steps (their noise) pile up pass after pass
        with np.errstate(invalid="ignore", divide="ignore"):
            d = np.where(ok, wsum(d * okf) / np.maximum(wsum(okf), 1e-6), 0).astype(np.float32)
    _, sig, good = fit(d)
    keep = ok & good & (np.abs(d - d0) <= 1.5) & (sig <= max_sigma_px)
    out = np.where(keep, d, np.nan).astype(np.float32)
    return (out, np.where(ok, sig, np.nan).astype(np.float32)) if return_sigma else out


def bin_points(xyz_grid: np.ndarray, grid: Grid) -> np.ndarray:
    """Mean height per cell (float32, NaN where empty) of points (k, 3) in grid coordinates."""
    c, r = grid.colrow_of_xy(xyz_grid[:, 0], xyz_grid[:, 1])
    c, r = np.round(c).astype(np.int64), np.round(r).astype(np.int64)
    ok = (c >= 0) & (c < grid.width) & (r >= 0) & (r < grid.height) & np.isfinite(xyz_grid[:, 2])
    idx = r[ok] * grid.width + c[ok]
    s = np.bincount(idx, weights=xyz_grid[ok, 2], minlength=grid.width * grid.height)
    n = np.bincount(idx, minlength=grid.width * grid.height)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, s / np.maximum(n, 1), np.nan).astype(np.float32).reshape(grid.height, grid.width)


def model_dsm(geom: EpipolarGeometry, disparity_px: np.ndarray, grid: Grid, frame: GroundFrame = IDENTITY
              ) -> np.ndarray:
    """Heights (grid.height, grid.width) float32 of one model's matched pixels, NaN where none."""
    xyz = triangulate_disparity(geom, disparity_px)
    return bin_points(frame.to_grid(xyz), grid)


@dataclass
class FusedDsm:
    """A DSM fused over stereo models: heights with holes filled, count of models per cell."""

    surface: Surface
    count: np.ndarray  # (h, w) uint16: models that measured the cell (0: filled)
    median_m: np.ndarray  # (h, w) float32 median before hole filling (NaN where count == 0)


def fuse_dsms(model_heights: list[np.ndarray], grid: Grid, min_count: int = 1) -> FusedDsm:
    """Median over the models' height rasters; cells seen by fewer than min_count models are filled."""
    med, count = median_fuse(model_heights)
    med = np.where(count >= min_count, med, np.nan).astype(np.float32)
    return FusedDsm(Surface(fill_holes(med), grid), count, med)


@dataclass(frozen=True)
class ModelHeights:
    """One model's heights on the window (row0, col0) of a DSM grid that its matched points cover."""

    name: str
    row0: int
    col0: int
    heights_m: np.ndarray  # (h, w) float32, NaN where no matched point
    n_matched: int  # left pixels with a consistent disparity
    n_valid: int  # valid pixels of the left normalised image (inside its scan)
    pixel_mm: float  # the normalised images' pixel
    disparity_range_px: int  # the SGBM search range used


def disparity_range_for(geom: EpipolarGeometry, z_range_m: tuple[float, float], margin: float = 0.25,
                        extra_px: int = 8) -> int:
    """SGBM search range (px, centred on 0) that covers heights z_range_m (min, max) with a margin."""
    d = [abs(disparity_of_height(geom, z)) for z in z_range_m]
    return int(np.ceil(2 * max(d) * (1 + margin) + extra_px))


def dense_model(geom: EpipolarGeometry, left: OrientedImage, right: OrientedImage, grid: Grid,
                frame: GroundFrame = IDENTITY, opts: SgbmOptions = SgbmOptions(),
                z_range_m: tuple[float, float] | None = None) -> ModelHeights:
    """Normalised pair, SGBM, triangulation and binning of one model into the window of ``grid`` it covers.

    With ``z_range_m`` the disparity range is chosen to cover those heights (disparity_range_for), otherwise
    ``opts.disparity_range_px``. Heights are in the grid's height system (``frame``)."""
    from dataclasses import replace

    if z_range_m is not None:
        opts = replace(opts, disparity_range_px=disparity_range_for(geom, z_range_m))
    # normalised pixels coarser than the scans' are box-filtered (aliased images lock SGBM's sub-pixel
    # disparities to whole pixels: height errors in bands along the contour lines)
    lft, vl = epipolar_image(geom, left, "left", oversample=oversampling_for(geom, left))
    rgt, vr = epipolar_image(geom, right, "right", oversample=oversampling_for(geom, right))
    disp = match_pair(lft, rgt, vl, vr, opts)
    if opts.refine:
        disp = refine_disparity(lft, rgt, disp, vl, vr, max_sigma_px=opts.refine_max_sigma_px)
    del lft, rgt
    n_valid = int(vl.sum())
    xyz = frame.to_grid(triangulate_disparity(geom, disp))
    del disp
    name = geom.model.name
    if len(xyz) == 0:
        return ModelHeights(name, 0, 0, np.full((1, 1), np.nan, np.float32), 0, n_valid, geom.pixel_mm,
                            opts.disparity_range_px)
    c, r = grid.colrow_of_xy(xyz[:, 0], xyz[:, 1])
    c0 = int(np.clip(np.floor(c.min()), 0, grid.width - 1))
    r0 = int(np.clip(np.floor(r.min()), 0, grid.height - 1))
    c1 = int(np.clip(np.ceil(c.max()) + 1, c0 + 1, grid.width))
    r1 = int(np.clip(np.ceil(r.max()) + 1, r0 + 1, grid.height))
    win = grid.window(r0, c0, r1 - r0, c1 - c0)
    return ModelHeights(name, r0, c0, bin_points(xyz, win), int(len(xyz)), n_valid, geom.pixel_mm,
                        opts.disparity_range_px)


@dataclass(frozen=True)
class ModelPlan:
    """One stereo model to match densely: its normalised geometry, its two scans and the heights to search."""

    name: str
    geom: EpipolarGeometry
    left: OrientedImage
    right: OrientedImage
    z_range_m: tuple[float, float]


def plan_models(models: list[tuple[str, object, OrientedImage, OrientedImage]], xyz_m: np.ndarray,
                max_pixels: int) -> list[ModelPlan]:
    """The normalised geometry and the height range of every model (name, adjustment.stereo.StereoModel, left
    and right image), from the object points xyz_m (n, 3; local frame): the heights of the points within a
    footprint of the base's middle bound the disparities to search (all points' heights where fewer than
    three are near); the normalised pair is centred on the middle of that range."""
    from .epipolar import epipolar_geometry

    xyz_m = np.asarray(xyz_m, float).reshape(-1, 3)
    if len(xyz_m) == 0:
        raise GridError("dense matching needs object points to bound the heights; none were given")
    z_all = (float(np.min(xyz_m[:, 2])), float(np.max(xyz_m[:, 2])))
    out = []
    for name, model, left, right in models:
        cam = left.camera
        mid = 0.5 * (model.center_left_m + model.center_right_m)
        reach = 0.6 * float(np.max(cam.format_mm)) / cam.focal_mm * (mid[2] - z_all[0])
        near = np.hypot(xyz_m[:, 0] - mid[0], xyz_m[:, 1] - mid[1]) < reach
        zr = (float(np.min(xyz_m[near, 2])), float(np.max(xyz_m[near, 2]))) if near.sum() >= 3 else z_all
        geom = epipolar_geometry(model, left, right, 0.5 * (zr[0] + zr[1]), max_pixels=max_pixels)
        out.append(ModelPlan(name, geom, left, right, zr))
    return out


def default_cell_m(plans: list[ModelPlan]) -> float:
    """Twice the normalised images' ground pixel (median over the models), m: the DSM cell by default."""
    gp = [p.geom.pixel_mm / p.geom.focal_mm * (0.5 * (p.geom.model.center_left_m[2] + p.geom.model.center_right_m[2])
                                               - 0.5 * (p.z_range_m[0] + p.z_range_m[1])) for p in plans]
    return 2.0 * float(np.median(gp))


def fuse_windows(models: list[ModelHeights], grid: Grid, reference: np.ndarray | None = None,
                 min_count: int = 1, tile: int = 512) -> FusedDsm:
    """Per-cell median and count over the models' windows, tile by tile; holes filled.

    Holes (fewer than min_count models) are filled from ``reference`` (heights on ``grid``, e.g. the
    tie-point surface) plus the smoothly interpolated difference DSM - reference (grid.fill_from_reference),
    or, without a reference, by interpolation from the surrounding cells (grid.fill_holes)."""
    if not models:
        raise GridError("nothing to fuse: no model produced heights")
    med = np.full((grid.height, grid.width), np.nan, np.float32)
    count = np.zeros((grid.height, grid.width), np.uint16)
    for r0, c0, h, w in grid.windows(tile):
        stack = []
        for m in models:
            mh, mw = m.heights_m.shape
            rr0, rr1 = max(r0, m.row0), min(r0 + h, m.row0 + mh)
            cc0, cc1 = max(c0, m.col0), min(c0 + w, m.col0 + mw)
            if rr1 <= rr0 or cc1 <= cc0:
                continue
            a = np.full((h, w), np.nan, np.float32)
            a[rr0 - r0:rr1 - r0, cc0 - c0:cc1 - c0] = m.heights_m[rr0 - m.row0:rr1 - m.row0,
                                                                   cc0 - m.col0:cc1 - m.col0]
            stack.append(a)
        if stack:
            med[r0:r0 + h, c0:c0 + w], count[r0:r0 + h, c0:c0 + w] = median_fuse(stack)
    med = np.where(count >= min_count, med, np.nan).astype(np.float32)
    count = np.where(count >= min_count, count, 0).astype(np.uint16)
    filled = fill_holes(med) if reference is None else fill_from_reference(med, reference)
    return FusedDsm(Surface(filled, grid), count, med)
