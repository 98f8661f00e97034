"""The import stage's files: the normalised tables, their one writer and their one reader.

Internal units: metres in a local object frame, film millimetres, radians. The frame is described in
frame.json; until the reference-frame module is wired in, the local frame is the project CRS shifted to a
rounded origin at the block centre (no earth-curvature or map-scale correction)."""

from __future__ import annotations

import csv
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adjustment.block import Block, GroundPoints, ImageObservations, PosObservations
from adjustment.camera import Camera
from adjustment.rotation import AngleConvention

FRAME = "frame.json"
GEOID = "geoid.npz"
CAMERA = "camera.json"
POS = "pos.csv"
IMAGES = "images.csv"
GCPS = "gcps.csv"
GEODETIC = "geodetic.csv"
FILM_POINTS = "film_points.csv"
IMAGE_POINTS_PX = "image_points_px.csv"
FIDUCIALS_MANUAL = "fiducials_manual.csv"


def _portable(ctx, path) -> str:
    """A path as the import stage writes it: relative to the project file's folder, so that the files are found
    through the project again (a project moved together with its scans, a work folder copied elsewhere)."""
    return os.path.relpath(Path(path).resolve(), ctx.project.path.parent)


def _located(project_dir: Path | None, path: str) -> str:
    """A path written by _portable, back as an absolute path through the project ("" stays "")."""
    if not path or project_dir is None or os.path.isabs(path):
        return path
    return os.path.normpath(Path(project_dir).resolve() / path)


def camera_to_json(cam: Camera) -> dict:
    """The camera's own fields as JSON (camera.json holds them, plus the import's extras)."""
    return {"name": cam.name, "focal_mm": cam.focal_mm, "pp_mm": list(cam.pp_mm), "radial_k": list(cam.radial_k),
            "decentering_p": list(cam.decentering_p), "format_mm": list(cam.format_mm),
            "fiducial_ids": list(cam.fiducial_ids), "fiducials_mm": np.asarray(cam.fiducials_mm).tolist(),
            "pixel_pitch_um": cam.pixel_pitch_um, "sensor_px": list(cam.sensor_px) if cam.sensor_px else None}


