"""Stage `matching`: automatic tie-point transfer (issue 6). POS-guided pairs, SIFT on a pyramid level in
tiles (masked in film mm), ratio test + RANSAC in film coordinates helped by the POS prediction, multi-image
tracks, Gruber-region thinning and least-squares matching at full resolution. Per-image and per-pair work
goes through the project's executor."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from adjustment.rotation import rotation_from_angles
from matching.features import FeatureOptions, FilmMask, extract_features
from matching.lsm import LsmError, LsmOptions, Resolution, effective_resolution, reference_patches, refine_points
from matching.matchers import MatchOptions, PairPrediction, match_pair, tolerance_from_pos
from matching.pairs import PairOptions, select_pairs
from matching.thinning import ThinningOptions
from matching.tracks import assemble_tracks, collect_tie_points, image_statistics, plan_refinement
from matching.views import ScanView

from ..artifacts import inner
from ..artifacts.imported import load_normalized
from ..artifacts.tiepoints import TiePoints, matches_db_path, write_tie_points
from ..config import option
from ..errors import InputError
from ..project import Project
from ..runner import Stage, StageContext
from ..scans import WindowReader


class LsmResolution(StrEnum):
    """How the least-squares matching sizes are chosen."""

    NOMINAL = "nominal"
    MEASURED = "measured"


@dataclass(frozen=True, kw_only=True)
class MatchingConf:
    """Options of the matching stage."""

    level: int = option(1, "pyramid level of the features (scan reduced by 2**level)")
    tile_px: int = option(640, "feature tile size at that level (a multiple of 16)")
    max_features: int = option(5000, "SIFT features per image")
    contrast_threshold: float = option(0.01, "SIFT contrast threshold (low for film grain)")
    min_overlap: float = option(0.1, "pairs whose predicted footprints overlap more than this fraction")
    spatial_neighbours: int = option(10, "without POS attitudes: pairs with this many nearest centres per image")
    exhaustive_max_images: int = option(200, "without POS positions: every pair is matched up to this many "
                                             "images (quadratic cost); more is an error")
    grid: tuple[int, int] = option((5, 5), "thinning regions per image (at least the 3 x 3 Gruber positions)")
    per_region: int = option(4, "tie points kept per region")
    lsm_half_window_px: int = option(10, "least-squares matching window half-size (scan px)")
    lsm_prefilter_sigma_px: float = option(0.7, "Gaussian smoothing of the scans before least-squares matching "
                                                "(scan px): grain and aliased detail differ between scans")
    lsm_max_iterations: int = option(30, "least-squares matching iterations at most")
    lsm_tolerance_px: float = option(0.001, "least-squares matching converged when the shift update is below "
                                            "this (scan px; compressed digital frames need ~0.02)")
    lsm_max_shift_px: float = option(4.0, "least-squares matching drops a point moved further from its feature "
                                          "position (scan px)")
    lsm_min_correlation: float = option(0.85, "least-squares matching drops a point whose final correlation is "
                                              "lower")
    lsm_resolution: LsmResolution = option(LsmResolution.NOMINAL, "'measured': each scan's effective pixel is "
                                                                  "measured from its power spectrum and the LSM "
                                                                  "window, prefilter and residual lag are scaled by "
                                                                  "the block's median (blurred or block-compressed "
                                                                  "scans); 'nominal': the lsm_* sizes as given")
    max_sigma_px: float = option(0.5, "tie-point observations with a larger LSM sigma are dropped (scan px)")
    min_sigma_px: float = option(0.01, "floor of the tie-point sigma given to the adjustment (scan px): 8-bit "
                                       "scans and interpolation limit LSM to about this")
    attitude_tolerance_deg: float = option(0.3, "unmodelled POS attitude error allowed by the match prediction "
                                                "(deg)")
    position_tolerance_m: float = option(3.0, "unmodelled POS position error (lever arm, GNSS shifts) allowed by "
                                              "the match prediction (m)")
    terrain_relief_m: float = option(100.0, "terrain relief around the mean height, for the match prediction")
    mask_margin_mm: float = option(3.0, "film border excluded from features (mm)")
    fiducial_radius_mm: float = option(4.0, "disc around each fiducial excluded from features (mm)")
    colmap_database: bool = option(True, "also write the matches as a COLMAP database")

    def validate(self) -> None:
        if self.spatial_neighbours < 1 or self.exhaustive_max_images < 2:
            raise ValueError("spatial_neighbours must be >= 1 and exhaustive_max_images >= 2")
        if self.position_tolerance_m < 0 or self.attitude_tolerance_deg < 0:
            raise ValueError("position_tolerance_m and attitude_tolerance_deg must be >= 0")
        if self.grid[0] < 3 or self.grid[1] < 3:
            raise ValueError("grid must be at least 3 x 3 (the Gruber positions)")
        if not 0.0 < self.lsm_min_correlation <= 1.0:
            raise ValueError(f"lsm_min_correlation must be in (0, 1], got {self.lsm_min_correlation}")
        try:
            self.lsm_options()
        except LsmError as e:
            raise ValueError(f"least-squares matching (lsm_* options): {e}") from None

    def lsm_options(self) -> LsmOptions:
        """The least-squares matching options of this stage."""
        return LsmOptions(half_window_px=self.lsm_half_window_px, prefilter_sigma_px=self.lsm_prefilter_sigma_px,
                          max_iterations=self.lsm_max_iterations, tolerance_px=self.lsm_tolerance_px,
                          max_shift_px=self.lsm_max_shift_px, min_correlation=self.lsm_min_correlation)

    def lsm_options_at(self, resolutions: list[Resolution] | None) -> LsmOptions:
        """The LSM options for scans of these measured resolutions: with lsm_resolution 'measured', the
        lsm_* sizes scaled by the median effective pixel of the block (Resolution.options); else as given."""
        base = self.lsm_options()
        if self.lsm_resolution != "measured":
            return base
        if not resolutions:
            raise ValueError("lsm_resolution 'measured' needs the scans' measured resolutions")
        return median_resolution(resolutions).options(base)


def pair_options(conf: MatchingConf) -> PairOptions:
    """The pair selection options of the stage."""
    return PairOptions(min_overlap=conf.min_overlap, spatial_neighbours=conf.spatial_neighbours,
                       exhaustive_max_images=conf.exhaustive_max_images)


def median_resolution(resolutions: list[Resolution]) -> Resolution:
    """The block's median scan by effective pixel (the upper one of an even count)."""
    return sorted(resolutions, key=lambda r: r.factor)[len(resolutions) // 2]


class _ScanReader:
    """The window reader of a scan's view (matching/views.py: flipped for a mirrored inner orientation), opened
    in the worker process."""

    def __init__(self, path: str, view: ScanView | None = None):
        self.file = WindowReader(Path(path))
        self.shape = self.file.shape
        self.read = (view or ScanView(self.shape[1], False)).reader(self.file, self.shape)

    def __call__(self, row0, col0, height, width):
        return self.read(row0, col0, height, width)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.file.close()


@dataclass(frozen=True)
class _FeatureJob:
    image: str
    scan: str
    transform: object  # adjustment.interior.InteriorOrientation
    mask: FilmMask
    options: FeatureOptions


def _features(job: _FeatureJob):
    io = job.transform
    with _ScanReader(job.scan) as scan:
        view = ScanView.of(io, scan.shape[1])
        return extract_features(view.reader(scan, scan.shape), scan.shape, view.transform(io), job.mask,
                                job.options, job.image)


def _match(args):
    fa, fb, pred, a, b = args
    return match_pair(fa, fb, MatchOptions(), pred, a, b)


def _resolution(scan: str) -> Resolution:
    with _ScanReader(scan) as r:
        try:
            return effective_resolution(r, r.shape)
        except LsmError as e:
            raise InputError(f"cannot measure the effective resolution ({e}); set [matching] lsm_resolution = "
                             "\"nominal\"", scan) from None


def _references(args):
    scan, view, at, lopt = args
    with _ScanReader(scan, view) as r:
        return reference_patches(r, at, lopt)


def _refine(args):
    scan, view, jobs, lopt = args
    with _ScanReader(scan, view) as r:
        return jobs, refine_points(r, jobs.ref_patches, jobs.colrow_init_px, jobs.affine_init, lopt, shape_px=r.shape)


def run(ctx: StageContext) -> dict:
    """Tie points of the block."""
    conf: MatchingConf = ctx.conf
    norm = load_normalized(ctx.upstream_dir("import"))
    transforms = inner.read_transforms(ctx.upstream_dir("inner_orientation"))
    rows = [r for r in norm.images if r["image"] in transforms]
    if len(rows) < 2:
        write_tie_points(ctx, TiePoints.empty())
        return {"n_images": len(rows), "n_tie_points": 0, "note": "fewer than two oriented scans"}
    cam = norm.camera
    ids = [r["image"] for r in rows]
    ds = norm.camera_info.get("data_strip_mm")
    rects = ((ds[0], ds[2], ds[1], ds[3]),) if ds else ()
    mask = FilmMask.from_camera(cam, margin_mm=conf.mask_margin_mm, fiducial_radius_mm=conf.fiducial_radius_mm,
                                exclude_rects_mm=rects)
    fopt = FeatureOptions(level=conf.level, tile_px=conf.tile_px, max_features=conf.max_features,
                          contrast_threshold=conf.contrast_threshold, threads=1)
    feats = ctx.map(_features, [_FeatureJob(r["image"], r["scan"], transforms[r["image"]], mask, fopt)
                                for r in rows], "features")

    # pairs from the POS (footprints on the mean terrain height), else spatial / exhaustive
    pos = {r["image"]: r for r in (norm.pos or [])}
    zs = [float(g["z_m"]) for g in (norm.gcps or []) if np.isfinite(float(g["z_m"]))]  # xy points: no height
    z_mean = float(np.mean(zs)) if zs else 0.0
    if pos:
        C = np.array([[float(pos[i][k]) for k in ("x_m", "y_m", "z_m")] for i in ids])
        A = np.array([[float(pos[i][k]) for k in ("phi_rad", "omega_rad", "kappa_rad")] for i in ids])
        R = rotation_from_angles(A[:, 0], A[:, 1], A[:, 2], norm.frame.get("angles", "phi_omega_kappa"))
        pairs = select_pairs(len(ids), centers_m=C, R=R, camera=cam, z_m=z_mean,
                             options=pair_options(conf), image_ids=ids)
        sig_xyz = float(np.median([float(pos[i]["sigma_x_m"]) for i in ids]))
        sig_ang = float(np.median([float(pos[i]["sigma_phi_rad"]) for i in ids]))
        height = float(np.median(C[:, 2]) - z_mean)
        tol = tolerance_from_pos(cam, height, sig_xyz, sig_ang, unmodelled_m=conf.position_tolerance_m,
                                 unmodelled_rad=np.radians(conf.attitude_tolerance_deg))
        half = 0.5 * conf.terrain_relief_m
        preds = [PairPrediction(camera=cam, center_a_m=C[a], R_a=R[a], center_b_m=C[b], R_b=R[b],
                                z_min_m=z_mean - half, z_max_m=z_mean + half, tolerance_mm=tol)
                 for a, b in pairs.pairs]
    else:
        pairs = select_pairs(len(ids), options=pair_options(conf), image_ids=ids)
        preds = [None] * len(pairs.pairs)
    matches = ctx.map(_match, [(feats[a], feats[b], p, int(a), int(b)) for (a, b), p in zip(pairs.pairs, preds)],
                      "pairs")
    tracks = assemble_tracks(feats, matches, cam.format_mm, ThinningOptions(grid=tuple(conf.grid),
                                                                            per_region=conf.per_region))
    plan = plan_refinement(tracks, feats)
    scans = [r["scan"] for r in rows]
    resolutions = ctx.map(_resolution, scans, "effective resolution") if conf.lsm_resolution == "measured" else None
    lopt = conf.lsm_options_at(resolutions)
    views = [ScanView.of(transforms[i], int(r["width_px"])) for i, r in zip(ids, rows)]
    refs = ctx.map(_references, [(scans[i], views[i], plan.reference_positions(i)[1], lopt)
                                 for i in range(len(ids))], "reference patches")
    patches = {}
    for i in range(len(ids)):
        patches.update({int(k): v for k, v in zip(plan.reference_positions(i)[0], refs[i])})
    refined = ctx.map(_refine, [(scans[i], views[i], plan.search_jobs(i, patches), lopt) for i in range(len(ids))],
                      "lsm")
    tie = collect_tie_points(plan, dict(enumerate(refined)), [v.transform(transforms[i]) for i, v in zip(ids, views)],
                             max_sigma_px=conf.max_sigma_px)
    # scan pixels of the original (unflipped) scans
    colrow = np.array(tie.colrow_px, float).reshape(-1, 2)
    for k, v in enumerate(views):
        sel = tie.obs_image == k
        colrow[sel] = v.scan_from_view(colrow[sel])
    px_mm = np.array([float(np.mean(transforms[i].scale_um_per_px)) * 1e-3 for i in ids])
    sigma = np.maximum(tie.sigma_mm, conf.min_sigma_px * px_mm[tie.obs_image])
    write_tie_points(ctx, TiePoints(point=[f"M{int(t):06d}" for t in tie.obs_track],
                                    image=[ids[int(i)] for i in tie.obs_image],
                                    xy_film_mm=np.asarray(tie.xy_film_mm, float).reshape(-1, 2),
                                    colrow_px=colrow.reshape(-1, 2), sigma_mm=np.asarray(sigma, float),
                                    lsm_sigma_px=np.asarray(tie.sigma_px, float),
                                    correlation=np.asarray(tie.correlation, float)))
    stats = image_statistics(tie, len(ids), cam.format_mm)
    if conf.colmap_database:
        from ..colmap_db import write_colmap_database

        shapes = [(int(r["height_px"]), int(r["width_px"])) for r in rows]
        kps = [v.scan_from_view(f.colrow_px) for f, v in zip(feats, views)]
        write_colmap_database(matches_db_path(ctx), ids, shapes, kps, matches,
                              focal_px=[cam.focal_mm * 1e3 / float(np.mean(transforms[i].scale_um_per_px))
                                        for i in ids])
    rays = np.bincount(tie.obs_track, minlength=tie.n_tracks) if tie.n_tracks else np.zeros(0, int)
    return {"n_images": len(ids), "n_pairs": len(pairs.pairs), "pair_method": pairs.method,
            "n_tie_points": int(tie.n_tracks), "n_observations": int(len(tie.obs_track)),
            "share_3_or_more_rays": float(np.mean(rays >= 3)) if rays.size else 0.0,
            "median_sigma_px": float(np.median(tie.sigma_px)) if len(tie.sigma_px) else None,
            "images": stats, "tie_stats": tie.stats,
            "lsm": {"resolution": conf.lsm_resolution, "half_window_px": lopt.half_window_px,
                    "prefilter_sigma_px": lopt.prefilter_sigma_px, "correlation_lag_px": lopt.correlation_lag_px,
                    "effective_pixel_px": ({i: round(float(r.factor), 3) for i, r in zip(ids, resolutions)}
                                           if resolutions else None),
                    "median_effective_pixel_px": (float(median_resolution(resolutions).factor)
                                                  if resolutions else None)}}


def _inputs(project: Project, conf: MatchingConf) -> dict[str, Path]:
    return {}


STAGE = Stage(name="matching", config=MatchingConf, upstream=("import", "inner_orientation"), run=run,
              inputs=_inputs, version="5", description="automatic tie-point transfer")
