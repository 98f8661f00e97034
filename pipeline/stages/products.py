"""Stages `dg` (direct-georeferencing stereo models against the adjusted ones, normalised pairs) and
`orthophoto` (surface: dense-matching DSM, tie-point surface or DEM, written as dsm.tif; per-image
orthophotos and the nadir-seamed mosaic as Cloud-Optimized GeoTIFFs).

WuCAPS function (2) and the seed's argument made measurable on the user's block: stereo models built from the
POS alone show large y-parallax; the adjusted ones are at the image-noise level."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from enum import StrEnum
from pathlib import Path

import numpy as np

from adjustment.frames import LocalFrame
from adjustment.posmodel import apply_pos_calibration
from adjustment.stereo import dg_comparison, eo_from_block_pos, make_model, model_pairs, strips_from_pos
from orthophoto.dense import (FusedDsm, ModelHeights, SgbmOptions, default_cell_m, dense_model, fuse_windows,
                              plan_models)
from orthophoto.epipolar import EpipolarGeometry, epipolar_geometry
from orthophoto.grid import Grid, GridError, Surface, fill_holes, surface_from_points
from orthophoto.mosaic import Mosaic
from orthophoto.rectify import (GroundFrame, OrientedImage, OrthoError, footprint_bounds, local_ground_frame,
                                orthophoto_grid)

from ..artifacts import adjusted, inner
from ..artifacts.imported import load_geoid, load_normalized
from ..artifacts.products import epipolar_folder, orthophoto_paths, per_image_path, write_comparison, write_dense_models
from ..config import option
from ..errors import InputError, StageError
from ..project import Project
from ..runner import Stage, StageContext
from .adjustment_stage import AdjustmentConf, load_calibration


def _orientation_sets(project: Project, upstream: dict, conf_adj: AdjustmentConf):
    """The normalised inputs, the block the adjustment adjusted (without the observations it rejected), and
    the orientation sets: adjusted, DG uncalibrated and (with a known calibration) DG calibrated."""
    norm = load_normalized(upstream["import"], project.path.parent)
    block = adjusted.read_block(upstream["adjustment"]).kept()
    sets = {"adjusted": adjusted.read_orientations(upstream["adjustment"]).for_images(block.image_ids)}
    if block.pos is not None and np.all(np.isfinite(np.asarray(block.pos.angles_rad, float))) and \
            len(block.pos.image_index) == len(block.image_ids):
        sets["dg_uncalibrated"] = eo_from_block_pos(block, conf_adj.options.lever_arm_m, (0.0, 0.0, 0.0))
        cal = load_calibration(project, conf_adj, block, required=False)
        if cal is not None:
            b2 = replace(block, pos=apply_pos_calibration(block.pos, cal))
            sets["dg_calibrated"] = eo_from_block_pos(b2, cal.lever_arm_m, cal.boresight_rad)
    return norm, block, sets


def _block_counts(block) -> dict:
    """How many image observations, points and tie points the products' block has."""
    o = block.observations
    ground = set(int(i) for i in block.ground.point_index)
    used = set(int(i) for i in o.point_index)
    return {"n_observations": len(o), "n_points": len(used), "n_tie_points": len(used - ground)}


# ---------------------------------------------------------------------------------------------------- dg


@dataclass(frozen=True, kw_only=True)
class DgConf:
    """Options of the direct-georeferencing stage."""

    epipolar_pairs: bool = option(True, "write normalised (epipolar) image pairs of the adjusted stereo models")
    epipolar_max_pixels: int = option(4_000_000, "largest normalised image (pixels); coarser pixels above it")


