"""Matching the features of one image pair: nearest neighbours with the ratio test and a mutual check,
guided by the POS prediction of where a point must land, then geometric verification with RANSAC
(fundamental matrix or homography) in film coordinates (mm).

Prediction: the ray of a film point of image a (``adjustment.camera.ray_from_film`` with the approximate
EO) is cut with the planes ``Z = z_min_m`` and ``Z = z_max_m`` (the terrain's height range) and the two
ground points are projected into image b (seed eq. 1); the match must lie within ``tolerance_mm`` of that
segment (a piece of the epipolar line). The tolerance comes from the POS accuracy
(``tolerance_from_pos``); the relief is in the segment's length. After RANSAC, the prediction's own error
is fitted (``corrected_segment_distance``) and matches off the corrected segment by more than the RANSAC
threshold are rejected: those that slide along the epipolar line to a height outside the terrain's range.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from adjustment.camera import Camera, project, ray_from_film
from adjustment.threads import blas_threads

from . import MatchingError
from .features import Features


class PairMatchingError(MatchingError):
    """A pair cannot be matched with these inputs (descriptor sizes, prediction geometry, options)."""


@dataclass(frozen=True, kw_only=True)
class MatchOptions:
    """Options of pair matching; the RANSAC threshold is in pixels of the features' pyramid level."""

    ratio: float = 0.8  # Lowe's ratio test on descriptor distances
    mutual: bool = True  # keep only mutual nearest neighbours
    root_sift: bool = True  # compare RootSIFT (Hellinger) descriptors
    geometry: str = "auto"  # "fundamental", "homography" or "auto" (homography when it explains as many)
    ransac_threshold_px: float = 1.5  # in pixels of the features' pyramid level
    ransac_confidence: float = 0.9999
    ransac_max_iterations: int = 5000
    planar_ratio: float = 0.95  # auto: homography if its inliers >= this x the fundamental matrix's
    min_inliers: int = 15  # fewer verified matches: the pair is reported empty
    guided: bool = True  # with a prediction, compare descriptors only with features near the prediction
    blas_threads: int | None = 1  # OpenBLAS threads while matching (spinning threads cost 3-10 x on shared
    #                               cores for the many small products); None leaves them alone

    def __post_init__(self):
        if not 0.0 < self.ratio <= 1.0:
            raise PairMatchingError(f"ratio must lie in (0, 1], got {self.ratio}")
        if self.geometry not in ("auto", "fundamental", "homography"):
            raise PairMatchingError(f"geometry must be 'auto', 'fundamental' or 'homography', got "
                                    f"{self.geometry!r}")
        if self.ransac_threshold_px <= 0 or self.min_inliers < 8:
            raise PairMatchingError("ransac_threshold_px must be positive and min_inliers >= 8")


@dataclass(frozen=True, kw_only=True)
class PairPrediction:
    """Approximate EO of both images, the terrain's height range and the tolerance of the prediction."""

    camera: Camera
    center_a_m: np.ndarray  # (3,) local object frame
    R_a: np.ndarray  # (3, 3) camera -> object
    center_b_m: np.ndarray
    R_b: np.ndarray
    z_min_m: float
    z_max_m: float
    tolerance_mm: float  # distance allowed between a match and its predicted segment, film mm

    def reversed(self) -> "PairPrediction":
        """The prediction from b into a."""
        return replace(self, center_a_m=self.center_b_m, R_a=self.R_b, center_b_m=self.center_a_m,
                       R_b=self.R_a)


def tolerance_from_pos(camera: Camera, flying_height_m: float, sigma_xyz_m: float, sigma_angle_rad: float,
                       unmodelled_m: float = 0.0, unmodelled_rad: float = 0.0, k_sigma: float = 3.0) -> float:
    """Prediction tolerance (film mm) from the POS sigmas of both images plus unmodelled offsets.

    A position error e (m) moves an image point by f e / H, an attitude error a (rad) by up to
    f a (1 + (r/f)^2) at the format corner r; both images contribute, the unmodelled lever arm (m) and
    boresight (rad) add linearly (they are systematic).
    """
    if flying_height_m <= 0:
        raise PairMatchingError(f"flying height {flying_height_m} m must be positive (centre Z minus terrain)")
    f = camera.focal_mm
    r = 0.5 * float(np.hypot(*camera.format_mm))
    corner = 1.0 + (r / f) ** 2
    random = np.hypot(np.sqrt(3.0) * f * sigma_xyz_m / flying_height_m, f * sigma_angle_rad * corner)
    system = f * unmodelled_m / flying_height_m + f * unmodelled_rad * corner
    return float(k_sigma * np.sqrt(2.0) * random + 2.0 * system)


