"""Stage `matching`: automatic tie-point transfer (issue 6). POS-guided pairs, SIFT on a pyramid level in
tiles (masked in film mm), ratio test + RANSAC in film coordinates helped by the POS prediction, multi-image
tracks, Gruber-region thinning and least-squares matching at full resolution. Per-image and per-pair work
goes through the project's executor."""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from adjustment.rotation import rotation_from_angles
from matching import MatchingError
from matching.block import (BlockMatchOptions, BlockTiePoints, PosGuide, ResolutionError, View, lsm_options_for,
                            match_block, median_resolution)
from matching.features import FeatureOptions, FilmMask
from matching.lsm import LsmOptions, Resolution
from matching.matchers import MatchOptions
from matching.pairs import PairOptions
from matching.thinning import ThinningOptions

from ..artifacts import imported, inner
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


class PairGeometry(StrEnum):
    """The geometric model a pair's matches are verified with."""

    AUTO = "auto"
    FUNDAMENTAL = "fundamental"
    HOMOGRAPHY = "homography"


@dataclass(frozen=True, kw_only=True)
class MatchingConf:
    """Options of the matching stage: every option of matching.block.BlockMatchOptions (features, pairs,
    matcher, thinning, least-squares matching) and of the POS-guided prediction."""

    # features (matching.features.FeatureOptions)
    level: int = option(1, "pyramid level of the features (scan reduced by 2**level)")
    tile_px: int = option(640, "feature tile size at that level (a multiple of 16)")
    tile_overlap_px: int = option(24, "extra border read around every feature tile (px at the level, a multiple "
                                      "of 8)")
    max_features: int = option(5000, "SIFT features per image")
    contrast_threshold: float = option(0.01, "SIFT contrast threshold (low for film grain)")
    edge_threshold: float = option(10.0, "SIFT edge threshold (larger keeps more edge-like features)")
    sift_sigma: float = option(1.6, "SIFT Gaussian sigma of the first octave (px at the level)")
    octave_layers: int = option(3, "SIFT layers per octave")
    mask_margin_mm: float | None = option(None, "border of the format excluded from features (mm); empty: 3 mm, at "
                                                "most 3 % of the format's shorter side")
    fiducial_radius_mm: float = option(4.0, "disc around each fiducial excluded from features (mm)")
    # pairs (matching.pairs.PairOptions)
    min_overlap: float = option(0.1, "pairs whose predicted footprints overlap more than this fraction")
    footprint_margin_mm: float | None = option(None, "the footprint outline is the format shrunk by this margin "
                                                     "(mm); empty: 5 mm, at most 5 % of the format's shorter side")
    spatial_neighbours: int = option(10, "without POS attitudes: pairs with this many nearest centres per image")
    exhaustive_max_images: int = option(200, "without POS positions: every pair is matched up to this many "
                                             "images (quadratic cost); more is an error")
    # matcher (matching.matchers.MatchOptions)
    ratio: float = option(0.8, "Lowe's ratio test on descriptor distances")
    mutual: bool = option(True, "keep only mutual nearest neighbours")
    root_sift: bool = option(True, "compare RootSIFT (Hellinger) descriptors")
    geometry: PairGeometry = option(PairGeometry.AUTO, "the pair's geometric model: fundamental, homography or auto "
                                                       "(homography when it explains as many matches)")
    ransac_threshold_px: float = option(1.5, "RANSAC inlier threshold (px at the features' pyramid level)")
    ransac_confidence: float = option(0.9999, "RANSAC confidence")
    ransac_max_iterations: int = option(5000, "RANSAC iterations at most")
    planar_ratio: float = option(0.95, "auto geometry: the homography wins when its inliers reach this fraction of "
                                       "the fundamental matrix's")
    min_inliers: int = option(15, "a pair with fewer verified matches is reported empty")
    guided: bool = option(True, "with a POS prediction, compare descriptors only with features near the "
                                "predicted position")
    attitude_tolerance_deg: float = option(0.3, "unmodelled POS attitude error allowed by the match prediction "
                                                "(deg)")
    position_tolerance_m: float = option(3.0, "unmodelled POS position error (lever arm, GNSS shifts) allowed by "
                                              "the match prediction (m)")
    terrain_relief_m: float = option(100.0, "terrain relief around the mean height, for the match prediction (m)")
    # tracks and thinning (matching.thinning.ThinningOptions)
    grid: tuple[int, int] = option((5, 5), "thinning regions per image (at least the 3 x 3 Gruber positions)")
    per_region: int = option(4, "tie points kept per region")
    per_region_two_rays: int = option(2, "a 2-ray tie point is kept only in regions holding fewer kept points than "
                                         "this")
    min_rays: int = option(2, "tie points with fewer rays are never kept")
    # least-squares matching (matching.lsm.LsmOptions)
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
    lsm_min_std_dn: float = option(1.0, "least-squares matching drops a reference patch flatter than this "
                                        "(grey-value standard deviation)")
    lsm_correlation_lag_px: int = option(3, "residual autocorrelation up to this lag enters the LSM sigma (scan "
                                            "px; 0: white noise)")
    lsm_resolution: LsmResolution = option(LsmResolution.NOMINAL, "'measured': each scan's effective pixel is "
                                                                  "measured from its power spectrum and the LSM "
                                                                  "window, prefilter and residual lag are scaled by "
                                                                  "the block's median (blurred or block-compressed "
                                                                  "scans); 'nominal': the lsm_* sizes as given")
    max_sigma_px: float = option(0.5, "tie-point observations with a larger LSM sigma are dropped (scan px)")
    min_sigma_px: float = option(0.01, "floor of the tie-point sigma given to the adjustment (scan px): 8-bit "
                                       "scans and interpolation limit LSM to about this")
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
            self.block_options()
        except MatchingError as e:
            raise ValueError(f"{e}") from None

    def lsm_options(self) -> LsmOptions:
        """The least-squares matching options of this stage."""
        return LsmOptions(half_window_px=self.lsm_half_window_px, prefilter_sigma_px=self.lsm_prefilter_sigma_px,
                          max_iterations=self.lsm_max_iterations, tolerance_px=self.lsm_tolerance_px,
                          max_shift_px=self.lsm_max_shift_px, min_correlation=self.lsm_min_correlation,
                          min_std_dn=self.lsm_min_std_dn, correlation_lag_px=self.lsm_correlation_lag_px)

    def lsm_options_at(self, resolutions: list[Resolution] | None) -> LsmOptions:
        """The LSM options for scans of these measured resolutions: with lsm_resolution 'measured', the
        lsm_* sizes scaled by the median effective pixel of the block (Resolution.options); else as given."""
        return lsm_options_for(self.block_options(), resolutions)

    def block_options(self) -> BlockMatchOptions:
        """The matching options of the whole block."""
        return BlockMatchOptions(
            features=FeatureOptions(level=self.level, tile_px=self.tile_px, tile_overlap_px=self.tile_overlap_px,
                                    max_features=self.max_features, contrast_threshold=self.contrast_threshold,
                                    edge_threshold=self.edge_threshold, sigma=self.sift_sigma,
                                    n_octave_layers=self.octave_layers, threads=1),
            pairs=PairOptions(min_overlap=self.min_overlap, footprint_margin_mm=self.footprint_margin_mm,
                              spatial_neighbours=self.spatial_neighbours,
                              exhaustive_max_images=self.exhaustive_max_images),
            matcher=MatchOptions(ratio=self.ratio, mutual=self.mutual, root_sift=self.root_sift,
                                 geometry=str(self.geometry.value), ransac_threshold_px=self.ransac_threshold_px,
                                 ransac_confidence=self.ransac_confidence,
                                 ransac_max_iterations=self.ransac_max_iterations, planar_ratio=self.planar_ratio,
                                 min_inliers=self.min_inliers, guided=self.guided),
            thinning=ThinningOptions(grid=tuple(self.grid), per_region=self.per_region,
                                     per_region_two_rays=self.per_region_two_rays, min_images=self.min_rays),
            lsm=self.lsm_options(), measured_resolution=self.lsm_resolution == LsmResolution.MEASURED,
            max_sigma_px=self.max_sigma_px, min_sigma_px=self.min_sigma_px)


