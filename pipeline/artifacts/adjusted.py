"""The adjustment stage's files.

block.npz holds the block exactly as the adjustment adjusted it (camera, image observations with the tie points,
POS, control, geodetic observations, frame) plus which image observations it kept, and the angle convention of
its orientations; the dg, orthophoto and export steps rebuild their block from it and from nothing else. The
CSV tables are the results for the user (docs/outputs.md lists every column and unit)."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from adjustment.block import Block, GroundPoints, ImageObservations, PosObservations
from adjustment.bundle import LINK_STATUS, AdjustmentResult
from adjustment.rotation import AngleConvention, rotation_from_angles

from . import OutputTable, read_output_table
from .imported import camera_from_json, camera_to_json, load_geoid, read_csv

BLOCK = "block.npz"
ORIENTATIONS = "orientations.csv"
POINTS = "points.csv"
CHECK_POINTS = "check_points.csv"
PARAMETERS = "parameters.csv"
RESIDUALS = "residuals.csv"
POS_RESIDUALS = "pos_residuals.csv"
GEODETIC_RESIDUALS = "geodetic_residuals.csv"
CORRELATION = "correlation.json"
REJECTED = "rejected.csv"
RELIABILITY = "reliability.csv"

_BLOCK_FORMAT = 1


# ------------------------------------------------------------------------------------------------ the block


def _rejected_image_observations(result: AdjustmentResult) -> set[tuple[str, str]]:
    q = result.quality
    if q is None:
        return set()
    return {(d["point"], d["image"]) for d in q.rejected if d["group"] == "image"}


def write_block(ctx, block: Block, result: AdjustmentResult, frame_info: dict) -> None:
    """block.npz: the adjusted block, which image observations were kept, the orientations' convention."""
    bad = _rejected_image_observations(result)
    o = block.observations
    used = np.array([(block.point_ids[p], block.image_ids[i]) not in bad
                     for p, i in zip(o.point_index, o.image_index)], bool)
    meta = {"format": _BLOCK_FORMAT, "camera": camera_to_json(block.camera), "convention": str(block.convention.value),
            "orientation_convention": str(AngleConvention(result.convention).value), "frame": frame_info,
            "has_pos": block.pos is not None, "has_geodetic": block.geodetic is not None and len(block.geodetic) > 0}
    arrays = {"meta": np.array(json.dumps(meta)), "image_ids": np.array(block.image_ids, dtype=str),
              "point_ids": np.array(block.point_ids, dtype=str),
              "obs_image_index": o.image_index, "obs_point_index": o.point_index, "obs_xy_film_mm": o.xy_film_mm,
              "obs_sigma_mm": o.sigma_mm, "obs_used": used,
              "ground_point_index": block.ground.point_index, "ground_xyz_m": block.ground.xyz_m,
              "ground_sigma_xyz_m": block.ground.sigma_xyz_m, "ground_is_check": block.ground.is_check}
    if block.pos is not None:
        p = block.pos
        arrays.update(pos_image_index=p.image_index, pos_time_s=p.time_s, pos_strip=p.strip,
                      pos_antenna_xyz_m=p.antenna_xyz_m, pos_angles_rad=p.angles_rad, pos_sigma_xyz_m=p.sigma_xyz_m,
                      pos_sigma_angles_rad=p.sigma_angles_rad, pos_convention=np.array(str(p.convention.value)))
    if meta["has_geodetic"]:
        g = block.geodetic
        arrays.update(geo_kind=np.array(g.kind, dtype=str), geo_point_a=g.point_a, geo_point_b=g.point_b,
                      geo_value_m=g.value_m, geo_sigma_m=g.sigma_m)
    with open(ctx.path(BLOCK), "wb") as f:
        np.savez_compressed(f, **arrays)


@dataclass
class AdjustedBlock:
    """block.npz loaded: the block as adjusted, the kept image observations, the orientations' convention."""

    block: Block
    used: np.ndarray  # (n_observations,) bool: False where the adjustment rejected the observation
    orientation_convention: AngleConvention
    frame: dict

    def kept(self) -> Block:
        """The block without the image observations the adjustment rejected."""
        o = self.block.observations
        k = self.used
        obs = replace(o, image_index=o.image_index[k], point_index=o.point_index[k], xy_film_mm=o.xy_film_mm[k],
                      sigma_mm=o.sigma_mm[k])
        return replace(self.block, observations=obs)


def _meta(z, stage_dir: Path) -> dict:
    meta = json.loads(str(z["meta"]))
    if meta.get("format") != _BLOCK_FORMAT:
        raise ValueError(f"{Path(stage_dir) / BLOCK}: format {meta.get('format')} is not {_BLOCK_FORMAT}; rerun the "
                         "adjustment stage")
    return meta


