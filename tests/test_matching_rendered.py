"""End to end on rendered, scanned images (sample_data.render) with known truth: pairs from the POS, tiled
SIFT, guided matching, tracks, thinning, LSM; the film-mm tie points must agree with the true projections of
their points triangulated with the true EO, and cover every Gruber region that overlaps a neighbour."""

from __future__ import annotations

import numpy as np
import pytest

from adjustment.camera import project, ray_from_film
from adjustment.rotation import rotation_from_angles
from matching.features import FeatureOptions, FilmMask, extract_features
from matching.lsm import LsmOptions, reference_patches, refine_points
from matching.matchers import MatchOptions, PairPrediction, match_pair, tolerance_from_pos
from matching.pairs import select_pairs
from matching.thinning import ThinningOptions, region_index
from matching.tracks import assemble_tracks, collect_tie_points, image_statistics, plan_refinement
from pipeline.colmap_db import write_colmap_database
from sample_data.block import BlockParams, simulate_block
from sample_data.generate import ground_extent_m
from sample_data.render import FilmStyle, ScanParams, ground_from_film, render_scan, scan_geometry
from sample_data.texture import TextureParams, make_texture
from conftest import array_reader as _reader

PIXEL_UM = 110.0
PARAMS = BlockParams(seed=2, n_strips=2, images_per_strip=3, photo_scale=6000.0, forward_overlap=0.6,
                     side_overlap=0.3, n_check=4, points_per_footprint=4)




@pytest.fixture(scope="module")
def run():
    """The whole tie-point transfer on a 2 x 3 rendered block, as the pipeline stage runs it."""
    p = PARAMS
    sim = simulate_block(p)
    cam = sim.block.camera
    sp = ScanParams(pixel_um=PIXEL_UM)
    texture = make_texture(ground_extent_m(sim), PIXEL_UM * 1e-6 * p.photo_scale, TextureParams())
    rng = np.random.default_rng(0)
    n = len(sim.block.image_ids)
    # the second strip flies the other way; image 4 is also scanned turned by 180 deg
    geos = [scan_geometry(sim.block.image_ids[i], rng, sp, rotation_deg=180 if i == 4 else 0) for i in range(n)]
    scans = [render_scan(sim, i, texture, geos[i], rng, params=sp) for i in range(n)]
    readers = [_reader(s) for s in scans]
    film_from_pixel = [g.film_from_pixel for g in geos]  # the exact scan affine (what interior.py estimates)

    pos = sim.block.pos  # POS with lever arm, boresight, shifts and drifts uncorrected
    R_pos = rotation_from_angles(*pos.angles_rad.T)
    pairs = select_pairs(n, centers_m=pos.antenna_xyz_m, R=R_pos, camera=cam, z_m=p.terrain_mean_m)

    style = FilmStyle()
    strip = (style.data_strip_x_mm[0], style.data_strip_y_mm[0], style.data_strip_x_mm[1], style.data_strip_y_mm[1])
    mask = FilmMask.from_camera(cam, margin_mm=3.0, fiducial_radius_mm=4.0, exclude_rects_mm=(strip,))
    fopt = FeatureOptions(level=1, tile_px=640, max_features=5000)
    feats = [extract_features(readers[i], scans[i].shape, film_from_pixel[i], mask, fopt, sim.block.image_ids[i])
             for i in range(n)]

    flying_height = p.focal_mm * 1e-3 * p.photo_scale
    tol = tolerance_from_pos(cam, flying_height, p.gnss_sigma_m, np.radians(p.imu_sigma_deg),
                             unmodelled_m=float(np.linalg.norm(p.lever_arm_m)), unmodelled_rad=np.radians(0.3))
    half_relief = 0.5 * p.terrain_relief_m + 10.0
    matches = []
    for a, b in pairs.pairs:
        pred = PairPrediction(camera=cam, center_a_m=pos.antenna_xyz_m[a], R_a=R_pos[a],
                              center_b_m=pos.antenna_xyz_m[b], R_b=R_pos[b], z_min_m=p.terrain_mean_m - half_relief,
                              z_max_m=p.terrain_mean_m + half_relief, tolerance_mm=tol)
        matches.append(match_pair(feats[a], feats[b], MatchOptions(), pred, int(a), int(b)))

    tracks = assemble_tracks(feats, matches, cam.format_mm, ThinningOptions(grid=(5, 5), per_region=4))
    plan = plan_refinement(tracks, feats)
    lopt = LsmOptions(half_window_px=10)
    patches = {}
    for i in range(n):  # per image (a process pool in the pipeline): reference patches ...
        ids, at = plan.reference_positions(i)
        patches.update({int(k): v for k, v in zip(ids, reference_patches(readers[i], at, lopt))})
    results = {}
    for i in range(n):  # ... then LSM of every other observation against its reference
        jobs = plan.search_jobs(i, patches)
        results[i] = (jobs, refine_points(readers[i], jobs.ref_patches, jobs.colrow_init_px, jobs.affine_init,
                                          lopt, shape_px=scans[i].shape))
    tie = collect_tie_points(plan, results, film_from_pixel)
    return dict(sim=sim, cam=cam, pairs=pairs, feats=feats, matches=matches, tracks=tracks, plan=plan, tie=tie,
                scans=scans)


