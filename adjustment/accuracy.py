"""Accuracy of the adjustment: theoretical accuracy of points from Qxx through the Schur complement
(seed eqs. 9-10) and practical accuracy at check points (seed eq. 11, Table 2)."""

from __future__ import annotations

import numpy as np

from .solver import Factor, Normals, Reduced, pairs_within, selected_inverse


def _point_terms(obs_pt, Nep, Pinv):
    Yb = Nep @ Pinv[obs_pt]
    pa, pb = pairs_within(obs_pt)
    return Yb, pa, pb


def point_covariances(ne: Normals, red: Reduced, fac: Factor, chk: tuple[np.ndarray, Normals] | None,
                      method: str = "banded"):
    """Cofactor blocks (3 x 3) of every unknown point, Q_pp = N_pp^-1 + Z^T Q_rr Z with Z = N_rp N_pp^-1,
    without inverting the full normal matrix; likewise for check points whose rays stayed out of the
    adjustment (their normals in ``chk``). Also returns the EO cofactor blocks and Q_gg of the globals."""
    n_img = ne.n_img
    cols = ne.pg_cols
    sets = [(ne.obs_img, ne.obs_pt, ne.Nep, red.Pinv, red.PgY, ne.n_pt)]
    if chk is not None:
        pts, cne = chk
        Pinv_c = np.linalg.inv(cne.Npp)
        Npg_c = cne.Npg
        if Npg_c.shape[2] < cols.size:  # the links of geodetic points come last; check points have none
            Npg_c = np.concatenate([Npg_c, np.zeros((pts.size, 3, cols.size - Npg_c.shape[2]))], axis=2)
        PgY_c = Pinv_c @ Npg_c if cols.size else np.zeros((pts.size, 3, 0))
        sets.append((cne.obs_img, cne.obs_pt, cne.Nep, Pinv_c, PgY_c, pts.size))
    terms = []
    keys = []
    for oi, op, Nep, Pinv, PgY, n in sets:
        Yb, pa, pb = _point_terms(op, Nep, Pinv)
        terms.append((Yb, pa, pb))
        keys.append(oi[pa] * n_img + oi[pb])
    allkeys = np.concatenate(keys)
    uniq, inv = np.unique(allkeys, return_inverse=True)
    Qee_u, eo_diag, Qeg, Qgg = selected_inverse(fac, red.S, n_img, uniq // n_img, uniq % n_img, method=method)
    out = []
    start = 0
    for (oi, op, Nep, Pinv, PgY, n), (Yb, pa, pb) in zip(sets, terms):
        q = Qee_u[inv[start:start + pa.size]]
        start += pa.size
        contrib = Yb[pa].transpose(0, 2, 1) @ q @ Yb[pb]
        Q = Pinv.copy()
        np.add.at(Q, op[pa], contrib)
        if cols.size:
            cross = Yb.transpose(0, 2, 1) @ Qeg[oi][:, :, cols] @ PgY[op].transpose(0, 2, 1)
            np.add.at(Q, op, cross + np.transpose(cross, (0, 2, 1)))
            Q += PgY @ Qgg[np.ix_(cols, cols)] @ PgY.transpose(0, 2, 1)
        out.append(Q)
    chk_out = (chk[0], out[1]) if chk is not None else None
    return out[0], chk_out, eo_diag, Qgg


def theoretical_accuracy(sigma_xyz_m: np.ndarray) -> dict:
    """Block theoretical accuracy (seed eq. 10) from per-point sigmas (n, 3) m: x, y, xy, z (None if empty)."""
    s = np.asarray(sigma_xyz_m, float).reshape(-1, 3)
    ok = np.isfinite(s)  # per axis: points checked in planimetry or height only count where they are
    rms = [float(np.sqrt(np.mean(s[ok[:, c], c] ** 2))) if ok[:, c].any() else None for c in range(3)]
    xy = ok[:, 0] & ok[:, 1]
    return {"x": rms[0], "y": rms[1], "z": rms[2],
            "xy": float(np.sqrt(np.mean(s[xy, 0] ** 2 + s[xy, 1] ** 2))) if xy.any() else None}


def check_statistics(delta_m: np.ndarray) -> dict:
    """Practical accuracy at check points (seed eq. 11) and the signed maximal residuals (seed Table 2)."""
    d = np.asarray(delta_m, float).reshape(-1, 3)
    ok = np.isfinite(d)  # per axis: a point checked in planimetry or height only counts where it is
    out: dict = {"n": int(np.sum(ok.any(axis=1)))}
    for k, c in (("x", 0), ("y", 1), ("z", 2)):
        v = d[ok[:, c], c]
        out[f"rmse_{k}_m"] = float(np.sqrt(np.mean(v**2))) if v.size else None
        out[f"max_{k}_m"] = float(v[np.argmax(np.abs(v))]) if v.size else None
    xy = ok[:, 0] & ok[:, 1]
    out["rmse_xy_m"] = float(np.sqrt(np.mean(d[xy, 0] ** 2 + d[xy, 1] ** 2))) if xy.any() else None
    out["max_xy_m"] = float(np.hypot(d[xy, 0], d[xy, 1]).max()) if xy.any() else None
    return out
