"""Stages `dg` (direct-georeferencing stereo models against the adjusted ones, normalised pairs) and
`orthophoto` (surface, per-image orthophotos and the nadir-seamed mosaic as Cloud-Optimized GeoTIFFs).

WuCAPS function (2) and the seed's argument made measurable on the user's block: stereo models built from the
POS alone show large y-parallax; the adjusted ones are at the image-noise level."""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from adjustment.frames import LocalFrame
from adjustment.posmodel import apply_pos_calibration
from adjustment.rotation import rotation_from_angles
from adjustment.stereo import dg_comparison, eo_from_block_pos, make_model, model_pairs, strips_from_pos
from orthophoto.grid import Grid, surface_from_points
from orthophoto.mosaic import Mosaic
from orthophoto.rectify import GroundFrame, OrientedImage, footprint_bounds, local_ground_frame, orthophoto_grid

from ..config import option
from ..errors import InputError
from ..normalized import load_geoid
from ..project import Project
from ..runner import Stage, StageContext
from .adjustment_stage import AdjustmentConf, load_block, load_calibration
from .inner_orientation import io_from_json


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def adjusted_eo(adj_dir: Path, image_ids: list[str], conv) -> tuple[np.ndarray, np.ndarray]:
    """Adjusted centres (local frame) and rotations of the images, from the adjustment's orientations.csv."""
    eo = {r["image"]: r for r in _rows(adj_dir / "orientations.csv")}
    c = np.array([[float(eo[i][k]) for k in ("x_m", "y_m", "z_m")] for i in image_ids])
    a = np.radians([[float(eo[i][k]) for k in ("phi_deg", "omega_deg", "kappa_deg")] for i in image_ids])
    return c, rotation_from_angles(a[:, 0], a[:, 1], a[:, 2], conv)


def _without_rejected(block, adj_dir: Path):
    """The block without the image observations the adjustment rejected as blunders (its rejected.csv)."""
    p = adj_dir / "rejected.csv"
    if not p.is_file():
        return block
    bad = {(r["point"], r["image"]) for r in _rows(p) if r.get("group") == "image"}
    if not bad:
        return block
    o = block.observations
    keep = np.array([(block.point_ids[pi], block.image_ids[ii]) not in bad
                     for pi, ii in zip(o.point_index, o.image_index)], bool)
    obs = replace(o, image_index=o.image_index[keep], point_index=o.point_index[keep],
                  xy_film_mm=o.xy_film_mm[keep], sigma_mm=o.sigma_mm[keep])
    return replace(block, observations=obs)


def _orientation_sets(project: Project, upstream: dict, conf_adj: AdjustmentConf):
    norm, block, _ = load_block(project, upstream, conf_adj)
    block = _without_rejected(block, upstream["adjustment"])
    conv = conf_adj.angle_convention or block.convention
    sets = {"adjusted": adjusted_eo(upstream["adjustment"], block.image_ids, conv)}
    if block.pos is not None:
        sets["dg_uncalibrated"] = eo_from_block_pos(block, conf_adj.lever_arm_m, (0.0, 0.0, 0.0))
        cal = load_calibration(project, conf_adj, block, required=False)
        if cal is not None:
            b2 = replace(block, pos=apply_pos_calibration(block.pos, cal))
            sets["dg_calibrated"] = eo_from_block_pos(b2, cal.lever_arm_m, cal.boresight_rad)
    return norm, block, sets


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
    strips = strips_from_pos(block)
    comparison = dg_comparison(block, sets, strips)
    ctx.write_json("comparison.json", comparison)
    rows = [[name, model, v] for name, res in comparison["orientations"].items()
            for model, v in res.get("y_parallax_rms_um_per_model", {}).items()]
    ctx.write_csv("models.csv", ["orientation", "model", "y_parallax_rms_um"], rows)
    pairs_written = 0
    if ctx.conf.epipolar_pairs and "inner_orientation" in ctx.upstream:
        pairs_written = _write_pairs(ctx, norm, block, sets["adjusted"], strips)
    return {"comparison": comparison, "n_models": len(model_pairs(strips)), "epipolar_pairs": pairs_written}


