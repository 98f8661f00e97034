"""Tracks (union-find with conflicting tracks cut) and thinning over the Gruber regions, against known truth."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from matching.thinning import ThinningOptions, region_counts, region_index, thin_tracks
from matching.tracks import TrackError, Tracks, build_tracks, keypoint_affine


def _m(a, b, ia, ib, score):
    return SimpleNamespace(image_a=a, image_b=b, idx_a=np.array(ia), idx_b=np.array(ib), score=np.array(score))


def _track_sets(tr: Tracks) -> list[set]:
    return [set(zip(tr.obs_image[s:e].tolist(), tr.obs_feature[s:e].tolist()))
            for s, e in zip(tr.start[:-1], tr.start[1:])]


def test_union_find_and_conflict_cut():
    matches = [
        _m(0, 1, [5], [7], [0.9]), _m(1, 2, [7], [9], [0.8]),  # a clean 3-ray track
        _m(0, 1, [1], [2], [0.9]), _m(1, 2, [2], [3], [0.8]),  # 0:1 - 1:2 - 2:3 ...
        _m(2, 0, [3], [4], [0.2]),  # ... - 0:4: a second feature of image 0 joins through a weak match
        _m(2, 3, [3], [0], [0.7]),  # and the track continues into image 3
    ]
    tr = build_tracks([10, 10, 10, 10], matches)
    sets = _track_sets(tr)
    assert {(0, 5), (1, 7), (2, 9)} in sets
    assert {(0, 1), (1, 2), (2, 3), (3, 0)} in sets  # the weak match was cut, the rest kept
    assert all((0, 4) not in s for s in sets)  # the lone feature is no track
    assert tr.n_tracks == 2
    assert tr.stats["n_conflicting"] == 1 and tr.stats["n_matches_cut"] == 1
    for s in sets:
        images = [i for i, _ in s]
        assert len(images) == len(set(images))


def test_conflicts_in_a_random_block_are_resolved():
    """True tracks over 6 images plus wrong matches that join tracks: every output track is consistent
    and the true tracks that no wrong match touched come out whole."""
    rng = np.random.default_rng(4)
    n_img, n_pts = 6, 400
    feat = np.array([rng.permutation(n_pts) for _ in range(n_img)])  # feature row of point p in image i
    matches = []
    for a in range(n_img):
        for b in range(a + 1, min(a + 3, n_img)):
            matches.append(_m(a, b, feat[a], feat[b], rng.uniform(0.5, 1.0, n_pts)))
    wrong = rng.choice(n_pts, (40, 2), replace=False)  # point p in image 0 matched to point q in image 1
    matches.append(_m(0, 1, feat[0, wrong[:, 0]], feat[1, wrong[:, 1]], np.full(40, 0.1)))
    tr = build_tracks([n_pts] * n_img, matches)
    sets = _track_sets(tr)
    for s in sets:
        assert len({i for i, _ in s}) == len(s)
    touched = set(wrong.ravel().tolist())
    truth = [{(i, int(feat[i, p])) for i in range(n_img)} for p in range(n_pts) if p not in touched]
    got = {frozenset(s) for s in sets}
    assert all(frozenset(t) in got for t in truth)
    assert tr.stats["n_conflicting"] > 0 and tr.stats["n_matches_cut"] >= 40


def test_build_tracks_rejects_bad_rows():
    with pytest.raises(TrackError, match="beyond"):
        build_tracks([3, 3], [_m(0, 1, [0, 5], [1, 2], [1.0, 1.0])])


def test_region_index_gruber_positions():
    fmt = (230.0, 230.0)
    xy = np.array([[-100, 100], [0, 100], [100, 100], [-100, 0], [0, 0], [100, 0], [-100, -100], [0, -100],
                   [100, -100], [500, 500]], float)
    np.testing.assert_array_equal(region_index(xy, fmt), [0, 1, 2, 3, 4, 5, 6, 7, 8, 2])


def _random_tracks(rng, n_img=5, n_tracks=3000):
    """Tracks over consecutive images with random film positions; returns tracks and xy per observation."""
    first = rng.integers(0, n_img - 1, n_tracks)
    rays = np.minimum(rng.integers(2, 5, n_tracks), n_img - first)
    obs_track = np.repeat(np.arange(n_tracks), rays)
    obs_image = np.concatenate([np.arange(f, f + r) for f, r in zip(first, rays)])
    xy = rng.uniform(-110, 110, (len(obs_track), 2))
    # leave region 0 (top-left) of image 2 almost empty: only one 2-ray candidate there
    reg = region_index(xy, (230.0, 230.0))
    xy[(obs_image == 2) & (reg == 0)] = [0.0, 0.0]
    tr = Tracks(obs_track=obs_track, obs_image=obs_image, obs_feature=np.arange(len(obs_track)),
                start=np.r_[0, np.cumsum(rays)], score=rng.uniform(0, 1, n_tracks))
    return tr, xy


def test_thinning_keeps_every_gruber_region_and_prefers_rays():
    rng = np.random.default_rng(2)
    tr, xy = _random_tracks(rng)
    lone = np.flatnonzero(tr.obs_image == 2)[0]  # one observation of image 2 moved into its top-left region
    xy[lone] = [-100.0, 100.0]
    opts = ThinningOptions(grid=(3, 3), per_region=5)
    keep = thin_tracks(tr, xy, (230.0, 230.0), opts)
    reg = region_index(xy, (230.0, 230.0))
    before = region_counts(tr.obs_image, reg, 5, 9)
    kept_rows = keep[tr.obs_track]
    after = region_counts(tr.obs_image[kept_rows], reg[kept_rows], 5, 9)
    assert np.all((before > 0) <= (after > 0)), "a Gruber region with candidates lost all its points"
    assert after[2, 0] >= 1
    assert keep.sum() < 0.1 * tr.n_tracks
    # every kept track was needed by a region (greedy cap), and 4-ray tracks are preferred
    rays = tr.n_images
    assert rays[keep].mean() > rays.mean() + 0.5
    # finer grids nest the Gruber positions: a 6 x 6 grid also keeps every non-empty 3 x 3 region
    keep6 = thin_tracks(tr, xy, (230.0, 230.0), ThinningOptions(grid=(6, 6), per_region=1))
    k6 = keep6[tr.obs_track]
    after6 = region_counts(tr.obs_image[k6], reg[k6], 5, 9)
    assert np.all((before > 0) <= (after6 > 0))


def test_thinning_order_rays_then_score():
    # one region, three candidate tracks in images 0, 1: (2 rays, score .9), (3 rays, .1), (3 rays, .5)
    tr = Tracks(obs_track=np.array([0, 0, 1, 1, 1, 2, 2, 2]), obs_image=np.array([0, 1, 0, 1, 2, 0, 1, 2]),
                obs_feature=np.arange(8), start=np.array([0, 2, 5, 8]), score=np.array([0.9, 0.1, 0.5]))
    xy = np.zeros((8, 2))
    keep = thin_tracks(tr, xy, (230.0, 230.0), ThinningOptions(grid=(3, 3), per_region=1))
    np.testing.assert_array_equal(keep, [False, False, True])


def test_keypoint_affine_rotation_and_scale():
    A = keypoint_affine(4.0, 10.0, 8.0, 100.0)
    np.testing.assert_allclose(A, 2.0 * np.array([[0.0, -1.0], [1.0, 0.0]]), atol=1e-12)


def test_two_ray_tracks_are_capped_per_region():
    # one region of images 0 and 1: five 2-ray candidates and one 3-ray candidate
    obs_track = np.r_[np.repeat(np.arange(5), 2), [5, 5, 5]]
    obs_image = np.r_[np.tile([0, 1], 5), [0, 1, 2]]
    tr = Tracks(obs_track=obs_track, obs_image=obs_image, obs_feature=np.arange(13),
                start=np.r_[0, 2, 4, 6, 8, 10, 13], score=np.linspace(1.0, 0.5, 6))
    keep = thin_tracks(tr, np.zeros((13, 2)), (230.0, 230.0),
                       ThinningOptions(grid=(3, 3), per_region=4, per_region_two_rays=2))
    # the 3-ray track first, then 2-ray tracks only while the region holds fewer than 2 points
    np.testing.assert_array_equal(keep, [True, False, False, False, False, True])