class _ScanOpener:
    """Opens a scan in the worker process (picklable): a window reader with .shape, closed on exit."""

    def __init__(self, path: str, cache_dir: str | None = None):
        self.path = str(path)
        self.cache_dir = cache_dir

    def __call__(self) -> WindowReader:
        return WindowReader(Path(self.path), Path(self.cache_dir) if self.cache_dir else None)


def _pos_guide(norm, conf: MatchingConf, ids: list[str], where=None) -> PosGuide | None:
    """The POS prediction of the pairs and matches (None without POS)."""
    pos = {r["image"]: r for r in (norm.pos or [])}
    if not pos:
        return None  # no POS: every pair is matched (up to exhaustive_max_images)
    zs = [float(g["z_m"]) for g in (norm.gcps or []) if np.isfinite(float(g["z_m"]))]  # xy points: no height
    nan = {"x_m": "nan", "y_m": "nan", "z_m": "nan", "phi_rad": "nan", "omega_rad": "nan", "kappa_rad": "nan",
           "sigma_x_m": "nan", "sigma_phi_rad": "nan"}
    pos = {i: pos.get(i, nan) for i in ids}  # an image without POS: NaN, paired with every other image
    C = np.array([[float(pos[i][k]) for k in ("x_m", "y_m", "z_m")] for i in ids])
    ground = float(np.mean(zs)) if zs else 0.0
    if not np.nanmedian(C[:, 2]) - ground > 0:
        raise InputError(f"the cameras (median height {np.nanmedian(C[:, 2]):.1f} m) are not above the ground "
                         f"({ground:.1f} m, {'the mean GCP height' if zs else 'height 0: no GCP heights'}) in the "
                         f"computation frame; check the height columns and [import] pos_heights / gcp_heights",
                         where)
    A = np.array([[float(pos[i][k]) for k in ("phi_rad", "omega_rad", "kappa_rad")] for i in ids])
    # positions only (GNSS without IMU): spatial pairs, matching without a prediction
    # (an image without POS has a NaN row: the images with POS keep their footprints and predictions)
    with_pos = np.all(np.isfinite(C), axis=1)
    R = rotation_from_angles(A[:, 0], A[:, 1], A[:, 2], norm.frame.get("angles", "phi_omega_kappa")) \
        if np.all(np.isfinite(A[with_pos])) else None
    return PosGuide(centers_m=C, R=R, z_mean_m=ground,
                    sigma_xyz_m=float(np.nanmedian([float(pos[i]["sigma_x_m"]) for i in ids])),
                    sigma_angle_rad=float(np.nanmedian([float(pos[i]["sigma_phi_rad"]) for i in ids])) if R is not None
                    else float("nan"),
                    terrain_relief_m=conf.terrain_relief_m, position_tolerance_m=conf.position_tolerance_m,
                    attitude_tolerance_rad=float(np.radians(conf.attitude_tolerance_deg)))