def read_block(stage_dir: Path) -> AdjustedBlock:
    """The adjustment stage's block.npz."""
    z = np.load(Path(stage_dir) / BLOCK, allow_pickle=False)
    meta = _meta(z, stage_dir)
    conv = AngleConvention(meta["convention"])
    obs = ImageObservations(image_index=z["obs_image_index"], point_index=z["obs_point_index"],
                            xy_film_mm=z["obs_xy_film_mm"], sigma_mm=z["obs_sigma_mm"])
    ground = GroundPoints(point_index=z["ground_point_index"], xyz_m=z["ground_xyz_m"],
                          sigma_xyz_m=z["ground_sigma_xyz_m"], is_check=z["ground_is_check"])
    pos = None
    if meta["has_pos"]:
        pos = PosObservations(image_index=z["pos_image_index"], time_s=z["pos_time_s"], strip=z["pos_strip"],
                              antenna_xyz_m=z["pos_antenna_xyz_m"], angles_rad=z["pos_angles_rad"],
                              sigma_xyz_m=z["pos_sigma_xyz_m"], sigma_angles_rad=z["pos_sigma_angles_rad"],
                              convention=AngleConvention(str(z["pos_convention"])))
    geodetic = None
    if meta["has_geodetic"]:
        from adjustment.geodetic import GeodeticObservations

        geodetic = GeodeticObservations(kind=np.array(z["geo_kind"].tolist(), dtype=object), point_a=z["geo_point_a"],
                                        point_b=z["geo_point_b"], value_m=z["geo_value_m"], sigma_m=z["geo_sigma_m"])
    frame = None
    if meta["frame"].get("kind") == "topocentric":
        from adjustment.frames import LocalFrame

        frame = LocalFrame.from_dict(meta["frame"]["local_frame"])
    block = Block(camera=camera_from_json(meta["camera"]), image_ids=z["image_ids"].tolist(),
                  point_ids=z["point_ids"].tolist(), observations=obs, ground=ground, pos=pos, convention=conv,
                  geodetic=geodetic, frame=frame, meta={"frame": meta["frame"]})
    return AdjustedBlock(block, z["obs_used"].astype(bool), AngleConvention(meta["orientation_convention"]),
                         meta["frame"])


# ------------------------------------------------------------------------------------------ orientations


