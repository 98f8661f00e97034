"""COLMAP models (a `sparse/N` folder, binary or text, as pycolmap reads them) as a ForeignBlock.

COLMAP's conventions (colmap.github.io/format.html): pixel coordinates with the top-left pixel's *corner* at
(0, 0), so the first pixel's centre is (0.5, 0.5) (ours is (0, 0): 0.5 is subtracted); camera x right, y down,
z forward, and the pose ``cam_from_world`` (R_cw, t): x_cam = R_cw X + t, centre C = -R_cw^T t. Our camera
frame is x right, y up, z back: R_world_from_cam = R_cw^T diag(1, -1, -1).

The model's frame is COLMAP's: arbitrary unless it was georeferenced (model_aligner) or written by
`filmtri export --format colmap` (export_frame.json beside it says which frame, id_map.csv gives our ids).
"""

from __future__ import annotations

import csv
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np

from .errors import InputError
from .foreign import ForeignBlock, ForeignCamera, ForeignImage

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".tif", ".tiff", ".png")
FLIP = np.diag([1.0, -1.0, -1.0])


def image_id_of(name: str) -> str:
    """Our image id of a tool's image name: the file name without folders and an image extension."""
    stem = Path(name.replace("\\", "/")).name
    return Path(stem).stem if Path(stem).suffix.lower() in IMAGE_SUFFIXES else stem


def _distortion(cam) -> callable:
    """ideal px (ours) -> measured px (ours) of a pycolmap camera, or None for a pinhole."""
    name = cam.model.name
    if name in ("SIMPLE_PINHOLE", "PINHOLE"):
        return None
    fx, fy = float(cam.focal_length_x), float(cam.focal_length_y)
    cx, cy = float(cam.principal_point_x), float(cam.principal_point_y)

    def apply(ideal_px: np.ndarray) -> np.ndarray:
        q = np.asarray(ideal_px, float).reshape(-1, 2)
        n = np.column_stack([(q[:, 0] + 0.5 - cx) / fx, (q[:, 1] + 0.5 - cy) / fy, np.ones(len(q))])
        return np.asarray(cam.img_from_cam(n, check_cheirality=False), float) - 0.5

    return apply


