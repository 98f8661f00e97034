"""SIFT in tiles on a pyramid level, masked in film mm, and pair matching, against known geometric truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from adjustment.camera import Camera
from matching.features import (FeatureError, FeatureOptions, FilmMask, PixelFilm, extract_features,
                               level_shape)
from matching.matchers import (MatchOptions, PairPrediction, match_pair, predict_segments, segment_distance,
                               tolerance_from_pos)
from matching.tracks import keypoint_affine
from conftest import array_reader as _reader

N = 1024  # scan size (px) of the synthetic pair
PIXEL_MM = 0.2


def _texture(n=N, seed=1):
    """Multi-scale random texture with film-like low contrast, uint8."""
    rng = np.random.default_rng(seed)
    img = np.zeros((n, n), np.float32)
    for s, a in [(48, 30), (12, 25), (3, 20), (1.2, 10)]:
        k = int(n / s) + 2
        img += cv2.resize(rng.standard_normal((k, k)).astype(np.float32) * a, (n, n), interpolation=cv2.INTER_CUBIC)
    return np.clip(128 + 0.6 * img, 0, 255).astype(np.uint8)




def _film_matrix(angle_deg=0.3):
    """2 x 3 pixel -> film: 0.2 mm pixels, rows down / y up, a small scan rotation, centred."""
    a = np.radians(angle_deg)
    lin = PIXEL_MM * np.array([[np.cos(a), np.sin(a)], [np.sin(a), -np.cos(a)]])
    c = np.array([(N - 1) / 2, (N - 1) / 2])
    return np.column_stack([lin, -lin @ c])


FIDS = np.array([[-95.0, 95.0], [95.0, 95.0], [95.0, -95.0], [-95.0, -95.0]])
MASK = FilmMask(half_size_mm=(98.0, 98.0), fiducials_mm=FIDS, fiducial_radius_mm=8.0,
                exclude_rects_mm=((-98.0, -30.0, -80.0, 30.0),))  # a data strip at the left edge
H_TRUE = np.array([[0.985, 0.14, -60.0], [-0.13, 0.99, 90.0], [1.5e-5, -1.0e-5, 1.0]])


@pytest.fixture(scope="module")
def pair():
    a = _texture()
    b = cv2.warpPerspective(a, H_TRUE, (N, N), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP)
    # WARP_INVERSE_MAP: b(x) = a(H x), so a point p of a lands at H^-1 p in b
    return a, b, np.linalg.inv(H_TRUE)


@pytest.fixture(scope="module")
def features(pair):
    a, b, _ = pair
    opt = FeatureOptions(level=0, tile_px=512, max_features=3000)
    m = _film_matrix()
    return (extract_features(_reader(a), a.shape, m, MASK, opt, "a"),
            extract_features(_reader(b), b.shape, m, MASK, opt, "b"))


def _apply(H, p):
    q = np.c_[p, np.ones(len(p))] @ H.T
    return q[:, :2] / q[:, 2:]


def test_mask_and_tiles(features):
    fa, _ = features
    assert 1500 <= len(fa) <= 3000
    assert MASK.contains(fa.xy_film_mm).all()
    np.testing.assert_allclose(fa.xy_film_mm, PixelFilm(_film_matrix()).film_from_pixel(fa.colrow_px))
    # nothing within the fiducial discs nor in the data strip, and features right up to them
    d_fid = np.min(np.linalg.norm(fa.xy_film_mm[:, None] - FIDS[None], axis=2), axis=1)
    assert d_fid.min() > 8.0 and d_fid.min() < 11.0
    in_strip = (fa.xy_film_mm[:, 0] < -80) & (np.abs(fa.xy_film_mm[:, 1]) < 30)
    assert not in_strip.any()
    # 4 tile cores of 512 px: every tile has features, and the seams are not empty
    tile = (fa.colrow_px // 512).astype(int)
    counts = np.bincount(tile[:, 1] * 2 + tile[:, 0], minlength=4)
    assert counts.min() > 0.5 * counts.mean()
    seam = np.abs(fa.colrow_px - 511.5) < 8
    assert seam[:, 0].mean() > 0.5 * 16 / N and seam[:, 1].mean() > 0.5 * 16 / N
    assert fa.stats["n_tiles"] == 4


def test_matches_agree_with_the_homography(pair, features):
    _, _, H_ab = pair
    fa, fb = features
    m = match_pair(fa, fb, MatchOptions(ransac_threshold_px=0.8))
    assert len(m) >= 400
    err = np.linalg.norm(_apply(H_ab, fa.colrow_px[m.idx_a]) - fb.colrow_px[m.idx_b], axis=1)
    assert err.max() < 1.0
    assert np.median(err) < 0.3
    assert m.geometry == "homography"  # a plane: the homography explains as many as F
    # keypoint scale and orientation give the local affine for LSM (sign convention of OpenCV's angle)
    A = keypoint_affine(fa.size_px[m.idx_a], fa.angle_deg[m.idx_a], fb.size_px[m.idx_b], fb.angle_deg[m.idx_b])
    angle = np.degrees(np.arctan2(A[:, 1, 0], A[:, 0, 0]))
    true_angle = np.degrees(np.arctan2(H_ab[1, 0], H_ab[0, 0]))
    assert np.median(angle) == pytest.approx(true_angle, abs=2.0)


def test_positions_at_pyramid_levels_are_full_resolution_pixels():
    """Gaussian blobs at known sub-pixel centres are found there at every level (level px -> full px)."""
    n = 1024
    cc, rr = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    rng = np.random.default_rng(5)
    centres = np.array([[x, y] for y in range(96, n - 64, 128) for x in range(96, n - 64, 128)], float)
    centres += rng.uniform(-0.5, 0.5, centres.shape)
    img = np.full((n, n), 60.0)
    for c in centres:
        img += 150.0 * np.exp(-((cc - c[0]) ** 2 + (rr - c[1]) ** 2) / (2 * 10.0**2))
    img = img.astype(np.uint8)
    lin = np.array([[0.2, 0.0, -102.3], [0.0, -0.2, 102.3]])
    for level in (0, 1, 2):
        f = extract_features(_reader(img), img.shape, lin, FilmMask(half_size_mm=(110.0, 110.0)),
                             FeatureOptions(level=level, tile_px=256, max_features=500))
        d = np.linalg.norm(f.colrow_px[:, None] - centres[None], axis=2)
        nearest = d.min(axis=0)
        assert np.median(nearest) < 0.15 * 2**level, f"level {level}: blob centres off by {np.median(nearest)}"


def test_sixteen_bit_scans_and_transforms():
    a16 = _texture(512).astype(np.uint16) * 64
    m = np.array([[0.2, 0.0, -51.1], [0.0, -0.2, 51.1]])
    mask = FilmMask(half_size_mm=(50.0, 50.0))
    f16 = extract_features(_reader(a16), a16.shape, m, mask, FeatureOptions(level=1, tile_px=128,
                                                                            intensity_range=(0, 255 * 64)))
    f8 = extract_features(_reader((a16 // 64).astype(np.uint8)), a16.shape, m, mask,
                          FeatureOptions(level=1, tile_px=128))
    assert len(f8) > 50 and len(f16) == pytest.approx(len(f8), rel=0.1)  # 16-bit averaging rounds differently
    d = np.linalg.norm(f16.colrow_px[:, None] - f8.colrow_px[None], axis=2).min(axis=1)
    assert np.mean(d < 0.1) > 0.6  # the same keypoints, up to those at the noise level
    # a callable transform (no inverse given): the Newton inverse round-trips
    pf = PixelFilm(lambda cr: cr @ m[:, :2].T + m[:, 2] + 1e-6 * cr**2)
    cr = np.array([[10.0, 20.0], [400.0, 300.0]])
    np.testing.assert_allclose(pf.pixel_from_film(pf.film_from_pixel(cr)), cr, atol=1e-8)
    with pytest.raises(FeatureError, match="no scan pixel"):
        extract_features(_reader(a16), a16.shape, m, FilmMask(half_size_mm=(1.0, 1.0),
                                                              exclude_rects_mm=((-2, -2, 2, 2),)))
    with pytest.raises(FeatureError, match="multiple of 16"):
        FeatureOptions(tile_px=1000)
    assert level_shape((11000, 10001), 2) == (2750, 2501)


def test_prediction_segment_contains_the_true_point():
    """A point at Z between z_min and z_max projects onto the predicted segment (exact EO)."""
    cam = Camera(focal_mm=153.0, format_mm=(230.0, 230.0))
    from adjustment.camera import project
    from adjustment.rotation import rotation_from_angles

    Ra = rotation_from_angles(0.01, -0.02, 0.05)
    Rb = rotation_from_angles(-0.015, 0.01, 0.03)
    ca, cb = np.array([0.0, 0.0, 1000.0]), np.array([380.0, 20.0, 1005.0])
    rng = np.random.default_rng(0)
    ground = np.column_stack([rng.uniform(100, 300, 50), rng.uniform(-200, 200, 50), rng.uniform(-30, 30, 50)])
    xa, xb = project(ground, ca, Ra, cam), project(ground, cb, Rb, cam)
    pred = PairPrediction(camera=cam, center_a_m=ca, R_a=Ra, center_b_m=cb, R_b=Rb, z_min_m=-30.0, z_max_m=30.0,
                          tolerance_mm=0.1)
    s0, s1 = predict_segments(pred, xa)
    assert segment_distance(xb, s0, s1).max() < 1e-6
    # the segment is long where the relief parallax is (x-parallax ~ base * f * dz / H^2)
    assert np.median(np.linalg.norm(s1 - s0, axis=1)) == pytest.approx(380 * 153 * 60 / 1000**2, rel=0.2)
    tol = tolerance_from_pos(cam, 1000.0, 0.05, np.radians(0.005))
    assert 0.03 < tol < 0.15  # 3 sigma of two images: mostly the attitude, ~13 um x 2.1 at the corner


def test_corrected_segment_distance_catches_matches_outside_the_height_range():
    """Predictions wrong by a similarity (EO errors) are corrected; a match slid along its epipolar line
    beyond the height range stands out, one within it does not. The along-line part of a rotation error is
    confounded with a tilt of the terrain: the height range carries a margin for it (here 15 % each side)."""
    from matching.matchers import corrected_segment_distance

    rng = np.random.default_rng(3)
    s0 = rng.uniform(-100, 100, (200, 2))
    s1 = s0 + [6.0, 0.3]  # z_min -> z_max: 6 mm of x-parallax
    t = rng.uniform(0.15, 0.85, 200)  # the terrain's heights, inside the range with its margin
    a = np.radians(0.25)  # a boresight kappa error
    S = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) * 1.004
    true = (s0 + t[:, None] * (s1 - s0)) @ S.T + [1.5, -0.8]  # the prediction is off by 1.7 mm
    obs = true + rng.normal(0, 0.005, true.shape)
    obs[:5] += [9.0, 0.0]  # slid along the epipolar line, 9 mm: far outside the height range
    obs[5:10] -= (s1 - s0)[5:10] * (t[5:10, None] - 0.5)  # slid within the range: a different height
    d, T = corrected_segment_distance(s0, s1, obs)
    assert (d[:5] > 2.0).all()
    assert d[5:].max() < 0.03
    assert segment_distance(obs[10:], s0[10:], s1[10:]).max() > 0.5  # uncorrected, they are off
