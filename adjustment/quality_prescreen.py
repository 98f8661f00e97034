"""Gross tie-point errors that keep the first adjustment from converging, found before the quality control.

A tie point seen in two images has one redundant coordinate: a mismatch that leaves its two rays far apart
cannot be told apart by its w-tests, and a few of them (hundreds of pixels off, from a matcher's repeated
texture) bend the Gauss-Newton iterations into a long curved valley they crawl along without converging.
When the first adjustment does not converge, the multi-ray tie points (three rays or more) and every other
observation are adjusted alone, each two-ray point is intersected with that solution (its orientations,
interior orientation and additional parameters) and a point whose rays miss by more than PRESCREEN_K of the
solution's own sigmas is left out; the adjustment then starts again from the multi-ray solution. No file I/O."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .additional import ap_set
from .block import Block
from .bundle import AdjustmentResult, Reweighting, adjust_internal
from .intersection import intersect_points
from .jacobians import image_model
from .options import AdjustmentOptions
from .rotation import rotation_derivatives, rotation_from_angles

PRESCREEN_K = 10.0  # a two-ray point is a gross error when its rays miss by more than this many sigmas


@dataclass
class Prescreen:
    """The observations the pre-screening left out and what it measured."""

    rows: np.ndarray  # block.observations rows left out (both rays of each point)
    v_mm: np.ndarray  # (len(rows), 2) their residuals in the multi-ray solution, film mm
    normalised: np.ndarray  # (len(rows),) |v| / (sigma sigma0) of each
    start: AdjustmentResult  # the multi-ray solution
    n_two_ray_points: int

    def summary(self) -> dict:
        return {"reason": "the first adjustment did not converge", "two_ray_points": self.n_two_ray_points,
                "points_left_out": int(len(np.unique(self.rows)) // 2 if len(self.rows) else 0),
                "threshold_sigma": PRESCREEN_K,
                "largest_normalised_residual": round(float(self.normalised.max()), 1) if len(self.rows) else None}


def prescreen_two_ray_points(block: Block, options: AdjustmentOptions, rw: Reweighting | None = None
                             ) -> Prescreen | None:
    """The gross two-ray tie points of the block, adjusted with the factors of `rw` (None when it has none to
    screen or the multi-ray block does not converge either). Rays are counted among the weighted observations."""
    from dataclasses import replace

    rw = rw or Reweighting()
    o = block.observations
    f = np.ones(len(o)) if rw.image is None else np.asarray(rw.image, float)
    op, oi = np.asarray(o.point_index, int), np.asarray(o.image_index, int)
    surveyed = np.zeros(len(block.point_ids), bool)
    surveyed[np.asarray(block.ground.point_index, int)] = True
    rays = np.bincount(op[f > 0], minlength=len(block.point_ids))
    two = (rays[op] == 2) & ~surveyed[op] & (f > 0)
    if not two.any():
        return None
    try:
        start, _ = adjust_internal(block, options, replace(rw, image=np.where(two, 0.0, f)))
    except Exception:  # the multi-ray block does not converge either: nothing to learn here
        return None
    aps = ap_set(options.additional_parameters, block.camera.format_mm)
    names = list(start.global_names)
    apv = np.array([start.global_values[names.index(n)] for n in aps.names], float)
    interior = np.array([start.global_values[names.index(n)] if n in names else 0.0
                         for n in ("interior_df_um", "interior_dx0_um", "interior_dy0_um")], float)
    rows = np.flatnonzero(two)
    X, _ = intersect_points(oi[rows], op[rows], o.xy_film_mm[rows], o.sigma_mm[rows], len(block.point_ids),
                            start.centers_m, start.angles_rad, start.convention, block.camera, aps, apv, interior)
    ii = oi[rows]
    R = rotation_from_angles(*start.angles_rad[ii].T, conv=start.convention)
    dR = rotation_derivatives(*start.angles_rad[ii].T, conv=start.convention)
    ok = np.all(np.isfinite(X[op[rows]]), axis=1)
    v = np.full((rows.size, 2), np.inf)
    if ok.any():
        J = image_model(block.camera, aps, apv, interior, start.centers_m[ii[ok]], R[ok],
                        tuple(d[ok] for d in dR), X[op[rows[ok]]])
        v[ok] = J.xy_film_mm - np.asarray(o.xy_film_mm, float)[rows[ok]]
    s0 = max(float(start.sigma0), 1e-12)
    norm = np.linalg.norm(v, axis=1) / (np.asarray(o.sigma_mm, float)[rows] * s0)
    bad_points = np.unique(op[rows[~(norm <= PRESCREEN_K)]])
    out = np.isin(op[rows], bad_points)
    return Prescreen(rows=rows[out], v_mm=v[out], normalised=norm[out], start=start,
                     n_two_ray_points=int(np.unique(op[rows]).size))
