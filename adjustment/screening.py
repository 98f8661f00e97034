"""Gross-error screening before the bundle adjustment: which image has a wrong (or swapped) POS, which surveyed
point is off, and whether the POS-oriented model shows a height scale error (a camera hint).

A least-squares adjustment started from a gross error may never converge, and its data snooping then has
nothing to test. The screening works on direct georeferencing (seed eqs. 3-5) with robust statistics only:

1. Every pair of images that shares tie points is intersected from the POS orientations, two rays at a time.
   A wrong or swapped POS shows in every pair of its image: the rays miss each other (a displacement across
   the base, an attitude error) or meet at heights far from the ground (a displacement along the base), or
   behind the cameras. An image is suspect when the median of its pairs' anomalies exceeds the tolerance;
   two suspects whose anomalies vanish when their POS rows are exchanged are named as a swap; a single
   suspect is resected from the points its good neighbours intersect and the resection is compared with its
   POS (position and attitude differences).
2. Every surveyed point measured in images with good POS is intersected (one ray meets the surveyed height)
   and compared with its survey. The part common to all points (the POS's systematic error: boresight,
   GNSS shift, datum) is removed with the median; a point whose remainder exceeds the tolerance is named.
   With one or two points only an implausible absolute discrepancy (beyond MAX_DG_FRACTION of the flying
   height) is named.
3. A common height discrepancy of the surveyed points beyond SCALE_HINT_FRACTION of the flying height is what
   a focal length that many percent off (or a height datum error) produces: the camera hint.

Arrays and dataclasses in and out; the pipeline decides whether findings stop the run.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .block import Block
from .intersection import resect_vertical
from .rotation import AngleConvention, angles_from_rotation
from .stereo import eo_from_block_pos, rays_from_film, space_intersection

MAX_RAYS_PER_POINT = 8  # pairs are formed among a point's first rays only (8 rays: 28 pairs)
HEIGHT_TOLERANCE = 0.15  # a pair whose points meet further from the ground than this fraction of the flying
#                         height (beyond the terrain's own spread) is anomalous
MISS_FACTOR = 10.0  # a pair whose rays miss by this many times the block's median miss is anomalous
MISS_FLOOR_UM = 50.0  # ... and by at least this much at film scale
GCP_FACTOR = 5.0  # a surveyed point whose discrepancy (common part removed) exceeds this many robust sigmas
GCP_FLOOR_FRACTION = 0.01  # ... and this fraction of the flying height is named
MAX_DG_FRACTION = 0.04  # direct georeferencing off by more than this fraction of the flying height (2.3 deg of
#                        attitude) is not a POS's systematic error
SCALE_HINT_FRACTION = 0.03  # a common height discrepancy beyond this fraction of the flying height: camera hint
MAX_SWAP_SUSPECTS = 12  # swaps are tried among the worst suspects only


@dataclass(frozen=True)
class Finding:
    """One suspected gross error: its kind, what it names and a sentence for the user."""

    kind: str  # "pos", "swapped_pos", "gcp", "camera"
    names: tuple[str, ...]  # the image ids or point ids
    message: str
    magnitude_m: float = float("nan")  # the discrepancy at ground scale, m (nan where not a length)


@dataclass
class Screening:
    """The screening's findings and the figures they rest on."""

    findings: list[Finding] = field(default_factory=list)
    flying_height_m: float = float("nan")  # median camera height over the ground level
    ground_m: float = float("nan")  # the ground level (median height of the pair intersections or the GCPs)
    n_pairs: int = 0
    image_score: dict[str, float] = field(default_factory=dict)  # median pair anomaly per image (1 = tolerance)
    gcp_discrepancy_m: dict[str, list[float]] = field(default_factory=dict)  # DG - survey per surveyed point
    note: str = ""

    @property
    def gross(self) -> list[Finding]:
        """The findings that are gross errors of the inputs (not hints)."""
        return [f for f in self.findings if f.kind != "camera"]

    def summary(self) -> dict:
        return {"findings": [{"kind": f.kind, "names": list(f.names), "message": f.message,
                              "magnitude_m": None if not np.isfinite(f.magnitude_m) else float(f.magnitude_m)}
                             for f in self.findings],
                "flying_height_m": float(self.flying_height_m), "n_pairs": self.n_pairs, "note": self.note,
                "image_score": {k: float(v) for k, v in self.image_score.items()},
                "gcp_discrepancy_m": self.gcp_discrepancy_m}


