"""Multi-image tracks from verified pairwise matches: union-find over the match graph, with conflicting
tracks (two features of one image) cut by re-joining their matches best score first and refusing every join
that would put a second feature of an image into a track.

A feature is addressed by ``(image, feature)``: the image index and the row in that image's ``Features``.
Pairwise matches are any objects with the attributes of ``matching.matchers.PairMatches``: ``image_a``,
``image_b``, ``idx_a``, ``idx_b`` (feature rows) and ``score`` (higher is better).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from . import MatchingError


class TrackError(MatchingError):
    """Tracks cannot be built from these matches (feature rows out of range, unknown image)."""


@dataclass(kw_only=True)
class Tracks:
    """Tracks as a table of observations sorted by track then image; track t is rows start[t]:start[t+1]."""

    obs_track: np.ndarray  # (m,) int, track index
    obs_image: np.ndarray  # (m,) int, image index
    obs_feature: np.ndarray  # (m,) int, row in that image's Features
    start: np.ndarray  # (n_tracks + 1,) int, CSR offsets into the observation rows
    score: np.ndarray  # (n_tracks,) mean matching score of the track's kept matches
    stats: dict = field(default_factory=dict)

    @property
    def n_tracks(self) -> int:
        """Number of tracks."""
        return int(self.start.shape[0] - 1)

    @property
    def n_images(self) -> np.ndarray:
        """Rays (images) per track, (n_tracks,)."""
        return np.diff(self.start)

    def __len__(self) -> int:
        return self.n_tracks

    def subset(self, keep: np.ndarray) -> "Tracks":
        """The tracks where keep (n_tracks,) is True, renumbered in order."""
        keep = np.asarray(keep, bool)
        if keep.shape != (self.n_tracks,):
            raise TrackError(f"keep has shape {keep.shape}, expected ({self.n_tracks},)")
        rows = keep[self.obs_track]
        new_index = np.cumsum(keep) - 1
        counts = self.n_images[keep]
        return Tracks(obs_track=new_index[self.obs_track[rows]], obs_image=self.obs_image[rows],
                      obs_feature=self.obs_feature[rows], start=np.r_[0, np.cumsum(counts)],
                      score=self.score[keep], stats=dict(self.stats, n_tracks=int(keep.sum())))


class _ConstrainedUnion:
    """Union-find whose sets may not share an image: a join of two sets that do is refused."""

    def __init__(self, nodes: np.ndarray, images: np.ndarray):
        self.parent = {int(n): int(n) for n in nodes}
        self.mask = {int(n): 1 << int(i) for n, i in zip(nodes, images)}  # bit set of the images in the set

    def find(self, a: int) -> int:
        p = self.parent
        root = a
        while p[root] != root:
            root = p[root]
        while p[a] != root:
            p[a], a = root, p[a]
        return root

    def union(self, a: int, b: int) -> bool:
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return True
        if self.mask[ra] & self.mask[rb]:
            return False
        self.parent[rb] = ra
        self.mask[ra] |= self.mask.pop(rb)
        return True


def build_tracks(n_features: Sequence[int], matches: Iterable, min_images: int = 2) -> Tracks:
    """Tracks from pairwise matches: union-find, conflicting components cut best score first (see module)."""
    n_features = np.asarray(n_features, np.int64)
    n_img = len(n_features)
    offset = np.r_[0, np.cumsum(n_features)]
    us, vs, ss = [], [], []
    for m in matches:
        a, b = int(m.image_a), int(m.image_b)
        if not (0 <= a < n_img and 0 <= b < n_img) or a == b:
            raise TrackError(f"matches of pair ({a}, {b}) name an image outside 0..{n_img - 1} or the same image "
                             "twice; give matches between two different images of the list")
        ia, ib = np.asarray(m.idx_a, np.int64), np.asarray(m.idx_b, np.int64)
        if ia.size and (ia.min() < 0 or ia.max() >= n_features[a] or ib.min() < 0 or ib.max() >= n_features[b]):
            raise TrackError(f"matches of pair ({a}, {b}) index features beyond the {n_features[a]} / "
                             f"{n_features[b]} features of the images; match the same Features that are counted")
        us.append(offset[a] + ia)
        vs.append(offset[b] + ib)
        ss.append(np.broadcast_to(np.asarray(m.score, float), ia.shape))
    u = np.concatenate(us) if us else np.zeros(0, np.int64)
    v = np.concatenate(vs) if vs else np.zeros(0, np.int64)
    s = np.concatenate(ss) if ss else np.zeros(0)
    node_image = np.repeat(np.arange(n_img), n_features)
    n_nodes = int(offset[-1])
    stats = {"n_matches": int(u.size)}

    graph = coo_matrix((np.ones(u.size), (u, v)), shape=(n_nodes, n_nodes))
    n_comp, comp = connected_components(graph, directed=False)
    used = np.zeros(n_nodes, bool)
    used[u], used[v] = True, True
    nodes = np.flatnonzero(used)
    # a component conflicts when it holds more features than distinct images
    c, im = comp[nodes], node_image[nodes]
    size = np.bincount(c, minlength=n_comp)
    pairs = np.unique(c.astype(np.int64) * n_img + im)
    distinct = np.bincount(pairs // n_img, minlength=n_comp)
    conflicting = np.flatnonzero(size > distinct)
    label = comp.astype(np.int64).copy()
    edge_kept = np.ones(u.size, bool)
    if conflicting.size:
        bad = np.zeros(n_comp, bool)
        bad[conflicting] = True
        e_bad = np.flatnonzero(bad[comp[u]])
        bad_nodes = nodes[bad[comp[nodes]]]
        cu = _ConstrainedUnion(bad_nodes, node_image[bad_nodes])
        for e in e_bad[np.argsort(-s[e_bad], kind="stable")]:
            if not cu.union(int(u[e]), int(v[e])):
                edge_kept[e] = False
        roots = np.array([cu.find(int(n)) for n in bad_nodes], np.int64)
        label[bad_nodes] = n_comp + roots  # new labels beyond the component labels
    stats.update(n_components=int(len(np.unique(comp[nodes]))), n_conflicting=int(conflicting.size),
                 n_matches_cut=int((~edge_kept).sum()))

    lab_nodes = label[nodes]
    uniq, track_of_node = np.unique(lab_nodes, return_inverse=True)
    counts = np.bincount(track_of_node, minlength=len(uniq))
    # score: mean of the kept matches inside each track
    lookup = np.full(n_nodes, -1, np.int64)
    lookup[nodes] = track_of_node
    tu = lookup[u[edge_kept]]
    score_sum = np.bincount(tu, weights=s[edge_kept], minlength=len(uniq))
    score_n = np.bincount(tu, minlength=len(uniq))
    score = score_sum / np.maximum(score_n, 1)
    keep_track = counts >= min_images
    new_index = np.cumsum(keep_track) - 1
    rows = keep_track[track_of_node]
    t_obs = new_index[track_of_node[rows]]
    n_obs = nodes[rows]
    order = np.lexsort((node_image[n_obs], t_obs))
    t_obs, n_obs = t_obs[order], n_obs[order]
    img_obs = node_image[n_obs]
    cnt = counts[keep_track]
    stats.update(n_tracks=int(keep_track.sum()),
                 rays_histogram={int(k): int(n) for k, n in zip(*np.unique(cnt, return_counts=True))})
    return Tracks(obs_track=t_obs, obs_image=img_obs, obs_feature=n_obs - offset[img_obs],
                  start=np.r_[0, np.cumsum(cnt)], score=score[keep_track], stats=stats)


# ------------------------------------------------------------------------------------- tie points


def assemble_tracks(features: Sequence, matches: Iterable, format_mm: tuple[float, float],
                    thinning=None) -> Tracks:
    """Tracks of all verified matches (build_tracks), thinned per image region (thinning.thin_tracks)."""
    from .thinning import ThinningOptions, thin_tracks

    opts = thinning if thinning is not None else ThinningOptions()
    tracks = build_tracks([len(f) for f in features], matches, min_images=opts.min_images)
    xy = _obs_values(tracks, [f.xy_film_mm for f in features])
    keep = thin_tracks(tracks, xy, format_mm, opts)
    kept = tracks.subset(keep)
    kept.stats = dict(tracks.stats, n_tracks_before_thinning=tracks.n_tracks, n_tracks=kept.n_tracks,
                      rays_histogram={int(k): int(n) for k, n in zip(*np.unique(kept.n_images, return_counts=True))})
    return kept


def _obs_values(tracks: Tracks, per_image: Sequence[np.ndarray]) -> np.ndarray:
    """Rows of per-image arrays gathered for every track observation, (m, ...)."""
    if len(tracks.obs_image) == 0:
        return np.zeros((0,) + np.asarray(per_image[0]).shape[1:]) if per_image else np.zeros((0, 2))
    out = np.empty((len(tracks.obs_image),) + np.asarray(per_image[0]).shape[1:])
    for i in np.unique(tracks.obs_image):
        rows = tracks.obs_image == i
        out[rows] = np.asarray(per_image[i])[tracks.obs_feature[rows]]
    return out


def keypoint_affine(size_ref_px, angle_ref_deg, size_px, angle_deg) -> np.ndarray:
    """Affines (k, 2, 2) from reference to search pixel offsets: scale ratio and rotation of SIFT keypoints."""
    s = np.asarray(size_px, float) / np.asarray(size_ref_px, float)
    d = np.radians(np.asarray(angle_deg, float) - np.asarray(angle_ref_deg, float))
    c, si = np.cos(d) * s, np.sin(d) * s
    return np.stack([np.stack([c, -si], -1), np.stack([si, c], -1)], -2)


@dataclass(frozen=True, kw_only=True)
class SearchJobs:
    """The least-squares matching work of one search image: start positions, affines and reference patches."""

    image: int
    obs_rows: np.ndarray  # (k,) rows of the plan's observation table
    colrow_init_px: np.ndarray  # (k, 2)
    affine_init: np.ndarray  # (k, 2, 2)
    ref_patches: np.ndarray  # (k, n, n) float32


@dataclass(kw_only=True)
class RefinementPlan:
    """Which observation of every track is its reference, and where LSM starts in the other images."""

    tracks: Tracks
    reference_row: np.ndarray  # (n_tracks,) observation row of the reference of every track
    colrow_px: np.ndarray  # (m, 2) keypoint positions of the observations, scan px
    xy_film_mm: np.ndarray  # (m, 2) keypoint positions in film mm
    affine_init: np.ndarray  # (m, 2, 2) reference -> observation pixel offsets (identity for references)

    def reference_positions(self, image: int) -> tuple[np.ndarray, np.ndarray]:
        """Tracks (k,) whose reference lies in this image and the reference positions (k, 2) scan px."""
        rows = self.reference_row[self.tracks.obs_image[self.reference_row] == image]
        return self.tracks.obs_track[rows], self.colrow_px[rows]

    def search_jobs(self, image: int, patches: dict[int, np.ndarray]) -> SearchJobs:
        """LSM jobs of one image; patches maps track -> reference patch (from lsm.reference_patches)."""
        t = self.tracks
        is_ref = np.zeros(len(t.obs_track), bool)
        is_ref[self.reference_row] = True
        rows = np.flatnonzero((t.obs_image == image) & ~is_ref)
        missing = [int(k) for k in t.obs_track[rows] if int(k) not in patches]
        if missing:
            raise TrackError(f"image {image}: no reference patch for track(s) {missing[:5]}; run "
                             "lsm.reference_patches on every image's reference_positions first")
        ref = np.stack([patches[int(k)] for k in t.obs_track[rows]]) if rows.size else np.zeros((0, 1, 1))
        return SearchJobs(image=image, obs_rows=rows, colrow_init_px=self.colrow_px[rows],
                          affine_init=self.affine_init[rows], ref_patches=ref.astype(np.float32))


def plan_refinement(tracks: Tracks, features: Sequence) -> RefinementPlan:
    """Reference of every track (its observation nearest the principal point) and LSM start values."""
    xy = _obs_values(tracks, [f.xy_film_mm for f in features])
    colrow = _obs_values(tracks, [f.colrow_px for f in features])
    size = _obs_values(tracks, [f.size_px for f in features])
    angle = _obs_values(tracks, [f.angle_deg for f in features])
    r2 = np.sum(xy * xy, axis=1)
    order = np.lexsort((r2, tracks.obs_track))  # by track, then by distance from the centre
    first = np.r_[True, tracks.obs_track[order][1:] != tracks.obs_track[order][:-1]]
    ref_row = np.empty(tracks.n_tracks, np.int64)
    ref_row[tracks.obs_track[order][first]] = order[first]
    rr = ref_row[tracks.obs_track]
    return RefinementPlan(tracks=tracks, reference_row=ref_row, colrow_px=colrow, xy_film_mm=xy,
                          affine_init=keypoint_affine(size[rr], angle[rr], size, angle))


@dataclass(kw_only=True)
class TiePoints:
    """Refined tie points: one row per observation, sorted by track then image."""

    obs_track: np.ndarray  # (m,) int, tie point (track) index 0..n_tracks-1
    obs_image: np.ndarray  # (m,) int
    colrow_px: np.ndarray  # (m, 2) scan px
    xy_film_mm: np.ndarray  # (m, 2) film mm
    sigma_px: np.ndarray  # (m,) LSM a-posteriori sigma, scan px (references: the track's median)
    sigma_mm: np.ndarray  # (m,) the same in film mm
    correlation: np.ndarray  # (m,) LSM correlation coefficient (references: 1)
    is_reference: np.ndarray  # (m,) bool
    n_tracks: int
    stats: dict = field(default_factory=dict)


def collect_tie_points(plan: RefinementPlan, results: dict, pixel_to_film: Sequence,
                       max_sigma_px: float = 0.5, min_images: int = 2) -> TiePoints:
    """Tie points from the LSM results {image: (SearchJobs, LsmResult)}; failed observations are dropped.

    pixel_to_film[i] is image i's pixel -> film transformation (anything features.PixelFilm accepts).
    """
    from .features import PixelFilm
    from .lsm import STATUS_NAMES

    t = plan.tracks
    m = len(t.obs_track)
    colrow = plan.colrow_px.copy()
    sigma = np.full(m, np.nan)
    corr = np.ones(m)
    ok = np.zeros(m, bool)
    ok[plan.reference_row] = True
    rejected: dict[str, int] = {}
    for image, (jobs, res) in results.items():
        if len(jobs.obs_rows) != len(res.status):
            raise TrackError(f"image {image}: {len(res.status)} LSM results for {len(jobs.obs_rows)} jobs; pass "
                             "the LsmResult of exactly these SearchJobs")
        good = res.ok & (res.sigma_px <= max_sigma_px)
        rows = jobs.obs_rows
        colrow[rows] = res.colrow_px
        sigma[rows] = res.sigma_px
        corr[rows] = res.correlation
        ok[rows] = good
        for code, n in zip(*np.unique(res.status[~good], return_counts=True)):
            key = STATUS_NAMES[code] if code else f"sigma above {max_sigma_px} px"
            rejected[key] = rejected.get(key, 0) + int(n)
    is_ref = np.zeros(m, bool)
    is_ref[plan.reference_row] = True
    not_run = ~is_ref & np.isnan(sigma)
    ok &= ~not_run
    # tracks keep >= min_images observations that passed
    n_ok = np.bincount(t.obs_track[ok], minlength=t.n_tracks)
    track_ok = n_ok >= min_images
    keep = ok & track_ok[t.obs_track]
    # reference sigma: the median of the track's refined observations
    med = np.full(t.n_tracks, np.nan)
    srows = np.flatnonzero(keep & ~is_ref)
    if srows.size:
        o = np.lexsort((sigma[srows], t.obs_track[srows]))
        tk, sg = t.obs_track[srows][o], sigma[srows][o]
        first = np.flatnonzero(np.r_[True, tk[1:] != tk[:-1]])
        cnt = np.diff(np.r_[first, tk.size])
        med[tk[first]] = 0.5 * (sg[first + (cnt - 1) // 2] + sg[first + cnt // 2])
    sigma[is_ref] = med[t.obs_track[is_ref]]
    new_index = np.cumsum(track_ok) - 1
    xy = np.empty((m, 2))
    s_mm = np.empty(m)
    for i in np.unique(t.obs_image[keep]):
        rows = keep & (t.obs_image == i)
        pf = PixelFilm(pixel_to_film[i])
        xy[rows] = pf.film_from_pixel(colrow[rows])
        s_mm[rows] = sigma[rows] * np.sqrt(np.abs(np.linalg.det(pf.jacobian(colrow[rows]))))
    rays = np.bincount(new_index[t.obs_track[keep]], minlength=int(track_ok.sum()))
    stats = {"n_tracks": int(track_ok.sum()), "n_observations": int(keep.sum()),
             "n_lsm_rejected": int((~ok & ~is_ref).sum()), "lsm_rejected": rejected,
             "n_observations_not_refined": int(not_run.sum()),
             "rays_histogram": {int(k): int(n) for k, n in zip(*np.unique(rays, return_counts=True))},
             "fraction_3_or_more_rays": float(np.mean(rays >= 3)) if rays.size else 0.0,
             "median_sigma_px": float(np.nanmedian(sigma[keep & ~is_ref])) if (keep & ~is_ref).any() else None}
    return TiePoints(obs_track=new_index[t.obs_track[keep]], obs_image=t.obs_image[keep], colrow_px=colrow[keep],
                     xy_film_mm=xy[keep], sigma_px=sigma[keep], sigma_mm=s_mm[keep], correlation=corr[keep],
                     is_reference=is_ref[keep], n_tracks=int(track_ok.sum()), stats=stats)


def image_statistics(tie: TiePoints, n_images: int, format_mm: tuple[float, float],
                     grid: tuple[int, int] = (3, 3)) -> dict:
    """Per image: tie points per region of the grid (3 x 3 Gruber by default), and mean rays per point."""
    from .thinning import region_counts, region_index

    reg = region_index(tie.xy_film_mm, format_mm, grid)
    counts = region_counts(tie.obs_image, reg, n_images, grid[0] * grid[1])
    rays = np.bincount(tie.obs_track, minlength=tie.n_tracks)[tie.obs_track]
    n = np.bincount(tie.obs_image, minlength=n_images)
    mean_rays = np.bincount(tie.obs_image, weights=rays, minlength=n_images) / np.maximum(n, 1)
    return {"points_per_region": counts, "points": n, "mean_rays_per_point": mean_rays}


def verify_tie_points(tie: TiePoints, threshold_px: float = 2.0, min_pairs: int = 15, confidence: float = 0.9999,
                      min_images: int = 2, seed: int = 0) -> TiePoints:
    """Tie points without the refined observations off their pair's epipolar geometry (LSM slipped onto a
    neighbouring look-alike): per (reference image, image) pair, a fundamental matrix is fitted by RANSAC to
    the refined scan positions (px) with threshold_px, and the non-reference observations outside it are
    dropped; tracks keep >= min_images observations. Pairs with fewer than min_pairs points are kept as they
    are (too few to judge), and so are near-planar pairs, where a homography explains nearly all of F's inliers
    (F is ill-determined there). The threshold is in full-resolution scan px, the precision of the refined
    points, not the features' pyramid level of the pair matching.
    """
    import cv2

    if threshold_px <= 0 or min_pairs < 8:
        raise TrackError(f"threshold_px {threshold_px} must be positive and min_pairs {min_pairs} >= 8")
    m = len(tie.obs_track)
    keep = np.ones(m, bool)
    ref_row = np.full(tie.n_tracks, -1, np.int64)
    ref_row[tie.obs_track[tie.is_reference]] = np.flatnonzero(tie.is_reference)
    others = np.flatnonzero(~tie.is_reference & (ref_row[tie.obs_track] >= 0))
    refs = ref_row[tie.obs_track[others]]
    key = tie.obs_image[refs].astype(np.int64) * (int(tie.obs_image.max(initial=0)) + 1) + tie.obs_image[others]
    n_tested = n_pairs = n_planar = 0
    for k in np.unique(key):
        sel = key == k
        if sel.sum() < min_pairs:
            continue
        a = np.ascontiguousarray(tie.colrow_px[refs[sel]], np.float64)
        b = np.ascontiguousarray(tie.colrow_px[others[sel]], np.float64)
        cv2.setRNGSeed(seed + int(k))
        F, mask = cv2.findFundamentalMat(a, b, cv2.FM_RANSAC, threshold_px, confidence, 5000)
        if F is None or mask is None or F.shape != (3, 3):
            continue
        inl = mask.ravel().astype(bool)
        # near-planar pairs (flat terrain, little parallax): F is ill-determined there and its RANSAC drops
        # good points and keeps slid ones; when a homography explains nearly all of F's inliers, the pair is
        # kept as it is (said in the stats)
        Hm, hmask = cv2.findHomography(a, b, cv2.RANSAC, threshold_px, maxIters=5000, confidence=confidence)
        if Hm is not None and hmask is not None and hmask.ravel().astype(bool).sum() >= 0.9 * inl.sum():
            n_planar += 1
            continue
        for _ in range(2):  # the minimal-sample model refitted to its inliers (8-point, normalised)
            if inl.sum() < 8:
                break
            F8, _m = cv2.findFundamentalMat(a[inl], b[inl], cv2.FM_8POINT)
            if F8 is None or F8.shape != (3, 3):
                break
            inl = _epipolar_distance_px(F8, a, b) <= threshold_px
        keep[others[sel][~inl]] = False
        n_tested += int(sel.sum())
        n_pairs += 1
    n_ok = np.bincount(tie.obs_track[keep], minlength=tie.n_tracks)
    track_ok = n_ok >= min_images
    keep &= track_ok[tie.obs_track]
    new_index = np.cumsum(track_ok) - 1
    rays = np.bincount(new_index[tie.obs_track[keep]], minlength=int(track_ok.sum()))
    stats = dict(tie.stats, n_tracks=int(track_ok.sum()), n_observations=int(keep.sum()),
                 n_epipolar_tested=n_tested, n_epipolar_pairs=n_pairs, n_epipolar_planar_pairs=n_planar,
                 n_epipolar_rejected=int(m - keep.sum()), epipolar_threshold_px=float(threshold_px),
                 rays_histogram={int(r): int(n) for r, n in zip(*np.unique(rays, return_counts=True))},
                 fraction_3_or_more_rays=float(np.mean(rays >= 3)) if rays.size else 0.0)
    return TiePoints(obs_track=new_index[tie.obs_track[keep]], obs_image=tie.obs_image[keep],
                     colrow_px=tie.colrow_px[keep], xy_film_mm=tie.xy_film_mm[keep], sigma_px=tie.sigma_px[keep],
                     sigma_mm=tie.sigma_mm[keep], correlation=tie.correlation[keep],
                     is_reference=tie.is_reference[keep], n_tracks=int(track_ok.sum()), stats=stats)


def _epipolar_distance_px(F: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Larger of the distances (k,) of b from the epipolar line F a and of a from F^T b (same units as a, b)."""
    ha, hb = np.c_[a, np.ones(len(a))], np.c_[b, np.ones(len(b))]
    la, lb = ha @ F.T, hb @ F  # lines in b, lines in a
    e = np.abs(np.sum(hb * la, axis=1))
    return np.maximum(e / np.maximum(np.hypot(la[:, 0], la[:, 1]), 1e-18),
                      e / np.maximum(np.hypot(lb[:, 0], lb[:, 1]), 1e-18))