def _truth_residuals_px(sim, cam, obs_track, obs_image, xy_film_mm):
    """Film residuals (m, 2) in scan px: observation minus the true projection of the point triangulated
    from its observations with the true EO."""
    C = sim.truth.centers_m
    R = rotation_from_angles(*sim.truth.angles_rad.T)
    d = ray_from_film(xy_film_mm, R[obs_image], cam)
    P = np.eye(3) - d[:, :, None] * d[:, None, :]  # projectors orthogonal to each ray
    nt = int(obs_track.max()) + 1
    A = np.zeros((nt, 3, 3))
    b = np.zeros((nt, 3))
    np.add.at(A, obs_track, P)
    np.add.at(b, obs_track, np.einsum("nij,nj->ni", P, C[obs_image]))
    X = np.linalg.solve(A, b[..., None])[..., 0]
    return (xy_film_mm - project(X[obs_track], C[obs_image], R[obs_image], cam)) / (PIXEL_UM * 1e-3)


@pytest.mark.slow
def test_pairs_and_matches(run):
    pairs = run["pairs"]
    assert pairs.method == "pos_footprints"
    got = {tuple(p) for p in pairs.pairs.tolist()}
    assert {(0, 1), (1, 2), (0, 2), (3, 4), (4, 5), (3, 5)} <= got  # along both strips, incl. the triple overlap
    assert {(1, 4), (0, 5), (2, 3)} <= got  # across the strips (the second strip flies back)
    for m in run["matches"]:
        assert len(m) >= 100, f"pair {m.image_a}-{m.image_b}: only {len(m)} matches ({m.stats})"
        assert m.stats["guided"]


@pytest.mark.slow
def test_tie_points_agree_with_the_truth(run):
    tie, plan = run["tie"], run["plan"]
    e = np.linalg.norm(_truth_residuals_px(run["sim"], run["cam"], tie.obs_track, tie.obs_image, tie.xy_film_mm),
                       axis=1)
    assert np.median(e) < 0.1
    assert np.sqrt(np.mean(e**2)) < 0.15
    assert e.max() < 0.6, "a blunder among the tie points"
    # LSM at full resolution is much better than the level-1 keypoints it started from
    t = plan.tracks
    e0 = np.linalg.norm(_truth_residuals_px(run["sim"], run["cam"], t.obs_track, t.obs_image, plan.xy_film_mm),
                        axis=1)
    assert np.sqrt(np.mean(e**2)) < 0.5 * np.sqrt(np.mean(e0**2))
    # the LSM sigma is of the order of the error (the reference's own error is not in it)
    s = tie.sigma_px[~tie.is_reference]
    assert 0.002 < np.median(s) < 0.1
    assert tie.stats["n_lsm_rejected"] <= 0.02 * len(tie.obs_track)


