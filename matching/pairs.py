"""Which image pairs to match: ground footprints predicted from the POS, overlapping pairs found through a
uniform grid (a spatial index), so the number of candidate pairs grows linearly with the block.

Frames: footprints are polygons in the local object frame (X east, Y north, m), the rays are those of
``adjustment.camera.ray_from_film`` through the outline of the film format (mm) intersected with the
plane ``Z = z_m`` or, iteratively, with a DEM ``dem(x_m, y_m) -> z_m``.
Without a POS the fallback is spatial pairing on positions alone (k nearest centres) or, without positions,
exhaustive (quadratic) pairing; the returned ``PairSelection.note`` says which and why.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from adjustment.camera import Camera, ray_from_film

from . import MatchingError

log = logging.getLogger(__name__)


class PairSelectionError(MatchingError):
    """Pairs cannot be selected from these inputs (rays above the horizon, inconsistent shapes)."""


@dataclass(frozen=True, kw_only=True)
class PairOptions:
    """Options of pair selection; overlaps are fractions of the smaller footprint's area."""

    min_overlap: float = 0.1  # keep pairs whose footprints overlap more than this fraction
    # the outline is the film format shrunk by this margin (mm); None: 5 mm, at most 5 % of the shorter side
    footprint_margin_mm: float | None = None
    points_per_edge: int = 4  # outline points per format edge on a DEM (on a plane the corners suffice)
    cell_m: float | None = None  # grid cell of the spatial index; default the median footprint extent
    dem_iterations: int = 12  # fixed-point iterations of the ray-DEM intersection
    spatial_neighbours: int = 10  # fallback without attitudes: this many nearest centres per image
    exhaustive_max_images: int = 200  # fallback without positions: exhaustive up to this many images

    def __post_init__(self):
        if not 0.0 <= self.min_overlap < 1.0:
            raise PairSelectionError(f"min_overlap must lie in [0, 1), got {self.min_overlap}")
        if self.points_per_edge < 1:
            raise PairSelectionError(f"points_per_edge must be >= 1, got {self.points_per_edge}")
        if self.spatial_neighbours < 1:
            raise PairSelectionError(f"spatial_neighbours must be >= 1, got {self.spatial_neighbours}")


@dataclass(kw_only=True)
class PairSelection:
    """Selected pairs (i < j, image indices), their footprint overlap and how they were chosen."""

    pairs: np.ndarray  # (m, 2) int, i < j, sorted
    overlap: np.ndarray  # (m,) overlap fraction of the smaller footprint; NaN when footprints are unknown
    method: str  # "pos_footprints" | "spatial" | "exhaustive"
    note: str  # what was done and, for a fallback, why
    footprints_m: np.ndarray | None = None  # (n_images, k, 2) ground polygons, local X, Y (m)
    n_candidates: int = 0  # pairs tested exactly after the grid and bounding-box filters

    def __len__(self) -> int:
        return int(self.pairs.shape[0])

    def pairs_per_image(self, n_images: int) -> np.ndarray:
        """Number of selected partners of every image, (n_images,)."""
        return np.bincount(self.pairs.ravel(), minlength=n_images)


DEFAULT_FOOTPRINT_MARGIN_MM = 5.0


def footprint_margin(camera: Camera, margin_mm: float | None) -> float:
    """The footprint margin (mm): the given one, or 5 mm at most 5 % of the format's shorter side (a film
    frame's 5 mm; 0.23 mm on a 6.17 x 4.63 mm drone sensor)."""
    if margin_mm is not None:
        return float(margin_mm)
    return min(DEFAULT_FOOTPRINT_MARGIN_MM, 0.05 * float(min(camera.format_mm)))


def film_outline_mm(camera: Camera, margin_mm: float | None = None, points_per_edge: int = 4) -> np.ndarray:
    """Counter-clockwise outline (k, 2) of the film format shrunk by margin_mm, film frame (mm)."""
    margin_mm = footprint_margin(camera, margin_mm)
    hx = 0.5 * camera.format_mm[0] - margin_mm
    hy = 0.5 * camera.format_mm[1] - margin_mm
    if hx <= 0 or hy <= 0:
        raise PairSelectionError(f"footprint margin {margin_mm} mm leaves nothing of the {camera.format_mm} mm "
                                 "format; use a smaller footprint margin ([matching] footprint_margin_mm)")
    t = np.linspace(-1.0, 1.0, points_per_edge + 1)[:-1]
    bottom = np.column_stack([t * hx, np.full_like(t, -hy)])
    right = np.column_stack([np.full_like(t, hx), t * hy])
    top = np.column_stack([-t * hx, np.full_like(t, hy)])
    left = np.column_stack([np.full_like(t, -hx), -t * hy])
    return np.vstack([bottom, right, top, left])


