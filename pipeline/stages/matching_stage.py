"""Stage `matching`: automatic tie-point transfer (issue 6). POS-guided pairs, SIFT on a pyramid level in
tiles (masked in film mm), ratio test + RANSAC in film coordinates helped by the POS prediction, multi-image
tracks, Gruber-region thinning and least-squares matching at full resolution. Per-image and per-pair work
goes through the project's executor."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adjustment.rotation import rotation_from_angles
from matching.features import FeatureOptions, FilmMask, extract_features
from matching.lsm import LsmError, LsmOptions, Resolution, effective_resolution, reference_patches, refine_points
from matching.matchers import MatchOptions, PairPrediction, match_pair, tolerance_from_pos
from matching.pairs import PairOptions, select_pairs
from matching.thinning import ThinningOptions
from matching.tracks import assemble_tracks, collect_tie_points, image_statistics, plan_refinement

from ..config import option
from ..errors import InputError
from ..normalized import load_normalized
from ..project import Project
from ..runner import Stage, StageContext
from ..scans import WindowReader
from .inner_orientation import io_from_json


@dataclass(frozen=True, kw_only=True)
class MatchingConf:
    """Options of the matching stage."""

    level: int = option(1, "pyramid level of the features (scan reduced by 2**level)")
    tile_px: int = option(640, "feature tile size at that level (a multiple of 16)")
    max_features: int = option(5000, "SIFT features per image")
    contrast_threshold: float = option(0.01, "SIFT contrast threshold (low for film grain)")
    min_overlap: float = option(0.1, "pairs whose predicted footprints overlap more than this fraction")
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
    lsm_resolution: str = option("nominal", "'measured': each scan's effective pixel is measured from its power "
                                            "spectrum and the LSM window, prefilter and residual lag are scaled by "
                                            "the block's median (blurred or block-compressed scans); 'nominal': "
                                            "the lsm_* sizes as given")
    max_sigma_px: float = option(0.5, "tie-point observations with a larger LSM sigma are dropped (scan px)")
    min_sigma_px: float = option(0.01, "floor of the tie-point sigma given to the adjustment (scan px): 8-bit "
                                       "scans and interpolation limit LSM to about this")
    attitude_tolerance_deg: float = option(0.3, "unmodelled POS attitude error allowed by the match prediction")
    terrain_relief_m: float = option(100.0, "terrain relief around the mean height, for the match prediction")
    mask_margin_mm: float = option(3.0, "film border excluded from features (mm)")
    fiducial_radius_mm: float = option(4.0, "disc around each fiducial excluded from features (mm)")
    colmap_database: bool = option(True, "also write the matches as a COLMAP database")

    def validate(self) -> None:
        if self.grid[0] < 3 or self.grid[1] < 3:
            raise ValueError("grid must be at least 3 x 3 (the Gruber positions)")
        if self.lsm_resolution not in ("nominal", "measured"):
            raise ValueError(f"lsm_resolution must be 'nominal' or 'measured', got {self.lsm_resolution!r}")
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


def median_resolution(resolutions: list[Resolution]) -> Resolution:
    """The block's median scan by effective pixel (the upper one of an even count)."""
    return sorted(resolutions, key=lambda r: r.factor)[len(resolutions) // 2]


class _ViewTransform:
    """Pixel <-> film of a scan seen through a left-right flip (mirrored scans: SIFT is not mirror-invariant,
    so a scanned-emulsion-down frame is matched through a flipped view that shows the film the right way)."""

    def __init__(self, io, width: int, flip: bool):
        self.io, self.width, self.flip = io, width, flip

    def _view(self, colrow):
        c = np.array(colrow, float).reshape(-1, 2)
        if self.flip:
            c[:, 0] = self.width - 1 - c[:, 0]
        return c

    def film_from_pixel(self, colrow_px):
        return self.io.film_from_pixel(self._view(colrow_px))

    def pixel_from_film(self, xy_film_mm):
        return self._view(self.io.pixel_from_film(np.asarray(xy_film_mm, float).reshape(-1, 2)))


class _ViewReader:
    """A window reader of the scan (flipped left-right when `flip`), opened in the worker process."""

    def __init__(self, path: str, flip: bool):
        self.reader = WindowReader(Path(path))
        self.flip = flip
        self.shape = self.reader.shape

    def __call__(self, row0, col0, height, width):
        if not self.flip:
            return self.reader(row0, col0, height, width)
        w = self.shape[1]
        return self.reader(row0, w - col0 - width, height, width)[:, ::-1]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.reader.close()


def _view_transform(t: dict, width: int) -> _ViewTransform:
    io = io_from_json(t)
    return _ViewTransform(io, width, bool(io.mirrored))


@dataclass(frozen=True)
class _FeatureJob:
    image: str
    scan: str
    transform: dict
    mask: FilmMask
    options: FeatureOptions


def _features(job: _FeatureJob):
    io = io_from_json(job.transform)
    with _ViewReader(job.scan, bool(io.mirrored)) as r:
        return extract_features(r, r.shape, _ViewTransform(io, r.shape[1], bool(io.mirrored)), job.mask,
                                job.options, job.image)


def _match(args):
    fa, fb, pred, a, b = args
    return match_pair(fa, fb, MatchOptions(), pred, a, b)


def _resolution(scan: str) -> Resolution:
    with _ViewReader(scan, False) as r:
        try:
            return effective_resolution(r, r.shape)
        except LsmError as e:
            raise InputError(f"cannot measure the effective resolution ({e}); set [matching] lsm_resolution = "
                             "\"nominal\"", scan) from None


def _references(args):
    scan, flip, at, lopt = args
    with _ViewReader(scan, flip) as r:
        return reference_patches(r, at, lopt)


def _refine(args):
    scan, flip, jobs, lopt = args
    with _ViewReader(scan, flip) as r:
        return jobs, refine_points(r, jobs.ref_patches, jobs.colrow_init_px, jobs.affine_init, lopt, shape_px=r.shape)


def run(ctx: StageContext) -> dict:
    """Tie points of the block."""
    conf: MatchingConf = ctx.conf
    norm = load_normalized(ctx.upstream_dir("import"))
    transforms = json.loads((ctx.upstream_dir("inner_orientation") / "transforms.json").read_text())
    rows = [r for r in norm.images if r["image"] in transforms]
    if len(rows) < 2:
        ctx.write_csv("tie_points.csv", ["point", "image", "x_mm", "y_mm", "col_px", "row_px", "sigma_mm",
                                         "correlation"], [])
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
                             options=PairOptions(min_overlap=conf.min_overlap), image_ids=ids)
        sig_xyz = float(np.median([float(pos[i]["sigma_x_m"]) for i in ids]))
        sig_ang = float(np.median([float(pos[i]["sigma_phi_rad"]) for i in ids]))
        height = float(np.median(C[:, 2]) - z_mean)
        tol = tolerance_from_pos(cam, height, sig_xyz, sig_ang, unmodelled_m=3.0,
                                 unmodelled_rad=np.radians(conf.attitude_tolerance_deg))
        half = 0.5 * conf.terrain_relief_m
        preds = [PairPrediction(camera=cam, center_a_m=C[a], R_a=R[a], center_b_m=C[b], R_b=R[b],
                                z_min_m=z_mean - half, z_max_m=z_mean + half, tolerance_mm=tol)
                 for a, b in pairs.pairs]
    else:
        pairs = select_pairs(len(ids), image_ids=ids)
        preds = [None] * len(pairs.pairs)
    matches = ctx.map(_match, [(feats[a], feats[b], p, int(a), int(b)) for (a, b), p in zip(pairs.pairs, preds)],
                      "pairs")
    tracks = assemble_tracks(feats, matches, cam.format_mm, ThinningOptions(grid=tuple(conf.grid),
                                                                            per_region=conf.per_region))
    plan = plan_refinement(tracks, feats)
    scans = [r["scan"] for r in rows]
    resolutions = ctx.map(_resolution, scans, "effective resolution") if conf.lsm_resolution == "measured" else None
    lopt = conf.lsm_options_at(resolutions)
    views = [_view_transform(transforms[i], int(r["width_px"])) for i, r in zip(ids, rows)]
    flips = [v.flip for v in views]
    refs = ctx.map(_references, [(scans[i], flips[i], plan.reference_positions(i)[1], lopt)
                                 for i in range(len(ids))], "reference patches")
    patches = {}
    for i in range(len(ids)):
        patches.update({int(k): v for k, v in zip(plan.reference_positions(i)[0], refs[i])})
    refined = ctx.map(_refine, [(scans[i], flips[i], plan.search_jobs(i, patches), lopt) for i in range(len(ids))],
                      "lsm")
    tie = collect_tie_points(plan, dict(enumerate(refined)), views, max_sigma_px=conf.max_sigma_px)
    # scan pixels of the original (unflipped) scans
    colrow = np.array(tie.colrow_px, float)
    for k, v in enumerate(views):
        if v.flip:
            sel = tie.obs_image == k
            colrow[sel, 0] = v.width - 1 - colrow[sel, 0]
    px_mm = np.array([float(np.mean(io_from_json(transforms[i]).scale_um_per_px)) * 1e-3 for i in ids])
    sigma = np.maximum(tie.sigma_mm, conf.min_sigma_px * px_mm[tie.obs_image])
    ctx.write_csv("tie_points.csv", ["point", "image", "x_mm", "y_mm", "col_px", "row_px", "sigma_mm",
                                     "lsm_sigma_px", "correlation"],
                  [[f"M{int(t):06d}", ids[int(i)], *map(float, xy), *map(float, cr), float(s), float(sp), float(c)]
                   for t, i, xy, cr, s, sp, c in zip(tie.obs_track, tie.obs_image, tie.xy_film_mm, colrow,
                                                     sigma, tie.sigma_px, tie.correlation)])
    stats = image_statistics(tie, len(ids), cam.format_mm)
    if conf.colmap_database:
        from ..colmap_db import write_colmap_database

        shapes = [(int(r["height_px"]), int(r["width_px"])) for r in rows]
        kps = []
        for f, v in zip(feats, views):
            c = np.array(f.colrow_px, float)
            if v.flip:
                c[:, 0] = v.width - 1 - c[:, 0]
            kps.append(c)
        write_colmap_database(ctx.path("matches.db"), ids, shapes, kps, matches,
                              focal_px=[cam.focal_mm * 1e3 / float(np.mean(io_from_json(transforms[i]).scale_um_per_px))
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