def run_dg(ctx: StageContext) -> dict:
    """DG-only versus adjusted stereo models: y-parallax and check-point errors; normalised pairs."""
    conf_adj = ctx.project.stage_conf("adjustment", AdjustmentConf)
    norm, block, sets = _orientation_sets(ctx.project, ctx.upstream, conf_adj)
    if block.pos is None:
        return {"note": "no POS: direct georeferencing needs GNSS/IMU observations", "comparison": {}}
    if "dg_uncalibrated" not in sets:
        return {"note": "the POS has no attitudes (or not every image has POS): direct georeferencing needs GNSS "
                        "positions and IMU attitudes for every image", "comparison": {}}
    strips = strips_from_pos(block)
    comparison = dg_comparison(block, sets, strips)
    write_comparison(ctx, comparison)
    pairs_written = 0
    if ctx.conf.epipolar_pairs and "inner_orientation" in ctx.upstream:
        pairs_written = _write_pairs(ctx, norm, block, sets["adjusted"], strips)
    return {"comparison": comparison, "n_models": len(model_pairs(strips)), "epipolar_pairs": pairs_written,
            "block": _block_counts(block)}


def _oriented_images(norm, block, upstream: dict, eo) -> list[OrientedImage]:
    from ..rasters import RasterWindowReader

    transforms = inner.read_transforms(upstream["inner_orientation"])
    scans = {r["image"]: r for r in norm.images}
    c, R = eo
    out = []
    f = 0.5 * np.asarray(block.camera.format_mm)
    m = min(3.0, 0.03 * float(np.min(block.camera.format_mm)))  # the format's border is left out (as in matching)
    for i, im in enumerate(block.image_ids):
        if im not in transforms or not scans[im]["scan"]:
            continue
        r = scans[im]
        out.append(OrientedImage(name=im, read_window=RasterWindowReader(r["scan"]),
                                 size_px=(int(r["width_px"]), int(r["height_px"])),
                                 pixel_film=transforms[im], camera=block.camera, center_m=c[i], R=R[i],
                                 film_bounds_mm=(-f[0] + m, -f[1] + m, f[0] - m, f[1] - m)))
    return out


def _z_ref(norm, c) -> float:
    """Reference height of the normalised pairs (disparity ~0): the GCPs' median, else 1000 m below the
    cameras."""
    return float(np.nanmedian([float(g["z_m"]) for g in norm.gcps])) if norm.gcps else float(np.mean(c[:, 2]) - 1000)


@dataclass(frozen=True)
class _PairJob:
    """One normalised pair to resample and write (a picklable job of the executor)."""

    folder: Path
    name: str
    geom: EpipolarGeometry
    left: OrientedImage
    right: OrientedImage
    image_ids: list[str]


def _write_pair_job(job: _PairJob) -> str:
    from orthophoto.epipolar import epipolar_image

    from ..rasters import write_epipolar_pair

    li, _ = epipolar_image(job.geom, job.left, "left")
    ri, _ = epipolar_image(job.geom, job.right, "right")
    write_epipolar_pair(job.folder, job.name, li, ri, job.geom.to_dict(job.image_ids))
    return job.name


def _write_pairs(ctx, norm, block, eo, strips) -> int:
    """The adjusted models' normalised pairs into epipolar/, one model per executor job.

    Each job holds its two normalised images whole (write_epipolar_pair takes arrays); resampling itself
    reads the scans in row bands."""
    images = {im.name: im for im in _oriented_images(norm, block, ctx.upstream, eo)}
    c, R = eo
    z_ref = _z_ref(norm, c)
    folder = epipolar_folder(ctx)  # write_epipolar_pair creates it
    jobs = []
    for left, right in model_pairs(strips):
        a, b = block.image_ids[left], block.image_ids[right]
        if a not in images or b not in images:
            continue
        model = make_model(left, right, c, R, block.image_ids)
        geom = epipolar_geometry(model, images[a], images[b], z_ref, max_pixels=ctx.conf.epipolar_max_pixels)
        jobs.append(_PairJob(folder, f"{a}__{b}", geom, images[a], images[b], list(block.image_ids)))
    return len(ctx.map(_write_pair_job, jobs, "normalised pairs"))


# ---------------------------------------------------------------------------------------------- orthophoto


class SurfaceKind(StrEnum):
    """The surface the orthophotos are rectified onto."""

    DENSE = "dense"
    TIE_POINTS = "tie_points"
    DEM = "dem"


class DsmFill(StrEnum):
    """How holes of the dense DSM are filled."""

    TIE_POINTS = "tie_points"
    INTERPOLATE = "interpolate"