def predict_segments(pred: PairPrediction, xy_film_a_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Film positions (n, 2) mm in image b of film points of image a on Z = z_min_m and Z = z_max_m."""
    xy = np.asarray(xy_film_a_mm, float).reshape(-1, 2)
    d = ray_from_film(xy, pred.R_a, pred.camera)
    c = np.asarray(pred.center_a_m, float)
    dz = np.where(np.abs(d[:, 2]) > 1e-9, d[:, 2], -1e-9)
    out = []
    for z in (pred.z_min_m, pred.z_max_m):
        t = (z - c[2]) / dz
        ground = c + t[:, None] * d
        out.append(project(ground, np.asarray(pred.center_b_m, float), np.asarray(pred.R_b, float), pred.camera))
    return out[0], out[1]


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points p from segments a-b, broadcast over leading axes (..., 2)."""
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-18), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


@dataclass(kw_only=True)
class PairMatches:
    """Verified matches of one pair: feature rows in each image, score, and the two-view geometry (film mm)."""

    image_a: int
    image_b: int
    idx_a: np.ndarray  # (k,) rows of image a's Features
    idx_b: np.ndarray  # (k,) rows of image b's Features
    score: np.ndarray  # (k,) 1 - d1 / d2 of the ratio test (higher is better)
    geometry: str  # "fundamental", "homography" or "none"
    model: np.ndarray  # (3, 3) F (x_b^T F x_a = 0) or H (x_b ~ H x_a), film mm; zeros for none
    stats: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.idx_a.shape[0])


def _root(desc: np.ndarray, root_sift: bool) -> np.ndarray:
    """Unit-norm float32 descriptors (RootSIFT when asked)."""
    d = np.asarray(desc, np.float32)
    if root_sift:
        d = np.sqrt(d / np.maximum(d.sum(axis=1, keepdims=True), 1e-9))
    else:
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    return np.ascontiguousarray(d)