def write_normalized(ctx, data: dict, conf) -> dict:
    """Write the normalised inputs into the stage folder; return the stage summary."""
    cam_file = data["camera"]
    cam: Camera = cam_file.camera
    images: list[str] = data["images"]
    pos, gcps = data["pos"], data["gcps"]

    conversion, local_xyz = data["conversion"], data["local"]
    frame = {**conversion.description, "angles": conf.pos_angles.value}
    ctx.write_json(FRAME, frame)
    if conversion.geoid.kind == "grid":
        np.savez_compressed(ctx.path(GEOID), grid_m=conversion.geoid.grid_m,
                            affine=np.asarray(conversion.geoid.affine), name=conversion.geoid.name)
    ctx.write_json(CAMERA, {
        **camera_to_json(cam), "kind": cam_file.kind, "ppa_mm": list(cam_file.ppa_mm), "mark": cam_file.mark,
        "template_path": _portable(ctx, cam_file.template_path) if cam_file.template_path else None,
        "template_pixel_um": cam_file.template_pixel_um,
        "data_strip_mm": list(cam_file.data_strip_mm) if cam_file.data_strip_mm else None})

    strip_of = {}
    time_of = {}
    if pos is not None:
        strips = data["strips"]
        sig_xyz = pos.sigma_xyz_m if pos.sigma_xyz_m is not None else np.full((len(pos.image_ids), 3),
                                                                              conf.default_sigma_xyz_m)
        sig_ang = pos.sigma_angle_rad if pos.sigma_angle_rad is not None else np.full(
            (len(pos.image_ids), 3), np.deg2rad(conf.default_sigma_angle_deg))
        if pos.angle_kind == "none":  # positions only: no attitude observations
            sig_ang = np.full((len(pos.image_ids), 3), np.nan)
        local = local_xyz["pos_xyz"]
        angles = local_xyz["pos_angles"]
        rows = []
        for i, im in enumerate(pos.image_ids):
            strip_of[im], time_of[im] = int(strips[i]), float(pos.time_s[i])
            rows.append([im, float(pos.time_s[i]), int(strips[i]), *map(float, local[i]),
                         *map(float, angles[i]), *map(float, sig_xyz[i]), *map(float, sig_ang[i])])
        ctx.write_csv(POS, ["image", "time_s", "strip", "x_m", "y_m", "z_m", "phi_rad", "omega_rad",
                                  "kappa_rad", "sigma_x_m", "sigma_y_m", "sigma_z_m", "sigma_phi_rad",
                                  "sigma_omega_rad", "sigma_kappa_rad"], rows)
    scans = data["scans"]
    ctx.write_csv(IMAGES, ["image", "scan", "width_px", "height_px", "scan_status", "time_s", "strip"],
                  [[im, _portable(ctx, scans[im]["path"]) if im in scans else "", scans.get(im, {}).get("width", 0),
                    scans.get(im, {}).get("height", 0), scans.get(im, {}).get("status", "no scan"),
                    time_of.get(im, ""), strip_of.get(im, "")] for im in images])
    if gcps is not None:
        local = local_xyz["gcp_xyz"]
        # coordinates not surveyed (planimetry of height points, height of planimetric ones): nan, sigma inf
        sv = gcps.surveyed if gcps.surveyed is not None else np.ones((len(gcps.ids), 3), bool)
        xyz_out = np.where(sv, local, np.nan)
        sig_out = np.where(sv, gcps.sigma_xyz_m, np.inf)
        ctx.write_csv(GCPS, ["id", "x_m", "y_m", "z_m", "sigma_x_m", "sigma_y_m", "sigma_z_m", "role"],
                      [[pid, *map(float, xyz_out[i]), *map(float, sig_out[i]),
                        "check" if gcps.is_check[i] else "control"] for i, pid in enumerate(gcps.ids)])
    if data.get("geodetic") is not None:
        t = data["geodetic"]
        ctx.write_csv(GEODETIC, ["kind", "from", "to", "value_m", "sigma_m"],
                      [[k, pa, pb, float(v), float(sg)]
                       for k, pa, pb, v, sg in zip(t.kinds, t.from_ids, t.to_ids, t.value_m, t.sigma_m)])
    if data["film_points"] is not None:
        t = data["film_points"]
        ctx.write_csv(FILM_POINTS, ["point", "image", "x_mm", "y_mm", "sigma_mm"],
                      [[p, im, float(xy[0]), float(xy[1]), float(s)]
                       for p, im, xy, s in zip(t.point_ids, t.image_ids, t.xy, t.sigma)])
    if data["image_points"] is not None:
        t = data["image_points"]
        ctx.write_csv(IMAGE_POINTS_PX, ["point", "image", "col_px", "row_px", "sigma_px"],
                      [[p, im, float(xy[0]), float(xy[1]), float(s)]
                       for p, im, xy, s in zip(t.point_ids, t.image_ids, t.xy, t.sigma)])
    if data["fiducials"] is not None:
        t = data["fiducials"]
        ctx.write_csv(FIDUCIALS_MANUAL, ["image", "fiducial", "col_px", "row_px"],
                      [[im, f, float(xy[0]), float(xy[1])]
                       for im, f, xy in zip(t.image_ids, t.fiducial_ids, t.colrow_px)])
    bad_scans = {im: s["status"] for im, s in scans.items() if s["status"] != "ok"}
    return {
        "n_images": len(images), "n_scans": len(scans), "unreadable_scans": bad_scans,
        "n_pos": 0 if pos is None else len(pos.image_ids),
        "n_strips": len(set(strip_of.values())) if strip_of else 0,
        "strips": data["strip_report"],
        "geoid": conversion.geoid.description,
        "n_control": 0 if gcps is None else int((~gcps.is_check).sum()),
        "n_check": 0 if gcps is None else int(gcps.is_check.sum()),
        "n_geodetic": 0 if data.get("geodetic") is None else len(data["geodetic"].kinds),
        "n_film_observations": 0 if data["film_points"] is None else len(data["film_points"].point_ids),
        "n_image_observations_px": 0 if data["image_points"] is None else len(data["image_points"].point_ids),
        "frame": frame,
    }


# --------------------------------------------------------------------------------------------- loading


def read_csv(path: Path) -> list[dict]:
    """A CSV file as a list of dicts (strings); comment lines before the header ('# ...') are skipped."""
    with open(path, newline="") as f:
        return list(csv.DictReader(_after_comments(f)))


def _after_comments(lines):
    """The lines of a file from the first one that is not a '#' comment."""
    started = False
    for line in lines:
        if not started and line.startswith("#"):
            continue
        started = True
        yield line


@dataclass
class Normalized:
    """The import stage's outputs, loaded."""

    folder: Path
    frame: dict
    camera: Camera
    camera_info: dict
    images: list[dict]
    pos: list[dict] | None
    gcps: list[dict] | None
    film_points: list[dict] | None
    image_points_px: list[dict] | None
    fiducials_manual: list[dict] | None
    geodetic: list[dict] | None = None


def camera_from_json(d: dict) -> Camera:
    """Camera from the import stage's camera.json."""
    return Camera(name=d["name"], focal_mm=d["focal_mm"], pp_mm=tuple(d["pp_mm"]), radial_k=tuple(d["radial_k"]),
                  decentering_p=tuple(d["decentering_p"]), format_mm=tuple(d["format_mm"]),
                  fiducial_ids=tuple(d["fiducial_ids"]), fiducials_mm=np.array(d["fiducials_mm"], float).reshape(-1, 2),
                  pixel_pitch_um=d["pixel_pitch_um"], sensor_px=tuple(d["sensor_px"]) if d["sensor_px"] else None)