@dataclass(frozen=True, kw_only=True)
class OrthophotoConf:
    """Options of the orthophoto stage."""

    cell_m: float = option(0.0, "ground cell of the orthophotos (m); 0 = the mean ground pixel of the scans")
    surface: SurfaceKind = option(SurfaceKind.TIE_POINTS, "surface to rectify onto, written as dsm.tif: dense (SGBM "
                                                          "on the normalised pairs of the adjusted models), "
                                                          "tie_points (the adjusted points) or dem")
    dem: str = option("", "external DEM (GeoTIFF, any CRS; heights as the GCPs') for surface = 'dem'")
    surface_cell_m: float = option(0.0, "cell of the tie-point surface (m); 0 = 8 orthophoto cells")
    dsm_cell_m: float = option(0.0, "cell of the dense DSM (m); 0 = twice the normalised images' ground pixel")
    dense_max_pixels: int = option(4_000_000, "largest normalised image for dense matching (pixels); coarser "
                                              "pixels (powers of two) above it")
    dense_block_size: int = option(5, "SGBM matching block (normalised pixels, odd)")
    dense_speckle_px: int = option(4000, "matched patches smaller than this (normalised pixels) that jump from "
                                         "their surroundings are dropped (mismatches on periodic texture)")
    dense_max_sigma_px: float = option(0.1, "refined disparities whose own precision is worse (px) are dropped")
    dense_fill: DsmFill = option(DsmFill.TIE_POINTS, "holes of the dense DSM: tie_points (the tie-point surface plus "
                                                     "the interpolated offset of the surrounding cells) or "
                                                     "interpolate (from the surrounding cells only)")
    dense_min_models: int = option(1, "cells measured by fewer models are holes (filled)")
    dg_mosaic: bool = option(True, "also a mosaic from the direct-georeferencing orientations, for comparison")
    per_image: bool = option(False, "also write one orthophoto per image")
    workers: int = option(2, "threads for rectification and compression (does not change results)",
                          affects_results=False)

    def validate(self) -> None:
        if self.surface == "dem" and not self.dem:
            raise ValueError("surface = 'dem' needs dem = 'path/to/dem.tif'")
        if self.dense_block_size < 1 or self.dense_block_size % 2 == 0:
            raise ValueError(f"dense_block_size must be a positive odd number, got {self.dense_block_size}")
        if self.dense_max_pixels < 10_000:
            raise ValueError(f"dense_max_pixels must be at least 10000, got {self.dense_max_pixels}")
        for name, ok, need in (("cell_m", self.cell_m >= 0, ">= 0"),
                               ("surface_cell_m", self.surface_cell_m >= 0, ">= 0"),
                               ("dsm_cell_m", self.dsm_cell_m >= 0, ">= 0"),
                               ("dense_speckle_px", self.dense_speckle_px >= 0, ">= 0"),
                               ("dense_min_models", self.dense_min_models >= 1, ">= 1")):
            if not ok:
                raise ValueError(f"{name} must be {need}, got {getattr(self, name)}")
        if not self.dense_max_sigma_px > 0:
            raise ValueError(f"dense_max_sigma_px must be positive, got {self.dense_max_sigma_px}")


class _ProjectedShift:
    """Projected CRS <-> local frame by the import stage's origin shift (picklable, for process executors)."""

    def __init__(self, origin_m):
        self.origin_m = np.asarray(origin_m, float)

    def object_from_grid(self, x, y, h):
        o = self.origin_m
        return np.stack(np.broadcast_arrays(np.asarray(x, float) - o[0], np.asarray(y, float) - o[1],
                                            np.asarray(h, float)), axis=-1)

    def grid_from_object(self, xyz):
        return np.asarray(xyz, float) + self.origin_m


class _LocalFrameMaps:
    """orthophoto.rectify.local_ground_frame's two maps, rebuilt after pickling (its closures are not
    picklable)."""

    def __init__(self, local_frame: LocalFrame, geoid):
        self.local_frame, self.geoid, self._gf = local_frame, geoid, None

    def __getstate__(self):
        return {"local_frame": self.local_frame, "geoid": self.geoid, "_gf": None}

    def _frame(self):
        if self._gf is None:
            self._gf = local_ground_frame(self.local_frame, self.geoid)
        return self._gf

    def object_from_grid(self, x, y, h):
        return self._frame().object_from_grid(x, y, h)

    def grid_from_object(self, xyz):
        return self._frame().grid_from_object(xyz)


