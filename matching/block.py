"""Tie points of a whole block from its oriented views, in one call: features per image, pairs (from the POS
footprints when there is a POS, else spatial or exhaustive), guided matching per pair, multi-image tracks with
Gruber thinning, and least-squares matching at full resolution.

Per-image and per-pair work goes through the caller's ``map_fn(fn, items, description)`` (the pipeline's
executor: local processes or a cluster), so every worker function here is a picklable top-level function and
every job carries what it needs. Scans come in as `View.open`, a picklable callable that opens the scan in
the worker and returns a window reader with ``shape`` (rows, cols) usable as a context manager; the mirror
flip of an emulsion-down scan is matching/views.py's, in one place.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from adjustment.camera import Camera

from .features import FeatureOptions, FilmMask, merge_tile_features, tile_features
from .lsm import (LsmError, LsmOptions, Resolution, correlated_sigma, effective_resolution, merge_results,
                  reference_patches, refine_points)
from .matchers import MatchOptions, PairPrediction, match_pair, tolerance_from_pos
from .pairs import PairOptions, PairSelection, select_pairs
from .thinning import ThinningOptions
from .tracks import TiePoints, assemble_tracks, collect_tie_points, image_statistics, plan_refinement
from .views import ScanView

MapFn = Callable[[Callable, list, str], list]


class ResolutionError(LsmError):
    """The effective resolution of a scan cannot be measured (its spectrum shows no scene signal)."""


@dataclass(frozen=True)
class View:
    """One oriented scan: its name, how a worker opens it, its pixel -> film transformation (an
    adjustment.interior.InteriorOrientation of the original scan) and its width."""

    image: str
    open: Callable  # () -> reader(row0, col0, height, width) with .shape, a context manager (closes the scan)
    io: object
    width_px: int

    @property
    def scan_view(self) -> ScanView:
        """How the matching sees the scan (flipped left-right for a mirrored inner orientation)."""
        return ScanView.of(self.io, self.width_px)


@dataclass(frozen=True)
class PosGuide:
    """What the POS says about the block: approximate centres (n, 3) m and rotations (n, 3, 3) camera -> object
    in the local frame (R None: positions only), the mean terrain height, the POS sigmas (medians) and what the
    prediction allows."""

    centers_m: np.ndarray
    R: np.ndarray
    z_mean_m: float
    sigma_xyz_m: float
    sigma_angle_rad: float
    terrain_relief_m: float = 100.0  # heights around z_mean searched by the prediction
    position_tolerance_m: float = 3.0  # unmodelled position error (lever arm, GNSS shifts)
    attitude_tolerance_rad: float = np.radians(0.3)  # unmodelled attitude error (boresight, IMU shifts)


@dataclass(frozen=True, kw_only=True)
class BlockMatchOptions:
    """Every option of the block's matching."""

    features: FeatureOptions = field(default_factory=FeatureOptions)
    pairs: PairOptions = field(default_factory=PairOptions)
    matcher: MatchOptions = field(default_factory=MatchOptions)
    thinning: ThinningOptions = field(default_factory=ThinningOptions)
    lsm: LsmOptions = field(default_factory=LsmOptions)
    measured_resolution: bool = False  # LSM sizes scaled by the block's median effective pixel
    max_sigma_px: float = 0.5  # observations with a larger LSM sigma are dropped (scan px)
    min_sigma_px: float = 0.01  # floor of the sigma given to the adjustment (scan px)


@dataclass
class BlockTiePoints:
    """The block's tie points and how they came about."""

    tie: TiePoints  # film mm, view pixels, LSM sigma and correlation per observation
    colrow_scan_px: np.ndarray  # (n, 2) pixels of the original (unflipped) scans
    sigma_mm: np.ndarray  # (n,) sigma for the adjustment (the LSM sigma, floored at min_sigma_px)
    pairs: PairSelection
    features: list  # per image (matching.features.Features, view pixels)
    matches: list  # per pair of `pairs`
    resolutions: list[Resolution] | None  # measured effective resolutions (measured_resolution only)
    lsm: LsmOptions  # the LSM options used
    image_stats: list  # per image: tie points, rays, Gruber regions covered

    def keypoints_scan_px(self, views: list[View]) -> list[np.ndarray]:
        """The features' positions in the original scans' pixels, per image (for a COLMAP database)."""
        return [v.scan_view.scan_from_view(f.colrow_px) for f, v in zip(self.features, views)]


