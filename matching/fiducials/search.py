"""Searching the marks: normalised cross-correlation coarse to fine, sub-pixel refinement (least-squares
template matching or a paraboloid), and the orientation hypotheses scored against the fiducial layout."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np


from .frame import Frame, _overview_from_scan, _Scan
from .marks import ALL_ORIENTATIONS, FiducialDetectionError, Orientation, _TemplateBank


@dataclass(frozen=True, kw_only=True)
class DetectionOptions:
    """Options of the fiducial detection (film mm, scan px, NCC scores)."""

    search_radius_mm: float = 8.0  # half-size of the search window around each predicted mark, film mm
    min_score: float = 0.5  # normalised cross-correlation a mark must reach to count as found
    orientations: tuple[Orientation, ...] = ALL_ORIENTATIONS  # candidate orientations of the film on the scan
    data_strip_mm: tuple[float, float, float, float] | None = None  # (x_min, x_max, y_min, y_max) film mm of
    # the data strip: tells apart orientations that the fiducial layout and marks cannot
    overview_max_px: int = 1024  # longer side of the decimated overview used to find the frame, px
    coarse_template_px: int = 24  # the coarse level shrinks templates to about this size, px
    subpixel: str = "lsm"  # "lsm" (least-squares template matching) or "paraboloid"
    tie_score: float = 0.05  # orientations whose mean NCC differ by less count as equally good
    strip_ratio: float = 1.5  # data-strip contrast ratio needed to prefer one of tied orientations
    outlier_mm: float = 1.0  # a coarse match farther than this from the layout's similarity fit is dropped

    def __post_init__(self):
        if not self.search_radius_mm > 0 or not 0 < self.min_score < 1 or self.overview_max_px < 64:
            raise FiducialDetectionError(
                f"detection options: need search_radius_mm > 0, 0 < min_score < 1, overview_max_px >= 64; got "
                f"{self.search_radius_mm}, {self.min_score}, {self.overview_max_px}")
        if self.subpixel not in ("lsm", "paraboloid"):
            raise FiducialDetectionError(f"detection options: subpixel must be 'lsm' or 'paraboloid', "
                                         f"got {self.subpixel!r}")
        if not self.orientations:
            raise FiducialDetectionError("detection options: orientations is empty; give at least one")


# ---------------------------------------------------------------------------------------------------------
# matching


def _ncc(window: np.ndarray, template: np.ndarray) -> np.ndarray:
    """Normalised cross-correlation map (TM_CCOEFF_NORMED), 0 where the window is flat."""
    w = window.astype(np.float32)
    t = template.astype(np.float32)
    res = cv2.matchTemplate(w, t, cv2.TM_CCOEFF_NORMED)
    th, tw = t.shape
    m = cv2.boxFilter(w, cv2.CV_64F, (tw, th), normalize=True, borderType=cv2.BORDER_CONSTANT)
    m2 = cv2.boxFilter(w.astype(np.float64) ** 2, cv2.CV_64F, (tw, th), normalize=True,
                       borderType=cv2.BORDER_CONSTANT)
    var = m2 - m * m
    oy, ox = th // 2, tw // 2
    var = var[oy:oy + res.shape[0], ox:ox + res.shape[1]]
    scale = max(1.0, float(np.abs(w).max()))
    flat = var <= (1e-4 * scale) ** 2
    res[flat | ~np.isfinite(res)] = 0.0
    return np.clip(res, -1.0, 1.0)


def _decimate(a: np.ndarray, d: int) -> np.ndarray:
    """Block mean by d (the array is cropped to a multiple of d)."""
    if d == 1:
        return a
    h, w = (a.shape[0] // d) * d, (a.shape[1] // d) * d
    return a[:h, :w].reshape(h // d, d, w // d, d).mean(axis=(1, 3))


def _paraboloid(res: np.ndarray, iy: int, ix: int) -> tuple[float, float]:
    """Sub-pixel peak offset (dx, dy) of a correlation map from a quadratic fitted to the 3x3 around (iy, ix)."""
    if not (0 < iy < res.shape[0] - 1 and 0 < ix < res.shape[1] - 1):
        return 0.0, 0.0
    z = res[iy - 1:iy + 2, ix - 1:ix + 2].astype(float)
    gx = (z[1, 2] - z[1, 0]) / 2
    gy = (z[2, 1] - z[0, 1]) / 2
    hxx = z[1, 2] - 2 * z[1, 1] + z[1, 0]
    hyy = z[2, 1] - 2 * z[1, 1] + z[0, 1]
    hxy = (z[2, 2] - z[2, 0] - z[0, 2] + z[0, 0]) / 4
    det = hxx * hyy - hxy * hxy
    if hxx < 0 and det > 0:
        dx = -(hyy * gx - hxy * gy) / det
        dy = -(hxx * gy - hxy * gx) / det
    else:
        dx = -gx / hxx if hxx < 0 else 0.0
        dy = -gy / hyy if hyy < 0 else 0.0
    return float(np.clip(dx, -1, 1)), float(np.clip(dy, -1, 1))


def _lsm(patch: np.ndarray, origin: np.ndarray, template: np.ndarray, start: np.ndarray,
         max_iter: int = 15) -> np.ndarray | None:
    """Least-squares template matching: mark position (col, row) in scan px minimising
    sum (g - a - b T(x - t))^2 over the template, with gain b and offset a; None if it does not converge."""
    th, tw = template.shape
    tc = np.array([(tw - 1) / 2, (th - 1) / 2])
    t = start.astype(float).copy()
    gx0 = cv2.Sobel(template, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)
    gy0 = cv2.Sobel(template, cv2.CV_32F, 0, 1, ksize=1, scale=0.5)
    inner = (slice(2, th - 2), slice(2, tw - 2))
    if th < 7 or tw < 7:
        return None
    for _ in range(max_iter):
        top_left = t - tc - origin  # template top-left in patch coordinates (col, row)
        i0 = np.round(top_left).astype(int)
        frac = top_left - i0  # in [-0.5, 0.5]
        if i0[0] < 0 or i0[1] < 0 or i0[0] + tw > patch.shape[1] or i0[1] + th > patch.shape[0]:
            return None
        g = patch[i0[1]:i0[1] + th, i0[0]:i0[0] + tw]
        m = np.float32([[1, 0, frac[0]], [0, 1, frac[1]]])  # dst(u) = src(u - frac)
        ts = cv2.warpAffine(template, m, (tw, th), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        tx = cv2.warpAffine(gx0, m, (tw, th), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        ty = cv2.warpAffine(gy0, m, (tw, th), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        gi, si, xi, yi = (a[inner].ravel().astype(float) for a in (g, ts, tx, ty))
        amat = np.stack([np.ones_like(si), si], axis=1)
        (a0, b0), *_ = np.linalg.lstsq(amat, gi, rcond=None)
        if not b0 > 0:
            return None
        e = gi - a0 - b0 * si
        jac = np.stack([np.ones_like(si), si, -b0 * xi, -b0 * yi], axis=1)
        try:
            delta, *_ = np.linalg.lstsq(jac, e, rcond=None)
        except np.linalg.LinAlgError:
            return None
        step = delta[2:4]
        t = t + step
        if np.linalg.norm(t - start) > 1.5:
            return None
        if np.all(np.abs(step) < 1e-3):
            return t
    return t


@dataclass
class _Hit:
    colrow: np.ndarray
    score: float


def _coarse_search(scan: _Scan, bank: _TemplateBank, fid: str, o: Orientation, centre: np.ndarray,
                   radius_px: float, cache: dict) -> _Hit:
    """Best coarse-level NCC match of a fiducial's template within radius_px of a scan position."""
    d = bank.level(fid)
    tpl = bank.get(fid, o, d)
    th, tw = tpl.shape
    half_w = int(math.ceil(radius_px + (tw + 1) * d / 2)) + d
    half_h = int(math.ceil(radius_px + (th + 1) * d / 2)) + d
    c0 = int(round(centre[0])) - half_w
    r0 = int(round(centre[1])) - half_h
    key = (r0, c0, half_h, half_w, d, bank.variant_key(fid, o, d))
    if key not in cache:
        win = _decimate(scan.read(r0, c0, 2 * half_h + 1, 2 * half_w + 1), d)
        if win.shape[0] < th or win.shape[1] < tw:
            cache[key] = _Hit(np.array([np.nan, np.nan]), 0.0)
        else:
            res = _ncc(win, tpl)
            _, mx, _, (ix, iy) = cv2.minMaxLoc(res)
            pos = np.array([c0 + (ix + (tw - 1) / 2) * d + (d - 1) / 2,
                            r0 + (iy + (th - 1) / 2) * d + (d - 1) / 2])
            cache[key] = _Hit(pos, float(mx))
    return cache[key]


