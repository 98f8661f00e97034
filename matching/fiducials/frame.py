"""Finding the film frame on a decimated overview of the scan: where the image area lies, its small rotation
and size."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np


from .marks import FiducialDetectionError, WindowReader


@dataclass(frozen=True, kw_only=True)
class Frame:
    """The film frame found coarsely on the scan: centre, small rotation and size of the image area."""

    center_px: np.ndarray  # (col, row) scan px
    angle_rad: float  # counterclockwise on screen, in (-pi/4, pi/4]
    size_px: tuple[float, float]  # side lengths of the fitted rectangle (along the angle, across), scan px
    found: bool
    note: str = ""


# ---------------------------------------------------------------------------------------------------------
# reading


class _Scan:
    """The scan seen through the caller's window reader: clipped, checked, float32."""

    def __init__(self, read_window: WindowReader, scan_shape: tuple[int, int], image: str):
        self.read_window = read_window
        self.rows, self.cols = int(scan_shape[0]), int(scan_shape[1])
        self.image = image
        self._cache: dict[tuple[int, int, int, int], np.ndarray] = {}

    def read(self, row0: int, col0: int, height: int, width: int) -> np.ndarray:
        """Window (height, width) float32; parts outside the scan are filled with the mean of the inside."""
        key = (row0, col0, height, width)
        if key in self._cache:
            return self._cache[key]
        r0, c0 = max(0, row0), max(0, col0)
        r1, c1 = min(self.rows, row0 + height), min(self.cols, col0 + width)
        out = np.zeros((height, width), np.float32)
        if r1 > r0 and c1 > c0:
            a = self._checked(r0, c0, r1 - r0, c1 - c0)
            out[:] = float(a.mean())
            out[r0 - row0:r1 - row0, c0 - col0:c1 - col0] = a
        if len(self._cache) < 64:
            self._cache[key] = out
        return out

    def _checked(self, row0: int, col0: int, height: int, width: int) -> np.ndarray:
        a = np.asarray(self.read_window(row0, col0, height, width))
        if a.ndim == 3 and a.shape[2] in (1, 2, 3, 4):  # bands last: grey[+alpha] or RGB[A] -> grey
            a = a[..., 0] if a.shape[2] <= 2 else a[..., :3].astype(np.float32).mean(axis=2)
        if a.ndim != 2:
            raise FiducialDetectionError(
                f"image {self.image}: read_window returned an array of shape {a.shape}; it must return one band "
                f"(height, width) or bands last (height, width, 1..4), e.g. src.read(1, window=...)")
        if a.shape != (height, width):
            raise FiducialDetectionError(
                f"image {self.image}: read_window({row0}, {col0}, {height}, {width}) returned {a.shape} for a "
                f"scan of {self.rows} x {self.cols} px: the file is truncated or its size is not the one given; "
                f"re-export the scan")
        a = a.astype(np.float32)
        if not np.all(np.isfinite(a)):
            raise FiducialDetectionError(f"image {self.image}: the scan holds nan or inf values in window "
                                         f"({row0}, {col0}, {height}, {width}); re-export it as integers")
        return a


