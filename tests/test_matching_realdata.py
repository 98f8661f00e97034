"""Tie-point transfer on other teams' real images (issue 6): our matching library on real JPEG frames.

DBAT SXB (../shared/data/dbat-sxb, 5 digital aerial frames of 8858 x 12996 px over Strasbourg): SIFT on
pyramid level 2 in tiles, exhaustive pairing (5 images, no attitudes: 10 pairs, stated by select_pairs),
ratio test + RANSAC, multi-image tracks, Gruber-region thinning and least-squares matching at full
resolution; exactly the library functions the matching stage chains, with the stage's LSM options for such
frames ([matching] lsm_resolution = "measured": the LSM sizes scaled by the frames' measured effective pixel,
MatchingConf.lsm_options_at, below). The tie points replace DBAT's PhotoModeler SmartPoints and keep their
prior (1 px), DBAT's manual marks (0.5 px) give the control and check points, and the block is adjusted with
DBAT's set-up (tests/test_dbat_sxb.py: IO fixed, 14 control, check points 351 and 410 whose rays are tie
observations, no POS) plus the pipeline's quality control (data snooping of the image points; no variance
components, so the weights stay DBAT's). The criterion is DBAT's published check-point RMS with its own tie
points, 0.421 m (RMS of the two 3-D differences); measured 0.417 m (351: (0.22, -0.01, -0.50) m, 410: (0.06,
-0.18, -0.12) m). Only two check points decide it, so it is a coarse figure: the adjustment's own sigma of
their heights is 0.14 and 0.11 m, LSM windows of 16-36 px give 0.40-0.47 m, and the estimate of the effective
pixel 2.78 or 2.70 px (before / after the review's fixes to it) gave 0.406 / 0.417 m (the window here is not
chosen by this figure but by the rule below); a change of a few cm is not by itself a change of the tie
points' precision. The other assertions are properties of the tie points.
A second SXB test adds tracks.verify_tie_points (not yet chained by the stage): LSM observations off their
pair's epipolar geometry, re-fitted at full resolution, are dropped before the adjustment; asserted is
that the snooping then finds far fewer blunders (the pair matching's RANSAC works at the features'
level, 1.5 level px = 6 scan px, so a point that LSM moved onto a look-alike is not caught there).

The JPEGs are heavily compressed (~0.07 bit/px) and blurred well beyond one pixel: their scene signal meets
the floor of the JPEG blocks' edges at ~0.185 cycles/px (lsm.effective_resolution), an effective pixel of
2.7 px, so LSM's film window, prefilter and residual-correlation lag are scaled by it (half window 10 -> 27 px,
prefilter 0.7 -> 1.89 px, lag 3 -> 8 px; Resolution.options), with a looser convergence tolerance (0.02 px).
Against the 16 px window used before, this brings the tie-point sigma0 (the RMS of their residuals after the
adjustment, per coordinate, over their redundancy) from 0.74 to 0.67 px and the snooping's rejections from 35
of 1107 to 17 of 1286 rays. The bound is 1.5 px: DBAT's own SmartPoints, adjusted the same way, come out at
1.05 px (DBAT's "0.589 px" is its sigma0 1.18 times the marks' 0.5 px prior; the SmartPoints' prior is 1 px),
and automatic points on urban relief, trees and cars carry a heavy tail (a tenth of the rays hold 60 % of the
sum of squares).

ODM Toledo (../shared/data/odm-toledo-dji) goes through the whole pipeline from its EXIF GPS in
tests/test_toledo_cli.py (one connected block, the adjusted block against COLMAP's mapper on our matches).
The tests skip without ../shared/data.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from adjustment.block import Block, GroundPoints, ImageObservations
from adjustment.bundle import AdjustmentOptions, adjust
from adjustment.camera import Camera
from adjustment.quality import adjust_with_quality
from adjustment.rotation import AngleConvention
from conftest import array_reader, shared_data
from matching.features import FeatureOptions, FilmMask, extract_features
from matching.lsm import effective_resolution, reference_patches, refine_points
from matching.matchers import MatchOptions, match_pair
from matching.pairs import select_pairs
from matching.thinning import ThinningOptions
from matching.tracks import assemble_tracks, collect_tie_points, plan_refinement, verify_tie_points
from pipeline.stages.matching_stage import MatchingConf, median_resolution
from test_dbat_sxb import CHECK_IDS, FOCAL_MM, PIXEL_MM, PP_CORNER_MM, SENSOR_PX, _film_from_pixel, _table

pytestmark = [pytest.mark.shared_data, pytest.mark.slow]  # the real blocks take minutes (SIFT, LSM)

DBAT_CHECK_RMS_M = 0.421  # script/sxb/result/report.txt: RMS of the check-point differences, DBAT's tie points
MIN_PAIR_MATCHES = 20  # an edge of the Toledo image graph


def _grey(path) -> np.ndarray:
    """Band 1 of a JPEG as 8-bit grey (colour converted by OpenCV's luminance weights)."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise OSError(f"{path}: cannot be read as an image")
    return img


def _sxb_camera() -> tuple[Camera, np.ndarray]:
    """The SXB camera (DBAT sxb.xml) and its pixel -> sensor mm matrix (the same as _film_from_pixel)."""
    w_mm, h_mm = SENSOR_PX[0] * PIXEL_MM, SENSOR_PX[1] * PIXEL_MM
    cam = Camera(name="SXB (DBAT)", focal_mm=FOCAL_MM,
                 pp_mm=(PP_CORNER_MM[0] - 0.5 * w_mm, 0.5 * h_mm - PP_CORNER_MM[1]),
                 format_mm=(w_mm, h_mm), pixel_pitch_um=PIXEL_MM * 1e3, sensor_px=SENSOR_PX)
    M = np.array([[PIXEL_MM, 0.0, -0.5 * w_mm], [0.0, -PIXEL_MM, 0.5 * h_mm]])
    return cam, M


def _sxb_block(cam: Camera, tie_image, tie_point, tie_colrow_px, tie_sigma_px: float) -> tuple[Block, np.ndarray]:
    """DBAT's marks (0.5 px) plus our tie points; returns the block and the mask of the tie observations."""
    base = shared_data("dbat-sxb", "script", "sxb")
    images = _table(base / "images" / "images.txt")
    image_of = {int(r[0]): k for k, r in enumerate(images)}
    marks = _table(base / "measurements" / "markpts.txt")
    ctrl = _table(base / "reference" / "sxb-control.txt")
    names = [r[0] for r in marks] + [f"T{int(t)}" for t in tie_point]
    img = np.r_[[image_of[int(r[1])] for r in marks], np.asarray(tie_image, int)].astype(int)
    cr = np.vstack([np.array([[float(r[2]), float(r[3])] for r in marks]), np.asarray(tie_colrow_px, float)])
    sig = np.r_[np.full(len(marks), 0.5), np.full(len(tie_point), tie_sigma_px)]
    pids = sorted(set(names))
    pindex = {p: k for k, p in enumerate(pids)}
    obs = ImageObservations(image_index=img, point_index=np.array([pindex[p] for p in names]),
                            xy_film_mm=_film_from_pixel(cr), sigma_mm=sig * PIXEL_MM)
    ground = GroundPoints(point_index=np.array([pindex[r[0]] for r in ctrl]),
                          xyz_m=np.array([[float(v) for v in r[2:5]] for r in ctrl]),
                          sigma_xyz_m=np.array([[float(v) for v in r[5:8]] for r in ctrl]),
                          is_check=np.array([int(r[0]) in CHECK_IDS for r in ctrl]))
    block = Block(camera=cam, image_ids=[r[1].split("/")[-1] for r in images], point_ids=pids, observations=obs,
                  ground=ground, convention=AngleConvention.OMEGA_PHI_KAPPA)
    return block, np.arange(len(names)) >= len(marks)


@pytest.fixture(scope="module")
def sxb_tie_points():
    """Our tie points of the 5 SXB frames (see module) and the figures of each step."""
    folder = shared_data("dbat-sxb", "prague2016", "sxb", "images")
    base = shared_data("dbat-sxb", "script", "sxb")
    files = [folder / r[1].split("/")[-1] for r in _table(base / "images" / "images.txt")]
    t0 = time.perf_counter()
    cam, M = _sxb_camera()
    mask = FilmMask.from_camera(cam, margin_mm=0.3, fiducial_radius_mm=0.0)  # digital frame: no fiducials
    fopt = FeatureOptions(level=2, tile_px=1024, max_features=5000, contrast_threshold=0.02, threads=1)
    imgs = [_grey(f) for f in files]  # 115 MB each, read once for the features and both LSM passes
    feats = [extract_features(array_reader(img), img.shape, M, mask, fopt, f.name) for f, img in zip(files, imgs)]
    steps = {"features": time.perf_counter() - t0}
    pairs = select_pairs(len(files), image_ids=[f.name for f in files])
    assert pairs.method == "exhaustive"
    matches = [match_pair(feats[a], feats[b], MatchOptions(), None, int(a), int(b)) for a, b in pairs.pairs]
    steps["matching"] = time.perf_counter() - t0 - sum(steps.values())
    tracks = assemble_tracks(feats, matches, cam.format_mm, ThinningOptions(grid=(8, 8), per_region=6))
    plan = plan_refinement(tracks, feats)
    # the matching stage's [matching] LSM options for compressed digital frames: lsm_resolution = "measured"
    # (the film window and prefilter scaled by the frames' median effective pixel, lsm.effective_resolution)
    resolutions = [effective_resolution(array_reader(img), img.shape) for img in imgs]
    resolution = median_resolution(resolutions)
    lopt = MatchingConf(lsm_resolution="measured", lsm_max_iterations=50, lsm_tolerance_px=0.02,
                        lsm_max_shift_px=8.0).lsm_options_at(resolutions)
    steps["resolution"] = time.perf_counter() - t0 - sum(steps.values())
    patches, refined = {}, {}
    for i, img in enumerate(imgs):
        ks, at = plan.reference_positions(i)
        patches.update({int(k): p for k, p in zip(ks, reference_patches(array_reader(img), at, lopt))})
    for i, img in enumerate(imgs):
        jobs = plan.search_jobs(i, patches)
        refined[i] = (jobs, refine_points(array_reader(img), jobs.ref_patches, jobs.colrow_init_px, jobs.affine_init,
                                          lopt, shape_px=img.shape))
    del imgs
    tie = collect_tie_points(plan, refined, [M] * len(files), max_sigma_px=0.5)
    seconds = time.perf_counter() - t0
    steps["tracks + lsm"] = seconds - sum(steps.values())
    return dict(cam=cam, files=files, feats=feats, pairs=pairs, matches=matches, tracks=tracks, tie=tie,
                seconds=seconds, steps=steps, resolution=resolution, lsm_options=lopt)


def _rms3(delta_m: np.ndarray) -> float:
    """DBAT's check-point figure: RMS over the points of the 3-D differences (m)."""
    return float(np.sqrt(np.mean(np.sum(delta_m**2, axis=1))))


@pytest.mark.slow
def test_sxb_tie_points_cover_every_image_with_multi_ray_points(sxb_tie_points):
    s = sxb_tie_points
    tie = s["tie"]
    n_img = len(s["files"])
    per_image = np.bincount(tie.obs_image, minlength=n_img)
    rays = np.bincount(tie.obs_track, minlength=tie.n_tracks)
    print(f"\nSXB: {tie.n_tracks} tie points, {len(tie.obs_track)} rays, per image {per_image.tolist()}, rays "
          f"histogram {tie.stats['rays_histogram']}, pair inliers {[len(m) for m in s['matches']]}, LSM rejected "
          f"{tie.stats['n_lsm_rejected']}, median LSM sigma {tie.stats['median_sigma_px']:.2f} px; effective pixel "
          f"{s['resolution'].factor:.2f} px (crossover {s['resolution'].crossover_cycles_px:.3f} cycles/px): LSM half "
          f"window {s['lsm_options'].half_window_px} px, prefilter {s['lsm_options'].prefilter_sigma_px} px; "
          f"{s['seconds']:.1f} s (" + ", ".join(f"{k} {v:.1f} s" for k, v in s["steps"].items()) + ")")
    assert (per_image >= 50).all(), per_image
    # the three strip images overlap ~60 %, the two cross-strip images less: most points are seen 3+ times
    assert np.mean(rays >= 3) > 0.6
    # every verified pair of the 10 is a real overlap: the block is one component through the tie points
    edges = np.array([(m.image_a, m.image_b) for m in s["matches"] if len(m) >= MIN_PAIR_MATCHES])
    g = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_img, n_img))
    assert connected_components(g, directed=False)[0] == 1
    assert np.median(tie.sigma_px[~tie.is_reference]) < 0.3  # LSM's own (optimistic) precision
    assert 2.2 < s["resolution"].factor < 3.5  # measured 2.6-3.0 on the five frames (blur and JPEG blocks)


