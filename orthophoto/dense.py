"""Dense matching of normalised pairs (OpenCV StereoSGBM) into a fused DSM (pure maths, no file I/O).

Per model: semi-global matching of the normalised pair (left-right consistency checked), triangulation
of every matched left pixel (orthophoto/epipolar.py), binning into the DSM grid (mean per cell). Over the
models: per-cell median and count of contributing models; holes filled from their surroundings.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .epipolar import EpipolarGeometry, triangulate_disparity
from .grid import Grid, GridError, Surface, fill_holes, median_fuse
from .rectify import GroundFrame, IDENTITY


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


_MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
          "hh": cv2.STEREO_SGBM_MODE_HH}


def _grey(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim == 3:
        a = cv2.cvtColor(a[..., :3], cv2.COLOR_RGB2GRAY) if a.shape[2] >= 3 else a[..., 0]
    if a.dtype != np.uint8:
        a = cv2.normalize(a.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return a


def match_pair(left: np.ndarray, right: np.ndarray, valid_left: np.ndarray, valid_right: np.ndarray,
               opts: SgbmOptions = SgbmOptions()) -> np.ndarray:
    """Disparity (float32, NaN where unmatched) d = col_left - col_right of every left pixel."""
    if opts.mode not in _MODES:
        raise GridError(f"SGBM mode {opts.mode!r} unknown; choose one of {sorted(_MODES)}")
    L, Rr = _grey(left), _grey(right)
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
