"""Writing the tie-point matches into a COLMAP database (pycolmap), so they can be inspected in COLMAP.

One SIMPLE_PINHOLE camera per scan (focal length in scan pixels, principal point at the scan centre), one
trivial rig and frame per image, keypoints, optional SIFT descriptors, the raw matches and the verified
two-view geometries. COLMAP puts the centre of the top-left pixel at (0.5, 0.5); our scan pixels put it at
(0, 0) (docs/formats.md), so 0.5 is added to every keypoint. F and H are estimated again from the inlier
keypoints in COLMAP's pixel convention (ours are in film mm).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError


class ColmapDatabaseError(InputError):
    """The arrays given cannot be written as a COLMAP database."""


def _geometry(kp_a: np.ndarray, kp_b: np.ndarray, kind: str):
    """(configuration, F, H) from inlier keypoints (k, 2) in COLMAP pixels, for a pycolmap TwoViewGeometry."""
    import pycolmap

    cfg = pycolmap.TwoViewGeometryConfiguration
    if len(kp_a) < 8:
        return cfg.DEGENERATE, None, None
    a, b = kp_a.astype(np.float64), kp_b.astype(np.float64)
    H, _ = cv2.findHomography(a, b, 0)
    F, _ = cv2.findFundamentalMat(a, b, cv2.FM_8POINT)
    if F is not None and F.shape != (3, 3):
        F = F[:3]
    if kind == "homography" and H is not None:
        return cfg.PLANAR, F, H
    if F is None:
        return cfg.DEGENERATE, None, H
    return cfg.UNCALIBRATED, F, H


def write_colmap_database(path: str | Path, image_names: Sequence[str], shapes_px: Sequence[tuple[int, int]],
                          keypoints_colrow_px: Sequence[np.ndarray], matches: Iterable, *,
                          focal_px: float | Sequence[float] | None = None,
                          descriptors: Sequence[np.ndarray] | None = None, overwrite: bool = True) -> dict:
    """Write a COLMAP database at path from per-image keypoints (n_i, 2) scan px and pairwise matches.

    `matches` are objects with image_a, image_b, idx_a, idx_b (and optionally geometry), e.g.
    matching.matchers.PairMatches; their matches are written both as raw and as verified (inlier) matches.
    Returns the counts written.
    """
    import pycolmap

    path = Path(path)
    n = len(image_names)
    if len(shapes_px) != n or len(keypoints_colrow_px) != n or (descriptors is not None and len(descriptors) != n):
        raise ColmapDatabaseError(f"{n} image names but {len(shapes_px)} shapes, {len(keypoints_colrow_px)} keypoint "
                                  "arrays" + ("" if descriptors is None else f", {len(descriptors)} descriptor arrays")
                                  + "; give one of each per image", path)
    if len(set(image_names)) != n:
        raise ColmapDatabaseError("image names are not unique; COLMAP identifies images by name", path)
    focal = np.broadcast_to(np.asarray(
        [1.2 * max(s) for s in shapes_px] if focal_px is None else focal_px, float), (n,))
    if path.exists():
        if not overwrite:
            raise ColmapDatabaseError("database exists; remove it or pass overwrite=True", path)
        path.unlink()
    path.parent.mkdir(parents=True, exist_ok=True)
    db = pycolmap.Database.open(str(path))
    ids = []
    kps = []
    try:
        for i, name in enumerate(image_names):
            rows, cols = int(shapes_px[i][0]), int(shapes_px[i][1])
            cam = pycolmap.Camera(model="SIMPLE_PINHOLE", width=cols, height=rows,
                                  params=[float(focal[i]), 0.5 * cols, 0.5 * rows])
            cam_id = db.write_camera(cam)
            cam.camera_id = cam_id
            rig = pycolmap.Rig()
            rig.add_ref_sensor(cam.sensor_id)
            rig_id = db.write_rig(rig)
            image = pycolmap.Image(name=str(name), camera_id=cam_id)
            image_id = db.write_image(image)
            image.image_id = image_id
            frame = pycolmap.Frame()
            frame.rig_id = rig_id
            frame.add_data_id(image.data_id)
            frame_id = db.write_frame(frame)
            image.frame_id = frame_id
            db.update_image(image)
            kp = np.asarray(keypoints_colrow_px[i], np.float64).reshape(-1, 2) + 0.5
            db.write_keypoints(image_id, kp.astype(np.float32))
            if descriptors is not None:
                d = np.ascontiguousarray(descriptors[i], np.uint8).reshape(len(kp), -1)
                db.write_descriptors(image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, d))
            ids.append(image_id)
            kps.append(kp)
        n_pairs = n_matches = 0
        for m in matches:
            a, b = int(m.image_a), int(m.image_b)
            if not (0 <= a < n and 0 <= b < n) or a == b:
                raise ColmapDatabaseError(f"matches of pair ({a}, {b}) name an image outside 0..{n - 1}", path)
            pm = np.column_stack([np.asarray(m.idx_a), np.asarray(m.idx_b)]).astype(np.uint32)
            if pm.size and (pm[:, 0].max() >= len(kps[a]) or pm[:, 1].max() >= len(kps[b])):
                raise ColmapDatabaseError(f"pair ({image_names[a]}, {image_names[b]}): match indices beyond the "
                                          "keypoints written", path)
            if len(pm) == 0:
                continue
            db.write_matches(ids[a], ids[b], pm)
            config, F, H = _geometry(kps[a][pm[:, 0]], kps[b][pm[:, 1]], getattr(m, "geometry", "fundamental"))
            tvg = pycolmap.TwoViewGeometry()
            tvg.config = config
            tvg.inlier_matches = pm
            if F is not None:
                tvg.F = F
            if H is not None:
                tvg.H = H
            db.write_two_view_geometry(ids[a], ids[b], tvg)
            n_pairs += 1
            n_matches += len(pm)
    finally:
        db.close()
    return {"n_images": n, "n_keypoints": int(sum(len(k) for k in kps)), "n_pairs": n_pairs,
            "n_matches": n_matches}
