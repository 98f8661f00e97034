"""Tie-point transfer speed and memory: our POS-guided tiled matching against pycolmap's default extraction
plus exhaustive matching on the same rendered block, and one simulated 11,000 px scan.

Every measured run happens in a fresh child process (spawn), so its peak resident memory (VmHWM) is its
own; a child that only imports the libraries gives the baseline. Scans are written to a temporary folder
(pycolmap reads image files; ours are read in windows through rasterio, as the pipeline does).

    python -m benchmarks.bench_matching [--strips 3 --per-strip 10 --pixel-um 120 --no-big --no-colmap]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.figures import record
from benchmarks.memory import peak_rss_mb


def _child_main(conn, fn, args) -> None:
    try:
        conn.send(("ok", fn(*args)))
    except BaseException as e:  # handed to the parent, which raises it
        conn.send(("error", repr(e)))
    finally:
        conn.close()


def _in_child(fn, *args):
    """fn(*args) in a fresh spawned process (its own peak memory); returns fn's result."""
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child_main, args=(child, fn, args))
    proc.start()
    child.close()
    status, value = parent.recv()
    proc.join()
    if status != "ok":
        raise RuntimeError(f"benchmark child {fn.__name__} failed: {value}")
    return value


def _baseline() -> dict:
    import cv2  # noqa: F401
    import pycolmap  # noqa: F401
    import rasterio  # noqa: F401
    import scipy.sparse  # noqa: F401

    import matching.features  # noqa: F401

    return {"peak_mb": peak_rss_mb()}


def _write_tif(path: Path, image: np.ndarray) -> None:
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        with rasterio.open(path, "w", driver="GTiff", width=image.shape[1], height=image.shape[0], count=1,
                           dtype="uint8", tiled=True, blockxsize=512, blockysize=512) as ds:
            ds.write(image, 1)


def render_block(folder: Path, n_strips: int, per_strip: int, pixel_um: float, seed: int = 4):
    """Simulate and render a block; writes scans/<id>.tif; returns (sim, film_from_pixel list, paths)."""
    from sample_data.block import BlockParams, simulate_block
    from sample_data.generate import ground_extent_m
    from sample_data.render import ScanParams, render_scan, scan_geometry
    from sample_data.texture import TextureParams, make_texture

    p = BlockParams(seed=seed, n_strips=n_strips, images_per_strip=per_strip, photo_scale=6000.0,
                    forward_overlap=0.6, side_overlap=0.3, n_check=4, points_per_footprint=3)
    sim = simulate_block(p)
    sp = ScanParams(pixel_um=pixel_um)
    texture = make_texture(ground_extent_m(sim), pixel_um * 1e-6 * p.photo_scale, TextureParams())
    rng = np.random.default_rng(seed)
    (folder / "scans").mkdir(parents=True, exist_ok=True)
    mats, paths = [], []
    for i, image_id in enumerate(sim.block.image_ids):
        geo = scan_geometry(image_id, rng, sp)
        scan = render_scan(sim, i, texture, geo, rng, params=sp)
        path = folder / "scans" / f"{image_id}.tif"
        _write_tif(path, scan)
        mats.append(geo.film_from_pixel)
        paths.append(path)
    return sim, mats, paths


def film_mask(cam):
    """The film area our features may come from: the format less a 3 mm margin, the fiducials and the data strip."""
    from matching.features import FilmMask
    from sample_data.render import FilmStyle

    style = FilmStyle()
    strip = (style.data_strip_x_mm[0], style.data_strip_y_mm[0], style.data_strip_x_mm[1], style.data_strip_y_mm[1])
    return FilmMask.from_camera(cam, margin_mm=3.0, fiducial_radius_mm=4.0, exclude_rects_mm=(strip,))