def _point_names(folder: Path) -> dict[int, str]:
    """point3D_id -> our id from a filmtri export's id_map.csv (empty without one)."""
    path = folder / "id_map.csv"
    if not path.is_file():
        return {}
    out = {}
    with open(path, newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            if row.get("kind") == "point":
                out[int(row["number"])] = row["id"]
    return out


def read_colmap(folder: Path, crs: str | None = None) -> ForeignBlock:
    """A COLMAP model folder (cameras, images, points3D as .bin or .txt) as a ForeignBlock.

    Registered images only; every 2-D point linked to a 3-D point is an observation of that tie point.
    ``crs``: the CRS of the model's frame (a georeferenced model); a filmtri export's export_frame.json gives
    it for a model exported in the project CRS."""
    import pycolmap

    folder = Path(folder)
    if folder.is_file() and folder.suffix.lower() == ".db":
        return read_colmap_database(folder)
    if not folder.is_dir():
        raise InputError("not a folder: give the COLMAP model's folder (sparse/0, with cameras, images and "
                         "points3D .bin or .txt)", folder)
    have = {p.name for p in folder.iterdir()}
    if not any(f"images{s}" in have for s in (".bin", ".txt")):
        sub = sorted(p.name for p in folder.iterdir() if p.is_dir() and any(
            (p / f"images{s}").is_file() for s in (".bin", ".txt")))
        hint = f"; the models in it: {', '.join(sub)}" if sub else ""
        raise InputError(f"no COLMAP model here (images.bin or images.txt){hint}", folder)
    try:
        rec = pycolmap.Reconstruction(str(folder))
    except Exception as e:  # pycolmap raises plain RuntimeError / ValueError on bad files
        raise InputError(f"pycolmap cannot read the model ({' '.join(str(e).split())[:200]})", folder) from None
    notes = []
    frame = folder / "export_frame.json"
    if crs is None and frame.is_file():
        f = json.loads(frame.read_text())
        if f.get("export_frame") == "crs" and f.get("crs"):
            crs = str(f["crs"])
        else:
            notes.append("export_frame.json: the model is in a filmtri project's local frame, not a CRS")
    cameras = {}
    for cid, cam in rec.cameras.items():
        fx, fy = float(cam.focal_length_x), float(cam.focal_length_y)
        cameras[str(cid)] = ForeignCamera(
            id=str(cid), width_px=int(cam.width), height_px=int(cam.height), focal_px=0.5 * (fx + fy),
            pp_px=(float(cam.principal_point_x) - 0.5, float(cam.principal_point_y) - 0.5),
            model=cam.model.name, distortion=dict(zip(cam.params_info.split(", "), map(float, cam.params))),
            distortion_px=_distortion(cam))
    images, obs_i, obs_p, obs_xy = [], [], [], []
    point_index: dict[int, int] = {}
    names = _point_names(folder)
    n_unreg = 0
    for image_id in sorted(rec.images):
        im = rec.images[image_id]
        if not im.has_pose:
            n_unreg += 1
            continue
        pose = im.cam_from_world()
        R_cw = np.asarray(pose.rotation.matrix(), float)
        t = np.asarray(pose.translation, float)
        k = len(images)
        images.append(ForeignImage(name=image_id_of(im.name), camera_id=str(im.camera_id),
                                   center_m=-R_cw.T @ t, R_world_from_cam=R_cw.T @ FLIP))
        for p2 in im.points2D:
            if not p2.has_point3D():
                continue
            pid = int(p2.point3D_id)
            obs_i.append(k)
            obs_p.append(point_index.setdefault(pid, len(point_index)))
            obs_xy.append(np.asarray(p2.xy, float) - 0.5)
    if n_unreg:
        notes.append(f"{n_unreg} image(s) without a pose (not registered) left out")
    ids = sorted(point_index, key=point_index.get)
    xyz = np.array([rec.points3D[i].xyz for i in ids], float).reshape(-1, 3)
    point_names = [names.get(i, f"colmap_{i}") for i in ids]
    return ForeignBlock(tool="colmap", source=str(folder), cameras=cameras, images=images,
                        obs_image=np.asarray(obs_i, int), obs_point=np.asarray(obs_p, int),
                        obs_xy_px=np.asarray(obs_xy, float).reshape(-1, 2), points_xyz_m=xyz, crs=crs,
                        notes=notes, point_names=point_names)


def read_colmap_database(path: Path) -> ForeignBlock:
    """A COLMAP database (keypoints and verified matches, no poses) as a ForeignBlock: tie points from the
    two-view geometries' inlier matches joined into tracks (matching.tracks.build_tracks: a track that would hold
    two keypoints of one image is cut). Its images have no orientation (centres and rotations NaN): import it
    into a project of its scans (`--project`), whose POS gives the approximations."""
    from types import SimpleNamespace

    import pycolmap

    from matching.tracks import TrackError, build_tracks

    path = Path(path)
    # pycolmap opens a database read-write and rewrites it (its schema upgrade), even one that is only read:
    # it reads a private copy, so that a matching stage's matches.db stays the file its manifest names
    if not path.is_file():
        raise InputError("no such file; give the path of a COLMAP database (database.db)", path)
    scratch = tempfile.TemporaryDirectory(prefix="filmtri-colmap-db-")
    try:
        copy = Path(scratch.name) / "database.db"
        shutil.copyfile(path, copy)
        db = pycolmap.Database.open(str(copy))
        images = sorted(db.read_all_images(), key=lambda im: im.image_id)
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        keypoints = [np.asarray(db.read_keypoints(im.image_id), float)[:, :2] for im in images]
        pair_ids, geometries = db.read_two_view_geometries()
    except Exception as e:  # pycolmap raises RuntimeError on anything but a COLMAP database
        raise InputError(f"pycolmap cannot read the file as a COLMAP database ({' '.join(str(e).split())[:200]})",
                         path) from None
    finally:
        if "db" in locals():
            db.close()
        scratch.cleanup()
    index = {im.image_id: k for k, im in enumerate(images)}
    matches = []
    for pid, g in zip(pair_ids, geometries):
        a, b = pycolmap.pair_id_to_image_pair(int(pid))
        m = np.asarray(g.inlier_matches, np.int64).reshape(-1, 2)
        if len(m) and a in index and b in index:
            matches.append(SimpleNamespace(image_a=index[a], image_b=index[b], idx_a=m[:, 0], idx_b=m[:, 1], score=1.0))
    if not matches:
        raise InputError("the database has no verified matches (two_view_geometries): run COLMAP's matcher first",
                         path)
    try:
        tracks = build_tracks([len(k) for k in keypoints], matches)
    except TrackError as e:
        raise InputError(f"the database's matches do not form tracks: {e}", path) from None
    cameras = {}
    for cid, cam in cams.items():
        fx, fy = float(cam.focal_length_x), float(cam.focal_length_y)
        cameras[str(cid)] = ForeignCamera(
            id=str(cid), width_px=int(cam.width), height_px=int(cam.height), focal_px=0.5 * (fx + fy),
            pp_px=(float(cam.principal_point_x) - 0.5, float(cam.principal_point_y) - 0.5), model=cam.model.name,
            distortion=dict(zip(cam.params_info.split(", "), map(float, cam.params))), distortion_px=_distortion(cam))
    nan3 = np.full(3, np.nan)
    fimages = [ForeignImage(name=image_id_of(im.name), camera_id=str(im.camera_id), center_m=nan3.copy(),
                            R_world_from_cam=np.full((3, 3), np.nan)) for im in images]
    obs_i = np.asarray(tracks.obs_image, int)
    xy = np.array([keypoints[i][f] for i, f in zip(obs_i, np.asarray(tracks.obs_feature, int))], float) - 0.5
    return ForeignBlock(tool="colmap", source=str(path), cameras=cameras, images=fimages, obs_image=obs_i,
                        obs_point=np.asarray(tracks.obs_track, int), obs_xy_px=xy.reshape(-1, 2), crs=None,
                        notes=[f"a database: {tracks.n_tracks} tracks from {len(matches)} verified pairs, no poses"],
                        point_names=[f"colmap_db_{t}" for t in range(tracks.n_tracks)])