def overview_from_reader(read_window: WindowReader, scan_shape: tuple[int, int], max_px: int = 1024,
                         image: str = "image", max_strip_px: int = 16_000_000) -> tuple[np.ndarray, int]:
    """Block-mean overview (float32) of a scan read in strips, and its integer decimation factor (scan px)."""
    scan = _Scan(read_window, scan_shape, image)
    f = max(1, math.ceil(max(scan.rows, scan.cols) / max_px))
    oh, ow = scan.rows // f, scan.cols // f
    if oh < 1 or ow < 1:
        raise FiducialDetectionError(f"image {image}: scan of {scan.rows} x {scan.cols} px is too small")
    ov = np.empty((oh, ow), np.float32)
    k = max(1, (max_strip_px // max(1, ow * f)) // f)  # overview rows per strip
    for i in range(0, oh, k):
        n = min(k, oh - i)
        a = scan._checked(i * f, 0, n * f, ow * f)
        ov[i:i + n] = a.reshape(n, f, ow, f).mean(axis=(1, 3))
    return ov, f


def _scan_from_overview(uv: np.ndarray, fx: float, fy: float) -> np.ndarray:
    """Scan (col, row) px of overview (col, row) px, block footprints of fx by fy scan px."""
    return np.stack([(uv[..., 0] + 0.5) * fx - 0.5, (uv[..., 1] + 0.5) * fy - 0.5], axis=-1)


def _overview_from_scan(cr: np.ndarray, fx: float, fy: float) -> np.ndarray:
    """Overview (col, row) px of scan (col, row) px."""
    return np.stack([(cr[..., 0] + 0.5) / fx - 0.5, (cr[..., 1] + 0.5) / fy - 0.5], axis=-1)


# ---------------------------------------------------------------------------------------------------------
# the frame


def _edge_box_search(gx: np.ndarray, gy: np.ndarray, sizes: Sequence[tuple[int, int]]
                     ) -> tuple[float, int, int, int, int, int]:
    """The box (score, cx, cy, w, h, polarity) whose weakest side has the strongest mean edge.

    ``gx`` / ``gy`` are the signed derivatives along col / row. A side counts with the sign that a box
    brighter inside (polarity +1) or darker inside (-1) gives it, so edges of the wrong sense (the outer edge
    of a bright border, the inner edge of a data strip) do not add up.
    """
    rows, cols = gx.shape
    cx_sum = np.vstack([np.zeros((1, cols)), np.cumsum(gx, axis=0)])  # cx_sum[r, c] = sum gx[:r, c]
    cy_sum = np.hstack([np.zeros((rows, 1)), np.cumsum(gy, axis=1)])  # cy_sum[r, c] = sum gy[r, :c]
    best = (-1.0, cols // 2, rows // 2, 0, 0, 1)
    for w, h in sizes:
        hw, hh = w // 2, h // 2
        if 2 * hw + 1 > cols or 2 * hh + 1 > rows:
            continue
        yc = np.arange(hh, rows - hh)[:, None]
        xc = np.arange(hw, cols - hw)[None, :]
        n_v, n_h = 2 * hh + 1, 2 * hw + 1
        left = (cx_sum[yc + hh + 1, xc - hw] - cx_sum[yc - hh, xc - hw]) / n_v
        right = (cx_sum[yc + hh + 1, xc + hw] - cx_sum[yc - hh, xc + hw]) / n_v
        top = (cy_sum[yc - hh, xc + hw + 1] - cy_sum[yc - hh, xc - hw]) / n_h
        bottom = (cy_sum[yc + hh, xc + hw + 1] - cy_sum[yc + hh, xc - hw]) / n_h
        for pol in (1, -1):
            score = np.minimum(np.minimum(pol * left, -pol * right), np.minimum(pol * top, -pol * bottom))
            iy, ix = np.unravel_index(int(np.argmax(score)), score.shape)
            if score[iy, ix] > best[0]:
                best = (float(score[iy, ix]), int(ix + hw), int(iy + hh), 2 * hw + 1, 2 * hh + 1, pol)
    return best


def _edge_line(g: np.ndarray, along: np.ndarray, across0: float, band: int, vertical: bool
               ) -> tuple[float, float] | None:
    """Robust line across = a + b * along through the gradient maxima near a side; None if too few points."""
    pts_a, pts_c = [], []
    for t in along:
        lo = int(round(across0)) - band
        hi = int(round(across0)) + band + 1
        prof = g[int(t), max(lo, 0):min(hi, g.shape[1])] if vertical else g[max(lo, 0):min(hi, g.shape[0]), int(t)]
        if prof.size < 3 or prof.max() <= 0:
            continue
        k = int(np.argmax(prof))
        off = 0.0
        if 0 < k < prof.size - 1:  # sub-pixel maximum of the profile
            den = prof[k - 1] - 2 * prof[k] + prof[k + 1]
            off = 0.5 * (prof[k - 1] - prof[k + 1]) / den if den < 0 else 0.0
        pts_a.append(float(t))
        pts_c.append(max(lo, 0) + k + off)
    if len(pts_a) < 8:
        return None
    a_, c_ = np.array(pts_a), np.array(pts_c)
    keep = np.ones(a_.size, bool)
    for _ in range(3):  # fit, drop points off the line (marks, data strip, rounded corners), re-fit
        b, a0 = np.polyfit(a_[keep], c_[keep], 1)
        r = c_ - (a0 + b * a_)
        mad = float(np.median(np.abs(r[keep]))) + 0.1
        keep = np.abs(r) <= 3 * mad
        if keep.sum() < 8:
            return None
    b, a0 = np.polyfit(a_[keep], c_[keep], 1)
    return float(a0), float(b)


def find_frame(overview: np.ndarray, scan_shape: tuple[int, int], format_mm: tuple[float, float],
               pixel_um: float) -> Frame:
    """Locate the film's image area (a rectangle of format_mm) on an overview; result in scan px.

    A box of the expected size (+-6 %) whose four sides lie on the strongest edges gives centre and size;
    lines fitted to the edge maxima along each side refine the centre and give the small rotation.
    """
    ov = np.asarray(overview, np.float32)
    if ov.ndim != 2:
        raise FiducialDetectionError(f"overview must be a 2-D array, got shape {ov.shape}")
    fy, fx = scan_shape[0] / ov.shape[0], scan_shape[1] / ov.shape[1]
    f = 0.5 * (fx + fy)
    expect = np.array(format_mm, float) * 1000.0 / pixel_um / f  # (x, y) overview px
    centre_fallback = _scan_from_overview(np.array([(ov.shape[1] - 1) / 2, (ov.shape[0] - 1) / 2]), fx, fy)
    fallback = Frame(center_px=centre_fallback, angle_rad=0.0, size_px=tuple(expect * f), found=False,
                     note="frame not found on the overview; searching around the scan centre")
    lo, hi = np.percentile(ov, [1, 99])
    if not hi > lo:
        return fallback
    o = np.clip((ov - lo) / (hi - lo), 0, 1).astype(np.float32)
    o = cv2.GaussianBlur(o, (0, 0), max(1.0, float(expect.min()) / 400))
    gx = cv2.Sobel(o, cv2.CV_32F, 1, 0, ksize=3) / 8
    gy = cv2.Sobel(o, cv2.CV_32F, 0, 1, ksize=3) / 8
    # coarse search on a reduced grid (side about 150 px), edge maps blurred to tolerate small rotations
    q = max(1, int(float(expect.min()) // 150))
    sig = max(1.0, float(expect.min()) / q / 100)
    gxq = cv2.GaussianBlur(cv2.resize(gx, (o.shape[1] // q, o.shape[0] // q), interpolation=cv2.INTER_AREA),
                           (0, 0), sig)
    gyq = cv2.GaussianBlur(cv2.resize(gy, (o.shape[1] // q, o.shape[0] // q), interpolation=cv2.INTER_AREA),
                           (0, 0), sig)
    sizes = []
    for ew, eh in {(expect[0], expect[1]), (expect[1], expect[0])}:
        sizes += [(int(round(ew * k / q)), int(round(eh * k / q))) for k in np.linspace(0.94, 1.06, 13)]
    _, ix, iy, w, h, _ = _edge_box_search(gxq, gyq, sizes)
    if w == 0:
        return fallback
    # the same search at full resolution near the coarse box: +-q px, +-2 % in size
    cx0, cy0 = int(round((ix + 0.5) * q - 0.5)), int(round((iy + 0.5) * q - 0.5))
    m = 2 * q + 2
    hw_max, hh_max = int(w * q * 1.02) // 2 + m, int(h * q * 1.02) // 2 + m
    r0, c0 = max(0, cy0 - hh_max), max(0, cx0 - hw_max)
    sub = (slice(r0, cy0 + hh_max + 1), slice(c0, cx0 + hw_max + 1))
    fine_sizes = [(int(round(w * q * k)), int(round(h * q * k))) for k in np.linspace(0.98, 1.02, 9)]
    score, ix, iy, w, h, pol = _edge_box_search(gx[sub], gy[sub], fine_sizes)
    if score < 0.02 or w == 0:  # no edge of a fiftieth of the dynamic range along all four sides
        return fallback
    cx, cy = float(ix + c0), float(iy + r0)
    # refine with lines through the edge maxima of each side
    band = max(3, int(round(0.02 * max(w, h))))
    ys = np.linspace(cy - 0.4 * h, cy + 0.4 * h, 41).clip(0, o.shape[0] - 1)
    xs = np.linspace(cx - 0.4 * w, cx + 0.4 * w, 41).clip(0, o.shape[1] - 1)
    lines = [_edge_line(pol * gx, ys, cx - w / 2, band, True), _edge_line(-pol * gx, ys, cx + w / 2, band, True),
             _edge_line(pol * gy, xs, cy - h / 2, band, False), _edge_line(-pol * gy, xs, cy + h / 2, band, False)]
    angle = 0.0
    if all(ln is not None for ln in lines):
        (la, lb), (ra, rb), (ta, tb), (ba, bb) = lines
        # vertical sides: col = a + b row; horizontal sides: row = a + b col; ccw on screen rotation
        angle = float(np.mean([math.atan(lb), math.atan(rb), -math.atan(tb), -math.atan(bb)]))
        # centre: intersection of the mid-lines (a fixed point: rows and cols are coupled by the slopes)
        ccol, crow = cx, cy
        for _ in range(5):
            ccol = 0.5 * ((la + lb * crow) + (ra + rb * crow))
            crow = 0.5 * ((ta + tb * ccol) + (ba + bb * ccol))
        w = float((ra + rb * crow) - (la + lb * crow))
        h = float((ba + bb * ccol) - (ta + tb * ccol))
        cx, cy = ccol, crow
    return Frame(center_px=_scan_from_overview(np.array([cx, cy]), fx, fy), angle_rad=angle,
                 size_px=(w * f, h * f), found=True)
