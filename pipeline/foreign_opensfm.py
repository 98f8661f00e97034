"""OpenSfM / ODM reconstructions (`reconstruction.json`, and `tracks.csv` beside it for tie points) as a
ForeignBlock.

OpenSfM's conventions (opensfm.org/docs/geometry.html): image coordinates normalised by the larger image side
``s = max(width, height)``, origin at the image centre, x right, y down: ``x_n = (col + 0.5 - width / 2) / s``
with our pixel convention (the first pixel's centre at col 0); cameras `perspective` (focal, k1, k2: radial
``1 + k1 r^2 + k2 r^4`` on the ideal normalised x = X / Z) and `brown` (focal_x, focal_y, c_x, c_y, k1, k2,
k3, p1, p2: ``x_d = x radial + 2 p1 x y + p2 (r^2 + 2 x^2)``, ``y_d = y radial + p1 (r^2 + 2 y^2) + 2 p2 x y``);
a shot's pose is world -> camera (axis-angle ``rotation``, ``translation``) in the topocentric frame of
``reference_lla``, turned into the project CRS as `pipeline orthorectify` does (orthorectify.read_opensfm).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .errors import InputError
from .foreign import ForeignBlock, ForeignCamera, ForeignImage
from .foreign_colmap import image_id_of

CAMERA_KEYS = {"perspective": ("focal", "k1", "k2"),
               "brown": ("focal_x", "focal_y", "c_x", "c_y", "k1", "k2", "k3", "p1", "p2")}


def _camera(cid: str, c: dict, path: Path) -> ForeignCamera:
    kind = c.get("projection_type", "perspective")
    if kind not in CAMERA_KEYS:
        raise InputError(f"camera {cid!r}: projection_type {kind!r} is not a frame camera this import converts "
                         f"(known: {', '.join(CAMERA_KEYS)})", path)
    try:
        w, h = int(c["width"]), int(c["height"])
        v = {k: float(c.get(k, 0.0)) for k in CAMERA_KEYS[kind]}
        if kind == "perspective":
            v.update(focal_x=v["focal"], focal_y=v["focal"], c_x=0.0, c_y=0.0, k3=0.0, p1=0.0, p2=0.0)
    except (KeyError, TypeError, ValueError):
        raise InputError(f"camera {cid!r}: needs width, height and the {kind} parameters "
                         f"{', '.join(CAMERA_KEYS[kind])}", path) from None
    s = float(max(w, h))
    fx, fy = v["focal_x"] * s, v["focal_y"] * s
    cx, cy = v["c_x"] * s + 0.5 * w - 0.5, v["c_y"] * s + 0.5 * h - 0.5

    def distort(ideal_px: np.ndarray) -> np.ndarray:
        q = np.asarray(ideal_px, float).reshape(-1, 2)
        x, y = (q[:, 0] - cx) / fx, (q[:, 1] - cy) / fy
        r2 = x * x + y * y
        radial = 1 + v["k1"] * r2 + v["k2"] * r2**2 + v["k3"] * r2**3
        xd = x * radial + 2 * v["p1"] * x * y + v["p2"] * (r2 + 2 * x * x)
        yd = y * radial + v["p1"] * (r2 + 2 * y * y) + 2 * v["p2"] * x * y
        return np.column_stack([cx + fx * xd, cy + fy * yd])

    return ForeignCamera(id=cid, width_px=w, height_px=h, focal_px=0.5 * (fx + fy), pp_px=(cx, cy), model=kind,
                         distortion=v, distortion_px=distort)


def _tracks(path: Path, shots: dict, cameras: dict, points: set | None):
    """(image name, track id, x px, y px) rows of tracks.csv for the reconstruction's shots."""
    rows = []
    lines = path.read_text(encoding="utf-8").splitlines()
    for lineno, line in enumerate(lines, 1):
        if lineno == 1 and line.startswith("OPENSFM_TRACKS_VERSION"):
            continue
        if not line.strip():
            continue
        f = line.split("\t")
        if len(f) < 5:
            raise InputError("a tracks.csv row needs image, track_id, feature_id, x, y (tab-separated)", path, lineno)
        image, track = f[0], f[1]
        if image not in shots or (points is not None and track not in points):
            continue
        cam = cameras[shots[image]["camera"]]
        try:
            xn, yn = float(f[3]), float(f[4])
        except ValueError:
            raise InputError(f"x, y must be numbers, got {f[3]!r}, {f[4]!r}", path, lineno) from None
        s = float(max(cam.width_px, cam.height_px))
        rows.append((image, track, xn * s + 0.5 * cam.width_px - 0.5, yn * s + 0.5 * cam.height_px - 0.5))
    return rows


def read_opensfm_block(path: Path, crs: str | None) -> ForeignBlock:
    """reconstruction.json (its largest reconstruction) and tracks.csv beside it, oriented in the CRS ``crs``."""
    from .orthorectify import read_opensfm

    path = Path(path)
    if path.is_dir():
        path = path / "reconstruction.json"
    if not path.is_file():
        raise InputError("no reconstruction.json: give OpenSfM's reconstruction.json (ODM: opensfm/)", path)
    if crs is None:
        raise InputError("an OpenSfM reconstruction is in a topocentric frame of its reference_lla: give the CRS to "
                         "import it into (--crs EPSG:...)", path)
    data = json.loads(path.read_text(encoding="utf-8-sig"))
    recs = [r for r in (data if isinstance(data, list) else [data]) if isinstance(r, dict) and r.get("shots")]
    if not recs:
        raise InputError("no reconstruction with shots in the file", path)
    rec = max(recs, key=lambda r: len(r["shots"]))
    oriented = read_opensfm(path, crs)
    cameras = {cid: _camera(cid, c, path) for cid, c in rec.get("cameras", {}).items()}
    images, index = [], {}
    for name, shot in rec["shots"].items():
        if shot.get("camera") not in cameras:
            raise InputError(f"shot {name!r}: camera {shot.get('camera')!r} is not in 'cameras'", path)
        center, R = oriented[image_id_of(name)]
        index[name] = len(images)
        images.append(ForeignImage(name=image_id_of(name), camera_id=shot["camera"], center_m=center,
                                   R_world_from_cam=R))
    notes = []
    obs_i, obs_p, obs_xy, track_ids = [], [], [], {}
    tracks = path.parent / "tracks.csv"
    if tracks.is_file():
        points = set(rec.get("points", {})) or None
        for image, track, x, y in _tracks(tracks, rec["shots"], cameras, points):
            obs_i.append(index[image])
            obs_p.append(track_ids.setdefault(track, len(track_ids)))
            obs_xy.append((x, y))
    else:
        notes.append("no tracks.csv beside the reconstruction: cameras and orientations only, no tie points")
    return ForeignBlock(tool="opensfm", source=str(path), cameras=cameras, images=images,
                        obs_image=np.asarray(obs_i, int), obs_point=np.asarray(obs_p, int),
                        obs_xy_px=np.asarray(obs_xy, float).reshape(-1, 2), crs=crs, notes=notes,
                        point_names=[f"opensfm_{t}" for t in sorted(track_ids, key=track_ids.get)])
