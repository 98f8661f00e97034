"""Part of a block: the images of a strip or a sub-block with their observations, POS rows, the object points
they see and the surveyed points among those. Pure array work; no file I/O."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .block import Block, GroundPoints, ImageObservations, PosObservations
from .errors import AdjustmentInputError


@dataclass
class SubBlock:
    """A block restricted to some images, and the maps back to the whole block's indices."""

    block: Block
    image_index: np.ndarray  # (n_images,) whole-block index of every image of the part
    point_index: np.ndarray  # (n_points,) whole-block index of every point of the part
    observation_rows: np.ndarray  # (n_obs,) whole-block row of every image observation of the part
    pos_rows: np.ndarray  # (n_pos,) whole-block POS row of every POS row of the part
    ground_rows: np.ndarray  # (n_ground,) whole-block ground row of every surveyed point of the part


def subset_block(block: Block, images, min_rays: int = 2) -> SubBlock:
    """The part of ``block`` made of ``images`` (indices or a boolean mask): their image observations of the
    points seen in at least ``min_rays`` of them, their POS rows, those points' surveys (control and check) and
    the geodetic observations between kept points; approximations carried over. Indices renumbered."""
    n_img = len(block.image_ids)
    sel = np.asarray(images)
    if sel.dtype == bool:
        if sel.shape != (n_img,):
            raise AdjustmentInputError(f"an image mask needs {n_img} entries, got {sel.shape}")
        sel = np.flatnonzero(sel)
    sel = np.unique(sel.astype(int))
    if sel.size == 0 or sel.min() < 0 or sel.max() >= n_img:
        raise AdjustmentInputError(f"image indices must lie in 0..{n_img - 1}, got {sel.size} of them")
    in_img = np.zeros(n_img, bool)
    in_img[sel] = True
    o = block.observations
    oi, op = np.asarray(o.image_index, int), np.asarray(o.point_index, int)
    mine = in_img[oi]
    rays = np.bincount(op[mine], minlength=len(block.point_ids))
    keep_pt = rays >= min_rays
    g = block.ground
    gi = np.asarray(g.point_index, int)
    # a surveyed point is kept when seen in the part at all (a control point with one ray still holds it)
    keep_pt[gi[rays[gi] >= 1]] = True
    rows = np.flatnonzero(mine & keep_pt[op])
    pts = np.flatnonzero(keep_pt & (np.bincount(op[rows], minlength=len(block.point_ids)) > 0))
    new_img = np.full(n_img, -1)
    new_img[sel] = np.arange(sel.size)
    new_pt = np.full(len(block.point_ids), -1)
    new_pt[pts] = np.arange(pts.size)
    obs = ImageObservations(image_index=new_img[oi[rows]], point_index=new_pt[op[rows]],
                            xy_film_mm=np.asarray(o.xy_film_mm, float)[rows],
                            sigma_mm=np.asarray(o.sigma_mm, float)[rows])
    g_rows = np.flatnonzero(new_pt[gi] >= 0)
    ground = GroundPoints(point_index=new_pt[gi[g_rows]], xyz_m=np.asarray(g.xyz_m, float)[g_rows],
                          sigma_xyz_m=np.asarray(g.sigma_xyz_m, float)[g_rows], is_check=np.asarray(g.is_check)[g_rows])
    pos, p_rows = None, np.zeros(0, int)
    if block.pos is not None:
        p = block.pos
        p_rows = np.flatnonzero(in_img[np.asarray(p.image_index, int)])
        pos = PosObservations(image_index=new_img[np.asarray(p.image_index, int)[p_rows]],
                              time_s=np.asarray(p.time_s, float)[p_rows], strip=np.asarray(p.strip)[p_rows],
                              antenna_xyz_m=np.asarray(p.antenna_xyz_m, float)[p_rows],
                              angles_rad=np.asarray(p.angles_rad, float)[p_rows],
                              sigma_xyz_m=np.asarray(p.sigma_xyz_m, float)[p_rows],
                              sigma_angles_rad=np.asarray(p.sigma_angles_rad, float)[p_rows],
                              convention=p.convention)
    geo = block.geodetic
    if geo is not None and len(geo):
        a, b = new_pt[np.asarray(geo.point_a, int)], new_pt[np.asarray(geo.point_b, int)]
        k = np.flatnonzero((a >= 0) & (b >= 0))
        geo = replace(geo, kind=np.asarray(geo.kind)[k], point_a=a[k], point_b=b[k],
                      value_m=np.asarray(geo.value_m, float)[k], sigma_m=np.asarray(geo.sigma_m, float)[k],
                      labels=[geo.labels[i] for i in k] if geo.labels else [])
        if not len(k):
            geo = None

    def part(a, idx):
        return None if a is None else np.asarray(a, float)[idx]

    sub = replace(block, image_ids=[block.image_ids[i] for i in sel], point_ids=[block.point_ids[i] for i in pts],
                  observations=obs, ground=ground, pos=pos, geodetic=geo,
                  approx_centers_m=part(block.approx_centers_m, sel),
                  approx_angles_rad=part(block.approx_angles_rad, sel),
                  approx_points_m=part(block.approx_points_m, pts), meta=dict(block.meta))
    return SubBlock(block=sub, image_index=sel, point_index=pts, observation_rows=rows, pos_rows=p_rows,
                    ground_rows=g_rows)