def _oriented_images(norm, block, upstream: dict, eo) -> list[OrientedImage]:
    from ..rasters import RasterWindowReader

    transforms = json.loads((upstream["inner_orientation"] / "transforms.json").read_text())
    scans = {r["image"]: r for r in norm.images}
    c, R = eo
    out = []
    f = 0.5 * np.asarray(block.camera.format_mm)
    for i, im in enumerate(block.image_ids):
        if im not in transforms or not scans[im]["scan"]:
            continue
        r = scans[im]
        out.append(OrientedImage(name=im, read_window=RasterWindowReader(r["scan"]),
                                 size_px=(int(r["width_px"]), int(r["height_px"])),
                                 pixel_film=io_from_json(transforms[im]), camera=block.camera, center_m=c[i], R=R[i],
                                 film_bounds_mm=(-f[0] + 3, -f[1] + 3, f[0] - 3, f[1] - 3)))
    return out


def _write_pairs(ctx, norm, block, eo, strips) -> int:
    from orthophoto.epipolar import epipolar_geometry, epipolar_image

    from ..rasters import write_epipolar_pair

    images = {im.name: im for im in _oriented_images(norm, block, ctx.upstream, eo)}
    c, R = eo
    z_ref = float(np.nanmedian([float(g["z_m"]) for g in norm.gcps])) if norm.gcps else float(np.mean(c[:, 2]) - 1000)
    n = 0
    for left, right in model_pairs(strips):
        a, b = block.image_ids[left], block.image_ids[right]
        if a not in images or b not in images:
            continue
        model = make_model(left, right, c, R, block.image_ids)
        geom = epipolar_geometry(model, images[a], images[b], z_ref, max_pixels=ctx.conf.epipolar_max_pixels)
        li, _ = epipolar_image(geom, images[a], "left")
        ri, _ = epipolar_image(geom, images[b], "right")
        write_epipolar_pair(ctx.path("epipolar"), f"{a}__{b}", li, ri, geom.to_dict(block.image_ids))
        n += 1
    return n


# ---------------------------------------------------------------------------------------------- orthophoto


@dataclass(frozen=True, kw_only=True)
class OrthophotoConf:
    """Options of the orthophoto stage."""

    cell_m: float = option(0.0, "ground cell of the orthophotos (m); 0 = the mean ground pixel of the scans")
    surface: str = option("tie_points", "surface to rectify onto: tie_points (the adjusted points) or dem")
    dem: str = option("", "external DEM (GeoTIFF, any CRS; heights as the GCPs') for surface = 'dem'")
    surface_cell_m: float = option(0.0, "cell of the tie-point surface (m); 0 = 8 orthophoto cells")
    dg_mosaic: bool = option(True, "also a mosaic from the direct-georeferencing orientations, for comparison")
    per_image: bool = option(False, "also write one orthophoto per image")
    workers: int = option(2, "threads for rectification and compression")

    def validate(self) -> None:
        if self.surface not in ("tie_points", "dem"):
            raise ValueError(f"surface must be tie_points or dem, got {self.surface!r}")
        if self.surface == "dem" and not self.dem:
            raise ValueError("surface = 'dem' needs dem = 'path/to/dem.tif'")


def ground_frame(norm) -> GroundFrame:
    """How the project CRS (grid) maps to the adjustment's local frame."""
    fr = norm.frame
    if fr["kind"] == "projected":
        o = np.asarray(fr["origin_m"], float)
        return GroundFrame(lambda x, y, h: np.stack(np.broadcast_arrays(np.asarray(x, float) - o[0],
                                                                        np.asarray(y, float) - o[1],
                                                                        np.asarray(h, float)), axis=-1),
                           lambda xyz: np.asarray(xyz, float) + o)
    geoid = load_geoid(norm)
    heights = fr.get("gcp_heights", "orthometric")
    return local_ground_frame(LocalFrame.from_dict(fr["local_frame"]),
                              geoid if heights == "orthometric" and geoid.kind != "none" else None)


