"""Fiducial-mark detection on scanned film frames, read through a window-reading callable (no file I/O here).

Frames (docs/formats.md): scan pixels ``colrow_px = (col, row)``, col right, row down, the centre of the
top-left pixel at (0, 0); film frame ``xy_film_mm``, x right, y up, viewed emulsion up with the data strip
on the left. A mark template's centre (the mark's position) is the centre of its array,
``((width - 1) / 2, (height - 1) / 2)``; templates are given as the mark appears on a scan in the standard
orientation (film x to the right, y up on screen).

Orientation of the film on the scan: ``Orientation(rotation_deg, mirrored)``: the film is first mirrored
left-right (scanned emulsion down) if ``mirrored``, then turned counterclockwise on screen by
``rotation_deg`` (0, 90, 180, 270); small extra rotations and offsets are measured, not assumed.

Steps of ``detect_fiducials``: a decimated overview (read in strips through the reader, or given) locates the
frame coarsely; for each candidate orientation the fiducial layout predicts a search window per mark; marks
are matched coarse-to-fine (normalised cross-correlation, ``cv2.matchTemplate``) and refined to sub-pixel
(least-squares template matching, or a fitted paraboloid); the orientation with the most marks, the best
scores and a consistent similarity fit wins; orientations the layout cannot tell apart (a symmetric layout of
symmetric marks) are told apart by the data strip when its film rectangle is given.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum

import cv2
import numpy as np

from adjustment.camera import Camera
from adjustment.imaging import ReadWindow
from adjustment.interior import (MIN_FIDUCIALS, InteriorOrientation, InteriorOrientationError, TransformModel,
                                 fit_interior)

from . import MatchingError

WindowReader = ReadWindow  # (adjustment/imaging.py)


class FiducialDetectionError(MatchingError):
    """Fiducial marks cannot be detected on an image (bad scan, bad reader, bad mark description)."""


class MarkDescriptionError(FiducialDetectionError):
    """The description or template of the fiducial mark is unusable."""


class MarkShape(StrEnum):
    """Drawn fiducial-mark shapes."""

    DOT = "dot"  # filled disc of diameter_mm
    RING = "ring"  # ring of outer diameter diameter_mm and line width line_mm
    DOT_RING = "dot_ring"  # a ring as above with a central dot of dot_mm (default diameter_mm / 3)
    CROSS = "cross"  # two bars of length diameter_mm and width line_mm


class Polarity(StrEnum):
    """Mark brighter (the usual positive scan) or darker than its surround."""

    BRIGHT = "bright"
    DARK = "dark"


@dataclass(frozen=True, kw_only=True)
class DrawnMark:
    """A fiducial mark described by its shape and size in film mm."""

    shape: MarkShape | str
    diameter_mm: float
    line_mm: float = 0.15
    polarity: Polarity | str = Polarity.BRIGHT
    dot_mm: float | None = None  # dot_ring only: diameter of the central dot (default diameter_mm / 3)

    def __post_init__(self):
        try:
            object.__setattr__(self, "shape", MarkShape(self.shape))
            object.__setattr__(self, "polarity", Polarity(self.polarity))
        except ValueError as e:
            raise MarkDescriptionError(
                f"fiducial mark: {e}; shapes are {[s.value for s in MarkShape]}, polarities "
                f"{[p.value for p in Polarity]}") from None
        if not self.diameter_mm > 0 or not self.line_mm > 0 or (self.dot_mm is not None and not self.dot_mm > 0):
            raise MarkDescriptionError(f"fiducial mark: diameter_mm, line_mm and dot_mm must be positive, got "
                                       f"{self.diameter_mm}, {self.line_mm}, {self.dot_mm}")
        if self.shape in (MarkShape.RING, MarkShape.DOT_RING) and 2 * self.line_mm >= self.diameter_mm:
            raise MarkDescriptionError(f"fiducial mark: a {self.shape} needs line_mm < diameter_mm / 2, got "
                                       f"line_mm {self.line_mm} for diameter_mm {self.diameter_mm}")

    @property
    def rotation_invariant(self) -> bool:
        """True for shapes that look the same at every rotation (all but the cross)."""
        return self.shape is not MarkShape.CROSS


@dataclass(frozen=True, kw_only=True)
class MarkTemplate:
    """An image of one fiducial mark centred on the array, at a pixel size in film um."""

    image: np.ndarray
    pixel_um: float

    def __post_init__(self):
        a = np.asarray(self.image)
        if a.ndim != 2 or min(a.shape) < 3:
            raise MarkDescriptionError(f"fiducial template: need a 2-D array of at least 3 x 3 px, got shape "
                                       f"{a.shape}; convert a colour crop to grey first")
        a = a.astype(np.float32)
        if not np.all(np.isfinite(a)) or float(a.std()) == 0.0:
            raise MarkDescriptionError("fiducial template: the array is constant or not finite; crop the mark "
                                       "itself, not an empty area")
        if not self.pixel_um > 0:
            raise MarkDescriptionError(f"fiducial template: pixel_um must be positive, got {self.pixel_um}")
        object.__setattr__(self, "image", a)


MarkAppearance = DrawnMark | MarkTemplate | Mapping[str, MarkTemplate]


@dataclass(frozen=True, order=True)
class Orientation:
    """The film's orientation on the scan: mirrored left-right first, then turned counterclockwise on screen."""

    rotation_deg: int = 0
    mirrored: bool = False

    def __post_init__(self):
        if self.rotation_deg not in (0, 90, 180, 270):
            raise MarkDescriptionError(f"orientation: rotation_deg must be 0, 90, 180 or 270, got {self.rotation_deg}")

    def scan_from_film(self) -> np.ndarray:
        """2x2 matrix: scan (col, row) direction of film (x, y) directions (unit scale, no small rotation)."""
        k = self.rotation_deg // 90
        rs = np.linalg.matrix_power(np.array([[0.0, 1.0], [-1.0, 0.0]]), k)  # ccw on screen in (col, row)
        d0 = np.array([[1.0, 0.0], [0.0, -1.0]])  # film y up, rows down
        mx = np.diag([-1.0, 1.0]) if self.mirrored else np.eye(2)
        return rs @ d0 @ mx

    def apply(self, image: np.ndarray) -> np.ndarray:
        """The array of a mark in the standard orientation as it appears on a scan in this orientation."""
        a = np.fliplr(image) if self.mirrored else image
        return np.ascontiguousarray(np.rot90(a, self.rotation_deg // 90))

    def __str__(self) -> str:
        return f"rot{self.rotation_deg}" + ("+mirror" if self.mirrored else "")


ALL_ORIENTATIONS = tuple(Orientation(r, m) for m in (False, True) for r in (0, 90, 180, 270))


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


@dataclass(frozen=True, kw_only=True)
class Frame:
    """The film frame found coarsely on the scan: centre, small rotation and size of the image area."""

    center_px: np.ndarray  # (col, row) scan px
    angle_rad: float  # counterclockwise on screen, in (-pi/4, pi/4]
    size_px: tuple[float, float]  # side lengths of the fitted rectangle (along the angle, across), scan px
    found: bool
    note: str = ""


@dataclass(frozen=True, kw_only=True)
class FiducialDetection:
    """One fiducial: scan position (nan if not found), NCC score, found flag."""

    fiducial_id: str
    colrow_px: np.ndarray
    score: float
    found: bool


@dataclass(frozen=True, kw_only=True)
class OrientationScore:
    """How well one candidate orientation explains the scan."""

    orientation: Orientation
    n_found: int
    mean_score: float
    rms_px: float  # RMS of a similarity fit over the found marks (coarse level), px
    strip_contrast: float = float("nan")  # std of the overview inside the predicted data strip


@dataclass(frozen=True, kw_only=True)
class FiducialDetections:
    """The fiducials found on one scan and the orientation of the film on it."""

    image: str
    detections: tuple[FiducialDetection, ...]
    orientation: Orientation | None
    ambiguous: bool  # True: several orientations explain the scan equally well (see candidates)
    candidates: tuple[OrientationScore, ...]
    frame: Frame
    notes: tuple[str, ...] = ()

    @property
    def fiducial_ids(self) -> tuple[str, ...]:
        """Fiducial ids in the camera's order."""
        return tuple(d.fiducial_id for d in self.detections)

    @property
    def colrow_px(self) -> np.ndarray:
        """(n, 2) scan positions, nan rows for marks not found."""
        return np.array([d.colrow_px if d.found else (np.nan, np.nan) for d in self.detections], float)

    @property
    def found(self) -> np.ndarray:
        """(n,) bool."""
        return np.array([d.found for d in self.detections], bool)

    @property
    def scores(self) -> np.ndarray:
        """(n,) NCC scores."""
        return np.array([d.score for d in self.detections], float)


@dataclass(frozen=True, kw_only=True)
class InnerOrientationResult:
    """Detection, fit and data snooping of one image, with a per-image status."""

    image: str
    status: str  # "ok", "failed: <reason>" or "residuals too large: <rms> um > <threshold> um"
    detections: FiducialDetections | None = None
    interior: InteriorOrientation | None = None

    @property
    def ok(self) -> bool:
        """True if the status is "ok"."""
        return self.status == "ok"


# ---------------------------------------------------------------------------------------------------------
# templates


def _odd(n: float) -> int:
    """The odd integer nearest to n, at least 3."""
    k = max(3, int(round(n)))
    return k if k % 2 else k + 1


def render_mark(mark: DrawnMark, pixel_um: float, angle_rad: float = 0.0, supersample: int = 8) -> MarkTemplate:
    """Draw a mark at a scan pixel size (um), turned counterclockwise on screen by angle_rad; centre = array centre."""
    if not pixel_um > 0:
        raise MarkDescriptionError(f"render_mark: pixel_um must be positive, got {pixel_um}")
    px_mm = pixel_um / 1000.0
    radius_mm = mark.diameter_mm / 2
    margin_mm = max(0.5 * radius_mm, 3 * px_mm)
    n = _odd(2 * (radius_mm + margin_mm) / px_mm)
    c = (n - 1) / 2
    s = supersample
    sub = (np.arange(n * s) + 0.5) / s - 0.5 - c  # sub-sample centres, px from the array centre
    col, row = np.meshgrid(sub, sub)
    # film-frame coordinates (mm, y up) of the sub-samples, in the mark's own (unrotated) frame
    ca, sa = math.cos(angle_rad), math.sin(angle_rad)
    x, y = col * px_mm, -row * px_mm
    xm, ym = ca * x + sa * y, -sa * x + ca * y
    r = np.hypot(xm, ym)
    lw = mark.line_mm
    if mark.shape is MarkShape.DOT:
        ink = r <= radius_mm
    elif mark.shape is MarkShape.RING:
        ink = (r <= radius_mm) & (r >= radius_mm - lw)
    elif mark.shape is MarkShape.DOT_RING:
        dot = mark.dot_mm if mark.dot_mm is not None else mark.diameter_mm / 3
        ink = ((r <= radius_mm) & (r >= radius_mm - lw)) | (r <= dot / 2)
    else:
        ink = (((np.abs(xm) <= lw / 2) & (np.abs(ym) <= radius_mm))
               | ((np.abs(ym) <= lw / 2) & (np.abs(xm) <= radius_mm)))
    cover = ink.reshape(n, s, n, s).mean(axis=(1, 3)).astype(np.float32)
    if mark.polarity is Polarity.DARK:
        cover = 1.0 - cover
    return MarkTemplate(image=cover, pixel_um=pixel_um)


def _warp(image: np.ndarray, scale: float, angle_rad: float = 0.0) -> np.ndarray:
    """Resample a centred template by a scale (output px per input px) and a ccw screen rotation, centre kept."""
    img = image.astype(np.float32)
    if scale == 1.0 and angle_rad == 0.0:
        return img
    if scale < 1.0:  # anti-alias: bring the pixel footprint to that of the output grid
        sigma = 0.29 * math.sqrt(1.0 / scale**2 - 1.0)
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REPLICATE)
    h, w = img.shape
    ca, sa = abs(math.cos(angle_rad)), abs(math.sin(angle_rad))
    # largest axis-aligned output inside the rotated input (small angles), so no border is invented
    ow = _odd(scale * max(3.0, w * ca - h * sa) - 1e-9) if sa > 0 else _odd(scale * w)
    oh = _odd(scale * max(3.0, h * ca - w * sa) - 1e-9) if sa > 0 else _odd(scale * h)
    rs = np.array([[math.cos(angle_rad), math.sin(angle_rad)], [-math.sin(angle_rad), math.cos(angle_rad)]])
    src_c = np.array([(w - 1) / 2, (h - 1) / 2])
    dst_c = np.array([(ow - 1) / 2, (oh - 1) / 2])
    m = np.hstack([scale * rs, (dst_c - scale * rs @ src_c)[:, None]])
    return cv2.warpAffine(img, m, (ow, oh), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)


@dataclass(frozen=True)
class _Appearance:
    """A mark's source image (standard orientation) at its pixel size, and how it may be transformed."""

    image: np.ndarray
    pixel_um: float
    drawn: DrawnMark | None = None


def _appearances(mark: MarkAppearance, ids: Sequence[str], pixel_um: float) -> dict[str, _Appearance]:
    """The appearance of every fiducial id."""
    if isinstance(mark, DrawnMark):
        t = render_mark(mark, pixel_um)
        a = _Appearance(t.image, t.pixel_um, mark)
        return {i: a for i in ids}
    if isinstance(mark, MarkTemplate):
        a = _Appearance(mark.image, mark.pixel_um)
        return {i: a for i in ids}
    if isinstance(mark, Mapping):
        missing = [i for i in ids if i not in mark]
        if missing:
            raise MarkDescriptionError(f"fiducial templates: none for fiducial(s) {missing}; give one template "
                                       f"per fiducial id of the camera ({list(ids)})")
        out = {}
        for i in ids:
            t = mark[i]
            if not isinstance(t, MarkTemplate):
                raise MarkDescriptionError(f"fiducial templates: the entry of fiducial {i} is a "
                                           f"{type(t).__name__}, not a MarkTemplate")
            out[i] = _Appearance(t.image, t.pixel_um)
        return out
    raise MarkDescriptionError(f"fiducial mark: expected a DrawnMark, a MarkTemplate or a mapping of fiducial id "
                               f"to MarkTemplate, got {type(mark).__name__}")


class _TemplateBank:
    """Templates per (fiducial, orientation, level, small rotation), computed once."""

    def __init__(self, appearances: dict[str, _Appearance], pixel_um: float, coarse_px: int):
        self.app = appearances
        self.pixel_um = pixel_um
        self.coarse_px = coarse_px
        self._cache: dict[tuple, np.ndarray] = {}
        self._level: dict[str, int] = {}

    def level(self, fid: str) -> int:
        """Decimation factor of the coarse level for a fiducial's template."""
        if fid not in self._level:
            a = self.app[fid]
            side = min(a.image.shape) * a.pixel_um / self.pixel_um
            self._level[fid] = max(1, int(side // self.coarse_px))
        return self._level[fid]

    def get(self, fid: str, orientation: Orientation, decimation: int = 1, angle_rad: float = 0.0) -> np.ndarray:
        """Template of a fiducial as it appears on the scan at 1/decimation resolution."""
        a = self.app[fid]
        if a.drawn is not None:  # drawn shapes are symmetric under the 8 orientations
            orientation = Orientation()
            if a.drawn.rotation_invariant:
                angle_rad = 0.0
        angle_rad = round(angle_rad, 4)
        key = (id(a), orientation, decimation, angle_rad)
        if key not in self._cache:
            if a.drawn is not None and decimation == 1:
                img = render_mark(a.drawn, self.pixel_um, angle_rad).image
            else:
                img = _warp(orientation.apply(a.image), a.pixel_um / (self.pixel_um * decimation), angle_rad)
            self._cache[key] = img
        return self._cache[key]

    def variant_key(self, fid: str, orientation: Orientation, decimation: int) -> bytes:
        """A key equal for templates with equal pixels (symmetric marks share coarse matches)."""
        t = self.get(fid, orientation, decimation)
        return t.shape[0].to_bytes(4, "little") + t.shape[1].to_bytes(4, "little") + t.tobytes()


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


def _check_inputs(camera: Camera, pixel_um: float, scan_shape: tuple[int, int], image: str
                  ) -> tuple[tuple[str, ...], np.ndarray]:
    """The camera's fiducial ids and film coordinates (n, 2) mm, after checking the inputs of a detection."""
    ids = tuple(str(i) for i in camera.fiducial_ids)
    xy_mm = np.asarray(camera.fiducials_mm, float).reshape(-1, 2)
    if len(ids) != xy_mm.shape[0] or len(ids) < 2 or not np.all(np.isfinite(xy_mm)):
        raise FiducialDetectionError(
            f"image {image}: camera {camera.name} has {len(ids)} fiducial ids and {xy_mm.shape[0]} coordinates; "
            f"give at least 2 fiducials with ids and finite xy_mm in the camera file")
    if not pixel_um > 0:
        raise FiducialDetectionError(f"image {image}: pixel_um must be positive, got {pixel_um}")
    if len(scan_shape) != 2 or min(scan_shape) < 1:
        raise FiducialDetectionError(f"image {image}: scan_shape must be (rows, cols), got {scan_shape}")
    return ids, xy_mm


def detect_fiducials(read_window: WindowReader, scan_shape: tuple[int, int], camera: Camera, pixel_um: float,
                     mark: MarkAppearance, *, image: str = "image", options: DetectionOptions | None = None,
                     overview: np.ndarray | None = None) -> FiducialDetections:
    """Find the camera's fiducial marks (scan px) and the film's orientation on a scan read through read_window.

    ``pixel_um`` is the approximate scan pixel size in film um; ``overview`` (optional) a decimated image of the
    whole scan whose pixel (i, j) covers the scan block of (rows / h, cols / w) px starting at its corner.
    """
    opts = options or DetectionOptions()
    ids, xy_mm = _check_inputs(camera, pixel_um, scan_shape, image)
    bank = _TemplateBank(_appearances(mark, ids, pixel_um), pixel_um, opts.coarse_template_px)
    scan = _Scan(read_window, scan_shape, image)
    if overview is None:
        overview, _ = overview_from_reader(read_window, scan_shape, opts.overview_max_px, image)
    ov = np.asarray(overview, np.float32)
    fy, fx = scan.rows / ov.shape[0], scan.cols / ov.shape[1]
    frame = find_frame(ov, scan_shape, camera.format_mm, pixel_um)
    notes = [frame.note] if frame.note else []

    cache: dict = {}
    hyps = [_evaluate(scan, bank, ids, xy_mm, o, frame, pixel_um, opts, cache) for o in opts.orientations]
    hyps.sort(key=lambda h: (-h.n_found, -h.mean_score, h.rms_px if np.isfinite(h.rms_px) else 1e9))
    best = hyps[0]
    tied = [h for h in hyps if h.n_found == best.n_found and h.mean_score >= best.mean_score - opts.tie_score]
    ambiguous = False
    if best.n_found == 0:
        ambiguous = len(opts.orientations) > 1
    elif len(tied) > 1:
        if opts.data_strip_mm is not None:
            best, note = _break_tie(ov, fx, fy, tied, opts.data_strip_mm, opts.strip_ratio)
            if note:
                ambiguous = True
                notes.append(note)
        else:
            ambiguous = True
            notes.append(f"orientations {', '.join(str(h.orientation) for h in tied)} explain the marks equally "
                         f"well; give data_strip_mm or restrict the orientations")
    candidates = tuple(OrientationScore(orientation=h.orientation, n_found=h.n_found, mean_score=h.mean_score,
                                        rms_px=h.rms_px, strip_contrast=h.strip) for h in hyps)

    # fine stage for the chosen orientation: re-predict from the fit, search again where nothing was found,
    # and refine every mark at full resolution with the template turned by the measured small rotation
    o = best.orientation
    base = o.scan_from_film()
    rel = best.matrix @ np.linalg.inv(base) if best.n_found >= 2 else None
    angle = float(math.atan2(-rel[1, 0], rel[0, 0])) if rel is not None else frame.angle_rad
    pred = xy_mm @ best.matrix.T + best.offset
    s = 1000.0 / pixel_um
    dets = []
    for i, fid in enumerate(ids):
        hit = best.hits[fid] if best.used[fid] else None
        if hit is None and best.n_found >= 2:
            r2 = max(opts.outlier_mm * s, 3.0 * bank.level(fid))
            h2 = _coarse_search(scan, bank, fid, o, pred[i], r2, cache)
            hit = h2 if h2.score >= opts.min_score else None
        if hit is None:
            dets.append(FiducialDetection(fiducial_id=fid, colrow_px=np.array([np.nan, np.nan]),
                                          score=float(best.hits[fid].score), found=False))
            continue
        fine = _fine(scan, bank, fid, o, angle, hit.colrow, opts.subpixel)
        ok = fine.score >= opts.min_score and bool(np.all(np.isfinite(fine.colrow)))
        dets.append(FiducialDetection(fiducial_id=fid, colrow_px=fine.colrow if ok else np.array([np.nan, np.nan]),
                                      score=fine.score, found=ok))
    return FiducialDetections(image=image, detections=tuple(dets), orientation=None if best.n_found == 0 else o,
                              ambiguous=ambiguous, candidates=candidates, frame=frame, notes=tuple(notes))


# ---------------------------------------------------------------------------------------------------------
# learning a template from hand measurements


def learn_template(read_window: WindowReader, scan_shape: tuple[int, int], colrow_px: np.ndarray, pixel_um: float,
                   size_mm: float, *, fiducial_ids: Sequence[str] | None = None, per_fiducial: bool = False,
                   orientation: Orientation = Orientation(), image: str = "image"
                   ) -> MarkTemplate | dict[str, MarkTemplate]:
    """Template(s) cropped around hand-measured marks (scan px) of one frame, in the standard orientation.

    The crops (size_mm square, re-centred to the sub-pixel measurement, normalised to zero mean and unit std)
    are averaged into one template (marks that look alike), or kept one per fiducial (``per_fiducial``).
    ``orientation`` is the film's orientation on this scan; the crops are turned back from it.
    """
    cr = np.asarray(colrow_px, float).reshape(-1, 2)
    ids = tuple(str(i) for i in (fiducial_ids if fiducial_ids is not None else range(1, len(cr) + 1)))
    if len(ids) != len(cr):
        raise FiducialDetectionError(f"image {image}: {len(ids)} fiducial ids for {len(cr)} measurements")
    ok = np.all(np.isfinite(cr), axis=1)
    if not ok.any():
        raise FiducialDetectionError(f"image {image}: no measured fiducial to learn a template from; measure at "
                                     f"least one mark by hand")
    if not size_mm > 0 or not pixel_um > 0:
        raise FiducialDetectionError(f"image {image}: size_mm and pixel_um must be positive")
    scan = _Scan(read_window, scan_shape, image)
    n = _odd(size_mm * 1000.0 / pixel_um)
    half = (n - 1) // 2
    crops = {}
    inv = _inverse_orientation(orientation)
    for fid, p, good in zip(ids, cr, ok):
        if not good:
            continue
        if not (0 <= p[0] <= scan.cols - 1 and 0 <= p[1] <= scan.rows - 1):
            raise FiducialDetectionError(f"image {image}: fiducial {fid} measured at {p} outside the scan "
                                         f"({scan.rows} x {scan.cols} px)")
        ic, ir = int(round(p[0])), int(round(p[1]))
        win = scan.read(ir - half - 2, ic - half - 2, n + 4, n + 4)
        frac = p - np.array([ic, ir])
        m = np.float32([[1, 0, -frac[0]], [0, 1, -frac[1]]])  # dst(u) = src(u + frac): mark to the centre
        crop = cv2.warpAffine(win, m, (n + 4, n + 4), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        crop = inv.apply(crop[2:-2, 2:-2])
        sd = float(crop.std())
        if sd == 0:
            raise FiducialDetectionError(f"image {image}: the scan is flat around fiducial {fid} at {p}; check "
                                         f"the measurement")
        crops[fid] = ((crop - crop.mean()) / sd).astype(np.float32)
    if per_fiducial:
        return {fid: MarkTemplate(image=c, pixel_um=pixel_um) for fid, c in crops.items()}
    return MarkTemplate(image=np.mean(np.stack(list(crops.values())), axis=0), pixel_um=pixel_um)


def _inverse_orientation(o: Orientation) -> Orientation:
    """The orientation whose `apply` undoes o's."""
    if o.mirrored:
        return o  # flip then turn by k is its own inverse: (R^k F)^-1 = F R^-k = R^k F
    return Orientation((360 - o.rotation_deg) % 360, False)


# ---------------------------------------------------------------------------------------------------------
# detection + fit + data snooping, with a per-image status


def inner_orientation(read_window: WindowReader, scan_shape: tuple[int, int], camera: Camera, pixel_um: float,
                      mark: MarkAppearance, *, image: str = "image", options: DetectionOptions | None = None,
                      overview: np.ndarray | None = None, model: TransformModel | str = "affine",
                      sigma_apriori_um: float | None = None, alpha: float = 0.001, max_rms_um: float | None = None,
                      raise_errors: bool = False) -> InnerOrientationResult:
    """Detect the fiducials, fit the pixel->film transformation with data snooping, and judge the image.

    ``max_rms_um`` (default half a scan pixel) bounds the RMS residual (um) of an accepted image. Problems of
    the image (nothing found, orientation ambiguous, unreadable or truncated scan, too few fiducials) give a
    "failed: ..." status instead of an exception unless ``raise_errors``; bad options always raise.
    """
    m = TransformModel(model)
    opts = options or DetectionOptions()
    limit = 0.5 * pixel_um if max_rms_um is None else max_rms_um
    if not limit > 0:
        raise FiducialDetectionError(f"image {image}: max_rms_um must be positive, got {max_rms_um}")
    ids, _ = _check_inputs(camera, pixel_um, scan_shape, image)  # bad options raise here, not per image
    _appearances(mark, ids, pixel_um)
    det = None
    try:
        det = detect_fiducials(read_window, scan_shape, camera, pixel_um, mark, image=image, options=opts,
                               overview=overview)
        n_found = int(det.found.sum())
        if det.orientation is None:
            raise FiducialDetectionError(
                f"image {image}: no fiducial mark found (best NCC {np.max(det.scores, initial=0):.2f} < "
                f"{opts.min_score}); check the mark description and pixel_um, or measure the marks by hand")
        if det.ambiguous:
            raise FiducialDetectionError(
                f"image {image}: the film's orientation is ambiguous ({'; '.join(det.notes)}); give the data "
                f"strip rectangle (data_strip_mm) or the known orientation")
        if n_found < MIN_FIDUCIALS[m]:
            missing = [d.fiducial_id for d in det.detections if not d.found]
            raise FiducialDetectionError(
                f"image {image}: {n_found} of {len(det.detections)} fiducials found, the {m} model needs "
                f"{MIN_FIDUCIALS[m]}; not found: {', '.join(missing)}; measure them by hand")
        io = fit_interior(det.colrow_px, np.asarray(camera.fiducials_mm, float), model=m,
                          fiducial_ids=det.fiducial_ids, image=image, sigma_apriori_um=sigma_apriori_um,
                          alpha=alpha)
    except (FiducialDetectionError, InteriorOrientationError) as e:
        if raise_errors:
            raise
        return InnerOrientationResult(image=image, status=f"failed: {e}", detections=det)
    except Exception as e:  # the caller's reader failing (I/O error of a truncated file) is a bad image too
        if raise_errors:
            raise
        return InnerOrientationResult(image=image, status=f"failed: image {image}: {type(e).__name__}: {e}",
                                      detections=det)
    if not io.rms_um <= limit:
        status = f"residuals too large: {io.rms_um:.1f} um > {limit:.1f} um"
        if raise_errors:
            raise FiducialDetectionError(f"image {image}: {status}; check the fiducial measurements")
        return InnerOrientationResult(image=image, status=status, detections=det, interior=io)
    return InnerOrientationResult(image=image, status="ok", detections=det, interior=io)
