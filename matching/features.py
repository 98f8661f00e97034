"""SIFT features of a scanned frame, detected on a pyramid level in tiles, inside a mask defined in film mm.

Frames (docs/formats.md): scan pixels ``colrow_px = (col, row)`` at full resolution, the centre of the
top-left pixel at (0, 0); film frame ``xy_film_mm`` from the caller's pixel -> film transformation.
Pyramid level L averages s x s pixels (s = 2**L), so level pixel ``u`` has its centre at full-resolution
``(u + 0.5) s - 0.5``. Tiles are read through ``read_window(row0, col0, height, width)`` (zero outside the
scan), so at most one tile of full-resolution pixels is in memory at a time.

The mask keeps film points inside the format shrunk by a margin and outside discs around the fiducials
and any rectangles (data strip, altimeter, ...), all in film mm, and maps it into each tile through the
pixel -> film transformation: a 2 x 3 or 3 x 3 matrix ``xy_film = M @ (col, row, 1)``, a callable
``film_from_pixel(colrow_px) -> xy_film_mm`` or any object with ``film_from_pixel`` (and optionally
``pixel_from_film``) such as ``adjustment.interior.InteriorOrientation``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from adjustment.camera import Camera
from adjustment.imaging import PixelFilm, ReadWindow

from . import MatchingError


class FeatureError(MatchingError):
    """Features cannot be extracted with these inputs (bad transformation, options or window reader)."""


@dataclass(frozen=True, kw_only=True)
class FilmMask:
    """Where features may be detected, in film mm: inside the half-format box, outside fiducials and rects."""

    half_size_mm: tuple[float, float]  # |x| <= hx and |y| <= hy
    fiducials_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (k, 2) excluded centres
    fiducial_radius_mm: float = 6.0
    exclude_rects_mm: tuple[tuple[float, float, float, float], ...] = ()  # (xmin, ymin, xmax, ymax)

    @classmethod
    def from_camera(cls, camera: Camera, margin_mm: float = 4.0, fiducial_radius_mm: float = 6.0,
                    exclude_rects_mm: tuple[tuple[float, float, float, float], ...] = ()) -> "FilmMask":
        """The format shrunk by margin_mm, minus the camera's fiducials (discs) and the given rectangles."""
        hx, hy = 0.5 * camera.format_mm[0] - margin_mm, 0.5 * camera.format_mm[1] - margin_mm
        if hx <= 0 or hy <= 0:
            raise FeatureError(f"mask margin {margin_mm} mm leaves nothing of the {camera.format_mm} mm format")
        return cls(half_size_mm=(hx, hy), fiducials_mm=np.asarray(camera.fiducials_mm, float).reshape(-1, 2),
                   fiducial_radius_mm=fiducial_radius_mm, exclude_rects_mm=tuple(exclude_rects_mm))

    def contains(self, xy_film_mm: np.ndarray) -> np.ndarray:
        """Boolean mask (...,) of film points (..., 2) mm where features may be detected."""
        xy = np.asarray(xy_film_mm)
        x, y = xy[..., 0], xy[..., 1]
        ok = (np.abs(x) <= self.half_size_mm[0]) & (np.abs(y) <= self.half_size_mm[1])
        r2 = self.fiducial_radius_mm**2
        for fx, fy in np.asarray(self.fiducials_mm, float).reshape(-1, 2):
            ok &= (x - fx) ** 2 + (y - fy) ** 2 > r2
        for x0, y0, x1, y1 in self.exclude_rects_mm:
            ok &= ~((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1))
        return ok