def _pair_rays(block: Block, centers: np.ndarray, R: np.ndarray, usable: np.ndarray, images=None):
    """Every pair of rays of the same point between two images with POS: image i, j, point, the midpoint
    height, the miss at film scale (mm) and whether the rays meet in front of both cameras. With ``images``,
    only the points those images observe."""
    o = block.observations
    keep = usable[o.image_index]
    if images is not None:
        keep &= np.isin(o.point_index, o.point_index[np.isin(o.image_index, images)])
    sel = np.flatnonzero(keep)
    order = sel[np.lexsort((o.image_index[sel], o.point_index[sel]))]
    pts = o.point_index[order]
    starts = np.flatnonzero(np.r_[True, pts[1:] != pts[:-1]]) if len(order) else np.zeros(0, int)
    ends = np.r_[starts[1:], len(order)]
    a_idx, b_idx = [], []
    for s, e in zip(starts, ends):
        rows = order[s:min(e, s + MAX_RAYS_PER_POINT)]
        if len(rows) < 2:
            continue
        ia, ib = np.triu_indices(len(rows), 1)
        a_idx.append(rows[ia])
        b_idx.append(rows[ib])
    if not a_idx:
        return None
    ka, kb = np.concatenate(a_idx), np.concatenate(b_idx)
    ia, ib = o.image_index[ka], o.image_index[kb]
    d1 = rays_from_film(o.xy_film_mm[ka], R[ia], block.camera)
    d2 = rays_from_film(o.xy_film_mm[kb], R[ib], block.camera)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    d2 /= np.linalg.norm(d2, axis=1, keepdims=True)
    o1, o2 = centers[ia], centers[ib]
    w = o1 - o2
    b = np.einsum("ij,ij->i", d1, d2)
    d = np.einsum("ij,ij->i", d1, w)
    e = np.einsum("ij,ij->i", d2, w)
    den = np.maximum(1.0 - b * b, 1e-12)
    s = (b * e - d) / den
    t = (e - b * d) / den
    p1 = o1 + s[:, None] * d1
    p2 = o2 + t[:, None] * d2
    miss_mm = np.linalg.norm(p1 - p2, axis=1) * block.camera.focal_mm / np.maximum(np.abs(s), 1e-3)
    front = (s > 0) & (t > 0) & (1.0 - b * b > 1e-10)
    return ia, ib, 0.5 * (p1[:, 2] + p2[:, 2]), miss_mm, front


@dataclass
class _Pairs:
    i: np.ndarray
    j: np.ndarray
    height: np.ndarray  # median midpoint height of the pair's points, m
    miss_mm: np.ndarray  # median miss at film scale, mm
    behind: np.ndarray  # fraction of the pair's rays meeting behind a camera