def load_normalized(folder: Path, project_dir: Path | None = None) -> Normalized:
    """Load the import stage's outputs from its folder; the scan and template paths are resolved against the
    project file's folder `project_dir` (left relative without it)."""
    folder = Path(folder)
    cam = json.loads((folder / CAMERA).read_text())
    if cam.get("template_path"):
        cam["template_path"] = _located(project_dir, cam["template_path"])
    images = read_csv(folder / IMAGES)
    for r in images:
        r["scan"] = _located(project_dir, r["scan"])

    def opt(name):
        p = folder / name
        return read_csv(p) if p.is_file() else None

    return Normalized(folder=folder, frame=json.loads((folder / FRAME).read_text()),
                      camera=camera_from_json(cam), camera_info=cam, images=images,
                      pos=opt(POS), gcps=opt(GCPS), film_points=opt(FILM_POINTS),
                      image_points_px=opt(IMAGE_POINTS_PX), fiducials_manual=opt(FIDUCIALS_MANUAL),
                      geodetic=opt(GEODETIC))


def load_geoid(norm: Normalized):
    """The geoid the import stage used (none, constant or its grid)."""
    from adjustment.frames import Geoid

    p = norm.folder / GEOID
    if p.is_file():
        z = np.load(p)
        return Geoid.from_grid(z["grid_m"], tuple(z["affine"]), str(z["name"]))
    g = norm.frame.get("geoid", "")
    if g.startswith("constant"):
        return Geoid.constant(float(g.split("=")[1].split()[0]))
    return Geoid.none()


def block_from_film_points(norm: Normalized, extra_observations: list[dict] | None = None,
                           film: bool = True) -> Block:
    """The adjustment's Block from film-mm observations (plus optional extra rows with the same columns)."""
    rows = (list(norm.film_points or []) if film else []) + list(extra_observations or [])
    image_ids = [r["image"] for r in norm.images]
    img_index = {im: i for i, im in enumerate(image_ids)}
    point_ids = list(dict.fromkeys([r["point"] for r in rows] + [g["id"] for g in (norm.gcps or [])]))
    pt_index = {p: i for i, p in enumerate(point_ids)}
    obs = ImageObservations(
        image_index=np.array([img_index[r["image"]] for r in rows], int),
        point_index=np.array([pt_index[r["point"]] for r in rows], int),
        xy_film_mm=np.array([[float(r["x_mm"]), float(r["y_mm"])] for r in rows], float).reshape(-1, 2),
        sigma_mm=np.array([float(r["sigma_mm"]) for r in rows], float))
    g = norm.gcps or []
    ground = GroundPoints(
        point_index=np.array([pt_index[r["id"]] for r in g], int),
        xyz_m=np.array([[float(r["x_m"]), float(r["y_m"]), float(r["z_m"])] for r in g], float).reshape(-1, 3),
        sigma_xyz_m=np.array([[float(r["sigma_x_m"]), float(r["sigma_y_m"]), float(r["sigma_z_m"])] for r in g],
                             float).reshape(-1, 3),
        is_check=np.array([r["role"] == "check" for r in g], bool))
    conv = AngleConvention(norm.frame.get("angles", "phi_omega_kappa"))
    pos = None
    if norm.pos:
        p = {r["image"]: r for r in norm.pos}
        with_pos = [i for i, im in enumerate(image_ids) if im in p]  # images without POS have no row
        rows_p = [p[image_ids[i]] for i in with_pos]
        f = lambda keys: np.array([[float(r[k]) for k in keys] for r in rows_p], float).reshape(-1, len(keys))  # noqa: E731
        pos = PosObservations(
            image_index=np.array(with_pos, int), time_s=f(["time_s"])[:, 0],
            strip=np.array([int(r["strip"]) for r in rows_p], int), antenna_xyz_m=f(["x_m", "y_m", "z_m"]),
            angles_rad=f(["phi_rad", "omega_rad", "kappa_rad"]),
            sigma_xyz_m=f(["sigma_x_m", "sigma_y_m", "sigma_z_m"]),
            sigma_angles_rad=f(["sigma_phi_rad", "sigma_omega_rad", "sigma_kappa_rad"]), convention=conv)
    geodetic = None
    if norm.geodetic:
        from adjustment.geodetic import GeodeticObservations

        # a point named in geodetic.csv but never measured stays out of the point list: its rows are skipped
        # (the adjustment reports the rows it used in the adjustment summary)
        use = [r for r in norm.geodetic if r["from"] in pt_index and r["to"] in pt_index]
        geodetic = GeodeticObservations(
            kind=np.array([r["kind"] for r in use], dtype=object),
            point_a=np.array([pt_index[r["from"]] for r in use], int),
            point_b=np.array([pt_index[r["to"]] for r in use], int),
            value_m=np.array([float(r["value_m"]) for r in use], float),
            sigma_m=np.array([float(r["sigma_m"]) for r in use], float))
    frame = None
    if norm.frame.get("kind") == "topocentric":
        from adjustment.frames import LocalFrame

        frame = LocalFrame.from_dict(norm.frame["local_frame"])
    return Block(camera=norm.camera, image_ids=image_ids, point_ids=point_ids, observations=obs, ground=ground,
                 pos=pos, convention=conv, geodetic=geodetic, frame=frame, meta={"frame": norm.frame})