def run_orthophoto(ctx: StageContext) -> dict:
    """The mosaic (adjusted orientations, and DG for comparison) on the chosen surface."""
    from ..rasters import read_surface, write_mosaic, write_orthophotos

    conf: OrthophotoConf = ctx.conf
    conf_adj = ctx.project.stage_conf("adjustment", AdjustmentConf)
    norm, block, sets = _orientation_sets(ctx.project, ctx.upstream, conf_adj)
    frame = ground_frame(norm)
    images = _oriented_images(norm, block, ctx.upstream, sets["adjusted"])
    if not images:
        return {"note": "no oriented scans: nothing to rectify", "files": []}
    pts = [r for r in _rows(ctx.upstream_dir("adjustment") / "points.csv") if r["crs_x"]]
    xyz = np.array([[float(r[k]) for k in ("crs_x", "crs_y", "crs_z")] for r in pts])
    zr = (float(np.min(xyz[:, 2])), float(np.max(xyz[:, 2])))
    b = np.array([footprint_bounds(im, zr, frame) for im in images])
    bounds = (b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max())
    if conf.surface == "dem":
        dem = (ctx.project.path.parent / conf.dem).resolve()
        if not dem.is_file():
            raise InputError(f"[orthophoto] dem {conf.dem!r} not found ({dem})", ctx.project.path)
        surface = read_surface(dem, bounds, crs=ctx.project.crs)
    else:
        probe = orthophoto_grid(images, surface_from_points(xyz, Grid.covering(bounds, 50.0)),
                                conf.cell_m or None, frame)
        cell = conf.surface_cell_m or 8 * probe.cell_m
        surface = surface_from_points(xyz, Grid.covering(bounds, cell))
    grid = orthophoto_grid(images, surface, conf.cell_m or None, frame)
    files = write_mosaic(ctx.path("mosaic.tif"), Mosaic(images, grid, surface, frame), ctx.project.crs,
                         seams_path=ctx.path("seams.tif"), workers=conf.workers)
    out = {"mosaic": "mosaic.tif", "seams": "seams.tif"}
    if conf.dg_mosaic and "dg_uncalibrated" in sets:
        dg_images = _oriented_images(norm, block, ctx.upstream, sets.get("dg_calibrated", sets["dg_uncalibrated"]))
        write_mosaic(ctx.path("mosaic_dg.tif"), Mosaic(dg_images, grid, surface, frame), ctx.project.crs,
                     workers=conf.workers)
        out["mosaic_dg"] = "mosaic_dg.tif"
    if conf.per_image:
        write_orthophotos([(im, grid, surface, ctx.path(f"images/{im.name}.tif")) for im in images],
                          ctx.project.crs, workers=conf.workers, frame=frame)
        out["per_image"] = len(images)
    return {"grid": {"cell_m": grid.cell_m, "width": grid.width, "height": grid.height,
                     "x0_m": grid.x0_m, "y0_m": grid.y0_m}, "n_images": len(images), "surface": conf.surface,
            "files": out, "megapixels": grid.width * grid.height / 1e6}


def _no_inputs(project: Project, conf) -> dict[str, Path]:
    return {}


def _ortho_inputs(project: Project, conf: OrthophotoConf) -> dict[str, Path]:
    if conf.surface == "dem" and conf.dem:
        p = (project.path.parent / conf.dem).resolve()
        return {"dem": p} if p.is_file() else {}
    return {}


DG_STAGE = Stage(name="dg", config=DgConf, upstream=("import", "inner_orientation", "adjustment"), run=run_dg,
                 inputs=_no_inputs, version="2", description="direct-georeferencing stereo models vs adjusted")
ORTHO_STAGE = Stage(name="orthophoto", config=OrthophotoConf, upstream=("import", "inner_orientation", "adjustment"),
                    run=run_orthophoto, inputs=_ortho_inputs, version="2",
                    description="orthophotos and mosaic (COG)")