def run(ctx: StageContext) -> dict:
    """Tie points of the block."""
    conf: MatchingConf = ctx.conf
    norm = load_normalized(ctx.upstream_dir("import"), ctx.project.path.parent)
    transforms = inner.read_transforms(ctx.upstream_dir("inner_orientation"))
    rows = [r for r in norm.images if r["image"] in transforms]
    if len(rows) < 2:
        write_tie_points(ctx, TiePoints.empty())
        return {"n_images": len(rows), "n_tie_points": 0, "note": "fewer than two oriented scans"}
    cam, ids = norm.camera, [r["image"] for r in rows]
    # a JPEG or PNG is decoded whole for any window: once for the stage (features, resolution, patches, LSM)
    ctx.out_dir.mkdir(parents=True, exist_ok=True)
    cache = Path(tempfile.mkdtemp(prefix=".decoded_", dir=ctx.out_dir))
    try:
        views = [View(r["image"], _ScanOpener(r["scan"], str(cache)), transforms[r["image"]], int(r["width_px"]))
                 for r in rows]
        return _match(ctx, conf, norm, cam, ids, rows, views)
    finally:
        shutil.rmtree(cache, ignore_errors=True)


def _match(ctx: StageContext, conf: MatchingConf, norm, cam, ids, rows, views) -> dict:
    """The tie points of the views, written."""
    ds = norm.camera_info.get("data_strip_mm")
    margin = conf.mask_margin_mm if conf.mask_margin_mm is not None else min(3.0, 0.03 * min(cam.format_mm))
    mask = FilmMask.from_camera(cam, margin_mm=margin, fiducial_radius_mm=conf.fiducial_radius_mm,
                                exclude_rects_mm=((ds[0], ds[2], ds[1], ds[3]),) if ds else ())
    try:
        guide = _pos_guide(norm, conf, ids, ctx.project.inputs.pos)
        m = match_block(views, cam, mask, conf.block_options(), ctx.map, guide)
    except ResolutionError as e:
        raise InputError(f"{e}; set [matching] lsm_resolution = \"nominal\"", ctx.project.path) from None
    t = m.tie
    write_tie_points(ctx, TiePoints(point=[f"M{int(k):06d}" for k in t.obs_track],
                                    image=[ids[int(i)] for i in t.obs_image],
                                    xy_film_mm=np.asarray(t.xy_film_mm, float).reshape(-1, 2),
                                    colrow_px=m.colrow_scan_px, sigma_mm=m.sigma_mm,
                                    lsm_sigma_px=np.asarray(t.sigma_px, float),
                                    correlation=np.asarray(t.correlation, float)))
    if conf.colmap_database:
        from ..colmap_db import write_colmap_database

        write_colmap_database(matches_db_path(ctx), ids, [(int(r["height_px"]), int(r["width_px"])) for r in rows],
                              m.keypoints_scan_px(views), m.matches,
                              focal_px=[cam.focal_mm * 1e3 / float(np.mean(v.io.scale_um_per_px)) for v in views])
    return _summary(m, ids, conf)