def _two_nn_brute(da: np.ndarray, db: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best index in b, best and second distances, for every row of da (unit descriptors)."""
    n = len(da)
    best = np.full(n, -1, np.int64)
    d1 = np.full(n, np.inf)
    d2 = np.full(n, np.inf)
    if len(db) == 0 or n == 0:
        return best, d1, d2
    if len(db) == 1:
        best[:] = 0
        d1[:] = np.linalg.norm(da - db[0], axis=1)
        return best, d1, d2
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
    for i, m in enumerate(knn):
        if m:
            best[i], d1[i] = m[0].trainIdx, m[0].distance
            if len(m) > 1:
                d2[i] = m[1].distance
    return best, d1, d2


def _top2_rows(sim: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Column of the largest value of every row of sim, the largest and the second largest (sim is restored)."""
    r = np.arange(sim.shape[0])
    i1 = np.argmax(sim, axis=1)
    s1 = sim[r, i1].copy()
    sim[r, i1] = -np.inf
    s2 = np.max(sim, axis=1) if sim.shape[1] > 1 else np.full(len(r), -np.inf, sim.dtype)
    sim[r, i1] = s1
    return i1, s1, s2


def _two_nn_both(da: np.ndarray, db: np.ndarray, rows: int = 2048):
    """_two_nn_brute in both directions from one similarity matrix (unit descriptors: |a - b|^2 = 2 - 2 a.b),
    by BLAS in blocks of `rows` descriptors of a (bounded memory): (best, d1, d2) for a -> b and for b -> a."""
    na, nb = len(da), len(db)
    if na < 2 or nb < 2:
        return _two_nn_brute(da, db), _two_nn_brute(db, da)
    ab = np.empty(na, np.int64)
    as1, as2 = np.empty(na, np.float32), np.empty(na, np.float32)
    ba = np.zeros(nb, np.int64)
    bs1, bs2 = np.full(nb, -np.inf, np.float32), np.full(nb, -np.inf, np.float32)
    for r0 in range(0, na, rows):
        sim = da[r0:r0 + rows] @ db.T
        ab[r0:r0 + rows], as1[r0:r0 + rows], as2[r0:r0 + rows] = _top2_rows(sim)
        j1, c1, c2 = _top2_rows(sim.T)
        # merge this block's two best of every column (descriptor of b) with the running two best
        better = c1 > bs1
        bs2 = np.where(better, np.maximum(bs1, c2), np.maximum(bs2, c1))
        ba = np.where(better, j1 + r0, ba)
        bs1 = np.where(better, c1, bs1)

    def dist(sim_):
        return np.sqrt(np.maximum(2.0 - 2.0 * sim_.astype(np.float64), 0.0))

    return (ab, dist(as1), dist(as2)), (ba, dist(bs1), dist(bs2))


def _two_nn_guided(da, xa, db, xb, pred: PairPrediction, cell_mm: float):
    """As _two_nn_brute, but among the features of b within the tolerance of each a's predicted segment."""
    n = len(da)
    best = np.full(n, -1, np.int64)
    d1 = np.full(n, np.inf)
    d2 = np.full(n, np.inf)
    if n == 0 or len(db) == 0:
        return best, d1, d2
    s0, s1 = predict_segments(pred, xa)
    tol2 = pred.tolerance_mm**2
    seg = s1 - s0
    seg_l2 = np.maximum(np.sum(seg * seg, axis=1), 1e-18)
    lo_all = np.minimum(s0, s1) - pred.tolerance_mm
    hi_all = np.maximum(s0, s1) + pred.tolerance_mm
    # group the features of a by the cell of their predicted position; b sorted by x for range queries
    key = np.floor(0.5 * (s0 + s1) / cell_mm).astype(np.int64)
    key = key[:, 0] * 1_000_003 + key[:, 1]
    order = np.argsort(key, kind="stable")
    ks = key[order]
    bounds = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1], True])
    bx_order = np.argsort(xb[:, 0], kind="stable")
    bx = xb[bx_order, 0]
    for g0, g1 in zip(bounds[:-1], bounds[1:]):
        rows = order[g0:g1]
        lo, hi = lo_all[rows].min(axis=0), hi_all[rows].max(axis=0)
        c = bx_order[np.searchsorted(bx, lo[0]):np.searchsorted(bx, hi[0], side="right")]
        c = c[(xb[c, 1] >= lo[1]) & (xb[c, 1] <= hi[1])]
        if c.size == 0:
            continue
        # squared distance of every candidate from every row's segment
        rel = xb[c][None, :, :] - s0[rows][:, None, :]
        t = np.clip(np.einsum("rcj,rj->rc", rel, seg[rows]) / seg_l2[rows][:, None], 0.0, 1.0)
        foot = rel - t[..., None] * seg[rows][:, None, :]
        near = np.einsum("rcj,rcj->rc", foot, foot) <= tol2
        dist2 = 2.0 - 2.0 * (da[rows] @ db[c].T)
        dist2[~near] = np.inf
        if c.size == 1:
            ok = np.isfinite(dist2[:, 0])
            best[rows] = np.where(ok, c[0], -1)
            d1[rows] = np.sqrt(np.maximum(dist2[:, 0], 0.0))
            continue
        two = np.argpartition(dist2, 1, axis=1)[:, :2]
        dd = np.take_along_axis(dist2, two, axis=1)
        swap = dd[:, 1] < dd[:, 0]
        two[swap] = two[swap][:, ::-1]
        dd[swap] = dd[swap][:, ::-1]
        ok = np.isfinite(dd[:, 0])
        best[rows] = np.where(ok, c[two[:, 0]], -1)
        d1[rows] = np.sqrt(np.maximum(dd[:, 0], 0.0))
        d2[rows] = np.sqrt(np.maximum(dd[:, 1], 0.0))
    return best, d1, d2


def _window_offset(t: np.ndarray) -> float:
    """Offset d closest to 0 such that [d, d + 1] holds as many of the values t as any unit window."""
    ts = np.sort(t)
    if ts.size == 0:
        return 0.0
    count = np.searchsorted(ts, ts + 1.0, side="right") - np.arange(ts.size)
    best = count.max()
    starts = np.flatnonzero(count == best)
    lo = ts[starts + best - 1] - 1.0  # every offset in [lo, hi] keeps the same points inside
    hi = ts[starts]
    cand = np.clip(0.0, lo, hi)
    return float(cand[np.argmin(np.abs(cand))])