@dataclass(frozen=True, kw_only=True)
class FeatureOptions:
    """SIFT detection options; tile sizes in pixels of the pyramid level."""

    level: int = 2  # pyramid level: features on the scan reduced by 2**level (0 = full resolution)
    tile_px: int = 1024  # tile core size at the level (a multiple of 16)
    tile_overlap_px: int = 24  # extra border read around every tile (a multiple of 8)
    max_features: int = 8000  # per image, shared among the tiles by their masked area
    contrast_threshold: float = 0.01  # SIFT DoG threshold; low for the weak contrast of film
    edge_threshold: float = 10.0
    sigma: float = 1.6
    n_octave_layers: int = 3
    intensity_range: tuple[float, float] | None = None  # grey values mapped to 0..255 for non-uint8 scans
    threads: int = 0  # sets OpenCV's (process-wide) thread count when > 0; 1 in a process pool

    def __post_init__(self):
        if self.level < 0 or self.tile_px < 64 or self.tile_px % 16:
            raise FeatureError(f"level {self.level} must be >= 0 and tile_px {self.tile_px} a multiple of 16 "
                               ">= 64 (multiples of 16 are much faster)")
        if self.tile_overlap_px < 0 or self.tile_overlap_px % 8:
            raise FeatureError(f"tile_overlap_px {self.tile_overlap_px} must be a non-negative multiple of 8")
        if self.max_features < 1:
            raise FeatureError(f"max_features must be >= 1, got {self.max_features}")


@dataclass(kw_only=True)
class Features:
    """Keypoints and descriptors of one image; positions at full scan resolution and in film mm."""

    image_id: str
    colrow_px: np.ndarray  # (n, 2) scan pixels (col, row), full resolution
    xy_film_mm: np.ndarray  # (n, 2) film frame, mm
    size_px: np.ndarray  # (n,) keypoint diameter, full-resolution px
    angle_deg: np.ndarray  # (n,) OpenCV keypoint angle
    response: np.ndarray  # (n,)
    descriptors: np.ndarray  # (n, 128) uint8
    level: int
    pixel_mm: float  # mean full-resolution pixel size, mm
    shape_px: tuple[int, int]  # (rows, cols) of the scan
    stats: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.colrow_px.shape[0])