def test_every_overlapping_gruber_region_has_tie_points(run):
    sim, cam, tie = run["sim"], run["cam"], run["tie"]
    n = len(sim.block.image_ids)
    R = rotation_from_angles(*sim.truth.angles_rad.T)
    counts = image_statistics(tie, n, cam.format_mm)["points_per_region"]
    g = np.linspace(-1.0, 1.0, 5)
    gx, gy = np.meshgrid(g, g)
    for i in range(n):
        for region in range(9):
            cx, cy = (region % 3 - 1) * 230.0 / 3, (1 - region // 3) * 230.0 / 3
            samples = np.column_stack([cx + gx.ravel() * 30.0, cy + gy.ravel() * 30.0])
            ground = ground_from_film(samples, sim.truth.centers_m[i], R[i], cam, sim.terrain)
            seen = np.zeros(len(samples), bool)
            for j in range(n):
                if j != i:
                    xy = project(ground, sim.truth.centers_m[j], R[j], cam)
                    seen |= np.all(np.abs(xy) < 105.0, axis=1)
            if seen.mean() >= 0.5:  # the region overlaps a neighbour
                assert counts[i, region] >= 1, f"image {i}: Gruber region {region} overlaps but has no tie point"


def test_tracks_are_multi_ray_and_cross_strip(run):
    tie, sim = run["tie"], run["sim"]
    strip = sim.block.pos.strip
    rays = np.bincount(tie.obs_track)
    assert tie.stats["fraction_3_or_more_rays"] > 0.4
    assert rays.max() >= 5  # points in the side overlap of the triple zone: up to 6 images
    n_strips = np.array([len(set(strip[tie.obs_image[tie.obs_track == k]])) for k in range(tie.n_tracks)])
    assert (n_strips == 2).sum() >= 30
    # one observation per image per track
    key = tie.obs_track.astype(np.int64) * 100 + tie.obs_image
    assert len(np.unique(key)) == len(key)
    # regions are spread: no image has more than half of its points in one Gruber region
    counts = image_statistics(tie, len(sim.block.image_ids), run["cam"].format_mm)["points_per_region"]
    assert (counts.max(axis=1) <= 0.5 * counts.sum(axis=1)).all()
    assert region_index(tie.xy_film_mm, run["cam"].format_mm).max() == 8


def test_colmap_database_of_the_block(run, tmp_path):
    import pycolmap

    feats, matches = run["feats"], run["matches"]
    counts = write_colmap_database(tmp_path / "block.db", [f.image_id for f in feats], [f.shape_px for f in feats],
                                   [f.colrow_px for f in feats], matches, descriptors=[f.descriptors for f in feats])
    db = pycolmap.Database.open(str(tmp_path / "block.db"))
    try:
        assert db.num_images() == len(feats)
        assert db.num_keypoints() == sum(len(f) for f in feats) == counts["n_keypoints"]
        assert db.num_inlier_matches() == sum(len(m) for m in matches)
        assert db.num_verified_image_pairs() == len(matches)
    finally:
        db.close()


def test_per_image_and_per_pair_inputs_pickle(run):
    """What a process pool sends: features, options, predictions, LSM jobs and results all pickle."""
    import pickle

    from matching.features import PixelFilm

    feats, plan = run["feats"], run["plan"]
    jobs = plan.search_jobs(0, {int(k): np.zeros((21, 21), np.float32) for k in plan.tracks.obs_track})
    mask = FilmMask.from_camera(run["cam"])
    items = (feats[0], run["matches"][0], jobs, mask, FeatureOptions(), MatchOptions(), LsmOptions(),
             PixelFilm(np.eye(3)[:2]))
    back = pickle.loads(pickle.dumps(items))
    np.testing.assert_array_equal(back[0].descriptors, feats[0].descriptors)
    np.testing.assert_array_equal(back[2].obs_rows, jobs.obs_rows)
    assert back[3].contains(np.zeros((1, 2)))[0]