def _summary(m: BlockTiePoints, ids: list[str], conf: MatchingConf) -> dict:
    t, res = m.tie, m.resolutions
    rays = np.bincount(t.obs_track, minlength=t.n_tracks) if t.n_tracks else np.zeros(0, int)
    return {"n_images": len(ids), "n_pairs": len(m.pairs.pairs), "pair_method": m.pairs.method,
            "n_tie_points": int(t.n_tracks), "n_observations": int(len(t.obs_track)),
            "share_3_or_more_rays": float(np.mean(rays >= 3)) if rays.size else 0.0,
            "median_sigma_px": float(np.median(t.sigma_px)) if len(t.sigma_px) else None,
            "images": m.image_stats, "tie_stats": t.stats,
            "lsm": {"resolution": conf.lsm_resolution, "half_window_px": m.lsm.half_window_px,
                    "prefilter_sigma_px": m.lsm.prefilter_sigma_px, "correlation_lag_px": m.lsm.correlation_lag_px,
                    "effective_pixel_px": ({i: round(float(r.factor), 3) for i, r in zip(ids, res)} if res else None),
                    "median_effective_pixel_px": float(median_resolution(res).factor) if res else None}}


def _inputs(project: Project, conf: MatchingConf) -> dict[str, Path]:
    return {}


STAGE = Stage(name="matching", config=MatchingConf, upstream=("import", "inner_orientation"), run=run,
              inputs=_inputs, version="5", description="automatic tie-point transfer",
              # the scans, the camera, the POS and the GCP heights (the approximate ground): not the measurements
              reads={"import": (imported.CAMERA, imported.IMAGES, imported.FRAME, imported.POS, imported.GCPS)})