def ground_frame(norm) -> GroundFrame:
    """How the project CRS (grid) maps to the adjustment's local frame (picklable)."""
    fr = norm.frame
    if fr["kind"] == "projected":
        m = _ProjectedShift(fr["origin_m"])
        return GroundFrame(m.object_from_grid, m.grid_from_object)
    geoid = load_geoid(norm)
    heights = fr.get("gcp_heights", "orthometric")
    m = _LocalFrameMaps(LocalFrame.from_dict(fr["local_frame"]),
                        geoid if heights == "orthometric" and geoid.kind != "none" else None)
    return GroundFrame(m.object_from_grid, m.grid_from_object)


@dataclass(frozen=True)
class _DenseJob:
    """One stereo model's dense matching (a picklable job of the executor)."""

    geom: EpipolarGeometry
    left: OrientedImage
    right: OrientedImage
    grid: Grid
    frame: GroundFrame
    opts: SgbmOptions
    z_range_m: tuple[float, float]


def _dense_job(job: _DenseJob) -> ModelHeights:
    return dense_model(job.geom, job.left, job.right, job.grid, job.frame, job.opts, job.z_range_m)


def _dense_dsm(ctx: StageContext, conf: OrthophotoConf, block, eo, images: list[OrientedImage],
               frame: GroundFrame, xyz_local: np.ndarray, bounds, tie_surface: Surface) -> tuple[FusedDsm, dict]:
    """Dense DSM over the adjusted stereo models: per-model SGBM through the executor, median fusion."""
    if block.pos is None:
        raise InputError("[orthophoto] surface = 'dense' needs the stereo models, found from the POS strips; "
                         "give pos.csv or use surface = 'tie_points'", ctx.project.path)
    by_name = {im.name: im for im in images}
    c, R = eo
    pairs = [(f"{block.image_ids[a]}__{block.image_ids[b]}", make_model(a, b, c, R, block.image_ids),
              by_name[block.image_ids[a]], by_name[block.image_ids[b]])
             for a, b in model_pairs(strips_from_pos(block))
             if block.image_ids[a] in by_name and block.image_ids[b] in by_name]
    if not pairs:
        raise InputError("[orthophoto] surface = 'dense': no stereo model has both scans oriented; "
                         "use surface = 'tie_points'", ctx.project.path)
    plans = plan_models(pairs, xyz_local, conf.dense_max_pixels)
    names = [p.name for p in plans]
    grid = Grid.covering(bounds, conf.dsm_cell_m or default_cell_m(plans))
    opts = SgbmOptions(block_size=conf.dense_block_size, speckle_window=conf.dense_speckle_px,
                       refine_max_sigma_px=conf.dense_max_sigma_px)
    t0 = time.perf_counter()
    models = ctx.map(_dense_job, [_DenseJob(p.geom, p.left, p.right, grid, frame, opts, p.z_range_m) for p in plans],
                     "dense matching")
    t1 = time.perf_counter()
    reference = tie_surface.sample_grid(grid) if conf.dense_fill == "tie_points" else None
    fused = fuse_windows(models, grid, reference, min_count=conf.dense_min_models)
    t2 = time.perf_counter()
    # (timings in the log, not in the summary: the stage's outputs stay reproducible)
    ctx.log.info("dense DSM: %d models matched in %.1f s, fused in %.1f s", len(models), t1 - t0, t2 - t1)
    per_model = [{"model": n, "matched_share": round(m.n_matched / max(m.n_valid, 1), 4),
                  "pixel_um": round(m.pixel_mm * 1e3, 3), "disparity_range_px": m.disparity_range_px}
                 for n, m in zip(names, models)]
    write_dense_models(ctx, per_model)
    return fused, {"n_models": len(models), "fill": conf.dense_fill,
                   "matched_share_mean": round(float(np.mean([r["matched_share"] for r in per_model])), 4),
                   "normalised_pixel_um": [round(float(np.min([r["pixel_um"] for r in per_model])), 1),
                                           round(float(np.max([r["pixel_um"] for r in per_model])), 1)]}


