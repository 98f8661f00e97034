"""Thinning tracks to a well-spread set: a grid of regions over the film format of every image (3 x 3 are the
Gruber positions; finer grids nest them), keeping in each region the tracks seen in the most images, then
with the best matching score, until the region holds `per_region` kept tracks; a track seen in only two
images is kept only while a region holds fewer than `per_region_two_rays`, so that multi-ray points
dominate where they exist and 2-ray points only fill regions that have nothing better.

Regions are numbered row-major from the top-left of the photograph: column from film x (left to right),
row from film y (top, y > 0, to bottom); points outside the format fall into the nearest border region.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from . import MatchingError

if TYPE_CHECKING:  # tracks.py imports this module
    from .tracks import Tracks


class ThinningError(MatchingError):
    """Thinning options or inputs are inconsistent."""


@dataclass(frozen=True, kw_only=True)
class ThinningOptions:
    """Options of the thinning: the region grid (columns, rows) over the format, and points kept per region."""

    grid: tuple[int, int] = (5, 5)  # regions across x and along y; (3, 3) are exactly the Gruber positions
    per_region: int = 4  # kept tracks per region of every image
    per_region_two_rays: int = 2  # a 2-ray track is kept only in regions holding fewer kept tracks than this
    min_images: int = 2  # tracks with fewer rays are never kept

    def __post_init__(self):
        if min(self.grid) < 1 or self.per_region < 1 or self.min_images < 2:
            raise ThinningError(f"grid {self.grid} and per_region {self.per_region} must be >= 1 and min_images "
                                f"{self.min_images} >= 2")
        if self.per_region_two_rays < 1:
            raise ThinningError(f"per_region_two_rays {self.per_region_two_rays} must be >= 1: every region "
                                "with points keeps at least one")


def region_index(xy_film_mm: np.ndarray, format_mm: tuple[float, float], grid: tuple[int, int] = (3, 3)
                 ) -> np.ndarray:
    """Region (n,) of film points (n, 2) mm in a grid (cols, rows) over the format, row-major from top-left."""
    xy = np.asarray(xy_film_mm, float).reshape(-1, 2)
    gx, gy = int(grid[0]), int(grid[1])
    col = np.floor((xy[:, 0] / format_mm[0] + 0.5) * gx).astype(int)
    row = np.floor((0.5 - xy[:, 1] / format_mm[1]) * gy).astype(int)
    return np.clip(row, 0, gy - 1) * gx + np.clip(col, 0, gx - 1)


def region_counts(obs_image: np.ndarray, obs_region: np.ndarray, n_images: int, n_regions: int) -> np.ndarray:
    """Observations per image and region, (n_images, n_regions)."""
    key = np.asarray(obs_image, np.int64) * n_regions + np.asarray(obs_region, np.int64)
    return np.bincount(key, minlength=n_images * n_regions).reshape(n_images, n_regions)


def thin_tracks(tracks: "Tracks", xy_film_mm: np.ndarray, format_mm: tuple[float, float],
                options: ThinningOptions = ThinningOptions()) -> np.ndarray:
    """Mask (n_tracks,) of kept tracks; xy_film_mm (m, 2) are the film positions of the track observations."""
    xy = np.asarray(xy_film_mm, float)
    if xy.shape != (len(tracks.obs_track), 2):
        raise ThinningError(f"xy_film_mm has shape {xy.shape}; give one film position per track observation "
                            f"({len(tracks.obs_track)}, 2)")
    n_reg = options.grid[0] * options.grid[1]
    key = tracks.obs_image.astype(np.int64) * n_reg + region_index(xy, format_mm, options.grid)
    rays = tracks.n_images
    order = np.lexsort((-tracks.score, -rays))
    keys_of = np.split(key, tracks.start[1:-1]) if tracks.n_tracks else []
    count: dict[int, int] = {}
    keep = np.zeros(tracks.n_tracks, bool)
    for t in order:
        if rays[t] < options.min_images:
            continue
        cap = min(options.per_region_two_rays, options.per_region) if rays[t] == 2 else options.per_region
        ks = keys_of[t].tolist()
        if any(count.get(k, 0) < cap for k in ks):
            keep[t] = True
            for k in ks:
                count[k] = count.get(k, 0) + 1
    return keep