def ground_footprints(centers_m: np.ndarray, R: np.ndarray, camera: Camera, z_m: float = 0.0,
                      dem: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                      margin_mm: float | None = None, points_per_edge: int = 4, dem_iterations: int = 12,
                      image_ids: list[str] | None = None) -> np.ndarray:
    """Ground polygons (n, k, 2) in local X, Y (m): the format outline's rays cut with Z = z_m or the DEM."""
    centers_m = np.asarray(centers_m, float).reshape(-1, 3)
    R = np.asarray(R, float).reshape(-1, 3, 3)
    if R.shape[0] != centers_m.shape[0]:
        raise PairSelectionError(f"{centers_m.shape[0]} centres but {R.shape[0]} rotations; give one of each "
                                 "per image")
    outline = film_outline_mm(camera, margin_mm, points_per_edge)
    d = ray_from_film(outline, R[:, None], camera)  # (n, k, 3)
    down = d[..., 2] < -1e-6
    if not down.all():
        i = int(np.flatnonzero(~down.all(axis=1))[0])
        name = image_ids[i] if image_ids else f"image {i}"
        raise PairSelectionError(f"{name}: a ray of the format outline does not reach the ground (tilt "
                                 f"{np.degrees(np.arccos(-d[i, :, 2].max())):.0f} deg); check the POS attitude "
                                 "angles and their convention")
    z = np.full(d.shape[:2], float(z_m))
    for _ in range(dem_iterations if dem is not None else 1):
        t = (z - centers_m[:, None, 2]) / d[..., 2]
        xy = centers_m[:, None, :2] + t[..., None] * d[..., :2]
        if dem is None:
            break
        z = np.asarray(dem(xy[..., 0], xy[..., 1]), float).reshape(z.shape)
    return xy


def polygon_area(poly: np.ndarray) -> np.ndarray:
    """Signed area (...,) of polygons (..., k, 2) by the shoelace formula, positive counter-clockwise."""
    x, y = poly[..., 0], poly[..., 1]
    return 0.5 * np.sum(x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y, axis=-1)


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull (h, 2) of points (k, 2), Andrew's monotone chain."""
    pts = np.unique(np.asarray(points, float), axis=0)
    if len(pts) < 3:
        return pts

    def half(seq):
        out: list = []
        for p in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


