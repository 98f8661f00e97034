"""Approximate exterior orientation where the POS gives none: attitudes of near-vertical images that have a GNSS
position but no IMU attitude (a drone's EXIF, a photo index), and whole orientations of images without POS.

Attitudes. For two near-vertical images i, j over flat ground, the ideal image coordinates of a common point are
x = s Rk(kappa)^T (X - C)_xy (s = f / H, Rk a plane rotation), so the plane similarity that carries x_i into x_j
has the rotation kappa_i - kappa_j and the translation t = -s Rk(kappa_j)^T (C_j - C_i)_xy: its rotations fix the
kappas relative to each other (to a fraction of a degree), and its translation against the GNSS baseline fixes
kappa_j itself (to the GNSS error over the baseline). The relative kappas are chained along a spanning tree of the
strongest pairs and the one remaining offset is the weighted circular mean of the baseline estimates; phi = omega
= 0. The model is the vertical frame's: oblique images are out of its reach.

Images without POS (or without a connected attitude): spatial resection on the tie points intersected from the
images oriented so far, repeated while it orients more images.
No file I/O here."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .camera import Camera
from .intersection import ideal_from_film_full, intersect_points, resect_vertical
from .rotation import AngleConvention

MIN_COMMON = 8  # common points of a pair whose similarity counts
MIN_RESECTION = 6  # intersected tie points an image needs for a resection


@dataclass
class Approximation:
    """Approximate centres (n, 3) m and angles (n, 3) rad (NaN where none was found) and how each came about."""

    centers_m: np.ndarray
    angles_rad: np.ndarray
    source: list[str]  # per image: "pos", "pos + tie-point kappa", "tie-point resection" or "none"
    figures: dict = field(default_factory=dict)


def _similarity(a: np.ndarray, b: np.ndarray) -> tuple[float, float, np.ndarray, int]:
    """Plane similarity b ~ s R(theta) a + t, fitted with two rounds of outlier rejection: (theta, s, t, inliers)."""
    keep = np.ones(len(a), bool)
    for _ in range(3):
        za = a[keep, 0] + 1j * a[keep, 1]
        zb = b[keep, 0] + 1j * b[keep, 1]
        ma, mb = za.mean(), zb.mean()
        m = np.vdot(za - ma, zb - mb) / max(np.vdot(za - ma, za - ma).real, 1e-30)  # s e^{i theta}
        t = mb - m * ma
        res = np.abs((b[:, 0] + 1j * b[:, 1]) - (m * (a[:, 0] + 1j * a[:, 1]) + t))
        mad = np.median(res[keep])
        new = res <= max(3.0 * 1.4826 * mad, 1e-9)
        if new.sum() < MIN_COMMON or np.array_equal(new, keep):
            break
        keep = new
    return float(np.angle(m)), float(abs(m)), np.array([t.real, t.imag]), int(keep.sum())


def tie_point_kappas(image_index: np.ndarray, point_index: np.ndarray, xy_film_mm: np.ndarray, camera: Camera,
                     centers_m: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, dict]:
    """Kappa (rad) of the near-vertical images `targets` (bool, n) from the tie points and the centres' baselines
    (see the module text); NaN for an image that no pair connects. Figures: pairs used, the spread of the
    baseline estimates about the solution (deg) and the flying height the pairs' scales give (m)."""
    n = len(centers_m)
    ii, pp = np.asarray(image_index, int), np.asarray(point_index, int)
    ideal = ideal_from_film_full(np.asarray(xy_film_mm, float), camera)
    rows_of = {i: np.flatnonzero(ii == i) for i in np.flatnonzero(targets)}
    pairs = []  # (i, j, theta = kappa_i - kappa_j, kappa_j from the baseline, weight, height)
    idx = sorted(rows_of)
    for a_k, i in enumerate(idx):
        for j in idx[a_k + 1:]:
            common, ia, ja = np.intersect1d(pp[rows_of[i]], pp[rows_of[j]], return_indices=True)
            if common.size < MIN_COMMON:
                continue
            theta, _, t, inl = _similarity(ideal[rows_of[i][ia]], ideal[rows_of[j][ja]])
            if inl < MIN_COMMON:
                continue
            b = (centers_m[j] - centers_m[i])[:2]
            bl = float(np.hypot(*b))
            tl = float(np.hypot(*t))
            if bl <= 0 or tl <= 0:
                continue
            kappa_j = np.arctan2(-b[1], -b[0]) - np.arctan2(t[1], t[0])
            pairs.append((i, j, theta, kappa_j, inl * bl**2, camera.focal_mm * bl / tl))
    kappa = np.full(n, np.nan)
    if not pairs:
        return kappa, {"pairs": 0}
    # spanning forest of the strongest pairs (most inliers x baseline^2): relative kappas
    adj: dict[int, list] = {}
    for k, (i, j, theta, _, w, _) in enumerate(pairs):
        adj.setdefault(i, []).append((w, j, -theta))  # kappa_j = kappa_i - theta
        adj.setdefault(j, []).append((w, i, theta))
    rel = np.full(n, np.nan)
    comp = np.full(n, -1)
    for root in sorted(adj, key=lambda v: -sum(w for w, _, _ in adj[v])):
        if comp[root] >= 0:
            continue
        c = int(comp.max()) + 1
        rel[root], comp[root] = 0.0, c
        # Prim-like growth: always take the strongest edge leaving the tree
        frontier = [(w, root, j, d) for w, j, d in adj[root]]
        while frontier:
            frontier.sort(key=lambda e: e[0])
            w, a, bnode, d = frontier.pop()
            if comp[bnode] >= 0:
                continue
            rel[bnode], comp[bnode] = rel[a] + d, c
            frontier += [(w2, bnode, j2, d2) for w2, j2, d2 in adj[bnode] if comp[j2] < 0]
    spread = []
    for c in range(int(comp.max()) + 1):
        members = np.flatnonzero(comp == c)
        offs, wts = [], []
        for i, j, theta, kj, w, _ in pairs:
            if comp[j] == c:
                offs += [kj - rel[j], kj + theta - rel[i]]
                wts += [w, w]
        offs, wts = np.asarray(offs), np.asarray(wts)
        offset = float(np.angle(np.sum(wts * np.exp(1j * offs))))
        kappa[members] = np.angle(np.exp(1j * (rel[members] + offset)))
        spread += list(np.degrees(np.angle(np.exp(1j * (offs - offset)))))
    heights = [h for *_, h in pairs]
    return kappa, {"pairs": len(pairs), "components": int(comp.max()) + 1,
                   "baseline_kappa_spread_deg": round(float(np.median(np.abs(spread))), 2) if spread else None,
                   "flying_height_m": round(float(np.median(heights)), 1)}