def _adjust_sxb(s: dict, tie, label: str) -> dict:
    """The SXB block with these tie points adjusted with DBAT's set-up, plain and with data snooping."""
    t0 = time.perf_counter()
    block, is_tie = _sxb_block(s["cam"], tie.obs_image, tie.obs_track, tie.colrow_px, 1.0)
    base = dict(angle_convention="omega_phi_kappa", check_rays="tie", pos_mode="none")
    plain = adjust(block, AdjustmentOptions(**base))
    res = adjust_with_quality(block, AdjustmentOptions(vce=False, **base))
    seconds = time.perf_counter() - t0
    used = is_tie & (res.quality.groups["image"].status == "used")
    v_px = res.v_image_mm[used] / PIXEL_MM
    # a-posteriori sigma of the tie-point coordinates: sum v^2 over their share of the redundancy
    sigma0_tie_px = float(np.sqrt(np.sum(v_px**2) / np.sum(res.quality.groups["image"].redundancy[used])))
    rms = _rms3(res.check_delta_m)
    print(f"\nSXB adjustment, {label}: {tie.n_tracks} tie points, {int(is_tie.sum())} rays, "
          f"{int((is_tie & ~used).sum())} rejected by snooping; sigma0 {res.sigma0:.3f} (plain LS "
          f"{plain.sigma0:.3f}); tie-point sigma0 {sigma0_tie_px:.2f} px per coordinate, median |v| "
          f"{np.median(np.linalg.norm(v_px, axis=1)):.2f} px; "
          "check deltas " + ", ".join(f"{p}: {np.round(d, 3).tolist()}"
                                      for p, d in zip(res.check_ids, res.check_delta_m))
          + f"; check RMS {rms:.3f} m (plain LS {_rms3(plain.check_delta_m):.3f} m, DBAT {DBAT_CHECK_RMS_M} m); "
          f"{seconds:.1f} s (+ {s['seconds']:.1f} s matching)")
    return dict(res=res, plain=plain, is_tie=is_tie, used=used, sigma0_tie_px=sigma0_tie_px, rms=rms)