def corrected_segment_distance(s0: np.ndarray, s1: np.ndarray, xy_b_mm: np.ndarray, iterations: int = 6
                               ) -> tuple[np.ndarray, np.ndarray]:
    """Distances (k,) mm of matches from their predicted segments after correcting the prediction's error.

    The POS prediction is wrong by a smooth map (EO errors): a homography T, fitted robustly to the feet
    of the matches on their (infinite) predicted lines, removes its part across the lines. Along the lines
    it is confounded with the terrain height, so only a common offset of the segments is estimated: the
    one, nearest zero, that puts the most matches between z_min and z_max. What is left is the distance
    from the corrected segment: a match sliding along its epipolar line to a height outside the terrain's
    range is far from it. The along-line part of a rotation error (a tilt of the apparent terrain) is not
    corrected: give z_min/z_max a margin for it. Returns (distances, T).
    """
    T = np.eye(3)
    xy = np.asarray(xy_b_mm, np.float64)
    use = np.ones(len(xy), bool)
    for it in range(iterations):
        t0 = cv2.perspectiveTransform(s0[None].astype(np.float64), T)[0]
        t1 = cv2.perspectiveTransform(s1[None].astype(np.float64), T)[0]
        ab = t1 - t0
        length = np.linalg.norm(ab, axis=1)
        t = np.sum((xy - t0) * ab, axis=1) / np.maximum(length**2, 1e-18)
        perp = np.linalg.norm(t0 + t[:, None] * ab - xy, axis=1)
        if it == iterations - 1:
            break
        if it:
            use = perp <= max(3.0 * 1.4826 * float(np.median(perp)), 1e-4)
        if use.sum() < 8:
            break
        T_new, _ = cv2.findHomography((s0 + t[:, None] * (s1 - s0))[use], xy[use], 0)
        if T_new is None:
            break
        T = T_new
    offset = _window_offset(t[use])
    excess = np.maximum(0.0, np.maximum(offset - t, t - 1.0 - offset)) * length
    return np.hypot(perp, excess), T


def _ratio_pass(best, d1, d2, ratio):
    """Mask of rows with a best neighbour passing the ratio test (a lone candidate passes)."""
    return (best >= 0) & (d1 < ratio * d2)


def verify_geometry(xy_a_mm: np.ndarray, xy_b_mm: np.ndarray, threshold_mm: float,
                    options: MatchOptions = MatchOptions(), seed: int = 0) -> tuple[np.ndarray, str, np.ndarray]:
    """RANSAC in film mm: inlier mask (k,), the geometry kind and its 3 x 3 model (F or H)."""
    a = np.ascontiguousarray(xy_a_mm, np.float64).reshape(-1, 2)
    b = np.ascontiguousarray(xy_b_mm, np.float64).reshape(-1, 2)
    k = len(a)
    none = (np.zeros(k, bool), "none", np.zeros((3, 3)))
    if k < 8:
        return none
    cv2.setRNGSeed(seed)
    F_in, F = np.zeros(k, bool), None
    H_in, H = np.zeros(k, bool), None
    if options.geometry in ("auto", "fundamental"):
        # plain RANSAC: as good as MAGSAC++ at these inlier ratios and 30 x faster
        F, m = cv2.findFundamentalMat(a, b, cv2.FM_RANSAC, threshold_mm, options.ransac_confidence,
                                      options.ransac_max_iterations)
        if F is not None and m is not None and F.shape == (3, 3):
            F_in = m.ravel().astype(bool)
        else:
            F = None
    if options.geometry in ("auto", "homography"):
        H, m = cv2.findHomography(a, b, cv2.USAC_MAGSAC, threshold_mm, maxIters=options.ransac_max_iterations,
                                  confidence=options.ransac_confidence)
        if H is not None and m is not None:
            H_in = m.ravel().astype(bool)
        else:
            H = None
    if H is not None and (F is None or H_in.sum() >= options.planar_ratio * F_in.sum()):
        return H_in, "homography", H
    if F is not None:
        return F_in, "fundamental", F
    return none