def level_shape(shape_px: tuple[int, int], level: int) -> tuple[int, int]:
    """(rows, cols) of pyramid level `level` of a scan of shape_px."""
    s = 1 << level
    return (-(-int(shape_px[0]) // s), -(-int(shape_px[1]) // s))


def choose_level(shape_px: tuple[int, int], target_px: int = 3000) -> int:
    """Smallest pyramid level whose longer side is at most target_px."""
    level = 0
    while max(level_shape(shape_px, level)) > target_px:
        level += 1
    return level


def _film_grid(pf: PixelFilm, row0: int, col0: int, h: int, w: int, s: int, step: int = 8) -> np.ndarray:
    """Film coordinates (h, w, 2) of level pixels (row0.., col0..), interpolated from a grid every `step`."""
    nr, nc = -(-h // step) + 2, -(-w // step) + 2
    # coarse nodes at level positions (j - 1 + 0.5) * step - 0.5, so cv2.resize maps them onto the pixels
    rc = (np.arange(nr) - 1 + 0.5) * step - 0.5
    cc = (np.arange(nc) - 1 + 0.5) * step - 0.5
    C, Rr = np.meshgrid(cc + col0, rc + row0)
    full = np.column_stack([(C.ravel() + 0.5) * s - 0.5, (Rr.ravel() + 0.5) * s - 0.5])
    xy = pf.film_from_pixel(full).reshape(nr, nc, 2).astype(np.float32)
    big = cv2.resize(xy, (nc * step, nr * step), interpolation=cv2.INTER_LINEAR)
    return big[step:step + h, step:step + w]


def _to_uint8(tile: np.ndarray, mask: np.ndarray, intensity_range) -> np.ndarray:
    """8-bit tile: unchanged for uint8, else the intensity range (or the masked 0.1..99.9 %) to 0..255."""
    if tile.dtype == np.uint8:
        return tile
    t = tile.astype(np.float32)
    if intensity_range is None:
        vals = t[mask > 0]
        if vals.size == 0:
            return np.zeros(t.shape, np.uint8)
        lo, hi = np.percentile(vals, [0.1, 99.9])
    else:
        lo, hi = intensity_range
    return np.clip((t - lo) * (255.0 / max(hi - lo, 1e-9)), 0, 255).astype(np.uint8)


def _tiles(n: int, core: int) -> list[tuple[int, int]]:
    """Start and size of tile cores covering 0..n at the level."""
    k = max(1, -(-n // core))
    size = -(-n // k)
    size = -(-size // 16) * 16
    return [(i * size, min(size, n - i * size)) for i in range(k) if i * size < n]


def extract_features(read_window: ReadWindow, shape_px: tuple[int, int], pixel_to_film, mask: FilmMask,
                     options: FeatureOptions = FeatureOptions(), image_id: str = "") -> Features:
    """SIFT features of one scan (see module): tiles on pyramid level options.level, masked in film mm."""
    t_start = time.perf_counter()
    raw = tile_features(read_window, shape_px, pixel_to_film, mask, options, image_id)
    return merge_tile_features([raw], shape_px, pixel_to_film, mask, options, image_id, time.perf_counter() - t_start)


@dataclass
class TileFeatures:
    """The raw keypoints (k, 5: col, row in scan px, size, angle, response at the level) and descriptors of some
    tiles of one scan, before the scan's selection (merge_tile_features)."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    n_tiles: int
    pixels_read: int


def tile_features(read_window: ReadWindow, shape_px: tuple[int, int], pixel_to_film, mask: FilmMask,
                  options: FeatureOptions = FeatureOptions(), image_id: str = "", part: int = 0, parts: int = 1
                  ) -> TileFeatures:
    """The SIFT keypoints of part `part` of `parts` of the scan's tile rows (contiguous bands; the budget of
    every tile is its share of the whole scan's masked area, as in one call for all tiles)."""
    pf = PixelFilm(pixel_to_film)
    rows, cols = int(shape_px[0]), int(shape_px[1])
    if rows < 16 or cols < 16:
        raise FeatureError(f"{image_id}: scan shape {shape_px} is too small for feature extraction")
    s = 1 << options.level
    lr, lc = level_shape((rows, cols), options.level)
    m = options.tile_overlap_px
    if options.threads:
        cv2.setNumThreads(options.threads)
    # share the feature budget among tiles by masked area (coarse estimate on the whole level)
    row_tiles, col_tiles = _tiles(lr, options.tile_px), _tiles(lc, options.tile_px)
    gc, gr = np.meshgrid(np.arange(0, lc, 16) + 7.5, np.arange(0, lr, 16) + 7.5)  # level px, every 16
    coarse = pf.film_from_pixel(np.column_stack([(gc.ravel() + 0.5) * s - 0.5, (gr.ravel() + 0.5) * s - 0.5]))
    inside = mask.contains(coarse).reshape(gc.shape)
    total_in = max(int(inside.sum()), 1)
    if not inside.any():
        raise FeatureError(f"{image_id}: no scan pixel maps inside the film mask; check the pixel -> film "
                           "transformation (fiducials) and the mask's half_size_mm")
    kp_all, desc_all = [], []
    n_read = 0
    band = -(-len(row_tiles) // parts)
    for r0, h in row_tiles[part * band:(part + 1) * band]:
        for c0, w in col_tiles:
            share = inside[r0 // 16:(r0 + h) // 16 + 1, c0 // 16:(c0 + w) // 16 + 1].sum() / total_in
            budget = int(np.ceil(options.max_features * share * 1.4))  # duplicates are removed below
            if budget == 0:
                continue
            er0, ec0 = r0 - m, c0 - m
            eh, ew = h + 2 * m, w + 2 * m
            eh16, ew16 = -(-eh // 16) * 16, -(-ew // 16) * 16
            full = np.asarray(read_window(er0 * s, ec0 * s, eh16 * s, ew16 * s))
            if full.shape[:2] != (eh16 * s, ew16 * s):
                raise FeatureError(f"{image_id}: read_window returned shape {full.shape} for a window of "
                                   f"{(eh16 * s, ew16 * s)}; it must return band 1 of exactly that window")
            n_read += full.size
            tile = full if s == 1 else cv2.resize(full, (ew16, eh16), interpolation=cv2.INTER_AREA)
            del full
            xy = _film_grid(pf, er0, ec0, eh16, ew16, s)
            tmask = mask.contains(xy).astype(np.uint8) * 255
            del xy
            core = np.zeros_like(tmask)
            core[m:m + h, m:m + w] = 1
            if not (tmask & core).any():
                continue
            img = _to_uint8(tile, tmask, options.intensity_range)
            sift = cv2.SIFT_create(nfeatures=budget, nOctaveLayers=options.n_octave_layers,
                                   contrastThreshold=options.contrast_threshold,
                                   edgeThreshold=options.edge_threshold, sigma=options.sigma,
                                   enable_precise_upscale=True)  # else positions are 0.25 px off
            kps, desc = sift.detectAndCompute(img, tmask)
            if not kps:
                continue
            pts = np.array([k.pt for k in kps], float)
            keep = (pts[:, 0] >= m - 0.5) & (pts[:, 0] < m + w - 0.5) & (pts[:, 1] >= m - 0.5) & (
                pts[:, 1] < m + h - 0.5)
            attrs = np.array([(k.size, k.angle, k.response) for k in kps], float)
            full_pts = (pts + [ec0, er0] + 0.5) * s - 0.5
            kp_all.append(np.column_stack([full_pts, attrs])[keep])
            desc_all.append(desc[keep])
    kp = np.vstack(kp_all) if kp_all else np.zeros((0, 5))
    desc = np.vstack(desc_all) if desc_all else np.zeros((0, 128), np.float32)
    return TileFeatures(kp, desc, len(row_tiles[part * band:(part + 1) * band]) * len(col_tiles), int(n_read))


def merge_tile_features(raw: list[TileFeatures], shape_px: tuple[int, int], pixel_to_film, mask: FilmMask,
                        options: FeatureOptions = FeatureOptions(), image_id: str = "", seconds: float = 0.0
                        ) -> Features:
    """The scan's features from the raw keypoints of all its tiles (tile_features, in tile order): one
    keypoint per position, the options.max_features strongest, inside the mask."""
    pf = PixelFilm(pixel_to_film)
    rows, cols = int(shape_px[0]), int(shape_px[1])
    s = 1 << options.level
    kp = np.vstack([r.keypoints for r in raw]) if raw else np.zeros((0, 5))
    desc = np.vstack([r.descriptors for r in raw]) if raw else np.zeros((0, 128), np.float32)
    # SIFT repeats a keypoint for every dominant orientation: keep the strongest one per position
    if len(kp):
        by_strength = np.argsort(-kp[:, 4], kind="stable")
        _, first = np.unique(np.round(kp[by_strength, :2] * 100.0).astype(np.int64), axis=0, return_index=True)
        keep = np.sort(by_strength[first])
        kp, desc = kp[keep], desc[keep]
    if len(kp) > options.max_features:
        best = np.argsort(-kp[:, 4], kind="stable")[:options.max_features]
        kp, desc = kp[best], desc[best]
    xy_film = pf.film_from_pixel(kp[:, :2]) if len(kp) else np.zeros((0, 2))
    inside_mask = mask.contains(xy_film)
    kp, desc, xy_film = kp[inside_mask], desc[inside_mask], xy_film[inside_mask]
    return Features(image_id=image_id, colrow_px=kp[:, :2], xy_film_mm=xy_film, size_px=kp[:, 2] * s,
                    angle_deg=kp[:, 3], response=kp[:, 4],
                    descriptors=np.clip(np.round(desc), 0, 255).astype(np.uint8), level=options.level,
                    pixel_mm=pf.pixel_mm((0.5 * cols, 0.5 * rows)), shape_px=(rows, cols),
                    stats={"n_tiles": sum(r.n_tiles for r in raw), "n_features": int(len(kp)),
                           "seconds": seconds, "pixels_read": sum(r.pixels_read for r in raw)})