def _group_median(key: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Median of values per key in 0..n-1 (NaN for keys without values), by one sort."""
    out = np.full(n, np.nan)
    if key.size == 0:
        return out
    order = np.lexsort((values, key))
    k, v = key[order], values[order]
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    counts = np.diff(np.r_[starts, len(k)])
    lo = starts + (counts - 1) // 2
    hi = starts + counts // 2
    out[k[starts]] = 0.5 * (v[lo] + v[hi])
    return out


def _pairs(block: Block, centers, R, usable, images=None) -> _Pairs | None:
    rays = _pair_rays(block, centers, R, usable, images)
    if rays is None:
        return None
    ia, ib, h, miss, front = rays
    n = len(block.image_ids)
    uk, inv = np.unique(ia * n + ib, return_inverse=True)
    total = np.bincount(inv, minlength=len(uk))
    infront = np.bincount(inv, weights=front, minlength=len(uk))
    return _Pairs(uk // n, uk % n, _group_median(inv[front], h[front], len(uk)),
                  _group_median(inv[front], miss[front], len(uk)), 1.0 - infront / total)


def _pair_anomaly(p: _Pairs, ground: float, flying: float, height_tol: float, miss_tol_mm: float) -> np.ndarray:
    """Anomaly of every pair in units of its tolerance (1 = at the tolerance; inf: rays behind the cameras)."""
    a_h = np.abs(p.height - ground) / (height_tol * flying)
    a_m = p.miss_mm / miss_tol_mm
    a = np.fmax(a_h, a_m)
    a[~np.isfinite(a) | (p.behind > 0.5)] = np.inf
    return a


def _image_scores(p: _Pairs, anomaly: np.ndarray, n_img: int) -> np.ndarray:
    """Median anomaly of every image's pairs (NaN for an image without pairs)."""
    a = np.where(np.isfinite(anomaly), anomaly, 1e300)
    s = _group_median(np.r_[p.i, p.j], np.r_[a, a], n_img)
    s[s >= 1e299] = np.inf
    return s


def _tolerances(p: _Pairs, centers, good_pairs=None):
    """Ground level, flying height and the height and miss tolerances, from the pairs (robustly)."""
    sel = np.isfinite(p.height) if good_pairs is None else (good_pairs & np.isfinite(p.height))
    if not sel.any():
        return None
    ground = float(np.median(p.height[sel]))
    flying = float(np.nanmedian(centers[:, 2]) - ground)
    if not flying > 0:
        return None
    spread = 1.4826 * float(np.median(np.abs(p.height[sel] - ground)))
    height_tol = max(HEIGHT_TOLERANCE, 5.0 * spread / flying)
    miss_tol = max(MISS_FACTOR * float(np.median(p.miss_mm[sel])), MISS_FLOOR_UM * 1e-3)
    return ground, flying, height_tol, miss_tol


def screen_block(block: Block, lever_arm_m=None, boresight_rad=None,
                 conv: AngleConvention | str = AngleConvention.PHI_OMEGA_KAPPA) -> Screening:
    """Screen a block with POS for gross errors before its adjustment (see the module docstring)."""
    out = Screening()
    if block.pos is None or len(block.pos.image_index) < 2:
        out.note = "no POS: nothing to screen"
        return out
    ids = list(block.image_ids)
    n_img = len(ids)
    centers, R = eo_from_block_pos(block, lever_arm_m, boresight_rad)
    usable = np.all(np.isfinite(centers), axis=1)
    pairs = _pairs(block, centers, R, usable)
    if pairs is None or len(pairs.i) < 3:
        out.note = "fewer than 3 image pairs share points: the POS cannot be screened"
        return out
    out.n_pairs = len(pairs.i)
    tol = _tolerances(pairs, centers)
    if tol is None:
        out.note = "the POS-oriented pairs do not meet below the cameras: nothing can be screened"
        return out
    ground, flying, h_tol, m_tol = tol
    anomaly = _pair_anomaly(pairs, ground, flying, h_tol, m_tol)
    # the tolerances again from the pairs that are not anomalous (a bad image's pairs pull the medians)
    tol2 = _tolerances(pairs, centers, anomaly <= 1.0)
    if tol2 is not None:
        ground, flying, h_tol, m_tol = tol2
        anomaly = _pair_anomaly(pairs, ground, flying, h_tol, m_tol)
    score = _image_scores(pairs, anomaly, n_img)
    out.ground_m, out.flying_height_m = ground, flying
    out.image_score = {ids[i]: float(score[i]) for i in range(n_img) if np.isfinite(score[i])}
    suspect = [int(i) for i in np.argsort(-np.nan_to_num(score, nan=-1.0, posinf=1e300)) if score[i] > 1.0]
    good = usable.copy()
    good[suspect] = False

    # swaps: two suspects whose pairs become normal with their POS exchanged
    swapped: set[int] = set()
    for a_pos, a in enumerate(suspect[:MAX_SWAP_SUSPECTS]):
        for b in suspect[a_pos + 1:MAX_SWAP_SUSPECTS]:
            if a in swapped or b in swapped:
                continue
            c2, r2 = centers.copy(), R.copy()
            c2[[a, b]], r2[[a, b]] = centers[[b, a]], R[[b, a]]
            p2 = _pairs(block, c2, r2, usable, images=[a, b])
            if p2 is None:
                continue
            s2 = _image_scores(p2, _pair_anomaly(p2, ground, flying, h_tol, m_tol), n_img)
            if s2[a] <= 1.0 and s2[b] <= 1.0:
                swapped |= {a, b}
                dist = float(np.linalg.norm(centers[a] - centers[b]))
                out.findings.append(Finding(
                    "swapped_pos", (ids[a], ids[b]),
                    f"the POS rows of images {ids[a]!r} and {ids[b]!r} look swapped: their tie points fit only "
                    f"with the two rows exchanged ({dist:.0f} m apart); fix the image names of the two rows",
                    dist))
    singles = [i for i in suspect if i not in swapped]
    if singles:  # the points the good images intersect, once for every suspect's resection
        X, _ = space_intersection(block, centers, R, images=np.flatnonzero(good))
        for i in singles:
            out.findings.append(_single_pos_finding(block, i, centers, R, X, score[i], flying, conv))

    _screen_ground(block, centers, R, good, flying, out)
    return out


def _single_pos_finding(block: Block, i: int, centers, R, X, score: float, flying: float, conv) -> Finding:
    """A suspect image: resected from the points X its good neighbours intersect, compared with its POS."""
    ids = block.image_ids
    o = block.observations
    mine = np.flatnonzero(o.image_index == i)
    mine = mine[np.isfinite(X[o.point_index[mine], 0])]
    if np.isfinite(score):
        what = (f"image {ids[i]!r}: its POS does not fit its tie points (its image pairs' rays miss each other or "
                f"meet away from the ground, {score:.1f} times the tolerance)")
    else:
        what = f"image {ids[i]!r}: its POS does not fit its tie points (its image pairs' rays meet behind the cameras)"
    if len(mine) >= 4:
        try:
            C, ang = resect_vertical(o.xy_film_mm[mine], X[o.point_index[mine]], block.camera, conv)
        except Exception:  # a degenerate resection: keep the plain statement
            C = None
        if C is not None and np.all(np.isfinite(C)):
            dC = C - centers[i]
            pos_ang = np.array(angles_from_rotation(R[i][None], conv=conv)).ravel()
            dA = np.degrees((ang - pos_ang + np.pi) % (2 * np.pi) - np.pi)
            others = [k for k in range(len(ids)) if k != i and np.all(np.isfinite(centers[k]))]
            near = min(others, key=lambda k: np.linalg.norm(C - centers[k])) if others else None
            if near is not None and np.linalg.norm(C - centers[near]) < 0.2 * np.linalg.norm(dC):
                what += (f"; its tie points put it at image {ids[near]!r}'s POS position: is its row given the "
                         f"wrong image name?")
            elif np.linalg.norm(dC) > 0.02 * flying:
                what += (f"; a resection from {len(mine)} tie points puts the camera {np.linalg.norm(dC):.0f} m "
                         f"from its POS (dX, dY, dZ = {dC[0]:.0f}, {dC[1]:.0f}, {dC[2]:.0f} m)")
            if np.max(np.abs(dA)) > 1.0:
                names = ("phi", "omega", "kappa") if AngleConvention(conv) == AngleConvention.PHI_OMEGA_KAPPA \
                    else ("omega", "phi", "kappa")
                k = int(np.argmax(np.abs(dA)))
                what += f"; its attitude differs from the POS by {dA[k]:.1f} deg in {names[k]}"
            return Finding("pos", (ids[i],), what + "; fix its row in the pos file or remove the row",
                           float(np.linalg.norm(dC)))
    return Finding("pos", (ids[i],), what + "; check its row in the pos file", float("nan"))


def _screen_ground(block: Block, centers, R, good, flying: float, out: Screening) -> None:
    """Surveyed points intersected from the good images' POS, against their survey."""
    g = block.ground
    if len(g.point_index) == 0:
        return
    o = block.observations
    sig = np.asarray(g.sigma_xyz_m, float)
    surveyed = np.isfinite(sig)
    names, disc, horiz_only = [], [], []
    for k, p in enumerate(np.asarray(g.point_index, int)):
        rows = np.flatnonzero((o.point_index == p) & good[o.image_index])
        if rows.size == 0:
            continue
        ii = o.image_index[rows]
        d = rays_from_film(o.xy_film_mm[rows], R[ii], block.camera)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        Xs = np.asarray(g.xyz_m[k], float)
        if rows.size >= 2:
            M = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
            A, b = M.sum(0), np.einsum("kij,kj->i", M, centers[ii])
            ev = np.linalg.eigvalsh(A)
            if ev[0] < 1e-6 * ev[-1]:
                continue
            X = np.linalg.solve(A, b)
            only_xy = False
        else:  # one ray: where it meets the surveyed height
            if abs(d[0, 2]) < 1e-6:
                continue
            t = (Xs[2] - centers[ii[0], 2]) / d[0, 2]
            X = centers[ii[0]] + t * d[0]
            only_xy = True
        r = X - Xs
        r[~surveyed[k]] = np.nan
        if only_xy:
            r[2] = np.nan
        names.append(block.point_ids[p])
        disc.append(r)
        horiz_only.append(only_xy)
    if not names:
        return
    D = np.array(disc)
    out.gcp_discrepancy_m = {n: [None if not np.isfinite(v) else float(v) for v in r] for n, r in zip(names, D)}
    common = np.nanmedian(D, axis=0) if len(names) >= 3 else np.zeros(3)
    common = np.nan_to_num(common)
    rem = np.sqrt(np.nansum((D - common) ** 2, axis=1))
    if len(names) >= 3:
        robust = 1.4826 * float(np.median(rem))
        tol = max(GCP_FACTOR * robust, GCP_FLOOR_FRACTION * flying)
        label = f"the others' common discrepancy ({', '.join(f'{v:.1f}' for v in common)} m) removed"
    else:
        tol = MAX_DG_FRACTION * flying
        label = f"more than {100 * MAX_DG_FRACTION:g} % of the flying height, beyond a POS's systematic error"
    is_check = {block.point_ids[p]: bool(c) for p, c in zip(np.asarray(g.point_index, int), g.is_check)}
    for k in np.argsort(-rem):
        if rem[k] <= tol:
            break
        r = D[k] - common
        comp = ", ".join(f"d{c} {v:+.1f}" for c, v in zip("XYZ", r) if np.isfinite(v))
        out.findings.append(Finding(
            "gcp", (names[k],),
            f"surveyed point {names[k]!r} lies {rem[k]:.1f} m from where the POS-oriented images put it "
            f"({comp} m; {label}); check its coordinates and its image measurements"
            f"{'' if is_check[names[k]] else ', or make it a check point'}",
            float(rem[k])))
    # the camera hint: a common height discrepancy proportional to the flying height
    bad = {f.names[0] for f in out.findings if f.kind == "gcp"}
    dz_good = np.array([D[k, 2] for k in range(len(names)) if names[k] not in bad and np.isfinite(D[k, 2])])
    if dz_good.size >= 2 and np.all(np.sign(dz_good) == np.sign(dz_good[0])):
        dz_med = float(np.median(dz_good))
        frac = dz_med / flying  # of the flying height over the POS-oriented model's ground
        # the depths scale with f_given / f: f_given / f - 1 = -dz / (depth + dz)
        f_off = -dz_med / (flying + dz_med) if flying + dz_med > 0 else float("nan")
        if abs(frac) > SCALE_HINT_FRACTION:
            out.findings.append(Finding(
                "camera", tuple(n for n in names if n not in bad),
                f"the POS-oriented images put all {dz_good.size} surveyed heights {abs(frac) * 100:.1f} % of the "
                f"flying height {'too low' if frac < 0 else 'too high'} ({dz_med:+.1f} m): a focal "
                f"length about {abs(f_off) * 100:.0f} % {'too long' if frac < 0 else 'too short'}? (estimate it with "
                f"[adjustment] additional_parameters = [\"interior\"]), or the heights' datums ([import] pos_heights, "
                f"gcp_heights)", dz_med))