def match_pair(feat_a: Features, feat_b: Features, options: MatchOptions = MatchOptions(),
               prediction: PairPrediction | None = None, image_a: int = 0, image_b: int = 1) -> PairMatches:
    """Verified matches of two images' features (see module); image_a/b are the indices reported back."""
    with blas_threads(options.blas_threads):
        return _match_pair(feat_a, feat_b, options, prediction, image_a, image_b)


def _match_pair(feat_a: Features, feat_b: Features, options: MatchOptions, prediction: PairPrediction | None,
                image_a: int, image_b: int) -> PairMatches:
    t0 = time.perf_counter()
    name = f"pair ({feat_a.image_id or image_a}, {feat_b.image_id or image_b})"
    for f in (feat_a, feat_b):
        if f.descriptors.ndim != 2 or (len(f) and f.descriptors.shape[1] != 128):
            raise PairMatchingError(f"{name}: descriptors of {f.image_id} have shape {f.descriptors.shape}; "
                                    "expected (n, 128) SIFT")
    da, db = _root(feat_a.descriptors, options.root_sift), _root(feat_b.descriptors, options.root_sift)
    xa, xb = feat_a.xy_film_mm, feat_b.xy_film_mm
    guided = prediction is not None and options.guided
    if prediction is not None and not prediction.tolerance_mm > 0:
        raise PairMatchingError(f"{name}: prediction tolerance_mm must be positive (see tolerance_from_pos)")
    if guided:
        cell = max(4.0 * prediction.tolerance_mm, 12.0)
        ab, ad1, ad2 = _two_nn_guided(da, xa, db, xb, prediction, cell)
        ba, bd1, bd2 = _two_nn_guided(db, xb, da, xa, prediction.reversed(), cell) if options.mutual else (
            None, None, None)
    else:
        (ab, ad1, ad2), (ba, bd1, bd2) = _two_nn_both(da, db)  # both directions from one BLAS product
    keep = _ratio_pass(ab, ad1, ad2, options.ratio)
    ia = np.flatnonzero(keep)
    ib = ab[ia]
    if options.mutual:
        ia_ok = ba[ib] == ia
        ia, ib = ia[ia_ok], ib[ia_ok]
    n_putative = int(ia.size)
    score = 1.0 - ad1[ia] / np.where(np.isfinite(ad2[ia]), ad2[ia], np.maximum(ad1[ia], 1e-9) / 0.5)
    n_pred_rejected = 0
    if prediction is not None and not guided:
        s0, s1 = predict_segments(prediction, xa[ia])
        near = segment_distance(xb[ib], s0, s1) <= prediction.tolerance_mm
        n_pred_rejected = int((~near).sum())
        ia, ib, score = ia[near], ib[near], score[near]
    px_mm = 0.5 * (feat_a.pixel_mm * (1 << feat_a.level) + feat_b.pixel_mm * (1 << feat_b.level))
    threshold_mm = options.ransac_threshold_px * px_mm
    inl, kind, model = verify_geometry(xa[ia], xb[ib], threshold_mm, options, seed=image_a * 7919 + image_b)
    n_ransac = int(inl.sum())
    n_height_rejected = 0
    if prediction is not None and n_ransac >= 2 * options.min_inliers:
        # matches that slide along the epipolar line (periodic texture) leave the terrain's height range
        r = np.flatnonzero(inl)
        s0, s1 = predict_segments(prediction, xa[ia[r]])
        d, _ = corrected_segment_distance(s0, s1, xb[ib[r]])
        off = d > threshold_mm
        inl[r[off]] = False
        n_height_rejected = int(off.sum())
    stats = {"n_a": len(feat_a), "n_b": len(feat_b), "n_putative": n_putative,
             "n_prediction_rejected": n_pred_rejected, "n_ransac_inliers": n_ransac,
             "n_height_rejected": n_height_rejected, "n_inliers": int(inl.sum()), "guided": guided,
             "threshold_mm": threshold_mm}
    if inl.sum() < options.min_inliers:
        inl[:] = False
        kind, model = "none", np.zeros((3, 3))
    stats["seconds"] = time.perf_counter() - t0
    return PairMatches(image_a=image_a, image_b=image_b, idx_a=ia[inl], idx_b=ib[inl], score=score[inl],
                       geometry=kind, model=model, stats=stats)
