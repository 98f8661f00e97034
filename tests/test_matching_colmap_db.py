"""The COLMAP database written from arrays opens with pycolmap and holds what was written."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pycolmap
import pytest

from pipeline.colmap_db import ColmapDatabaseError, write_colmap_database


def _scene(rng):
    """Three images related by known homographies; keypoints (scan px) and matches of every pair."""
    n_pts = 120
    base = rng.uniform(50, 950, (n_pts, 2))
    Hs = [np.eye(3), np.array([[1.0, 0.02, -30], [-0.02, 1.0, 12], [0, 0, 1]]),
          np.array([[0.98, -0.05, 40], [0.05, 0.98, -20], [1e-5, 0, 1]])]
    kps, order = [], []
    for H in Hs:
        q = np.c_[base, np.ones(n_pts)] @ H.T
        perm = rng.permutation(n_pts)
        kps.append(np.vstack([(q[:, :2] / q[:, 2:])[perm], rng.uniform(0, 1000, (30, 2))]))  # plus unmatched
        order.append(np.argsort(perm))  # row of point p in this image
    matches = [SimpleNamespace(image_a=a, image_b=b, idx_a=order[a][:k], idx_b=order[b][:k], geometry=g)
               for a, b, k, g in ((0, 1, 100, "homography"), (1, 2, 80, "fundamental"), (2, 0, 60, "homography"))]
    return kps, matches


def test_database_counts_and_contents(tmp_path):
    rng = np.random.default_rng(0)
    kps, matches = _scene(rng)
    desc = [rng.integers(0, 256, (len(k), 128)).astype(np.uint8) for k in kps]
    names = ["s01_0000.tif", "s01_0001.tif", "s02_0002.tif"]
    path = tmp_path / "db" / "matches.db"
    counts = write_colmap_database(path, names, [(1000, 1000)] * 3, kps, matches, focal_px=1500.0, descriptors=desc)
    assert counts == {"n_images": 3, "n_keypoints": 450, "n_pairs": 3, "n_matches": 240}
    db = pycolmap.Database.open(str(path))
    try:
        assert db.num_images() == 3 and db.num_cameras() == 3 and db.num_frames() == 3 and db.num_rigs() == 3
        assert db.num_keypoints() == 450 and db.num_descriptors() == 450
        assert db.num_matched_image_pairs() == 3 and db.num_verified_image_pairs() == 3
        assert db.num_matches() == 240 and db.num_inlier_matches() == 240
        img = db.read_image_with_name("s01_0001.tif")
        # COLMAP's pixel centre convention: ours + 0.5
        np.testing.assert_allclose(db.read_keypoints(img.image_id)[:, :2], kps[1] + 0.5, atol=1e-4)
        # matches come back with the image order of the pair id
        i0, i1 = db.read_image_with_name(names[0]).image_id, db.read_image_with_name(names[2]).image_id
        m = db.read_matches(i0, i1)
        np.testing.assert_array_equal(np.sort(m[:, 0]), np.sort(matches[2].idx_b))
        tvg = db.read_two_view_geometry(i0, i1)
        assert tvg.config == pycolmap.TwoViewGeometryConfiguration.PLANAR
        # the stored homography maps COLMAP keypoints of image 1 onto image 3
        a = db.read_keypoints(i0)[m[:, 0], :2].astype(float)
        b = db.read_keypoints(i1)[m[:, 1], :2].astype(float)
        q = cv2.perspectiveTransform(a[None], tvg.H)[0]
        assert np.abs(q - b).max() < 1e-3
        tvg01 = db.read_two_view_geometry(db.read_image_with_name(names[1]).image_id,
                                          db.read_image_with_name(names[2]).image_id)
        assert tvg01.config == pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
    finally:
        db.close()


def test_database_rejects_inconsistent_inputs(tmp_path):
    rng = np.random.default_rng(1)
    kps, matches = _scene(rng)
    with pytest.raises(ColmapDatabaseError, match="one of each per image"):
        write_colmap_database(tmp_path / "a.db", ["a", "b"], [(1000, 1000)] * 3, kps, matches)
    with pytest.raises(ColmapDatabaseError, match="not unique"):
        write_colmap_database(tmp_path / "b.db", ["a", "a", "b"], [(1000, 1000)] * 3, kps, matches)
    bad = [SimpleNamespace(image_a=0, image_b=1, idx_a=np.array([0, 999]), idx_b=np.array([0, 1]))]
    with pytest.raises(ColmapDatabaseError, match="beyond the keypoints"):
        write_colmap_database(tmp_path / "c.db", ["a", "b", "c"], [(1000, 1000)] * 3, kps, bad)
