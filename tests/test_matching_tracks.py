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


def test_plan_and_collect_tie_points():
    """References are the observations nearest the principal point; failed LSM observations are dropped,
    and a track left with one observation goes; film positions come from each image's transformation."""
    from matching.features import Features
    from matching.lsm import DIVERGED, OK, LsmResult
    from matching.tracks import collect_tie_points, plan_refinement

    def feats(xy, angle):
        xy = np.asarray(xy, float)
        return Features(image_id="", colrow_px=(xy - [-115.0, 115.0]) / [0.1, -0.1], xy_film_mm=xy,
                        size_px=np.full(len(xy), 4.0), angle_deg=np.full(len(xy), angle), response=np.ones(len(xy)),
                        descriptors=np.zeros((len(xy), 128), np.uint8), level=0, pixel_mm=0.1, shape_px=(2300, 2300))

    f = [feats([[-80.0, 0.0], [-70.0, 50.0]], 0.0), feats([[10.0, 5.0], [20.0, 55.0]], 90.0),
         feats([[90.0, 0.0], [100.0, 50.0]], 0.0)]
    matches = [_m(0, 1, [0, 1], [0, 1], [0.9, 0.9]), _m(1, 2, [0, 1], [0, 1], [0.8, 0.8])]
    tr = build_tracks([2, 2, 2], matches)
    plan = plan_refinement(tr, f)
    assert set(tr.obs_image[plan.reference_row].tolist()) == {1}  # image 1 is nearest the centre
    np.testing.assert_allclose(plan.affine_init[tr.obs_image == 0][0], [[0.0, 1.0], [-1.0, 0.0]], atol=1e-12)
    ids, at = plan.reference_positions(1)
    patches = {int(k): np.zeros((21, 21), np.float32) for k in ids}
    results = {}
    for i in (0, 2):
        jobs = plan.search_jobs(i, patches)
        k = len(jobs.obs_rows)
        status = np.full(k, OK)
        if i == 2:
            status[jobs.ref_patches.shape[0] - 1] = DIVERGED  # track 1 loses its image-2 observation
        results[i] = (jobs, LsmResult(colrow_px=jobs.colrow_init_px + 0.25, affine=jobs.affine_init,
                                      radiometry=np.zeros((k, 2)), sigma_px=np.array([0.02, 0.04])[:k],
                                      sigma_colrow_px=np.zeros((k, 2)), sigma0_dn=np.ones(k), correlation=np.ones(k),
                                      iterations=np.ones(k, int), status=status))
    M = np.array([[0.1, 0.0, -115.0], [0.0, -0.1, 115.0]])
    tie = collect_tie_points(plan, results, [M, M, M])
    assert tie.n_tracks == 2 and len(tie.obs_track) == 5
    assert tie.stats["lsm_rejected"] == {"did not converge": 1}
    moved = ~tie.is_reference
    np.testing.assert_allclose(tie.xy_film_mm[moved] - plan.xy_film_mm[np.flatnonzero(
        np.isin(np.arange(len(tr.obs_track)), np.r_[results[0][0].obs_rows, results[2][0].obs_rows[:1]]))],
        [[0.025, -0.025]] * int(moved.sum()), atol=1e-9)
    ref_sigma = tie.sigma_px[tie.is_reference]
    assert ref_sigma[0] == pytest.approx(0.02)  # median of 0.02 and 0.02 (images 0 and 2)
    np.testing.assert_allclose(tie.sigma_mm, tie.sigma_px * 0.1)


def test_verify_tie_points_drops_observations_off_the_epipolar_geometry():
    """Three views of random relief (0.3 px noise); a tenth of the image-1 observations slid 8 px across their
    epipolar lines (baseline along x: lines are rows) are dropped, the rest kept, one-ray tracks removed."""
    from matching.tracks import TiePoints, verify_tie_points

    rng = np.random.default_rng(3)
    n = 200
    X = np.column_stack([rng.uniform(-50, 50, n), rng.uniform(-50, 50, n), rng.uniform(90, 110, n)])

    def view(shift):
        q = X - shift
        return 1000.0 * q[:, :2] / q[:, 2:3] + 500.0 + rng.normal(0, 0.3, (n, 2))

    obs = [view(np.zeros(3)), view(np.array([20.0, 0, 0])), view(np.array([0, 20.0, 0]))]
    bad = rng.choice(n, n // 10, replace=False)
    obs[1][bad, 1] += 8.0
    colrow = np.stack(obs, axis=1).reshape(-1, 2)  # by track, then image 0 (reference), 1, 2
    track = np.repeat(np.arange(n), 3)
    image = np.tile([0, 1, 2], n)
    keep = ~(np.isin(track, bad[:5]) & (image == 2))  # five slid tracks have no image-2 observation
    m = int(keep.sum())
    tie = TiePoints(obs_track=track[keep], obs_image=image[keep], colrow_px=colrow[keep],
                    xy_film_mm=colrow[keep] * 0.01,
                    sigma_px=np.full(m, 0.1), sigma_mm=np.full(m, 0.001), correlation=np.ones(m),
                    is_reference=image[keep] == 0, n_tracks=n, stats={})
    out = verify_tie_points(tie, threshold_px=1.5)
    assert out.stats["n_epipolar_pairs"] == 2
    # the slid observations are gone, and the five tracks left with their reference alone
    assert out.n_tracks == n - 5 and out.is_reference.sum() == out.n_tracks
    assert int(np.sum(out.obs_image == 1)) == n - len(bad)
    assert int(np.sum(out.obs_image == 2)) >= 0.99 * (n - 5)  # 0.3 px noise: the good ones stay
    assert out.stats["n_epipolar_rejected"] == m - len(out.obs_track)
    np.testing.assert_array_equal(np.unique(out.obs_track), np.arange(out.n_tracks))
    with pytest.raises(TrackError):
        verify_tie_points(tie, threshold_px=0.0)


def test_verify_tie_points_keeps_near_planar_pairs_as_they_are():
    """Relief of 0.5 % of the distance (about 1 px of parallax): the fundamental matrix is ill-determined, so the
    pair is not judged (no good observation dropped) and the stats say so; with 20 % relief it is judged."""
    from matching.tracks import TiePoints, verify_tie_points

    for relief, planar in ((0.5, True), (20.0, False)):
        rng = np.random.default_rng(5)
        n = 200
        X = np.column_stack([rng.uniform(-50, 50, n), rng.uniform(-50, 50, n),
                             100.0 + rng.uniform(-relief / 2, relief / 2, n)])

        def view(shift):
            q = X - shift
            return 1000.0 * q[:, :2] / q[:, 2:3] + 500.0 + rng.normal(0, 0.3, (n, 2))

        colrow = np.stack([view(np.zeros(3)), view(np.array([20.0, 0, 0]))], axis=1).reshape(-1, 2)
        track, image = np.repeat(np.arange(n), 2), np.tile([0, 1], n)
        tie = TiePoints(obs_track=track, obs_image=image, colrow_px=colrow, xy_film_mm=colrow * 0.01,
                        sigma_px=np.full(2 * n, 0.1), sigma_mm=np.full(2 * n, 0.001), correlation=np.ones(2 * n),
                        is_reference=image == 0, n_tracks=n, stats={})
        out = verify_tie_points(tie, threshold_px=1.5)
        assert out.stats["n_epipolar_planar_pairs"] == int(planar)
        assert out.stats["n_epipolar_pairs"] == int(not planar)
        assert out.n_tracks >= 0.99 * n  # the good observations stay either way