def _points_dsm(xyz: np.ndarray, surface: Surface) -> FusedDsm:
    """The tie-point surface as a FusedDsm: count = tie points per cell (0 where interpolated)."""
    g = surface.grid
    c, r = g.colrow_of_xy(xyz[:, 0], xyz[:, 1])
    c, r = np.round(c).astype(np.int64), np.round(r).astype(np.int64)
    ok = (c >= 0) & (c < g.width) & (r >= 0) & (r < g.height)
    n = np.bincount(r[ok] * g.width + c[ok], minlength=g.width * g.height).reshape(g.height, g.width)
    count = np.minimum(n, np.iinfo(np.uint16).max).astype(np.uint16)
    return FusedDsm(surface, count, np.full(surface.heights_m.shape, np.nan, np.float32))


def _dem_dsm(surface: Surface) -> FusedDsm:
    """An external DEM as a FusedDsm: count 1 where the DEM has a height, its holes filled."""
    h = surface.heights_m
    ok = np.isfinite(h)
    return FusedDsm(Surface(fill_holes(h), surface.grid), ok.astype(np.uint16), np.where(ok, h, np.nan))


def dsm_figures(fused: FusedDsm) -> dict:
    """The DSM's figures for the stage summary: cells, filled share, count per measured cell."""
    n = fused.count
    seen = n > 0
    hist = np.bincount(n[seen].astype(np.int64)) if seen.any() else np.zeros(1, np.int64)
    return {"cell_m": fused.surface.grid.cell_m, "width": fused.surface.grid.width,
            "height": fused.surface.grid.height, "cells": int(n.size), "cells_measured": int(seen.sum()),
            "filled_share": round(float(1.0 - seen.mean()), 4),
            "count_mean": round(float(n[seen].mean()), 3) if seen.any() else 0.0, "count_max": int(n.max()),
            "count_histogram": {str(k): int(v) for k, v in enumerate(hist) if k > 0 and v},
            "height_range_m": [round(v, 3) for v in fused.surface.height_range_m()]}


def _surface(ctx: StageContext, conf: OrthophotoConf, block, eo, images, frame: GroundFrame, pts, bounds
             ) -> tuple[FusedDsm, dict]:
    """The surface to rectify onto (dense DSM, tie-point surface or external DEM) and the dense figures."""
    from ..rasters import read_surface

    xyz = pts.crs_xyz[pts.determined()]
    if conf.surface == "dem":
        dem = (ctx.project.path.parent / conf.dem).resolve()
        if not dem.is_file():
            raise InputError(f"[orthophoto] dem {conf.dem!r} not found ({dem})", ctx.project.path)
        surface, _ = read_surface(dem, bounds, crs=ctx.project.crs)
        try:
            return _dem_dsm(surface), {}
        except GridError as e:
            raise InputError(f"[orthophoto] dem {conf.dem!r}: {e}; give a DEM that covers the block "
                             f"({bounds})", ctx.project.path) from None
    probe = orthophoto_grid(images, surface_from_points(xyz, Grid.covering(bounds, 50.0)), conf.cell_m or None, frame)
    tie_surface = surface_from_points(xyz, Grid.covering(bounds, conf.surface_cell_m or 8 * probe.cell_m))
    if conf.surface != "dense":
        return _points_dsm(xyz, tie_surface), {}
    try:
        return _dense_dsm(ctx, conf, block, eo, images, frame, pts.xyz_m[pts.determined()], bounds, tie_surface)
    except (GridError, OrthoError) as e:
        raise StageError(f"[orthophoto] dense DSM: {e}; set surface = \"tie_points\" in the project's "
                         "[orthophoto] table to rectify on the tie points instead") from None