@dataclass
class Orientations:
    """The adjusted exterior orientations: local frame (m), angles in `convention` (rad), their sigmas, and the
    centres in the project CRS."""

    image_ids: list[str]
    centers_m: np.ndarray  # (n, 3) local frame
    angles_rad: np.ndarray  # (n, 3)
    sigma_centers_m: np.ndarray
    sigma_angles_rad: np.ndarray
    crs_xyz: np.ndarray  # (n, 3) project CRS (heights as the GCPs')
    convention: AngleConvention
    frame: dict  # the local frame (import/frame.json) the centres are in

    def for_images(self, image_ids: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """(centres (n, 3), rotations (n, 3, 3)) of the given images, in their order."""
        at = {im: k for k, im in enumerate(self.image_ids)}
        missing = [im for im in image_ids if im not in at]
        if missing:
            raise KeyError(f"no adjusted orientation for {', '.join(missing[:5])}")
        idx = np.array([at[im] for im in image_ids], int)
        a = self.angles_rad[idx]
        return self.centers_m[idx], rotation_from_angles(a[:, 0], a[:, 1], a[:, 2], self.convention)


def read_orientations(stage_dir: Path) -> Orientations:
    """orientations.csv with the convention recorded in block.npz."""
    rows = read_csv(Path(stage_dir) / ORIENTATIONS)
    f = lambda keys: np.array([[float(r[k]) for k in keys] for r in rows], float).reshape(-1, len(keys))  # noqa
    with np.load(Path(stage_dir) / BLOCK, allow_pickle=False) as z:  # (only its meta member is read)
        meta = _meta(z, stage_dir)
    conv = AngleConvention(meta["orientation_convention"])
    return Orientations(frame=meta["frame"], image_ids=[r["image"] for r in rows], centers_m=f(("x_m", "y_m", "z_m")),
                        angles_rad=np.radians(f(("phi_deg", "omega_deg", "kappa_deg"))),
                        sigma_centers_m=f(("sigma_x_m", "sigma_y_m", "sigma_z_m")),
                        sigma_angles_rad=np.radians(f(("sigma_phi_deg", "sigma_omega_deg", "sigma_kappa_deg"))),
                        crs_xyz=f(("crs_x", "crs_y", "crs_z")), convention=conv)


@dataclass
class Points:
    """The adjusted object points: local frame (m, nan where not determined), sigmas, status, project CRS."""

    ids: list[str]
    status: list[str]
    xyz_m: np.ndarray
    sigma_m: np.ndarray
    crs_xyz: np.ndarray  # nan where the point was not determined

    def determined(self) -> np.ndarray:
        """Mask of the points with coordinates."""
        return np.all(np.isfinite(self.crs_xyz), axis=1)


def read_points(stage_dir: Path) -> Points:
    """points.csv."""
    rows = read_csv(Path(stage_dir) / POINTS)
    num = lambda v: float(v) if v != "" else np.nan  # noqa: E731
    f = lambda keys: np.array([[num(r[k]) for k in keys] for r in rows], float).reshape(-1, len(keys))  # noqa
    return Points(ids=[r["point"] for r in rows], status=[r["status"] for r in rows], xyz_m=f(("x_m", "y_m", "z_m")),
                  sigma_m=f(("sigma_x_m", "sigma_y_m", "sigma_z_m")), crs_xyz=f(("crs_x", "crs_y", "crs_z")))


def read_parameters(stage_dir: Path) -> OutputTable:
    """parameters.csv: parameter, value, sigma, status."""
    return read_output_table(Path(stage_dir) / PARAMETERS, text=("parameter", "status"))


def read_residuals(stage_dir: Path) -> OutputTable:
    """residuals.csv: point, image, vx_um, vy_um, sigma_um."""
    return read_output_table(Path(stage_dir) / RESIDUALS, text=("point", "image"))


def read_pos_residuals(stage_dir: Path) -> OutputTable | None:
    """pos_residuals.csv (None without POS): image, vx_m .. vkappa_deg."""
    p = Path(stage_dir) / POS_RESIDUALS
    return read_output_table(p, text=("image",)) if p.is_file() else None


def read_geodetic_residuals(stage_dir: Path) -> OutputTable | None:
    """geodetic_residuals.csv (None without geodetic observations)."""
    p = Path(stage_dir) / GEODETIC_RESIDUALS
    return read_output_table(p, text=("kind", "from", "to", "status")) if p.is_file() else None


def read_rejected(stage_dir: Path) -> OutputTable | None:
    """rejected.csv (None without quality control)."""
    p = Path(stage_dir) / REJECTED
    return read_output_table(p, text=("group", "observation", "point", "image", "component", "reason", "unit")) \
        if p.is_file() else None


def read_reliability(stage_dir: Path) -> OutputTable | None:
    """reliability.csv (None without quality control)."""
    p = Path(stage_dir) / RELIABILITY
    return read_output_table(p, text=("group", "observation", "point", "image", "component", "status", "vce_group",
                               "unit")) if p.is_file() else None


def read_correlation(stage_dir: Path) -> tuple[list[str], np.ndarray]:
    """correlation.json: the estimated global parameters and their correlation matrix."""
    d = json.loads((Path(stage_dir) / CORRELATION).read_text())
    return list(d["parameters"]), np.array(d["correlation"], float).reshape(len(d["parameters"]), -1)


def read_check_points(stage_dir: Path) -> list[dict]:
    """check_points.csv as dicts (point, dx_m, dy_m, dz_m, sigma_x_m, ...), [] when there is none."""
    p = Path(stage_dir) / CHECK_POINTS
    return read_csv(p) if p.is_file() else []


# ------------------------------------------------------------------------------------------ writing


def write_adjustment(ctx, r: AdjustmentResult, norm, block: Block) -> None:
    """Every file of the adjustment stage: the block, orientations, points, check points, residuals,
    parameters (local frame and project CRS), correlation and, with quality control, rejected and reliability."""
    from ..localframe import projected_from_local

    write_block(ctx, block, r, norm.frame)
    geoid = load_geoid(norm)
    heights = norm.frame.get("gcp_heights", "orthometric")
    crs_c = projected_from_local(norm.frame, r.centers_m, geoid, heights)
    deg = np.degrees
    conv = str(getattr(r.convention, "value", r.convention))
    order = "R = R_phi(Y) R_omega(X) R_kappa(Z)" if conv == "phi_omega_kappa" else "R = R_omega(X) R_phi(Y) R_kappa(Z)"
    comment = (f"adjusted exterior orientations; angles in the {conv} convention ({order}, camera to object, "
               f"docs/frames.md)\n"
               f"x_m, y_m, z_m: the local {norm.frame.get('kind', '')} computation frame (import/frame.json); "
               f"crs_x, crs_y, crs_z: the project CRS {norm.frame.get('crs', '')}")
    ctx.write_csv(ORIENTATIONS,
                  ["image", "x_m", "y_m", "z_m", "phi_deg", "omega_deg", "kappa_deg", "sigma_x_m", "sigma_y_m",
                   "sigma_z_m", "sigma_phi_deg", "sigma_omega_deg", "sigma_kappa_deg", "crs_x", "crs_y", "crs_z"],
                  [[im, *map(float, r.centers_m[i]), *map(float, deg(r.angles_rad[i])),
                    *map(float, r.sigma_centers_m[i]), *map(float, deg(r.sigma_angles_rad[i])),
                    *map(float, crs_c[i])] for i, im in enumerate(r.image_ids)], comment=comment)
    crs_p = projected_from_local(norm.frame, np.nan_to_num(r.points_m), geoid, heights)
    ctx.write_csv(POINTS, ["point", "status", "x_m", "y_m", "z_m", "sigma_x_m", "sigma_y_m", "sigma_z_m",
                           "crs_x", "crs_y", "crs_z"],
                  [[p, str(r.point_status[i]), *map(float, r.points_m[i]), *map(float, r.sigma_points_m[i]),
                    *(map(float, crs_p[i]) if np.all(np.isfinite(r.points_m[i])) else ["", "", ""])]
                   for i, p in enumerate(r.point_ids)])
    ctx.write_csv(CHECK_POINTS, ["point", "dx_m", "dy_m", "dz_m", "sigma_x_m", "sigma_y_m", "sigma_z_m"],
                  [[p, *map(float, r.check_delta_m[i]), *map(float, r.check_sigma_m[i])]
                   for i, p in enumerate(r.check_ids)])
    ctx.write_csv(PARAMETERS, ["parameter", "value", "sigma", "status"],
                  [[n, float(v), float(s), st] for n, v, s, st in zip(r.global_names, r.global_values,
                                                                       r.global_sigmas, r.global_status)
                   if st != LINK_STATUS])  # (the copies of the geodetic points are in points.csv)
    o = block.observations
    ctx.write_csv(RESIDUALS, ["point", "image", "vx_um", "vy_um", "sigma_um"],
                  [[block.point_ids[o.point_index[k]], block.image_ids[o.image_index[k]],
                    *map(float, r.v_image_mm[k] * 1e3), float(o.sigma_mm[k] * 1e3)] for k in range(len(o))])
    if block.pos is not None:
        ctx.write_csv(POS_RESIDUALS, ["image", "vx_m", "vy_m", "vz_m", "vphi_deg", "vomega_deg", "vkappa_deg"],
                      [[block.image_ids[block.pos.image_index[k]], *map(float, r.v_gnss_m[k]),
                        *map(float, np.degrees(r.v_imu_rad[k]))] for k in range(len(block.pos.image_index))])
    geo = block.geodetic
    if geo is not None and len(geo):
        ctx.write_csv(GEODETIC_RESIDUALS, ["kind", "from", "to", "value_m", "sigma_m", "v_m", "status"],
                      [[str(geo.kind[k]), block.point_ids[geo.point_a[k]], block.point_ids[geo.point_b[k]],
                        float(geo.value_m[k]), float(geo.sigma_m[k]), float(r.v_geodetic_m[k]),
                        r.geodetic_status[k]] for k in range(len(geo))])
    ctx.write_json(CORRELATION, {"parameters": list(r.global_free_names),
                                 "correlation": np.round(r.global_correlation, 6).tolist()})
    if r.quality is not None:
        _write_quality(ctx, r.quality)


def _num(v):
    return "" if v is None else float(v)


def _write_quality(ctx, q) -> None:
    """rejected.csv (every rejected or dropped observation with residual, w-value and reason) and
    reliability.csv (one row per observation coordinate: status, residual, redundancy, w, MDB, external
    reliability). Units per row: um (image points), m (GNSS, GCP, geodetic), deg (IMU), the parameter's
    (priors)."""
    ctx.write_csv(REJECTED, ["group", "observation", "point", "image", "component", "reason", "round",
                             "w_at_rejection", "v_at_rejection", "w_final", "v_final", "sigma", "unit"],
                  [[d["group"], d["observation"], d["point"], d["image"], d["component"], d["reason"],
                    "" if d["round"] is None else d["round"], *(_num(d[k]) for k in (
                        "w_at_rejection", "v_at_rejection", "w_final", "v_final", "sigma")), d["unit"]]
                   for d in q.rejected])
    rows = []
    for g in q.groups.values():
        for i in range(len(g)):
            if g.status[i] == "not used" and g.name == "prior":
                continue
            for c, comp in enumerate(g.components):
                rows.append([g.name, g.labels[i], g.point[i], g.image[i], comp, g.status[i], float(g.v[i, c]),
                             float(g.sigma[i, c]), float(g.redundancy[i, c]), float(g.w[i, c]), float(g.mdb[i, c]),
                             float(g.ext_point_m[i, c]), float(g.ext_factor[i, c]), g.vce_group[i], g.unit])
    ctx.write_csv(RELIABILITY, ["group", "observation", "point", "image", "component", "status", "v", "sigma",
                                "redundancy", "w", "mdb", "ext_point_m", "ext_factor", "vce_group", "unit"], rows)