def median_resolution(resolutions: list[Resolution]) -> Resolution:
    """The block's median scan by effective pixel (the upper one of an even count)."""
    return sorted(resolutions, key=lambda r: r.factor)[len(resolutions) // 2]


def lsm_options_for(options: BlockMatchOptions, resolutions: list[Resolution] | None) -> LsmOptions:
    """The LSM options of the block: with measured_resolution, options.lsm's sizes scaled by the block's median
    effective pixel (Resolution.options); else options.lsm as given."""
    if not options.measured_resolution:
        return options.lsm
    if not resolutions:
        raise LsmError("measured_resolution needs the scans' measured resolutions")
    return median_resolution(resolutions).options(options.lsm)


# ------------------------------------------------------------------------------------------ workers


def _view_reader(scan, view: ScanView):
    return view.reader(scan, scan.shape)


@dataclass(frozen=True)
class _FeatureJob:
    image: str
    view: View
    mask: FilmMask
    options: FeatureOptions
    part: int = 0
    parts: int = 1


def _features(job: _FeatureJob):
    sv = job.view.scan_view
    with job.view.open() as scan:
        t0 = time.perf_counter()
        raw = tile_features(_view_reader(scan, sv), scan.shape, sv.transform(job.view.io), job.mask, job.options,
                            job.image, job.part, job.parts)
        return raw, scan.shape, time.perf_counter() - t0


FEATURE_JOBS = 8  # a block of fewer images has its scans' tile rows split into parts: every worker stays busy


def _block_features(views: list[View], mask: FilmMask, options: FeatureOptions, map_fn: MapFn) -> list:
    """Features of every view: one job per scan, or per part of its tile rows for a small block (the parts of
    one scan run after the first part of every scan, which decodes a JPEG for the others)."""
    parts = max(1, -(-FEATURE_JOBS // max(len(views), 1)))
    jobs = [_FeatureJob(v.image, v, mask, options, p, parts) for p in range(parts) for v in views]
    done = map_fn(_features, jobs, "features")
    out = []
    for i, v in enumerate(views):
        mine = [done[p * len(views) + i] for p in range(parts)]
        out.append(merge_tile_features([m[0] for m in mine], mine[0][1], v.scan_view.transform(v.io), mask, options,
                                       v.image, sum(m[2] for m in mine)))
    return out


def _match(args):
    fa, fb, pred, a, b, options = args
    return match_pair(fa, fb, options, pred, a, b)


def _resolution(view: View) -> Resolution:
    with view.open() as scan:
        try:
            return effective_resolution(scan, scan.shape)
        except LsmError as e:
            raise ResolutionError(f"image {view.image}: cannot measure the effective resolution ({e})") from None


def _references(args):
    view, at, lopt = args
    with view.open() as scan:
        return reference_patches(_view_reader(scan, view.scan_view), at, lopt)


LSM_PART = 48  # search points per least-squares matching job: a few jobs per image keep every worker busy


def _split_jobs(jobs, size: int = LSM_PART) -> list:
    """A scan's SearchJobs in parts of at most `size` points (at least one part)."""
    from dataclasses import replace as _replace

    k = len(jobs.obs_rows)
    return [_replace(jobs, obs_rows=jobs.obs_rows[s:s + size], colrow_init_px=jobs.colrow_init_px[s:s + size],
                     affine_init=jobs.affine_init[s:s + size], ref_patches=jobs.ref_patches[s:s + size])
            for s in range(0, max(k, 1), size)]


def _refine(args):
    view, jobs, lopt = args
    with view.open() as scan:
        return jobs, refine_points(_view_reader(scan, view.scan_view), jobs.ref_patches, jobs.colrow_init_px,
                                   jobs.affine_init, lopt, shape_px=scan.shape, pool=False)


# ------------------------------------------------------------------------------------------ the block


def _pairs(views: list[View], camera: Camera, options: BlockMatchOptions, pos: PosGuide | None):
    ids = [v.image for v in views]
    if pos is None:
        pairs = select_pairs(len(views), options=options.pairs, image_ids=ids)
        return pairs, [None] * len(pairs.pairs)
    C, R = pos.centers_m, pos.R
    known = np.all(np.isfinite(C), axis=1)
    if R is not None and not known.all():
        return _pairs_some_without_pos(views, camera, options, pos, known)
    pairs = select_pairs(len(views), centers_m=C, R=R, camera=camera, z_m=pos.z_mean_m, options=options.pairs,
                         image_ids=ids)
    if R is None:  # positions only: spatial pairs, no prediction of the matches
        return pairs, [None] * len(pairs.pairs)
    height = float(np.median(C[:, 2]) - pos.z_mean_m)
    tol = tolerance_from_pos(camera, height, pos.sigma_xyz_m, pos.sigma_angle_rad,
                             unmodelled_m=pos.position_tolerance_m, unmodelled_rad=pos.attitude_tolerance_rad)
    half = 0.5 * pos.terrain_relief_m
    preds = [PairPrediction(camera=camera, center_a_m=C[a], R_a=R[a], center_b_m=C[b], R_b=R[b],
                            z_min_m=pos.z_mean_m - half, z_max_m=pos.z_mean_m + half, tolerance_mm=tol)
             for a, b in pairs.pairs]
    return pairs, preds


def _pairs_some_without_pos(views, camera, options, pos: PosGuide, known: np.ndarray):
    """POS footprints and predictions among the images with POS; every pair of an image without one, matched
    without a prediction."""
    from dataclasses import replace as _replace

    from .pairs import PairSelection, pairs_without_position

    k = np.flatnonzero(known)
    sub = _replace(pos, centers_m=pos.centers_m[k], R=pos.R[k])
    sel, preds = _pairs([views[i] for i in k], camera, options, sub)
    pairs = [tuple(sorted((int(k[a]), int(k[b])))) for a, b in sel.pairs]
    by_pair = dict(zip(pairs, preds))
    unknown = np.flatnonzero(~known)
    extra = [tuple(p) for p in pairs_without_position(len(views), unknown, options.pairs).tolist()]
    allp = sorted(set(pairs) | set(extra))
    note = (f"{sel.note}; {unknown.size} image(s) without POS paired with every other image (no prediction): "
            f"{len(allp)} pairs")
    out = PairSelection(pairs=np.array(allp, int).reshape(-1, 2), overlap=np.full(len(allp), np.nan),
                        method=sel.method, note=note, n_candidates=len(allp))
    return out, [by_pair.get(p) for p in allp]


def match_block(views: list[View], camera: Camera, mask: FilmMask, options: BlockMatchOptions, map_fn: MapFn,
                pos: PosGuide | None = None) -> BlockTiePoints:
    """Tie points of the block seen through `views` (at least two), every job through `map_fn`."""
    n = len(views)
    feats = _block_features(views, mask, options.features, map_fn)
    pairs, preds = _pairs(views, camera, options, pos)
    matches = map_fn(_match, [(feats[a], feats[b], p, int(a), int(b), options.matcher)
                              for (a, b), p in zip(pairs.pairs, preds)], "pairs")
    tracks = assemble_tracks(feats, matches, camera.format_mm, options.thinning)
    plan = plan_refinement(tracks, feats)
    resolutions = map_fn(_resolution, list(views), "effective resolution") if options.measured_resolution else None
    lopt = lsm_options_for(options, resolutions)
    refs = map_fn(_references, [(views[i], plan.reference_positions(i)[1], lopt) for i in range(n)],
                  "reference patches")
    patches = {}
    for i in range(n):
        patches.update({int(k): v for k, v in zip(plan.reference_positions(i)[0], refs[i])})
    # each scan's points in parts (one job each), merged per scan and their correlated sigmas pooled over the
    # whole scan, as one job per scan would
    whole = [plan.search_jobs(i, patches) for i in range(n)]
    parts = [(i, p) for i in range(n) for p in _split_jobs(whole[i])]
    done = map_fn(_refine, [(views[i], p, lopt) for i, p in parts], "lsm")
    refined = []
    for i in range(n):
        res = [r for (j, _), (_, r) in zip(parts, done) if j == i]
        refined.append((whole[i], correlated_sigma(merge_results(res))))
    tie = collect_tie_points(plan, dict(enumerate(refined)), [v.scan_view.transform(v.io) for v in views],
                             max_sigma_px=options.max_sigma_px)
    colrow = np.array(tie.colrow_px, float).reshape(-1, 2)
    for k, v in enumerate(views):
        sel = tie.obs_image == k
        colrow[sel] = v.scan_view.scan_from_view(colrow[sel])
    px_mm = np.array([float(np.mean(v.io.scale_um_per_px)) * 1e-3 for v in views])
    sigma = np.maximum(tie.sigma_mm, options.min_sigma_px * px_mm[tie.obs_image])
    return BlockTiePoints(tie=tie, colrow_scan_px=colrow, sigma_mm=np.asarray(sigma, float), pairs=pairs,
                          features=feats, matches=matches, resolutions=resolutions, lsm=lopt,
                          image_stats=image_statistics(tie, n, camera.format_mm))