def complete_orientations(image_index: np.ndarray, point_index: np.ndarray, xy_film_mm: np.ndarray,
                          sigma_mm: np.ndarray, n_points: int, camera: Camera, conv: AngleConvention | str,
                          centers_m: np.ndarray, angles_rad: np.ndarray, source: list[str] | None = None
                          ) -> Approximation:
    """The approximate orientation of every image: the given rows where complete (`source` says where they came
    from; default "pos"), kappa from the tie points where only the centre is known (phi = omega = 0), then
    resections on intersected tie points for the rest."""
    C = np.array(centers_m, float)
    A = np.array(angles_rad, float)
    n = len(C)
    has_c = np.all(np.isfinite(C), axis=1)
    has_a = np.all(np.isfinite(A), axis=1)
    source = [(source[i] if source else "pos") if c and a else "none" for i, (c, a) in enumerate(zip(has_c, has_a))]
    figures: dict = {}
    need_kappa = has_c & ~has_a
    if need_kappa.any():
        kappa, figures["kappa"] = tie_point_kappas(image_index, point_index, xy_film_mm, camera, C, has_c)
        ok = need_kappa & np.isfinite(kappa)
        A[ok] = np.column_stack([np.zeros(ok.sum()), np.zeros(ok.sum()), kappa[ok]])
        for i in np.flatnonzero(ok):
            source[i] = "pos + tie-point kappa"
        C[need_kappa & ~ok] = np.nan  # unconnected: a resection below, from its own tie points
    ii, pp = np.asarray(image_index, int), np.asarray(point_index, int)
    xy = np.asarray(xy_film_mm, float)
    sg = np.asarray(sigma_mm, float)
    resected = 0
    for _ in range(n):
        done = np.all(np.isfinite(C), axis=1) & np.all(np.isfinite(A), axis=1)
        if done.all() or not done.any():
            break
        sel = done[ii]
        X, _ = intersect_points(ii[sel], pp[sel], xy[sel], sg[sel], n_points, np.where(done[:, None], C, 0.0),
                                np.where(done[:, None], A, 0.0), conv, camera)
        progress = False
        for i in np.flatnonzero(~done):
            r = np.flatnonzero((ii == i) & np.all(np.isfinite(X[pp]), axis=1))
            if r.size < MIN_RESECTION:
                continue
            try:
                C[i], A[i] = resect_vertical(xy[r], X[pp[r]], camera, conv)
            except Exception:  # a degenerate point set: left for the error below
                continue
            if np.all(np.isfinite(C[i])) and np.all(np.isfinite(A[i])):
                source[i] = "tie-point resection"
                resected += 1
                progress = True
        if not progress:
            break
    figures["resected"] = resected
    return Approximation(C, A, source, figures)
