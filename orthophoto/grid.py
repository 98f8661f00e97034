"""North-up raster grids in the map frame and height surfaces on them (pure maths, no file I/O).

Grid frame: X east, Y north in the units of the project CRS (m). Cell (col, row) has its centre at
``X = x0_m + (col + 0.5) cell_m``, ``Y = y0_m - (row + 0.5) cell_m``: (x0_m, y0_m) is the top-left *corner*,
as in a GeoTIFF / rasterio transform ``(cell_m, 0, x0_m, 0, -cell_m, y0_m)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import OrthophotoError


class GridError(OrthophotoError):
    """A grid or surface that cannot be built or sampled as asked."""


@dataclass(frozen=True)
class Grid:
    """A north-up grid: top-left corner (x0_m, y0_m), square cells of cell_m, width x height cells."""

    x0_m: float
    y0_m: float
    cell_m: float
    width: int
    height: int

    def __post_init__(self):
        if not (self.cell_m > 0 and math.isfinite(self.cell_m)):
            raise GridError(f"grid cell size {self.cell_m!r} must be a positive number of CRS units")
        if self.width < 1 or self.height < 1:
            raise GridError(f"grid of {self.width} x {self.height} cells is empty; enlarge the bounds")

    @classmethod
    def covering(cls, bounds_m: tuple[float, float, float, float], cell_m: float, snap: bool = True) -> "Grid":
        """The grid of cell_m that covers bounds (xmin, ymin, xmax, ymax); corners on multiples of cell_m."""
        x_min, y_min, x_max, y_max = (float(v) for v in bounds_m)
        if not (x_max > x_min and y_max > y_min):
            raise GridError(f"bounds {bounds_m} are empty; give (xmin, ymin, xmax, ymax) with max > min")
        if snap:
            x_min, y_max = math.floor(x_min / cell_m) * cell_m, math.ceil(y_max / cell_m) * cell_m
        width = max(int(math.ceil((x_max - x_min) / cell_m - 1e-9)), 1)
        height = max(int(math.ceil((y_max - y_min) / cell_m - 1e-9)), 1)
        return cls(x_min, y_max, float(cell_m), width, height)

    @classmethod
    def from_transform(cls, transform, width: int, height: int) -> "Grid":
        """A grid from a rasterio/GDAL affine (a, b, c, d, e, f) that is north-up with square cells."""
        a, b, c, d, e, f = (float(v) for v in tuple(transform)[:6])
        if abs(b) > 1e-12 * abs(a) or abs(d) > 1e-12 * abs(a) or a <= 0 or abs(a + e) > 1e-9 * a:
            raise GridError(f"transform {tuple(transform)[:6]} is not north-up with square cells; "
                            "warp the raster to a north-up grid first")
        return cls(c, f, a, int(width), int(height))

    @property
    def transform(self) -> tuple[float, float, float, float, float, float]:
        """The affine (a, b, c, d, e, f) of rasterio: X = a col + b row + c at the cell corner."""
        return (self.cell_m, 0.0, self.x0_m, 0.0, -self.cell_m, self.y0_m)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the grid's outer edges."""
        return (self.x0_m, self.y0_m - self.height * self.cell_m, self.x0_m + self.width * self.cell_m, self.y0_m)

    def x_of_col(self, col) -> np.ndarray:
        """X of cell centres of columns (any shape)."""
        return self.x0_m + (np.asarray(col, float) + 0.5) * self.cell_m

    def y_of_row(self, row) -> np.ndarray:
        """Y of cell centres of rows (any shape)."""
        return self.y0_m - (np.asarray(row, float) + 0.5) * self.cell_m

    def colrow_of_xy(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Fractional (col, row) of map positions, cell centres at integers."""
        return ((np.asarray(x, float) - self.x0_m) / self.cell_m - 0.5,
                (self.y0_m - np.asarray(y, float)) / self.cell_m - 0.5)

    def window(self, row0: int, col0: int, height: int, width: int) -> "Grid":
        """The sub-grid of height x width cells starting at (row0, col0)."""
        return Grid(self.x0_m + col0 * self.cell_m, self.y0_m - row0 * self.cell_m, self.cell_m, int(width),
                    int(height))

    def windows(self, size: int = 512):
        """(row0, col0, height, width) tiles of at most size x size cells covering the grid, row by row."""
        for r in range(0, self.height, size):
            for c in range(0, self.width, size):
                yield r, c, min(size, self.height - r), min(size, self.width - c)

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """X (1, width) and Y (height, 1) of the cell centres, for broadcasting."""
        return self.x_of_col(np.arange(self.width))[None, :], self.y_of_row(np.arange(self.height))[:, None]


@dataclass(frozen=True)
class Surface:
    """Heights (m, float32, NaN = none) on a grid: a DEM, a DSM, or a surface from points."""

    heights_m: np.ndarray  # (grid.height, grid.width)
    grid: Grid

    def __post_init__(self):
        h = np.asarray(self.heights_m)
        if h.shape != (self.grid.height, self.grid.width):
            raise GridError(f"surface heights {h.shape} do not match the grid "
                            f"({self.grid.height}, {self.grid.width})")
        if h.dtype != np.float32:
            object.__setattr__(self, "heights_m", h.astype(np.float32))

    @classmethod
    def constant(cls, height_m: float, bounds_m, cell_m: float | None = None) -> "Surface":
        """A horizontal plane at height_m over bounds (xmin, ymin, xmax, ymax)."""
        x0, y0, x1, y1 = bounds_m
        cell = cell_m or max(x1 - x0, y1 - y0) / 4
        g = Grid.covering((x0 - cell, y0 - cell, x1 + cell, y1 + cell), cell, snap=False)
        return cls(np.full((g.height, g.width), height_m, np.float32), g)

    def height_range_m(self) -> tuple[float, float]:
        """(min, max) finite height (m)."""
        finite = self.heights_m[np.isfinite(self.heights_m)]
        if finite.size == 0:
            raise GridError("the surface has no finite height; fill its holes or give another DEM/DSM")
        return float(finite.min()), float(finite.max())

    def sample_xy(self, x, y) -> np.ndarray:
        """Bilinear heights (float32, NaN outside or next to a hole) at map positions of any shape."""
        c, r = self.grid.colrow_of_xy(x, y)
        c, r = np.broadcast_arrays(c, r)
        c0, tc, okc = _weights(c.ravel(), self.grid.width)
        r0, tr, okr = _weights(r.ravel(), self.grid.height)
        h = self.heights_m
        top = h[r0, c0] * (1 - tc) + h[r0, c0 + 1] * tc
        bot = h[r0 + 1, c0] * (1 - tc) + h[r0 + 1, c0 + 1] * tc
        out = (top * (1 - tr) + bot * tr).astype(np.float32)
        out[~(okc & okr)] = np.nan
        return out.reshape(c.shape)

    def sample_grid(self, grid: Grid) -> np.ndarray:
        """Bilinear heights (grid.height, grid.width) float32 at the cell centres of another (north-up) grid."""
        s = grid.cell_m / self.grid.cell_m
        c0 = (grid.x0_m + 0.5 * grid.cell_m - self.grid.x0_m) / self.grid.cell_m - 0.5
        r0 = (self.grid.y0_m - (grid.y0_m - 0.5 * grid.cell_m)) / self.grid.cell_m - 0.5
        ci, tc, okc = _weights(c0 + s * np.arange(grid.width, dtype=np.float64), self.grid.width)
        ri, tr, okr = _weights(r0 + s * np.arange(grid.height, dtype=np.float64), self.grid.height)
        # separable and exact (cv2.remap would quantise the positions to 1/32 of a DEM cell), on the rows and
        # columns the window needs only
        rlo, rhi = int(ri.min()), int(ri.max()) + 2
        clo, chi = int(ci.min()), int(ci.max()) + 2
        h = self.heights_m[rlo:rhi, clo:chi]
        ci, ri = ci - clo, ri - rlo
        ci1 = np.minimum(ci + 1, h.shape[1] - 1)
        ri1 = np.minimum(ri + 1, h.shape[0] - 1)
        cols = h[:, ci1] - h[:, ci]
        cols *= tc[None, :]
        cols += h[:, ci]  # the DEM rows interpolated to the window's columns (few rows)
        # out = top + (bottom - top) * tr, in place on the window-sized arrays
        out = np.take(cols, ri, axis=0)
        bottom = np.take(cols, ri1, axis=0)
        bottom -= out
        bottom *= tr[:, None]
        out += bottom
        if not okr.all():
            out[~okr, :] = np.nan
        if not okc.all():
            out[:, ~okc] = np.nan
        return out


def _weights(pos: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left index, fraction (float32) and inside-flag of fractional positions on n samples (half a cell of
    edge extension)."""
    pos = np.asarray(pos, np.float64)
    ok = (pos >= -0.5) & (pos <= n - 0.5)
    p = np.clip(pos, 0.0, max(n - 1, 0))
    i0 = np.minimum(np.floor(p).astype(np.int64), max(n - 2, 0))
    t = (p - i0).astype(np.float32)
    if n == 1:
        return np.zeros_like(i0), np.zeros_like(t), ok
    return i0, t, ok


def fill_holes(heights_m: np.ndarray, max_levels: int = 16) -> np.ndarray:
    """Heights with NaN holes filled smoothly from their surroundings (push-pull pyramid), float32."""
    h = np.asarray(heights_m, np.float32)
    valid = np.isfinite(h)
    if valid.all():
        return h.copy()
    if not valid.any():
        raise GridError("the surface has no finite height to fill its holes from")
    # push: average valid values down a pyramid; pull: fill holes from the coarser level, finest first
    levels = [(np.where(valid, h, 0.0).astype(np.float32), valid.astype(np.float32))]
    while min(levels[-1][0].shape) > 1 and len(levels) < max_levels:
        v, w = levels[-1]
        rows, cols = v.shape
        pr, pc = rows % 2, cols % 2
        v2 = np.pad(v, ((0, pr), (0, pc)))
        w2 = np.pad(w, ((0, pr), (0, pc)))
        sv = v2[0::2, 0::2] + v2[1::2, 0::2] + v2[0::2, 1::2] + v2[1::2, 1::2]
        sw = w2[0::2, 0::2] + w2[1::2, 0::2] + w2[0::2, 1::2] + w2[1::2, 1::2]
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(sw > 0, sv / np.maximum(sw, 1e-12), 0.0).astype(np.float32)
        levels.append((mean * (sw > 0), (sw > 0).astype(np.float32)))
    filled = levels[-1][0]
    for v, w in reversed(levels[:-1]):
        up = cv2.resize(filled, (v.shape[1], v.shape[0]), interpolation=cv2.INTER_LINEAR)
        filled = np.where(w > 0, v, up).astype(np.float32)
    return np.where(valid, h, filled).astype(np.float32)


def fill_from_reference(heights_m: np.ndarray, reference_m: np.ndarray) -> np.ndarray:
    """Heights with NaN holes filled by a reference surface plus the smoothly interpolated difference.

    ``filled = reference + fill_holes(heights - reference)`` in the holes: a small hole takes its
    surroundings' offset from the reference (no step at its border), a large one follows the reference's
    shape (e.g. the tie-point surface where dense matching found nothing). float32."""
    h = np.asarray(heights_m, np.float32)
    ref = np.asarray(reference_m, np.float32)
    if ref.shape != h.shape:
        raise GridError(f"reference {ref.shape} and heights {h.shape} differ in shape; sample it onto the grid")
    valid = np.isfinite(h)
    if valid.all():
        return h.copy()
    if not np.isfinite(ref).all():
        ref = fill_holes(ref)
    if not valid.any():
        return ref.copy()
    diff = fill_holes(np.where(valid, h - ref, np.nan))
    return np.where(valid, h, ref + diff).astype(np.float32)


def surface_from_points(xyz_m: np.ndarray, grid: Grid) -> Surface:
    """A surface on ``grid`` from scattered points (n, 3): linear on their Delaunay triangles, filled outside."""
    from scipy.interpolate import LinearNDInterpolator

    p = np.asarray(xyz_m, float)
    p = p[np.all(np.isfinite(p), axis=1)]
    if p.shape[0] < 3:
        raise GridError(f"a surface from points needs at least 3 finite points, got {p.shape[0]}; "
                        "use an external DEM or enable dense matching")
    x, y = grid.centres()
    ox, oy = float(np.mean(p[:, 0])), float(np.mean(p[:, 1]))  # centred coordinates for Qhull's precision
    interp = LinearNDInterpolator(np.column_stack([p[:, 0] - ox, p[:, 1] - oy]), p[:, 2])
    xx, yy = np.broadcast_arrays(x - ox, y - oy)
    z = interp(xx, yy).astype(np.float32)
    return Surface(fill_holes(z), grid)


def median_fuse(stacks: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per-cell median (float32, NaN where none) and count (uint16) of equally shaped height rasters."""
    if not stacks:
        raise GridError("nothing to fuse: no model produced heights")
    a = np.stack([np.asarray(s, np.float32) for s in stacks])
    count = np.isfinite(a).sum(axis=0)
    # sorted along the models, NaN last: the median of n values is the mean of entries (n-1)//2 and n//2
    a.sort(axis=0)
    lo = np.take_along_axis(a, np.maximum((count - 1) // 2, 0)[None], axis=0)[0]
    hi = np.where(count % 2 == 1, lo, np.take_along_axis(a, np.minimum(count // 2, len(a) - 1)[None], axis=0)[0])
    med = np.where(count > 0, 0.5 * (lo + hi), np.nan).astype(np.float32)
    return med, count.astype(np.uint16)