def _fine(scan: _Scan, bank: _TemplateBank, fid: str, o: Orientation, angle: float, start: np.ndarray,
          subpixel: str) -> _Hit:
    """Full-resolution NCC peak near a coarse position, refined to sub-pixel."""
    d = bank.level(fid)
    tpl = bank.get(fid, o, 1, angle)
    th, tw = tpl.shape
    r = d + 3
    half_w, half_h = (tw - 1) // 2 + r + 3, (th - 1) // 2 + r + 3
    c0 = int(round(start[0])) - half_w
    r0 = int(round(start[1])) - half_h
    win = scan.read(r0, c0, 2 * half_h + 1, 2 * half_w + 1)
    # correlate only in the central part (+-r px) so that the LSM below has a margin
    sub = win[3:-3, 3:-3]
    res = _ncc(sub, tpl)
    _, mx, _, (ix, iy) = cv2.minMaxLoc(res)
    dx, dy = _paraboloid(res, iy, ix)
    pos = np.array([c0 + 3 + ix + dx + (tw - 1) / 2, r0 + 3 + iy + dy + (th - 1) / 2])
    if subpixel == "lsm":
        refined = _lsm(win, np.array([c0, r0], float), tpl, pos)
        if refined is not None:
            pos = refined
    return _Hit(pos, float(mx))


