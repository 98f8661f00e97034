"""Rank-defect diagnosis: parameters that the geometry itself confounds (fixed or merged by rule, with the
reason), and parameters that the observations leave undetermined (found numerically in the Schur
complement of the global parameters, named, and dropped or reported)."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import scipy.sparse as sp

from .errors import RankDefectError
from .parameters import GlobalLayout
from .posmodel import PosGroups
from .solver import Factor

REMEDY = {
    "gnss_shift": "add ground control (at least one full GCP, and GCPs or tie points reaching every strip that "
                  "has its own shift), or set gnss_shift='none'",
    "gnss_drift": "tie every strip with a drift to control (GCPs or cross-strip tie points), or use "
                  "gnss_drift='block' or 'none'",
    "imu_shift": "add ground control or set imu_shift='block' / 'none'",
    "imu_drift": "tie every strip with a drift to control, or use imu_drift='block' or 'none'",
    "lever_arm": "measure the lever arm and set estimate_lever_arm=False (or give lever_arm_sigma_m)",
    "boresight": "fly strips in opposite directions, or fix the boresight from a calibration "
                 "(estimate_boresight=False with boresight_rad)",
    "ap": "use fewer additional parameters or a smaller ap_sigma_um",
    "interior": "use a smaller interior_sigma_um or drop 'interior'",
}


def describe(names: list[str]) -> str:
    """Compact list of parameter names: ``gnss_shift_x_m[strip 0..8]``."""
    by_base: dict[str, list[str]] = defaultdict(list)
    order = []
    for n in names:
        base, _, grp = n.partition("[")
        if base not in by_base:
            order.append(base)
        by_base[base].append(grp.rstrip("]"))
    parts = []
    for base in order:
        grps = [g for g in by_base[base] if g]
        if not grps:
            parts.append(base)
        elif len(grps) == 1:
            parts.append(f"{base}[{grps[0]}]")
        else:
            kind = grps[0].split()[0]
            parts.append(f"{base}[{kind} {_runs([g.split()[-1] for g in grps])}]")
    return ", ".join(parts)


def _runs(nums: list[str]) -> str:
    """'0, 1, 2, 4' -> '0-2, 4' for integer labels (other labels are joined as they are)."""
    try:
        v = sorted(int(n) for n in nums)
    except ValueError:
        return ", ".join(nums)
    out, start = [], v[0]
    for a, b in zip(v, v[1:] + [None]):
        if b is None or b != a + 1:
            out.append(str(start) if start == a else f"{start}-{a}")
            start = b
    return ", ".join(out)


def _single_heading(headings: np.ndarray, groups: PosGroups, rows_image: np.ndarray) -> bool:
    """True when every group's exposures share one flight direction (mean resultant length > 0.9)."""
    h = headings[rows_image]
    for g in range(groups.n):
        z = np.exp(1j * h[groups.index == g])
        if z.size and abs(z.mean()) < 0.9:
            return False
    return True


def geometric_confounding(layout: GlobalLayout, R_approx: np.ndarray, pos_image: np.ndarray,
                          gnss_shift: PosGroups | None, imu_shift: PosGroups | None, nadir_tilt_deg: float
                          ) -> list[dict]:
    """Fix the parameters that a nadir block's geometry confounds with others, and say which and why.

    * boresight kappa and a constant IMU kappa shift are the same rotation about the vertical;
    * boresight phi/omega and the IMU phi/omega shifts are the same rotation when every shift group is flown
      in one direction (they separate only through opposite flight directions, where they flip sign);
    * the vertical lever arm and the GNSS Z shift move every antenna by the same vertical offset;
    * the horizontal lever arm and the GNSS X/Y shift separate only through opposite flight directions.
    """
    out: list[dict] = []
    if R_approx.size == 0:
        return out
    tilt = np.degrees(np.arccos(np.clip(R_approx[:, 2, 2], -1.0, 1.0)))
    if tilt.max() > nadir_tilt_deg:
        return out
    heading = np.arctan2(R_approx[:, 1, 0], R_approx[:, 0, 0])

    def merge(idx, into, reason):
        """Fix the still-free parameters among idx and record why."""
        idx = [int(i) for i in idx if layout.free[i]]
        if not idx:
            return
        layout.fix(idx, "merged")
        out.append({"parameters": [layout.names[i] for i in idx], "action": "fixed at its known/approximate "
                    f"value; its effect is absorbed by {into}", "reason": reason, "kind": "geometry"})

    def free_group(idx: np.ndarray) -> bool:
        """A shift group absorbs a confounded parameter only when it is free (no a-priori sigma)."""
        return idx.size > 0 and bool(np.all(layout.free[idx.ravel()] & ~np.isfinite(layout.prior_sigma[idx.ravel()])))

    if layout.bore_idx is not None and imu_shift is not None and imu_shift.n and free_group(layout.imu_shift_idx):
        merge([layout.bore_idx[2]], "the IMU kappa shift",
              "a constant IMU kappa shift and the boresight kappa are one and the same rotation about the "
              "(near-vertical) camera axis")
        if _single_heading(heading, imu_shift, pos_image):
            merge(layout.bore_idx[:2], f"the IMU phi/omega shift of each {imu_shift.grouping.value}",
                  f"every IMU-shift group ({imu_shift.grouping.value}) is flown in a single direction, so the "
                  f"boresight phi/omega and a constant phi/omega shift are the same rotation; they separate only "
                  f"through opposite flight directions within a group")
    if layout.lever_idx is not None and gnss_shift is not None and gnss_shift.n and \
            free_group(layout.gnss_shift_idx):
        merge([layout.lever_idx[2]], "the GNSS Z shift",
              "in a nadir block the vertical lever arm moves every antenna by the same height, exactly like a "
              "GNSS height shift")
        if _single_heading(heading, gnss_shift, pos_image):
            merge(layout.lever_idx[:2], f"the GNSS X/Y shift of each {gnss_shift.grouping.value}",
                  f"every GNSS-shift group ({gnss_shift.grouping.value}) is flown in a single direction, so the "
                  f"horizontal lever arm is a constant horizontal shift; it separates from the shift only "
                  f"through alternating flight directions")
    return out


