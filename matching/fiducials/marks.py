"""Fiducial marks: their description (shape, polarity, size), the film's orientation on the scan, and the
rendered and scaled templates that the search matches."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum

import cv2
import numpy as np

from adjustment.imaging import ReadWindow

from .. import MatchingError


WindowReader = ReadWindow  # the read-window protocol (adjustment/imaging.py)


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
