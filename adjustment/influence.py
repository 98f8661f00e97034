"""The influence of every observation on the adjustment: redundancy numbers (the diagonal of Qvv P), the
covariances the w-tests need and the effect of an observation on the points, from the adjustment's factor."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .bundle import Internals
from .solver import Factor, aggregator, pairs_within, reduce, segment_sum, selected_inverse


@dataclass
class Influence:
    """h_i = a_i^T Q_xx a_i per coordinate of every observation in the adjustment (problem row order), the effect
    of a unit weighted residual p_i v_i on the object points (max |Q_px a_i| over the affected points, m per
    unit of p v) and Q_gg of the free globals. Cofactors: unit weight, no sigma0 applied."""

    image_h: np.ndarray  # (n_rows, 2)
    image_effect: np.ndarray  # (n_rows, 2) on the observed point (0 for a fixed point)
    gnss_h: np.ndarray  # (m, 3)
    gnss_effect: np.ndarray  # (m, 3) largest over the points measured in the exposure's image
    imu_h: np.ndarray
    imu_effect: np.ndarray
    gcp_h: np.ndarray  # (n_gcp, 3)
    gcp_effect: np.ndarray
    prior_h: np.ndarray  # (n_prior,)
    Qgg: np.ndarray  # (n_g, n_g)
    pair_a: np.ndarray  # (n_pairs,) problem image rows a (sorted) ...
    pair_b: np.ndarray  # ... and b != a of the same point
    pair_h: np.ndarray  # (n_pairs, 2, 2) a_a^T Q_xx a_b (the residual cofactor is its negative)
    blocks: dict = field(default_factory=dict)  # group -> (n, c, c) a_i^T Q_xx a_i blocks (both coordinates)
    constraint_h: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (k,) c^T Q_gg c of the constraints
    geodetic_h: np.ndarray = field(default_factory=lambda: np.zeros((0, 1)))  # (n_geo, 1) problem rows
    geodetic_effect: np.ndarray = field(default_factory=lambda: np.zeros((0, 1)))  # on the larger of its points


def _sym(M: np.ndarray) -> np.ndarray:
    return M + M.transpose(0, 2, 1)


def _chunks(n: int, size: int):
    for c0 in range(0, n, size):
        yield slice(c0, min(n, c0 + size))


def compute_influence(internals: Internals, method: str = "banded", chunk: int = 100_000) -> Influence:
    """a_i^T Q_xx a_i of every observation from the Schur-complement blocks (module docstring).

    Work O(sum over points of rays^2) with the blocks of the image pairs that share a point; memory bounded by
    processing the ray pairs in chunks of ``chunk``. Q_pg is formed only for the image-related globals (APs,
    interior); the POS Jacobians' few global columns are used where the POS effect on points needs the rest.
    """
    I = internals
    ne, lin = I.normals, I.lin
    n_img, n_pt, n_g = ne.n_img, ne.n_pt, ne.n_g
    red = I.reduced if I.reduced is not None else reduce(ne, 0.0, I.plan)
    fac = I.factor if I.factor is not None else Factor(red.S, n_img=n_img)
    pa, pb = pairs_within(ne.obs_pt)
    uniq, inv = np.unique(ne.obs_img[pa] * n_img + ne.obs_img[pb], return_inverse=True)
    Qee_u, Qdiag, Qeg, Qgg = selected_inverse(fac, red.S, n_img, uniq // n_img, uniq % n_img, method=method)
    Pinv = red.Pinv
    cols = np.asarray(ne.pg_cols, int)
    k = cols.size
    n_o = ne.obs_pt.size
    Qeg_c = Qeg[:, :, cols]  # (n_img, 6, k) the image-related globals
    Qgg_cc = Qgg[np.ix_(cols, cols)]
    NpeT = ne.Nep.transpose(0, 2, 1)  # (n_o, 3, 6) = N_pe of each (point, image) observation
    # Q_pe for every observation (j, k), summed over the pairs of rays of the same point
    T = np.zeros((n_o, 3, 6))
    for s in _chunks(pa.size, chunk):
        T += segment_sum(aggregator(pb[s], n_o), NpeT[pa[s]] @ Qee_u[inv[s]])
    if k:
        T += ne.Npg[ne.obs_pt] @ Qeg_c[ne.obs_img].transpose(0, 2, 1)
    Qpe = -Pinv[ne.obs_pt] @ T
    del T
    agg_p = aggregator(ne.obs_pt, n_pt)
    if k:
        Qpg_c = -Pinv @ (segment_sum(agg_p, NpeT @ Qeg_c[ne.obs_img]) + ne.Npg @ Qgg_cc)  # (n_pt, 3, k)
    else:
        Qpg_c = np.zeros((n_pt, 3, 0))
    Sp = segment_sum(agg_p, Qpe @ ne.Nep)
    if k:
        Sp = Sp + Qpg_c @ ne.Npg.transpose(0, 2, 1)
    Qpp = Pinv - Sp @ Pinv
    Qpp = 0.5 * (Qpp + Qpp.transpose(0, 2, 1))

    # image observations (their global columns: the first ka of pg_cols; the links of geodetic points follow)
    ib = lin["image_blocks"]
    Ae, Ap, Ag, kk = ib.j_eo, ib.j_point, ib.j_glob, ib.image
    AeT, ApT, AgT = Ae.transpose(0, 2, 1), Ap.transpose(0, 2, 1), Ag.transpose(0, 2, 1)
    ka = Ag.shape[2]
    Qeg_a, Qgg_aa = Qeg_c[:, :, :ka], Qgg_cc[:ka, :ka]
    H = Ae @ Qdiag[kk] @ AeT
    if ka:
        H += _sym(Ae @ Qeg_a[kk] @ AgT) + Ag @ Qgg_aa @ AgT
    has = ib.point >= 0
    hr = np.flatnonzero(has)
    j = ib.point[has]
    Aph = Ap[hr]
    H[hr] += Aph @ Qpp[j] @ ApT[hr] + _sym(Aph @ Qpe @ AeT[hr])
    E = Qpp[j] @ ApT[hr] + Qpe @ AeT[hr]  # (n_o, 3, 2) effect on the own point of a unit p v
    if ka:
        QpgA = Qpg_c[j][:, :, :ka] @ AgT[hr]
        H[hr] += _sym(Aph @ QpgA)
        E = E + QpgA
    image_h = np.einsum("nii->ni", H)
    image_effect = np.zeros((kk.size, 2))
    image_effect[hr] = np.linalg.norm(E, axis=1)
    del E
    # a_a^T Q_xx a_b between different rays a, b of one point (for the correlation of their w-tests)
    off = np.flatnonzero(pa != pb)
    X = np.empty((off.size, 2, 2))
    for s in _chunks(off.size, chunk):
        o = off[s]
        a, b_ = pa[o], pb[o]
        ra, rb_ = hr[a], hr[b_]
        x = Ap[ra] @ Qpp[ne.obs_pt[a]] @ ApT[rb_] + Ap[ra] @ Qpe[b_] @ AeT[rb_] \
            + (Ap[rb_] @ Qpe[a] @ AeT[ra]).transpose(0, 2, 1) + Ae[ra] @ Qee_u[inv[o]] @ AeT[rb_]
        if ka:
            Qj = Qpg_c[ne.obs_pt[a]][:, :, :ka]
            x += Ag[ra] @ Qgg_aa @ AgT[rb_] + Ae[ra] @ Qeg_a[kk[ra]] @ AgT[rb_] \
                + (Ae[rb_] @ Qeg_a[kk[rb_]] @ AgT[ra]).transpose(0, 2, 1) + Ap[ra] @ Qj @ AgT[rb_] \
                + (Ap[rb_] @ Qj @ AgT[ra]).transpose(0, 2, 1)
        X[s] = x
    ra_all, rb_all = hr[pa[off]], hr[pb[off]]
    order = np.argsort(ra_all, kind="stable")

    def rows(name):
        """H blocks of a POS group and the largest effect on the points of its image."""
        rb = lin.get(f"{name}_blocks")
        if rb is None:
            return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3))
        Ae_, Ag_, k_ = rb.j_eo, rb.j_glob, rb.image
        m = k_.size
        AeT_ = Ae_.transpose(0, 2, 1)
        H_ = Ae_ @ Qdiag[k_] @ AeT_
        # the few global columns each row depends on (lever/boresight, its group's shift and drift)
        nzm = np.any(Ag_ != 0, axis=1) if n_g else np.zeros((m, 0), bool)
        K = int(nzm.sum(axis=1).max()) if nzm.size else 0
        nz = np.argsort(~nzm, axis=1, kind="stable")[:, :K]  # (m, K) nonzero columns first
        vals = np.take_along_axis(Ag_, nz[:, None, :], axis=2) if K else np.zeros((m, 3, 0))  # (m, 3, K)
        if K:
            QegA = np.einsum("mrk,mck->mrc", np.take_along_axis(Qeg[k_], nz[:, None, :], axis=2), vals)
            GgA = np.einsum("mkl,mcl->mkc", Qgg[nz[:, :, None], nz[:, None, :]], vals)  # Qgg[nz, nz] Ag^T
            H_ += _sym(Ae_ @ QegA) + vals @ GgA
        row_of = -np.ones(n_img, int)
        row_of[k_] = np.arange(m)
        t_rows = row_of[ne.obs_img]
        sel = np.flatnonzero(t_rows >= 0)
        E_ = np.zeros((n_o, 3, 3))
        E_[sel] = Qpe[sel] @ AeT_[t_rows[sel]]
        if K:
            # Q_pg(j) Ag^T = -N_pp^-1 (sum_t' N_pe(t') Q_eg(k_t') Ag^T + N_pg Q_gg[cols, :] Ag^T)
            S = np.zeros((n_o, 3, 3))
            use = np.flatnonzero(t_rows[pb] >= 0)
            for s in _chunks(use.size, chunk):
                u = use[s]
                rr = t_rows[pb[u]]
                Y = np.einsum("pkr,pck->prc", Qeg[ne.obs_img[pa[u]][:, None], :, nz[rr]], vals[rr])  # (p, 6, 3)
                S += segment_sum(aggregator(pb[u], n_o), NpeT[pa[u]] @ Y)
            if k:
                rr = t_rows[sel]
                Gc = np.einsum("pjk,pck->pjc", Qgg[cols[None, :, None], nz[rr][:, None, :]], vals[rr])
                S[sel] += ne.Npg[ne.obs_pt[sel]] @ Gc
            E_[sel] -= Pinv[ne.obs_pt[sel]] @ S[sel]
        eff = np.zeros((m, 3))
        np.maximum.at(eff, t_rows[sel], np.linalg.norm(E_[sel], axis=1))
        return np.einsum("nii->ni", H_), eff, H_

    gnss_h, gnss_eff, gnss_H = rows("gnss")
    imu_h, imu_eff, imu_H = rows("imu")
    gj = I.problem.gcp_unknown
    gcp_h = np.einsum("nii->ni", Qpp[gj]) if gj.size else np.zeros((0, 3))
    gcp_eff = np.linalg.norm(Qpp[gj], axis=1) if gj.size else np.zeros((0, 3))
    pc = np.asarray(lin["prior_cols"], int)
    prior_h = np.diag(Qgg)[pc] if pc.size else np.zeros(0)
    Cc = lin.get("constraint_coef", np.zeros((0, n_g)))
    constraint_h = np.einsum("kg,gh,kh->k", Cc, Qgg, Cc) if len(Cc) else np.zeros(0)
    # geodetic observations: functions of the copies of their points among the globals
    geo_h, geo_eff = np.zeros((0, 1)), np.zeros((0, 1))
    rb = lin.get("geodetic_blocks")
    if rb is not None:
        Ag_ = rb.j_glob[:, 0, :]
        QA = Ag_ @ Qgg
        geo_h = np.einsum("mg,mg->m", QA, Ag_)[:, None]
        geo_eff = np.zeros((Ag_.shape[0], 1))
        Pb = I.problem
        fpos = Pb.layout.free_position()
        for end in (Pb.geo_a, Pb.geo_b):  # the larger effect on its two points
            ok = np.flatnonzero(end >= 0)
            if ok.size:
                e = np.linalg.norm(np.take_along_axis(QA[ok], fpos[Pb.link_idx[end[ok]]], axis=1), axis=1)
                geo_eff[ok, 0] = np.maximum(geo_eff[ok, 0], e)
    return Influence(image_h, image_effect, gnss_h, gnss_eff, imu_h, imu_eff, gcp_h, gcp_eff, prior_h, Qgg,
                     ra_all[order], rb_all[order], X[order],
                     {"image": H, "gnss": gnss_H, "imu": imu_H, "gcp": Qpp[gj] if gj.size else np.zeros((0, 3, 3)),
                      "geodetic": geo_h[:, :, None]},
                     constraint_h, geo_h, geo_eff)