def _similarity_fit(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares similarity dst ~ s R src + t (same handedness) as 2x2 matrix and translation."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    den = float(np.sum(a * a))
    if den == 0:
        return np.eye(2), md - ms
    p = float(np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])) / den
    q = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])) / den
    m = np.array([[p, -q], [q, p]])
    return m, md - m @ ms


@dataclass
class _Hypothesis:
    orientation: Orientation
    hits: dict[str, _Hit]
    used: dict[str, bool]
    matrix: np.ndarray  # scan px from film mm, 2x2
    offset: np.ndarray
    rms_px: float
    strip: float = float("nan")

    @property
    def n_found(self) -> int:
        return int(sum(self.used.values()))

    @property
    def mean_score(self) -> float:
        s = [self.hits[f].score for f, u in self.used.items() if u]
        return float(np.mean(s)) if s else 0.0


def _evaluate(scan: _Scan, bank: _TemplateBank, ids: Sequence[str], xy_mm: np.ndarray, o: Orientation,
              frame: Frame, pixel_um: float, opts: DetectionOptions, cache: dict) -> _Hypothesis:
    """Coarse matches of all fiducials under one orientation and a similarity fit over them."""
    s = 1000.0 / pixel_um
    ca, sa = math.cos(frame.angle_rad), math.sin(frame.angle_rad)
    rs = np.array([[ca, sa], [-sa, ca]])
    m0 = s * rs @ o.scan_from_film()
    pred = frame.center_px + xy_mm @ m0.T
    radius = opts.search_radius_mm * s
    hits = {f: _coarse_search(scan, bank, f, o, p, radius, cache) for f, p in zip(ids, pred)}
    used = {f: bool(h.score >= opts.min_score) for f, h in hits.items()}
    matrix, offset, rms = m0, frame.center_px, float("nan")
    tol = max(opts.outlier_mm * s, 2.0 * max(bank.level(f) for f in ids))
    while sum(used.values()) >= 2:
        sel = [i for i, f in enumerate(ids) if used[f]]
        src = xy_mm[sel] @ o.scan_from_film().T  # film in the orientation's frame, mm
        dst = np.array([hits[ids[i]].colrow for i in sel])
        m, t = _similarity_fit(src, dst)
        r = np.linalg.norm(src @ m.T + t - dst, axis=1)
        rms = float(np.sqrt(np.mean(r ** 2)))
        matrix, offset = m @ o.scan_from_film(), t
        if len(sel) <= 2 or r.max() <= tol:
            break
        used[ids[sel[int(np.argmax(r))]]] = False
    return _Hypothesis(o, hits, used, matrix, offset, rms)


def _strip_mask(shape: tuple[int, int], fx: float, fy: float, hyp: _Hypothesis,
                rect_mm: tuple[float, float, float, float]) -> np.ndarray:
    """Overview pixels inside the data strip as a hypothesis places it."""
    x0, x1, y0, y1 = rect_mm
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)
    poly = _overview_from_scan(corners @ hyp.matrix.T + hyp.offset, fx, fy)
    mask = np.zeros(shape, np.uint8)
    cv2.fillConvexPoly(mask, np.round(poly).astype(np.int32), 1)
    return mask.astype(bool)


def _std(values: np.ndarray) -> float:
    return float(values.std()) if values.size >= 4 else float("nan")


def _break_tie(ov: np.ndarray, fx: float, fy: float, tied: list[_Hypothesis],
               rect_mm: tuple[float, float, float, float], ratio: float) -> tuple[_Hypothesis, str]:
    """The tied hypothesis whose data strip has the most structure where it differs from every other's.

    For each pair the overview's standard deviation is compared on the two set differences of their strip
    regions; a hypothesis wins if it beats every other by ``ratio``. Returns it and "" or the best and a note.
    """
    masks = [_strip_mask(ov.shape, fx, fy, h, rect_mm) for h in tied]
    for h, m in zip(tied, masks):
        h.strip = _std(ov[m])
    margins = []
    for i, mi in enumerate(masks):
        worst = float("inf")
        for j, mj in enumerate(masks):
            if i == j:
                continue
            a, b = _std(ov[mi & ~mj]), _std(ov[mj & ~mi])
            worst = min(worst, a / b if np.isfinite(a) and np.isfinite(b) and b > 0 else
                        (float("inf") if np.isfinite(a) and b == 0 else 0.0))
        margins.append(worst)
    k = int(np.argmax(margins))
    if margins[k] > ratio:
        return tied[k], ""
    others = ", ".join(str(h.orientation) for i, h in enumerate(tied) if i != k)
    return tied[k], (f"the data strip does not tell {tied[k].orientation} from {others} "
                     f"(contrast ratio {margins[k]:.2f} <= {ratio})")