def run_orthophoto(ctx: StageContext) -> dict:
    """The mosaic (adjusted orientations, and DG for comparison) on the chosen surface."""
    from ..rasters import write_dsm, write_mosaic, write_orthophotos

    conf: OrthophotoConf = ctx.conf
    norm, block, sets = _orientation_sets(ctx.project, ctx.upstream, ctx.project.stage_conf("adjustment",
                                                                                             AdjustmentConf))
    frame = ground_frame(norm)
    images = _oriented_images(norm, block, ctx.upstream, sets["adjusted"])
    if not images:
        return {"note": "no oriented scans: nothing to rectify", "files": []}
    pts = adjusted.read_points(ctx.upstream_dir("adjustment"))
    z = pts.crs_xyz[pts.determined(), 2]
    b = np.array([footprint_bounds(im, (float(z.min()), float(z.max())), frame) for im in images])
    bounds = (b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max())
    fused, dense = _surface(ctx, conf, block, sets["adjusted"], images, frame, pts, bounds)
    surface, paths = fused.surface, orthophoto_paths(ctx)
    write_dsm(paths["folder"], paths["dsm_stem"], fused, ctx.project.crs)
    grid = orthophoto_grid(images, surface, conf.cell_m or None, frame)
    write_mosaic(paths["mosaic"], Mosaic(images, grid, surface, frame), ctx.project.crs, seams_path=paths["seams"],
                 workers=conf.workers)
    out = {"dsm": f"{paths['dsm_stem']}.tif", "dsm_count": f"{paths['dsm_stem']}_count.tif",
           "mosaic": paths["mosaic"].name, "seams": paths["seams"].name}
    if conf.dg_mosaic and "dg_uncalibrated" in sets:
        dg_images = _oriented_images(norm, block, ctx.upstream, sets.get("dg_calibrated", sets["dg_uncalibrated"]))
        write_mosaic(paths["mosaic_dg"], Mosaic(dg_images, grid, surface, frame), ctx.project.crs,
                     workers=conf.workers)
        out["mosaic_dg"] = paths["mosaic_dg"].name
    if conf.per_image:
        write_orthophotos([(im, grid, surface, per_image_path(ctx, im.name)) for im in images],
                          ctx.project.crs, workers=conf.workers, frame=frame)
        out["per_image"] = len(images)
    return {"grid": {"cell_m": grid.cell_m, "width": grid.width, "height": grid.height,
                     "x0_m": grid.x0_m, "y0_m": grid.y0_m}, "n_images": len(images), "surface": conf.surface,
            "dsm": {**dsm_figures(fused), **({"dense": dense} if dense else {}),
                    "count_meaning": {"dense": "stereo models per cell", "tie_points": "tie points per cell",
                                      "dem": "1 where the DEM has a height"}[conf.surface]},
            "files": out, "megapixels": grid.width * grid.height / 1e6}


def _no_inputs(project: Project, conf) -> dict[str, Path]:
    return {}


def _ortho_inputs(project: Project, conf: OrthophotoConf) -> dict[str, Path]:
    if conf.surface == "dem" and conf.dem:
        p = (project.path.parent / conf.dem).resolve()
        return {"dem": p} if p.is_file() else {}
    return {}


DG_STAGE = Stage(name="dg", config=DgConf, upstream=("import", "inner_orientation", "adjustment"), run=run_dg,
                 inputs=_no_inputs, version="3", description="direct-georeferencing stereo models vs adjusted")
def _validate_ortho(project: Project, conf: OrthophotoConf) -> None:
    """Before anything is written: the external DEM of surface = "dem" exists and opens as a raster."""
    if conf.surface != "dem":
        return
    p = (project.path.parent / conf.dem).resolve()
    if not p.is_file():
        raise InputError(f"[orthophoto] dem {conf.dem!r} not found ({p}); give the DEM's path relative to the "
                         f"project file", project.path)
    import rasterio

    try:
        with rasterio.open(p):
            pass
    except (rasterio.errors.RasterioIOError, OSError) as e:
        raise InputError(f"[orthophoto] dem: cannot be opened as a raster ({str(e).splitlines()[0][:120]}); give a "
                         f"GeoTIFF", p) from None


ORTHO_STAGE = Stage(name="orthophoto", config=OrthophotoConf, upstream=("import", "inner_orientation", "adjustment"),
                    run=run_orthophoto, inputs=_ortho_inputs, version="6",
                    description="orthophotos and mosaic (COG)", validate=_validate_ortho)