def global_schur(S: sp.csc_matrix, n_img: int, full: Factor | None = None) -> tuple[np.ndarray, Factor]:
    """Normal matrix of the globals with EO and points eliminated: G = S_gg - S_ge S_ee^-1 S_eg.

    When the factor of the whole S is given and regular, G = (S^-1)_gg^-1 from n_g solves; otherwise (S
    singular: a rank defect) G comes from a factorisation of S_ee alone.
    """
    n_e = 6 * n_img
    S = sp.csc_matrix(S)
    n_g = S.shape[0] - n_e
    if full is not None and full.min_pivot > 1e-10:
        if n_g == 0:
            return np.zeros((0, 0)), full
        E = np.zeros((S.shape[0], n_g))
        E[n_e + np.arange(n_g), np.arange(n_g)] = 1.0
        Qgg = full.solve(E)[n_e:]
        G = np.linalg.inv(0.5 * (Qgg + Qgg.T))
        return 0.5 * (G + G.T), full
    See = S[:n_e, :n_e]
    fe = Factor(See, "exterior-orientation normal matrix")
    if fe.min_pivot < 1e-12:
        img = fe.min_pivot_column // 6
        raise RankDefectError(
            f"the exterior orientations have a datum defect (the orientation of image #{img} and others is not "
            f"determined, pivot {fe.min_pivot:.1e}): the observations fix neither the block's position, "
            f"scale and rotation nor every image; add ground control (at least 2 full GCPs and 1 height GCP "
            f"spread over the block) or GNSS/IMU observations, and check that every image has tie points")
    if S.shape[0] == n_e:
        return np.zeros((0, 0)), fe
    Seg = S[:n_e, n_e:].toarray()
    Sgg = S[n_e:, n_e:].toarray()
    G = Sgg - Seg.T @ fe.solve(Seg)
    return 0.5 * (G + G.T), fe


# when a null space joins several kinds, the first kind in this list is fixed: the system calibration
# (boresight, lever arm) is absorbed by the shifts, drifts by shifts, shifts only when nothing else is left
DROP_PRIORITY = ("boresight", "lever_arm", "imu_drift", "gnss_drift", "imu_shift", "gnss_shift", "interior", "ap")


def null_space_drops(G: np.ndarray, diag_before: np.ndarray, tol: float, kinds: list[str]
                     ) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """Globals to fix so that G becomes regular: (fixed indices, eigenvalue, indices in the null space).

    For each null space, of the kinds that take part in it (weight >= 0.2 x the largest) the first in
    DROP_PRIORITY is fixed, all its participating parameters at once; then the analysis repeats.
    """
    n = G.shape[0]
    keep = np.arange(n)
    drops: list[tuple[np.ndarray, float, np.ndarray]] = []
    while keep.size:
        Gk = G[np.ix_(keep, keep)]
        d = np.diag(Gk)
        lost = d <= tol * np.maximum(diag_before[keep], 1e-300)
        if np.any(lost):
            drops.append((keep[lost], 0.0, keep[lost]))
            keep = keep[~lost]
            continue
        s = 1.0 / np.sqrt(d)
        w, V = np.linalg.eigh(Gk * s[:, None] * s[None, :])
        null = w < tol
        if not np.any(null):
            break
        mass = np.linalg.norm(V[:, null], axis=1)
        part = mass >= 0.2 * mass.max()
        present = {kinds[i] for i in keep[part]}
        kind = next(k for k in DROP_PRIORITY if k in present)
        sel = part & np.array([kinds[i] == kind for i in keep])
        drops.append((keep[sel], float(w[null].min()), keep[part]))
        keep = keep[~sel]
    return drops


def weak_modes(G: np.ndarray, keep: np.ndarray, tol: float) -> list[tuple[np.ndarray, float]]:
    """Nearly singular directions of G restricted to ``keep``: (indices with large weight, eigenvalue)."""
    if keep.size == 0:
        return []
    Gk = G[np.ix_(keep, keep)]
    s = 1.0 / np.sqrt(np.diag(Gk))
    w, V = np.linalg.eigh(Gk * s[:, None] * s[None, :])
    out = []
    for k in np.flatnonzero(w < tol):
        mass = np.abs(V[:, k])
        out.append((keep[mass >= 0.5 * mass.max()], float(w[k])))
    return out