def run_ours(sim, mats, paths, level: int, max_features: int) -> dict:
    """Our tie-point transfer, serially in this process; timings per stage and the done-criteria figures."""
    import cv2

    from adjustment.rotation import rotation_from_angles
    from matching.features import FeatureOptions, extract_features
    from matching.lsm import LsmOptions, reference_patches, refine_points
    from matching.matchers import MatchOptions, PairPrediction, match_pair, tolerance_from_pos
    from matching.pairs import select_pairs
    from matching.thinning import ThinningOptions
    from matching.tracks import assemble_tracks, collect_tie_points, image_statistics, plan_refinement
    from pipeline.scans import WindowReader

    cv2.setNumThreads(1)
    p, cam, n = sim.params, sim.block.camera, len(paths)
    t = {}
    t0 = time.perf_counter()
    pos = sim.block.pos
    R = rotation_from_angles(*pos.angles_rad.T)
    pairs = select_pairs(n, centers_m=pos.antenna_xyz_m, R=R, camera=cam, z_m=p.terrain_mean_m)
    t["pairs"] = time.perf_counter() - t0

    mask = film_mask(cam)
    fopt = FeatureOptions(level=level, tile_px=640, max_features=max_features)
    t0 = time.perf_counter()
    readers = [WindowReader(pth) for pth in paths]
    feats = [extract_features(readers[i], readers[i].shape, mats[i], mask, fopt, sim.block.image_ids[i])
             for i in range(n)]
    t["features"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    tol = tolerance_from_pos(cam, p.focal_mm * 1e-3 * p.photo_scale, p.gnss_sigma_m, np.radians(p.imu_sigma_deg),
                             unmodelled_m=float(np.linalg.norm(p.lever_arm_m)), unmodelled_rad=np.radians(0.3))
    half = 0.5 * p.terrain_relief_m + 10.0
    matches = []
    for a, b in pairs.pairs:
        pred = PairPrediction(camera=cam, center_a_m=pos.antenna_xyz_m[a], R_a=R[a], center_b_m=pos.antenna_xyz_m[b],
                              R_b=R[b], z_min_m=p.terrain_mean_m - half, z_max_m=p.terrain_mean_m + half,
                              tolerance_mm=tol)
        matches.append(match_pair(feats[a], feats[b], MatchOptions(), pred, int(a), int(b)))
    t["matching"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    tracks = assemble_tracks(feats, matches, cam.format_mm, ThinningOptions(grid=(5, 5), per_region=4))
    plan = plan_refinement(tracks, feats)
    t["tracks"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    lopt = LsmOptions()
    patches = {}
    for i in range(n):
        ids, at = plan.reference_positions(i)
        patches.update({int(k): v for k, v in zip(ids, reference_patches(readers[i], at, lopt))})
    results = {}
    for i in range(n):
        jobs = plan.search_jobs(i, patches)
        results[i] = (jobs, refine_points(readers[i], jobs.ref_patches, jobs.colrow_init_px, jobs.affine_init, lopt,
                                          shape_px=readers[i].shape))
    tie = collect_tie_points(plan, results, mats)
    t["lsm"] = time.perf_counter() - t0

    # done-criteria figures against the truth
    pixel_mm = float(np.sqrt(abs(np.linalg.det(mats[0][:, :2]))))
    e = truth_reprojection_px(sim, tie.obs_image, tie.obs_track, tie.xy_film_mm, pixel_mm)
    strip_of = sim.block.pos.strip
    n_strips = int(strip_of.max()) + 1
    links = []
    for s in range(n_strips - 1):
        in_s = np.bincount(tie.obs_track[strip_of[tie.obs_image] == s], minlength=tie.n_tracks) > 0
        in_n = np.bincount(tie.obs_track[strip_of[tie.obs_image] == s + 1], minlength=tie.n_tracks) > 0
        links.append(int((in_s & in_n).sum()))
    stats = image_statistics(tie, n, cam.format_mm)
    empty_overlapping = _empty_overlapping_regions(sim, stats["points_per_region"])
    for r in readers:
        r.close()
    return {"seconds": t, "n_pairs": len(pairs), "n_features_mean": float(np.mean([len(f) for f in feats])),
            "n_matches": int(sum(len(m) for m in matches)), "n_tracks": tie.n_tracks,
            "fraction_3_rays": tie.stats["fraction_3_or_more_rays"], "strip_links": links,
            "empty_gruber_regions": empty_overlapping,
            "lsm_rejected": tie.stats["n_lsm_rejected"], "n_obs": len(tie.obs_track),
            "median_sigma_px": tie.stats["median_sigma_px"], "truth_rms_px": float(np.sqrt(np.mean(e**2))),
            "truth_max_px": float(e.max()), "peak_mb": peak_rss_mb(),
            "adjusted": adjusted_precision(sim, tie.obs_image, tie.obs_track, tie.xy_film_mm,
                                           np.maximum(tie.sigma_mm, 0.01 * pixel_mm), pixel_mm)}


def truth_reprojection_px(sim, obs_image, obs_track, xy_mm, pixel_mm: float) -> np.ndarray:
    """Per observation: the distance (scan px) between the measured film point and the projection of its track
    intersected with the TRUE orientations (the precision of the tie points themselves, orientation-free)."""
    from adjustment.camera import project, ray_from_film
    from adjustment.rotation import rotation_from_angles
    from adjustment.stereo import intersect_rays

    cam = sim.block.camera
    C, Rt = sim.truth.centers_m, rotation_from_angles(*sim.truth.angles_rad.T)
    X, _ = intersect_rays(C[obs_image], ray_from_film(xy_mm, Rt[obs_image], cam), obs_track)
    return np.linalg.norm(xy_mm - project(X[obs_track], C[obs_image], Rt[obs_image], cam), axis=1) / pixel_mm


def adjusted_precision(sim, obs_image, obs_track, xy_mm, sigma_mm, pixel_mm: float) -> dict:
    """These tie points in place of the simulated ones, with the simulation's GCP / check-point image
    measurements, GNSS and IMU, adjusted as the pipeline does (POS model, data snooping, variance components):
    the tie points' a-posteriori sigma per coordinate (scan px, sqrt(sum v^2 / sum r) over the used ones), the
    share rejected, and the check-point RMSE."""
    from dataclasses import replace

    from adjustment.block import ImageObservations
    from adjustment.bundle import AdjustmentOptions
    from adjustment.quality import adjust_with_quality

    b = sim.block
    g = np.asarray(b.ground.point_index)
    keep = np.isin(b.observations.point_index, g)
    remap = np.full(len(b.point_ids), -1)
    remap[g] = np.arange(len(g))
    _, track = np.unique(obs_track, return_inverse=True)
    n_t = int(track.max()) + 1
    obs = ImageObservations(image_index=np.r_[b.observations.image_index[keep], obs_image].astype(int),
                            point_index=np.r_[remap[b.observations.point_index[keep]], len(g) + track].astype(int),
                            xy_film_mm=np.vstack([b.observations.xy_film_mm[keep], xy_mm]),
                            sigma_mm=np.r_[b.observations.sigma_mm[keep], sigma_mm])
    blk = replace(b, point_ids=[b.point_ids[k] for k in g] + [f"T{k}" for k in range(n_t)], observations=obs,
                  ground=replace(b.ground, point_index=np.arange(len(g))), approx_points_m=None)
    t0 = time.perf_counter()
    res = adjust_with_quality(blk, AdjustmentOptions(lever_arm_m=tuple(sim.truth.lever_arm_m)))
    is_tie = np.arange(len(obs)) >= int(keep.sum())
    grp = res.quality.groups["image"]
    used = is_tie & (grp.status == "used")
    v = res.v_image_mm[used] / pixel_mm
    r = grp.redundancy[used]
    out = {"sigma0_tie_px": float(np.sqrt(np.nansum(v**2) / np.nansum(r))),
           "rejected_share": float((is_tie & (grp.status == "rejected")).sum() / is_tie.sum()),
           "n_tracks": n_t, "n_obs": int(is_tie.sum()), "seconds": time.perf_counter() - t0}
    out.update({f"check_rmse_{k}_m": float(np.sqrt(np.mean(res.check_delta_m[:, j] ** 2)))
                for j, k in enumerate("xyz")})
    return out


def pycolmap_tie_points(db_path: Path, image_ids: list[str], mats, mask=None
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """pycolmap's verified matches as multi-image tie points: (image, track, film mm) per observation. Tracks
    are the connected components of the two-view inlier matches over (image, keypoint) nodes; a track holding
    two keypoints of one image is dropped (as our tracks' consistency check does), and with ``mask`` (a
    FilmMask) so is a track with a keypoint outside it: pycolmap's extraction has no film mask, and the
    fiducials and data strip, alike in every frame, match each other. COLMAP's keypoints put the first pixel's
    centre at (0.5, 0.5); ours at (0, 0)."""
    import pycolmap
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    db = pycolmap.Database.open(str(db_path))
    try:
        images = sorted(db.read_all_images(), key=lambda im: im.image_id)
        index = {im.image_id: image_ids.index(Path(im.name).stem) for im in images}
        kps = {im.image_id: np.asarray(db.read_keypoints(im.image_id))[:, :2] for im in images}
        offset, n = {}, 0
        for im in images:
            offset[im.image_id], n = n, n + len(kps[im.image_id])
        ends = []
        for pid, geo in zip(*db.read_two_view_geometries()):
            m = np.asarray(geo.inlier_matches).reshape(-1, 2)
            if len(m):
                i1, i2 = pycolmap.pair_id_to_image_pair(pid)
                ends.append(np.column_stack([offset[i1] + m[:, 0], offset[i2] + m[:, 1]]))
    finally:
        db.close()
    ends = np.vstack(ends)
    _, label = connected_components(coo_matrix((np.ones(len(ends)), (ends[:, 0], ends[:, 1])), shape=(n, n)),
                                    directed=False)
    node_image = np.concatenate([np.full(len(kps[im.image_id]), index[im.image_id]) for im in images])
    node_xy = np.vstack([kps[im.image_id] for im in images]).astype(float) - 0.5
    nodes = np.unique(ends)
    lab, img = label[nodes], node_image[nodes]
    xy = np.einsum("nij,nj->ni", np.asarray(mats)[img], np.column_stack([node_xy[nodes], np.ones(len(nodes))]))
    key = lab.astype(np.int64) * len(image_ids) + img
    keys, counts = np.unique(key, return_counts=True)
    bad = np.unique(keys[counts > 1] // len(image_ids))
    if mask is not None:
        bad = np.union1d(bad, lab[~mask.contains(xy)])
    ok = ~np.isin(lab, bad)
    return img[ok], np.unique(lab[ok], return_inverse=True)[1], xy[ok]


def _empty_overlapping_regions(sim, counts: np.ndarray) -> int:
    """Gruber regions (3 x 3) without tie points among those that overlap another image (from the truth)."""
    from adjustment.camera import project
    from adjustment.rotation import rotation_from_angles
    from sample_data.render import ground_from_film

    cam = sim.block.camera
    C, R = sim.truth.centers_m, rotation_from_angles(*sim.truth.angles_rad.T)
    g = np.linspace(-1.0, 1.0, 5)
    gx, gy = np.meshgrid(g, g)
    empty = 0
    for i in range(len(C)):
        near = np.flatnonzero(np.linalg.norm(C[:, :2] - C[i, :2], axis=1) < 2.0 * (C[i, 2] - sim.params.terrain_mean_m))
        for region in range(9):
            cx, cy = (region % 3 - 1) * cam.format_mm[0] / 3, (1 - region // 3) * cam.format_mm[1] / 3
            xy = np.column_stack([cx + 30.0 * gx.ravel(), cy + 30.0 * gy.ravel()])
            ground = ground_from_film(xy, C[i], R[i], cam, sim.terrain)
            seen = np.zeros(len(xy), bool)
            for j in near[near != i]:
                seen |= np.all(np.abs(project(ground, C[j], R[j], cam)) < 105.0, axis=1)
            empty += int(seen.mean() >= 0.5 and counts[i, region] == 0)
    return empty


def run_pycolmap(image_dir: Path, db_path: Path, threads: int) -> dict:
    """pycolmap's default SIFT extraction and exhaustive matching with geometric verification."""
    import pycolmap

    t0 = time.perf_counter()
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = threads
    pycolmap.extract_features(db_path, image_dir, extraction_options=ext, device=pycolmap.Device.cpu)
    t_ext = time.perf_counter() - t0
    t0 = time.perf_counter()
    mopt = pycolmap.FeatureMatchingOptions()
    mopt.num_threads = threads
    pycolmap.match_exhaustive(db_path, matching_options=mopt, device=pycolmap.Device.cpu)
    t_match = time.perf_counter() - t0
    db = pycolmap.Database.open(str(db_path))
    out = {"seconds": {"features": t_ext, "matching": t_match}, "n_pairs": db.num_matched_image_pairs(),
           "n_verified_pairs": db.num_verified_image_pairs(), "n_inlier_matches": db.num_inlier_matches(),
           "n_features_mean": db.num_keypoints() / max(db.num_images(), 1), "peak_mb": peak_rss_mb()}
    db.close()
    return out


ORACLE_PX = 1.0  # pycolmap's observations further than this from the truth are removed before its adjustment
ADJUSTED_TRACKS = 6000  # pycolmap's tracks adjusted (a random subset)


def pycolmap_precision(sim, db_path: Path, mats) -> dict:
    """The precision of pycolmap's verified matches as tie points (pycolmap_tie_points), measured as ours are:
    against the truth, and after the adjustment (flat 0.5 px prior; the variance components rescale it). Its
    tracks carry gross errors (chained wrong matches) that stop the least-squares adjustment from converging,
    so before the adjustment an oracle removes every observation more than ORACLE_PX from the truth (and the
    tracks left with one ray): a cleaning in pycolmap's favour, ours gets none."""
    pixel_mm = float(np.sqrt(abs(np.linalg.det(mats[0][:, :2]))))
    img, track, xy = pycolmap_tie_points(db_path, list(sim.block.image_ids), mats, film_mask(sim.block.camera))
    e = truth_reprojection_px(sim, img, track, xy, pixel_mm)
    rays = np.bincount(track)
    good = e <= ORACLE_PX
    good &= np.bincount(track[good], minlength=len(rays))[track] >= 2
    e_clean = truth_reprojection_px(sim, img[good], np.unique(track[good], return_inverse=True)[1], xy[good],
                                    pixel_mm)
    # the adjustment on a random subset of the tracks (the sigma0 is per observation; all of them take minutes)
    pick = np.random.default_rng(0).permutation(len(rays))[:ADJUSTED_TRACKS]
    sub = good & np.isin(track, pick)
    return {"n_tracks": len(rays), "n_obs": len(track), "fraction_3_rays": float(np.mean(rays >= 3)),
            "truth_rms_px": float(np.sqrt(np.mean(e**2))), "truth_median_px": float(np.median(e)),
            "oracle_removed": float(1.0 - good.mean()), "truth_rms_clean_px": float(np.sqrt(np.mean(e_clean**2))),
            "adjusted": adjusted_precision(sim, img[sub], track[sub], xy[sub],
                                           np.full(int(sub.sum()), 0.5 * pixel_mm), pixel_mm)}


def _adjusted_line(a: dict) -> str:
    return (f"after the adjustment: tie-point sigma0 {a['sigma0_tie_px']:.3f} px, rejected {a['rejected_share']:.2%} "
            f"of {a['n_obs']} observations ({a['n_tracks']} points), check RMSE X/Y/Z "
            f"{a['check_rmse_x_m']:.3f} / {a['check_rmse_y_m']:.3f} / {a['check_rmse_z_m']:.3f} m "
            f"({a['seconds']:.0f} s)")


def make_big_scan(path: Path, source: Path, size_px: int = 11000) -> np.ndarray:
    """An 11,000 px scan: a rendered scan enlarged (cubic) with film grain, written in 512-row strips."""
    import cv2
    import rasterio
    import warnings
    from rasterio.errors import NotGeoreferencedWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        with rasterio.open(source) as ds:
            small = ds.read(1)
        zoom = size_px / max(small.shape)
        rng = np.random.default_rng(0)
        with rasterio.open(path, "w", driver="GTiff", width=size_px, height=size_px, count=1, dtype="uint8",
                           tiled=True, blockxsize=512, blockysize=512) as ds:
            for r0 in range(0, size_px, 512):
                h = min(512, size_px - r0)
                # rows r0..r0+h of the enlarged image: map back into the small one
                rows = ((np.arange(r0, r0 + h) + 0.5) / zoom - 0.5).astype(np.float32)
                cols = ((np.arange(size_px) + 0.5) / zoom - 0.5).astype(np.float32)
                mc, mr = np.meshgrid(cols, rows)
                band = cv2.remap(small, mc, mr, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE).astype(np.float32)
                band += rng.normal(0.0, 3.0, band.shape).astype(np.float32)
                ds.write(np.clip(band, 0, 255).astype(np.uint8)[None], window=((r0, r0 + h), (0, size_px)))
    # pixel -> film: the small scan's pixel size divided by the zoom, centred
    px = 230.0 / size_px * 1.05
    return np.array([[px, 0.0, -px * (size_px - 1) / 2], [0.0, -px, px * (size_px - 1) / 2]])


def run_big(path: Path, matrix: np.ndarray, level: int) -> dict:
    """Features of one big scan (and LSM of 500 points at full resolution) through rasterio windows."""
    import cv2

    from adjustment.camera import Camera
    from matching.features import FeatureOptions, FilmMask, extract_features
    from matching.lsm import LsmOptions, reference_patches, refine_points
    from pipeline.scans import WindowReader

    cv2.setNumThreads(1)
    cam = Camera(focal_mm=153.0, format_mm=(230.0, 230.0))
    with WindowReader(path) as rd:
        t0 = time.perf_counter()
        f = extract_features(rd, rd.shape, matrix, FilmMask.from_camera(cam), FeatureOptions(level=level))
        t_feat = time.perf_counter() - t0
        t0 = time.perf_counter()
        pts = f.colrow_px[:: max(1, len(f) // 500)][:500]
        ref = reference_patches(rd, pts, LsmOptions())
        res = refine_points(rd, ref, pts + 0.7, None, LsmOptions(), shape_px=rd.shape)
        t_lsm = time.perf_counter() - t0
    return {"shape": rd.shape, "level": level, "n_features": len(f), "seconds_features": t_feat,
            "seconds_lsm_500": t_lsm, "lsm_ok": float(res.ok.mean()),
            "lsm_error_px": float(np.median(np.linalg.norm(res.colrow_px - pts, axis=1)[res.ok])),
            "peak_mb": peak_rss_mb()}


def pa_sigma(prec: dict) -> float:
    """pycolmap's tie-point sigma0 after the adjustment (px)."""
    return float(prec["adjusted"]["sigma0_tie_px"])


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(prog="bench_matching")
    ap.add_argument("--strips", type=int, default=3)
    ap.add_argument("--per-strip", type=int, default=10)
    ap.add_argument("--pixel-um", type=float, default=120.0)
    ap.add_argument("--level", type=int, default=1, help="pyramid level of our features on the block")
    ap.add_argument("--max-features", type=int, default=6000)
    ap.add_argument("--colmap-threads", type=int, default=1)
    ap.add_argument("--no-colmap", action="store_true")
    ap.add_argument("--no-big", action="store_true")
    args = ap.parse_args([] if argv is None else argv)
    # the children run single-threaded, as process-pool workers should: OpenBLAS threads spin on the small
    # guided-matching products and cost 3-10 x when other processes share the cores
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    tmp = Path(tempfile.mkdtemp(prefix="filmtri_bench_matching_"))
    try:
        base = _in_child(_baseline)
        print(f"child process after imports: {base['peak_mb']:.0f} MB")
        t0 = time.perf_counter()
        sim, mats, paths = render_block(tmp, args.strips, args.per_strip, args.pixel_um)
        n = len(paths)
        print(f"rendered {n} scans of {args.pixel_um:.0f} um in {time.perf_counter() - t0:.0f} s")
        ours = _in_child(run_ours, sim, mats, paths, args.level, args.max_features)
        s = ours["seconds"]
        total = sum(s.values())
        print(f"ours:     {ours['n_pairs']} pairs ({ours['n_pairs'] / n:.1f} per image), "
              f"{ours['n_features_mean']:.0f} features/image at level {args.level}; seconds per image: "
              + ", ".join(f"{k} {v / n:.2f}" for k, v in s.items()) + f"; total {total:.0f} s; "
              f"peak {ours['peak_mb']:.0f} MB")
        print(f"          {ours['n_tracks']} tie points, {ours['n_obs']} observations, "
              f"{ours['fraction_3_rays']:.0%} in >= 3 images, strip links {ours['strip_links']}, "
              f"overlapping Gruber regions without points {ours['empty_gruber_regions']}, "
              f"LSM rejected {ours['lsm_rejected']}, "
              f"LSM sigma {ours['median_sigma_px']:.3f} px, vs truth rms {ours['truth_rms_px']:.3f} px "
              f"max {ours['truth_max_px']:.2f} px")
        print("          " + _adjusted_line(ours["adjusted"]))
        record("seconds_per_image", total / n, "s", f"our tie-point transfer per image ({n} rendered scans)")
        record("peak_mb", ours["peak_mb"], "MB", "its peak memory")
        if not args.no_colmap:
            col = _in_child(run_pycolmap, tmp / "scans", tmp / "colmap.db", args.colmap_threads)
            cs = col["seconds"]
            ctotal = sum(cs.values())
            print(f"pycolmap: {col['n_pairs']} pairs exhaustive ({col['n_verified_pairs']} verified), "
                  f"{col['n_features_mean']:.0f} features/image; seconds per image: "
                  + ", ".join(f"{k} {v / n:.2f}" for k, v in cs.items())
                  + f"; total {ctotal:.0f} s ({args.colmap_threads} thread(s)); peak {col['peak_mb']:.0f} MB")
            prec = _in_child(pycolmap_precision, sim, tmp / "colmap.db", mats)
            print(f"          its verified matches as tracks: {prec['n_tracks']} tie points, {prec['n_obs']} "
                  f"observations, {prec['fraction_3_rays']:.0%} in >= 3 images; vs truth rms "
                  f"{prec['truth_rms_px']:.3g} px (median {prec['truth_median_px']:.3f} px); an oracle removes the "
                  f"{prec['oracle_removed']:.2%} further than {ORACLE_PX:g} px from the truth: rms "
                  f"{prec['truth_rms_clean_px']:.3f} px")
            print("          " + _adjusted_line(prec["adjusted"]))
            ours_fm = s["features"] + s["matching"]
            print(f"speed-up: features + matching {ctotal / ours_fm:.1f} x; whole transfer with tracks and LSM "
                  f"{ctotal / total:.1f} x")
            record("speedup_vs_pycolmap", ctotal / total, "x",
                   f"whole tie-point transfer on {n} rendered scans against exhaustive pycolmap")
            record("tie_sigma0_px", ours["adjusted"]["sigma0_tie_px"], "px",
                   "tie-point sigma0 after the adjustment (pycolmap's: " f"{pa_sigma(prec):.3f} px)")
            oa, pa = ours["adjusted"], prec["adjusted"]
            ok = (ctotal / total >= 5.0 and oa["sigma0_tie_px"] <= pa["sigma0_tie_px"]
                  and oa["rejected_share"] <= pa["rejected_share"] and ours["peak_mb"] < 2048 and n >= 30)
            print(f"target (issue 6): >= 5 x exhaustive pycolmap on >= 30 images (whole transfer), tie-point sigma0 "
                  f"after the adjustment no worse (with no larger share rejected; pycolmap's flat 0.5 px prior and "
                  f"ours per-point LSM sigmas are rescaled by the variance components), peak < 2 GB -> "
                  f"{'met' if ok else 'NOT met'}")
        if not args.no_big:
            t0 = time.perf_counter()
            m = make_big_scan(tmp / "big.tif", paths[n // 2])
            print(f"wrote an 11,000 px scan in {time.perf_counter() - t0:.0f} s")
            for level in (2, 1):
                big = _in_child(run_big, tmp / "big.tif", m, level)
                print(f"11,000 px scan, level {level}: {big['n_features']} features in "
                      f"{big['seconds_features']:.1f} s, LSM of 500 points {big['seconds_lsm_500']:.1f} s "
                      f"({big['lsm_ok']:.0%} ok), peak {big['peak_mb']:.0f} MB")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    import sys

    raise SystemExit(main(sys.argv[1:]))
