"""Orthophoto mosaic with nearest-nadir seamlines, computed window by window (pure maths, no file I/O).

Each ground cell takes its value from the image whose nadir point (below the perspective centre) is closest
in the grid frame among the images that see the cell: the seamlines are the Voronoi edges of the nadir
points, clipped by the footprints. Memory is bounded by one output window and the scan windows it needs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .grid import Grid, Surface
from .rectify import (IDENTITY, GroundFrame, Interp, OrientedImage, OrthoError, footprint_bounds, nadir_grid_xy,
                      parallel_map, rectify_window)

NO_IMAGE = 65535  # seam raster value of cells that no image sees


@dataclass
class Mosaic:
    """A mosaic plan: the images, their nadir points and footprints on a grid and surface."""

    images: list[OrientedImage]
    grid: Grid
    surface: Surface
    frame: GroundFrame = IDENTITY
    interp: Interp | str = Interp.CUBIC
    nodata: float = 0

    def __post_init__(self):
        if not self.images:
            raise OrthoError("a mosaic needs at least one image")
        names = [im.name for im in self.images]
        if len(set(names)) != len(names):
            raise OrthoError(f"image names repeat in the mosaic: {sorted({n for n in names if names.count(n) > 1})}")
        if len(self.images) >= NO_IMAGE:
            raise OrthoError(f"{len(self.images)} images exceed the seam raster's {NO_IMAGE - 1}")
        zr = self.surface.height_range_m()
        self.nadirs = np.array([nadir_grid_xy(im, self.frame) for im in self.images])
        self.footprints = np.array([footprint_bounds(im, zr, self.frame) for im in self.images])
        probe = self.images[0].read_window(0, 0, 1, 1)
        self.bands = 1 if np.ndim(probe) == 2 else int(np.shape(probe)[2])
        self.dtype = np.asarray(probe).dtype

    def candidates(self, win: Grid) -> np.ndarray:
        """Indices of the images whose footprint meets the window, nearest nadir (to its centre) first."""
        x0, y0, x1, y1 = win.bounds
        f = self.footprints
        hit = (f[:, 0] <= x1) & (f[:, 2] >= x0) & (f[:, 1] <= y1) & (f[:, 3] >= y0)
        idx = np.flatnonzero(hit)
        cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
        d = (self.nadirs[idx, 0] - cx) ** 2 + (self.nadirs[idx, 1] - cy) ** 2
        return idx[np.argsort(d, kind="stable")]

    def window(self, row0: int, col0: int, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
        """Mosaic pixels (height, width[, bands]) and seam raster (uint16 image index, NO_IMAGE) of a window."""
        win = self.grid.window(row0, col0, height, width)
        shape = (height, width) if self.bands == 1 else (height, width, self.bands)
        out = np.full(shape, self.nodata, self.dtype)
        seam = np.full((height, width), NO_IMAGE, np.uint16)
        cand = self.candidates(win)
        if cand.size == 0:
            return out, seam
        heights = self.surface.sample_grid(win)
        x, y = win.centres()
        best = np.full((height, width), np.inf, np.float32)
        xr = np.array([win.bounds[0], win.bounds[2]])
        yr = np.array([win.bounds[1], win.bounds[3]])
        for i in cand:
            nx, ny = self.nadirs[i]
            # the nearest possible distance of this nadir to the window: skip when every cell has a nearer one
            dmin2 = (np.clip(nx, *xr) - nx) ** 2 + (np.clip(ny, *yr) - ny) ** 2
            if np.isfinite(best).all() and dmin2 >= best.max():
                continue
            d2 = ((x - nx) ** 2 + (y - ny) ** 2).astype(np.float32)
            take_possible = d2 < best
            if not take_possible.any():
                continue
            pix, valid = rectify_window(self.images[i], win, heights, self.interp, self.frame, self.nodata)
            if pix is None:
                continue
            take = valid & take_possible
            if pix.ndim == 3 and self.bands == 1:
                pix = pix[..., 0]
            out[take] = pix[take]
            seam[take] = i
            best[take] = d2[take]
        return out, seam


def rectified_tiles(mosaic: Mosaic, window_cells: int = 512, workers: int = 1):
    """Yield ((row0, col0, height, width), pixels, seam) over the mosaic's grid, window by window."""

    def one(w):
        return (w, *mosaic.window(*w))

    yield from parallel_map(one, mosaic.grid.windows(window_cells), workers)