@pytest.fixture(scope="module")
def sxb_adjusted(sxb_tie_points):
    """The adjustment with the tie points of the matching stage's chain of functions."""
    return _adjust_sxb(sxb_tie_points, sxb_tie_points["tie"], "stage chain")


def test_sxb_adjustment_with_our_tie_points_fits(sxb_adjusted):
    a = sxb_adjusted
    res = a["res"]
    assert sorted(res.check_ids) == sorted(str(c) for c in CHECK_IDS)
    assert (a["is_tie"] & ~a["used"]).sum() < 0.1 * a["is_tie"].sum()  # snooping removes blunders, not the points
    assert a["sigma0_tie_px"] < 1.5
    assert res.sigma0 < 1.2  # the marks (0.5 px) and our tie points (1 px, as DBAT's SmartPoints) fit their priors


def test_sxb_epipolar_verification_removes_blunders_before_the_adjustment(sxb_tie_points, sxb_adjusted):
    """tracks.verify_tie_points (2 px, full resolution) drops LSM observations off the pair geometry: the data
    snooping then finds far fewer blunders and the tie points fit better; few observations are lost."""
    tie = sxb_tie_points["tie"]
    ver = verify_tie_points(tie, threshold_px=2.0)
    a = _adjust_sxb(sxb_tie_points, ver, "after verify_tie_points (2 px)")
    b = sxb_adjusted
    n_rej = lambda r: int((r["is_tie"] & ~r["used"]).sum())  # noqa: E731
    print(f"epipolar verification: {ver.stats['n_epipolar_rejected']} of {len(tie.obs_track)} observations dropped "
          f"in {ver.stats['n_epipolar_pairs']} pairs; snooping rejections {n_rej(b)} -> {n_rej(a)}")
    assert ver.stats["n_epipolar_rejected"] < 0.15 * len(tie.obs_track)
    assert n_rej(a) < 0.6 * n_rej(b)
    assert a["sigma0_tie_px"] < b["sigma0_tie_px"]
    assert (np.bincount(ver.obs_image, minlength=len(sxb_tie_points["files"])) >= 50).all()


def test_sxb_check_rms_no_worse_than_dbat(sxb_adjusted):
    """Issue 6 on real frames: measured 0.417 m against DBAT's 0.421 m (a coarse figure, see the module)."""
    rms = sxb_adjusted["rms"]
    sig = sxb_adjusted["res"].check_sigma_m
    print(f"SXB check RMS {rms:.3f} m (DBAT {DBAT_CHECK_RMS_M} m); the adjustment's sigmas of the check points "
          f"{np.round(sig, 3).tolist()} m")
    assert rms <= DBAT_CHECK_RMS_M, f"check RMS {rms:.3f} m > DBAT's {DBAT_CHECK_RMS_M} m"