def clip_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Intersection polygon of a polygon with a counter-clockwise convex polygon (Sutherland-Hodgman)."""
    out = np.asarray(subject, float)
    clip = np.asarray(clip, float)
    for k in range(len(clip)):
        if len(out) == 0:
            break
        a, b = clip[k], clip[(k + 1) % len(clip)]
        e = b - a
        side = e[0] * (out[:, 1] - a[1]) - e[1] * (out[:, 0] - a[0])  # >= 0 inside (left of a->b)
        nxt = np.roll(out, -1, axis=0)
        side_n = np.roll(side, -1)
        res = []
        for p, q, sp, sq in zip(out, nxt, side, side_n):
            if sp >= 0:
                res.append(p)
            if (sp >= 0) != (sq >= 0):
                res.append(p + (q - p) * (sp / (sp - sq)))
        out = np.array(res).reshape(-1, 2)
    return out


def _grid_candidates(lo: np.ndarray, hi: np.ndarray, cell_m: float) -> np.ndarray:
    """Pairs (i < j) of boxes [lo, hi] (n, 2) that share a grid cell and whose boxes intersect."""
    c0 = np.floor(lo / cell_m).astype(np.int64)
    c1 = np.floor(hi / cell_m).astype(np.int64)
    span = c1 - c0 + 1
    if span.max() > 64:
        raise PairSelectionError(f"a footprint spans {int(span.max())} grid cells of {cell_m:.1f} m; increase "
                                 "PairOptions.cell_m")
    img, key = [], []
    offset = c0.min(axis=0)
    width = int((c1[:, 0] - offset[0]).max()) + 1
    for i in range(len(lo)):
        gx, gy = np.meshgrid(np.arange(c0[i, 0], c1[i, 0] + 1), np.arange(c0[i, 1], c1[i, 1] + 1))
        cells = (gy.ravel() - offset[1]) * width + (gx.ravel() - offset[0])
        img.append(np.full(cells.size, i))
        key.append(cells)
    img, key = np.concatenate(img), np.concatenate(key)
    order = np.lexsort((img, key))
    img, key = img[order], key[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    ends = np.r_[starts[1:], len(key)]
    pairs = []
    for s, e in zip(starts, ends):
        members = img[s:e]
        if len(members) > 1:
            a, b = np.triu_indices(len(members), 1)
            pairs.append(np.column_stack([members[a], members[b]]))
    if not pairs:
        return np.zeros((0, 2), int)
    cand = np.unique(np.vstack(pairs), axis=0)
    i, j = cand[:, 0], cand[:, 1]
    boxes_meet = np.all(lo[i] <= hi[j], axis=1) & np.all(lo[j] <= hi[i], axis=1)
    return cand[boxes_meet]


def overlapping_pairs(footprints_m: np.ndarray, min_overlap: float = 0.1, cell_m: float | None = None
                      ) -> tuple[np.ndarray, np.ndarray, int]:
    """Pairs (m, 2), overlap fractions (m,) and candidate count of footprints overlapping > min_overlap."""
    fp = np.asarray(footprints_m, float)
    n = fp.shape[0]
    if n < 2:
        return np.zeros((0, 2), int), np.zeros(0), 0
    hulls = [convex_hull(f) for f in fp]
    areas = np.array([polygon_area(h) for h in hulls])
    lo, hi = fp.min(axis=1), fp.max(axis=1)
    if cell_m is None:
        cell_m = float(np.median(np.max(hi - lo, axis=1)))
    cand = _grid_candidates(lo, hi, max(cell_m, 1e-9))
    keep, frac = [], []
    for i, j in cand:
        inter = clip_convex(hulls[i], hulls[j])
        a = polygon_area(inter) if len(inter) >= 3 else 0.0
        f = a / max(min(areas[i], areas[j]), 1e-12)
        if f > min_overlap:
            keep.append((i, j))
            frac.append(f)
    pairs = np.array(keep, int).reshape(-1, 2)
    return pairs, np.array(frac, float), len(cand)


def spatial_pairs(centers_m: np.ndarray, neighbours: int = 10) -> np.ndarray:
    """Pairs (m, 2), i < j, of every image with its `neighbours` nearest centres in X, Y (a k-d tree)."""
    from scipy.spatial import cKDTree

    xy = np.asarray(centers_m, float)[:, :2]
    n = len(xy)
    k = min(neighbours + 1, n)
    if n < 2:
        return np.zeros((0, 2), int)
    _, idx = cKDTree(xy).query(xy, k=k)
    a = np.repeat(np.arange(n), k - 1)
    b = idx[:, 1:].ravel()
    p = np.column_stack([np.minimum(a, b), np.maximum(a, b)])
    return np.unique(p[p[:, 0] != p[:, 1]], axis=0)


def pairs_without_position(n_images: int, unknown: np.ndarray, options: PairOptions) -> np.ndarray:
    """Every pair (i < j) of the images `unknown` (no POS position) with every other image; more than
    exhaustive_max_images allows is an error."""
    unknown = np.asarray(unknown, int)
    n_cand = unknown.size * (n_images - 1) - unknown.size * (unknown.size - 1) // 2
    if n_cand > options.exhaustive_max_images * (options.exhaustive_max_images - 1) // 2:
        raise PairSelectionError(f"{unknown.size} image(s) without a POS position would each be matched with every "
                                 f"other of the {n_images} images ({n_cand} pairs); give their positions or raise "
                                 f"exhaustive_max_images (now {options.exhaustive_max_images})")
    a, b = np.meshgrid(unknown, np.arange(n_images), indexing="ij")
    ex = np.column_stack([np.minimum(a, b).ravel(), np.maximum(a, b).ravel()])
    return np.unique(ex[ex[:, 0] != ex[:, 1]], axis=0).reshape(-1, 2)


def _pairs_with_unknown_centres(n_images: int, centers_m: np.ndarray, options: PairOptions) -> PairSelection:
    """Spatial pairs among the images with a position, and every pair of an image without one."""
    known = np.flatnonzero(np.all(np.isfinite(centers_m), axis=1))
    unknown = np.setdiff1d(np.arange(n_images), known)
    ex = pairs_without_position(n_images, unknown, options)
    sp = known[spatial_pairs(centers_m[known], options.spatial_neighbours)] if known.size >= 2 \
        else np.zeros((0, 2), int)
    pairs = np.unique(np.vstack([sp.reshape(-1, 2), ex]), axis=0)
    note = (f"{unknown.size} image(s) without a position paired with every other image; spatial pairing with the "
            f"{options.spatial_neighbours} nearest centres for the {known.size} others; {len(pairs)} pairs")
    log.warning(note)
    return PairSelection(pairs=pairs, overlap=np.full(len(pairs), np.nan), method="spatial", note=note,
                         n_candidates=len(pairs))


def exhaustive_pairs(n_images: int) -> np.ndarray:
    """All n (n - 1) / 2 pairs (i < j)."""
    i, j = np.triu_indices(n_images, 1)
    return np.column_stack([i, j]).astype(int)


def select_pairs(n_images: int, *, centers_m: np.ndarray | None = None, R: np.ndarray | None = None,
                 camera: Camera | None = None, z_m: float = 0.0,
                 dem: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                 options: PairOptions = PairOptions(), image_ids: list[str] | None = None) -> PairSelection:
    """Pairs to match: POS footprints on Z = z_m (or the DEM) when centres, rotations and camera are given."""
    if centers_m is not None and np.asarray(centers_m).reshape(-1, 3).shape[0] != n_images:
        raise PairSelectionError(f"{np.asarray(centers_m).reshape(-1, 3).shape[0]} centres for {n_images} "
                                 "images; give one POS position per image (NaN for an image without one)")
    if centers_m is not None and not np.all(np.isfinite(np.asarray(centers_m, float))):
        return _pairs_with_unknown_centres(n_images, np.asarray(centers_m, float), options)
    if centers_m is not None and R is not None and camera is not None:
        per_edge = options.points_per_edge if dem is not None else 1  # straight edges stay straight on a plane
        fp = ground_footprints(centers_m, R, camera, z_m, dem, options.footprint_margin_mm, per_edge,
                               options.dem_iterations, image_ids)
        pairs, frac, n_cand = overlapping_pairs(fp, options.min_overlap, options.cell_m)
        surface = "the DEM" if dem is not None else f"Z = {z_m:.1f} m"
        note = (f"POS footprints on {surface}: {len(pairs)} pairs overlapping > {options.min_overlap:.0%} "
                f"({n_cand} candidates from the grid index)")
        return PairSelection(pairs=pairs, overlap=frac, method="pos_footprints", note=note, footprints_m=fp,
                             n_candidates=n_cand)
    if centers_m is not None:
        pairs = spatial_pairs(centers_m, options.spatial_neighbours)
        note = (f"no POS attitudes (or no camera): spatial pairing with the {options.spatial_neighbours} "
                f"nearest centres per image, {len(pairs)} pairs")
        log.warning(note)
        return PairSelection(pairs=pairs, overlap=np.full(len(pairs), np.nan), method="spatial", note=note,
                             n_candidates=len(pairs))
    if n_images > options.exhaustive_max_images:
        raise PairSelectionError(f"no POS: exhaustive pairing of {n_images} images would match "
                                 f"{n_images * (n_images - 1) // 2} pairs; give POS positions in pos.csv or "
                                 f"raise exhaustive_max_images (now {options.exhaustive_max_images})")
    pairs = exhaustive_pairs(n_images)
    note = f"no POS: exhaustive pairing, {len(pairs)} pairs (quadratic in the number of images)"
    log.warning(note)
    return PairSelection(pairs=pairs, overlap=np.full(len(pairs), np.nan), method="exhaustive", note=note,
                         n_candidates=len(pairs))
