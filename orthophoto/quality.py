"""Accuracy checks of products: a true orthophoto from a ground texture, chip matching (pure maths).

Chip matching: a small chip of one raster around a position is searched in another raster by normalised
cross-correlation (cv2.matchTemplate) with a parabolic sub-pixel peak; the offset (d_col, d_row) in cells
is where the chip's content lies in the searched raster minus where it was taken.
"""

from __future__ import annotations

import cv2
import numpy as np

from .errors import OrthophotoError
from .grid import Grid


def true_orthophoto(texture, grid: Grid) -> np.ndarray:
    """The ground texture (sample_data.texture.GroundTexture-like: image, texel_from_ground) on a grid's cells."""
    x, y = grid.centres()
    tc, tr = texture.texel_from_ground(*np.broadcast_arrays(x, y))
    out = np.empty((grid.height, grid.width), np.float32)
    src = texture.image
    step = 16000
    for r in range(0, grid.height, step):
        for c in range(0, grid.width, step):
            mx = np.ascontiguousarray(tc[r:r + step, c:c + step], np.float32)
            my = np.ascontiguousarray(tr[r:r + step, c:c + step], np.float32)
            out[r:r + step, c:c + step] = cv2.remap(src, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return out


def _subpixel(score: np.ndarray, r: int, c: int) -> tuple[float, float]:
    """Parabolic refinement of an integer peak (r, c) of a correlation surface."""
    def one(m, z, p):
        den = m - 2 * z + p
        return 0.0 if abs(den) < 1e-12 else float(np.clip(0.5 * (m - p) / den, -0.5, 0.5))

    dc = one(score[r, c - 1], score[r, c], score[r, c + 1]) if 0 < c < score.shape[1] - 1 else 0.0
    dr = one(score[r - 1, c], score[r, c], score[r + 1, c]) if 0 < r < score.shape[0] - 1 else 0.0
    return dc, dr


def chip_offset(chip_from: np.ndarray, search_in: np.ndarray, col: float, row: float, half: int = 12,
                search: int = 6) -> tuple[float, float, float]:
    """Offset (d_col, d_row) of the chip of ``chip_from`` centred at (col, row) found in ``search_in``, and
    its correlation; NaNs when the chip or the search area leaves either raster or has no texture."""
    c, r = int(round(col)), int(round(row))
    nan = (float("nan"),) * 3
    h, w = chip_from.shape[:2]
    if r - half - search < 0 or c - half - search < 0 or r + half + search >= h or c + half + search >= w:
        return nan
    if search_in.shape[:2] != (h, w):
        raise OrthophotoError(f"rasters differ in shape {chip_from.shape} and {search_in.shape}; give the same grid")
    t = np.ascontiguousarray(chip_from[r - half:r + half + 1, c - half:c + half + 1], np.float32)
    s = np.ascontiguousarray(search_in[r - half - search:r + half + search + 1,
                                       c - half - search:c + half + search + 1], np.float32)
    if t.std() < 1e-3 or s.std() < 1e-3:
        return nan
    score = cv2.matchTemplate(s, t, cv2.TM_CCOEFF_NORMED)
    pr, pc = np.unravel_index(int(np.argmax(score)), score.shape)
    dc, dr = _subpixel(score, pr, pc)
    return float(pc + dc - search), float(pr + dr - search), float(score[pr, pc])


def chip_offsets(chip_from: np.ndarray, search_in: np.ndarray, colrow: np.ndarray, half: int = 12,
                 search: int = 6, min_score: float = 0.6) -> np.ndarray:
    """Offsets (k, 2) in cells for positions (k, 2) = (col, row); NaN where not found or below min_score."""
    out = np.full((len(colrow), 2), np.nan)
    for k, (c, r) in enumerate(np.asarray(colrow, float)):
        dc, dr, s = chip_offset(chip_from, search_in, c, r, half, search)
        if np.isfinite(s) and s >= min_score:
            out[k] = dc, dr
    return out


def lattice_offsets(a: np.ndarray, b: np.ndarray, valid: np.ndarray, step: int = 48, half: int = 12,
                    search: int = 4, min_std: float = 4.0, min_score: float = 0.6) -> np.ndarray:
    """Offsets (k, 2) of b against a on a lattice of textured positions where both are valid (cells)."""
    rows = np.arange(half + search, a.shape[0] - half - search, step)
    cols = np.arange(half + search, a.shape[1] - half - search, step)
    pts = []
    for r in rows:
        for c in cols:
            win = valid[r - half - search:r + half + search + 1, c - half - search:c + half + search + 1]
            if win.all() and a[r - half:r + half + 1, c - half:c + half + 1].std() >= min_std:
                pts.append((c, r))
    if not pts:
        return np.zeros((0, 2))
    off = chip_offsets(a, b, np.array(pts, float), half, search, min_score)
    return off[np.all(np.isfinite(off), axis=1)]


def offset_report(offsets_cells: np.ndarray, cell_m: float) -> dict:
    """Plain-JSON summary of chip offsets (k, 2) in cells: count, RMSE and maximum in cells and m, mean shift."""
    off = np.asarray(offsets_cells, float).reshape(-1, 2)
    off = off[np.all(np.isfinite(off), axis=1)]
    if off.size == 0:
        return {"n": 0, "rmse_px": float("nan"), "rmse_m": float("nan"), "max_px": float("nan"),
                "mean_px": [float("nan")] * 2}
    d = np.hypot(off[:, 0], off[:, 1])
    rmse = float(np.sqrt(np.mean(d**2)))
    return {"n": int(len(off)), "rmse_px": rmse, "rmse_m": rmse * cell_m, "max_px": float(d.max()),
            "mean_px": off.mean(axis=0).tolist()}


def dsm_report(fused, truth_m: np.ndarray | None = None) -> dict:
    """Plain-JSON summary of a fused DSM: cells measured, models per cell, and (with truth) RMSE / bias in m."""
    count = np.asarray(fused.count)
    seen = count > 0
    out = {"cells": int(count.size), "measured_fraction": float(seen.mean()),
           "mean_models_per_measured_cell": float(count[seen].mean()) if seen.any() else 0.0,
           "max_models": int(count.max()) if count.size else 0}
    if truth_m is not None:
        e = np.asarray(fused.median_m, float)[seen] - np.asarray(truth_m, float)[seen]
        e = e[np.isfinite(e)]
        out.update(rmse_m=float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
                   bias_m=float(np.mean(e)) if e.size else float("nan"),
                   p95_abs_m=float(np.percentile(np.abs(e), 95)) if e.size else float("nan"))
    return out
