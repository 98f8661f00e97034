"""Quality control of the bundle adjustment (seed section 3, WuCAPS features 6, 8 and 9): redundancy numbers,
Baarda data snooping with an iterative reweighting (Danish method) before it when there are many blunders,
internal and external reliability, variance component estimation per observation group, and the significance
and correlations of the additional parameters. `adjust_with_quality(block, options)` runs it all.

An *observation* is one row of a block table with its coordinates: an image point (x, y film, mm), a GNSS
antenna position (X, Y, Z, m), an IMU attitude (phi, omega, kappa, rad), a GCP (X, Y, Z, m) or the prior of a
global parameter (its unit). Each coordinate is tested; the observation is rejected as a whole. A rejected
observation stays in the adjustment with weight 0, so its residual is still computed, and it is reported with
its w-values and the reason. Fiducial marks are snooped in the inner orientation (adjustment/interior.py).

Redundancy numbers r_i = (Q_vv P)_ii = 1 - p_i a_i^T Q_xx a_i. The terms a_i^T Q_xx a_i come from the blocks of
Q_xx that the Schur complement on the points gives, never from a dense Q_vv: Q_rr of the reduced unknowns
(orientations e, globals g) from the selected inverse of the reduced system, and per point j and image k
observing it

    Q_pe(j, k) = -N_pp^-1 (sum_k' N_pe(j, k') Q_ee(k', k) + N_pg Q_ge(k)),
    Q_pg(j)    = -N_pp^-1 (sum_k' N_pe(j, k') Q_eg(k') + N_pg Q_gg),
    Q_pp(j)    = N_pp^-1 - (sum_k Q_pe(j, k) N_ep(k, j) + Q_pg N_gp) N_pp^-1,

which need Q_ee only for the image pairs that share a point (as the point covariances do); the cross terms
a_a^T Q_xx a_b between rays of one point come from the same blocks.

Test statistics (a-priori sigma of unit weight 1): w_i = v_i sqrt(p0_i) / sqrt(s_i) with p0_i the weight the
observation has when accepted, f_i the factor applied (1 accepted, 0 rejected, in (0, 1) while reweighted) and
s_i = 1 + p0 h (1 - 2 f) - f (1 - f) (p0 h)^2, h = a_i^T Q_xx a_i: Baarda's w-test for f = 1 (s = r). For a
rejected observation the w-values it would have if re-admitted (`readmission_w`, exact for its 2 or 3
coordinates). Minimal detectable blunder (internal reliability) nabla0_i = delta0 sigma_i / sqrt(r_i), delta0 =
z(1 - alpha/2) + z(beta0); its effect on the object point(s) (external reliability) |Q_px a_i p_i nabla0_i| in m
(the own point for image points and GCPs, the worst point of the image for GNSS and IMU), and Baarda's factor
delta0_bar = delta0 sqrt((1 - r_i) / r_i).

The procedure (`_QC.run`):

1. adjustment with the a-priori weights; the variance components are corrected at once where the robust
   estimate (1.4826 x the median |w| of the group) says they are grossly wrong;
2. Danish method (`danish` "auto": when many observations fail): weights of image points and GNSS positions
   times exp(1 - (w_D / c)^2) above c, w_D = v sqrt(p0) / sqrt(r0) with the r0 of step 1, re-adjusting until
   the weights settle; what ends below weight 0.01 is rejected;
3. data snooping: the failing observation with the largest joint test of its coordinates is rejected in every
   neighbourhood (observations sharing an image or a point; one per round for the GNSS, the IMU and the
   control: GCPs with the rays of control points), together with the rays of its point whose w-test it cannot
   be told from (correlation above snooping_max_correlation); re-adjust; repeat;
4. once nothing fails: rejected observations whose w would now pass are re-admitted (once), then Foerstner's
   variance components (sigma_g^2 = v_g^T P_g v_g / r_g, iterated; at convergence the iterated Helmert/BIQUE
   estimate) become the weights, and 3-4 repeat until nothing changes;
5. AP t-tests and correlations; with drop_aps the worst AP is fixed and 3-5 repeat;
6. the final adjustment with covariances.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import stats

from .block import Block
from .bundle import AdjustmentResult, Internals, Reweighting, adjust_internal
from .intersection import intersect_points
from .jacobians import image_model
from .options import AdjustmentOptions, DanishMode, SnoopingMode
from .rotation import rotation_derivatives, rotation_from_angles
from .solver import Factor, aggregator, pairs_within, reduce, segment_sum, selected_inverse
from .threads import blas_threads

__all__ = ["GroupQuality", "Influence", "QualityReport", "adjust_with_quality", "compute_influence",
           "danish_weight", "joint_test", "observation_statistics", "readmission_w"]

MIN_TESTABLE = 1e-3  # an observation whose redundancy (or s_i) is below this cannot be tested
UNCONTROLLED = 0.1  # redundancy numbers below this are reported as (nearly) uncontrolled
AP_KINDS = ("ap", "interior")
DANISH_STABLE = 0.05  # the reweighting has settled when at most a fraction DANISH_SETTLED of the weight
DANISH_SETTLED = 0.001  # factors changes by more than DANISH_STABLE in an iteration
DANISH_REJECT = 0.01  # the reweighting rejects what ends below this weight factor (|w_D| > 2.36 danish_c)
# far-reaching groups: one rejection per round
GLOBAL_KEY = {"gnss": "gnss", "imu": "imu", "gcp": "control", "geodetic": "geodetic"}
DEG = 180.0 / np.pi


# ------------------------------------------------------------------------------------------ influence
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
    fac = I.factor if I.factor is not None else Factor(red.S)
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


# ------------------------------------------------------------------------------------------ groups
@dataclass
class GroupQuality:
    """Quality figures of one observation group: one row per block-table row, one column per coordinate.
    Values in the report unit ``unit`` (um for image points, m, deg for the IMU, the parameter's unit)."""

    name: str  # image, gnss, imu, gcp, geodetic, prior
    unit: str
    components: tuple[str, ...]
    labels: list[str]  # "point @ image", image id, point id or parameter name
    point: list[str]  # point id ("" when none)
    image: list[str]  # image id ("" when none)
    status: np.ndarray  # (n,) used / rejected / dropped (its point lost its rays) / not used / check ray /
    #   check point / fixed control
    sigma: np.ndarray  # (n, c) sigma of the observation with the final weights (NaN when not in the adjustment)
    v: np.ndarray  # (n, c) residual adjusted - observed
    redundancy: np.ndarray  # (n, c) r_i (NaN unless used)
    w: np.ndarray  # (n, c) normalized residual; for a rejected observation the standardised predicted residual
    mdb: np.ndarray  # (n, c) minimal detectable blunder nabla0 (internal reliability)
    ext_point_m: np.ndarray  # (n, c) effect of a blunder of the MDB on the object point(s), m
    ext_factor: np.ndarray  # (n, c) delta0_bar = delta0 sqrt((1 - r) / r)
    weight_factor: np.ndarray  # (n,) final weight / a-priori weight (VCE; 0 for rejected)
    vce_group: list[str]  # (n,) the variance component of the row ("" when none)

    def __len__(self) -> int:
        return len(self.labels)


@dataclass
class _Rows:
    """Fixed description of a group's block rows and the driver's state over them (adjustment units)."""

    name: str
    comps: tuple[str, ...]
    unit: str
    scale: float  # adjustment unit -> report unit
    labels: list[str]
    point: np.ndarray  # (n,) block point index or -1
    image: np.ndarray  # (n,) block image index or -1
    base: np.ndarray  # (n, c) a-priori weight (adjustment units), 0 where the row never entered
    vce: np.ndarray  # (n,) variance-component index (-1: none)
    accepted: np.ndarray  # (n,) bool
    danish: np.ndarray  # (n,) weight factor of the reweighting

    @property
    def n(self) -> int:
        """Number of rows."""
        return len(self.labels)


@dataclass
class _Stats:
    """Statistics of one group from one adjustment (adjustment units)."""

    in_problem: np.ndarray  # (n,) bool
    v: np.ndarray  # (n, c)
    p: np.ndarray  # (n, c) weight used
    p0: np.ndarray  # (n, c) weight when accepted
    h: np.ndarray
    r: np.ndarray  # NaN unless used with weight > 0
    w: np.ndarray
    mdb: np.ndarray
    ext: np.ndarray
    dbar: np.ndarray
    rank: np.ndarray | None = None  # (n,) -log p of the observation's joint test (identification order)

    def obs_w(self) -> np.ndarray:
        """Largest |w| over the coordinates (NaN when untestable)."""
        a = np.abs(self.w)
        out = np.full(a.shape[0], np.nan)
        ok = np.any(np.isfinite(a), axis=1)
        out[ok] = np.nanmax(a[ok], axis=1)
        return out


def danish_weight(w_abs: np.ndarray, c: float) -> np.ndarray:
    """Danish-method weight factor: 1 for |w| <= c, exp(1 - (|w| / c)^2) above (continuous), floored at 1e-6."""
    w_abs = np.nan_to_num(np.asarray(w_abs, float), nan=0.0)
    return np.maximum(np.where(w_abs <= c, 1.0, np.exp(1.0 - (w_abs / c) ** 2)), 1e-6)


def readmission_w(v: np.ndarray, p0: np.ndarray, H: np.ndarray) -> np.ndarray:
    """w-values a left-out observation would have if re-admitted, from its predicted residual v (n, c), its
    weight p0 and H = a^T Q_xx a of the adjustment without it (n, c, c): with z = P^1/2 v and
    B = I + P^1/2 H P^1/2 (the cofactor of z), w = (B^-1 z)_c / sqrt((B^-1)_cc)."""
    sp_ = np.sqrt(p0)
    B = np.eye(v.shape[1])[None] + sp_[:, :, None] * H * sp_[:, None, :]
    Bi = np.linalg.inv(B)
    z = np.einsum("nij,nj->ni", Bi, sp_ * v)
    return z / np.sqrt(np.einsum("nii->ni", Bi))


def joint_test(v: np.ndarray, p: np.ndarray, H: np.ndarray) -> np.ndarray:
    """-log p-value of the joint test of all coordinates of each observation, T = v^T Q_vv^+ v ~ chi2(rank).

    Q_vv = P^-1 - H (its block for the observation); directions with a redundancy below MIN_TESTABLE are left
    out of T and of its degrees of freedom. Used to order the failing observations: for a blunder oblique to
    the axes it identifies the observation better than the largest per-coordinate |w| (NaN when p = 0).
    """
    out = np.full(v.shape[0], np.nan)
    ok = np.all(p > 0, axis=1)
    if not ok.any():
        return out
    sp_ = np.sqrt(p[ok])
    S = np.eye(v.shape[1])[None] - sp_[:, :, None] * H[ok] * sp_[:, None, :]
    lam, U = np.linalg.eigh(0.5 * (S + S.transpose(0, 2, 1)))
    z = np.einsum("nij,ni->nj", U, v[ok] * sp_)
    keep = lam > MIN_TESTABLE
    T = np.sum(np.where(keep, z**2 / np.where(keep, lam, 1.0), 0.0), axis=1)
    dof = keep.sum(axis=1)
    res = np.full(T.size, np.nan)
    has = dof > 0
    res[has] = -stats.chi2.logsf(T[has], dof[has])
    out[ok] = res
    return out


def observation_statistics(v, p, p0, f, h, effect, delta0: float) -> tuple:
    """Redundancy r = 1 - p h, w (module docstring), MDB nabla0 = delta0 / sqrt(p0 r), external effect and
    delta0_bar, for arrays of residuals v, weights used p, weights when accepted p0, factors f = p / p0."""
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(p > 0, 1.0 - p * h, np.nan)
        q = p0 * h
        s = 1.0 + q * (1.0 - 2.0 * f) - f * (1.0 - f) * q**2
        w = np.where((p0 > 0) & (s > MIN_TESTABLE), v * np.sqrt(p0) / np.sqrt(np.maximum(s, MIN_TESTABLE)), np.nan)
        ok = (p > 0) & (r > MIN_TESTABLE) & (f >= 1.0)
        mdb = np.where(ok, delta0 / np.sqrt(p0 * np.maximum(r, MIN_TESTABLE)), np.nan)
        ext = np.where(ok, effect * p * mdb, np.nan)
        dbar = np.where(ok, delta0 * np.sqrt(np.maximum(1.0 - r, 0.0) / np.maximum(r, MIN_TESTABLE)), np.nan)
    return r, w, mdb, ext, dbar


# ------------------------------------------------------------------------------------------ report
@dataclass
class QualityReport:
    """Everything the quality control found: per-group figures, rejections, variance components, AP tests."""

    alpha: float
    critical_w: float
    delta0: float
    groups: dict[str, GroupQuality]
    rejected: list[dict]  # one per rejected (or dropped) observation, in rejection order
    variance_components: list[dict]
    additional_parameters: list[dict]
    t_critical: float
    high_correlations: list[dict]
    redundancy_sum: float  # sum of the redundancy numbers of the weighted observations (= n - u)
    log: list[dict] = field(default_factory=list)
    settings: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """JSON-serialisable counts per group, variance components, AP tests and the worst reliabilities."""
        groups = {}
        worst = []
        for name, g in self.groups.items():
            if len(g) == 0:
                continue
            used = g.status == "used"
            r = g.redundancy[used]
            w = np.abs(g.w[used])
            ext = g.ext_point_m[used]
            mdb = g.mdb[used]
            groups[name] = {
                "unit": g.unit, "n": len(g), "n_used": int(used.sum()),
                "n_rejected": int(np.sum(g.status == "rejected")),
                "n_dropped": int(np.sum(g.status == "dropped")),
                "n_not_used": int(np.sum(~np.isin(g.status, ["used", "rejected", "dropped"]))),
                "redundancy": _f(np.nansum(r)), "mean_redundancy": _f(np.nanmean(r)) if r.size else None,
                "min_redundancy": _f(np.nanmin(r)) if np.isfinite(r).any() else None,
                "n_uncontrolled": int(np.sum(np.nanmin(np.where(np.isfinite(r), r, 1.0), axis=1) < UNCONTROLLED))
                if r.size else 0,
                "max_abs_w": _f(np.nanmax(w)) if np.isfinite(w).any() else None,
                "mean_mdb": _f(np.nanmean(mdb)) if np.isfinite(mdb).any() else None,
                "max_mdb": _f(np.nanmax(mdb)) if np.isfinite(mdb).any() else None,
                "max_ext_point_m": _f(np.nanmax(ext)) if np.isfinite(ext).any() else None,
            }
            if name == "prior":
                if not np.isin(g.status, ["used", "rejected"]).any():
                    del groups[name]  # no prior on any estimated parameter
                continue
            e = np.where(np.isfinite(g.ext_point_m), g.ext_point_m, -1.0).max(axis=1)
            for i in np.argsort(-e)[:10]:
                if e[i] > 0:
                    c = int(np.nanargmax(g.ext_point_m[i]))
                    worst.append({"group": name, "observation": g.labels[i], "component": g.components[c],
                                  "redundancy": _f(g.redundancy[i, c]), "mdb": _f(g.mdb[i, c]), "unit": g.unit,
                                  "ext_point_m": _f(g.ext_point_m[i, c])})
        worst.sort(key=lambda d: -d["ext_point_m"])
        return {
            "settings": self.settings,
            "critical_w": _f(self.critical_w), "delta0": _f(self.delta0),
            "fiducials": "snooped in the inner_orientation stage (its fiducials.csv), not in the adjustment",
            "groups": groups,
            "n_rejected": sum(1 for d in self.rejected if d["reason"] != "point lost its rays"),
            "n_dropped": sum(1 for d in self.rejected if d["reason"] == "point lost its rays"),
            "rejected": [{k: (_f(v) if isinstance(v, (float, np.floating)) else v) for k, v in d.items()}
                         for d in self.rejected[:50]],
            "variance_components": self.variance_components,
            "additional_parameters": self.additional_parameters, "t_critical": _f(self.t_critical),
            "high_correlations": self.high_correlations,
            "redundancy_sum": _f(self.redundancy_sum),
            "worst_external_reliability": worst[:10],
            "log": self.log,
        }


def _f(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if np.isfinite(x) else None


# ------------------------------------------------------------------------------------------ driver
def adjust_with_quality(block: Block, options: AdjustmentOptions | None = None) -> AdjustmentResult:
    """The adjustment with the quality control of the options: VCE, Danish reweighting, data snooping, AP
    tests; returns the final AdjustmentResult with ``quality`` (a QualityReport) and every rejection kept."""
    options = options or AdjustmentOptions()
    with blas_threads(options.blas_threads):
        return _QC(block, options).run()


class _QC:
    """State of one quality-controlled adjustment (rows, factors, rejections) and its steps."""

    def __init__(self, block: Block, options: AdjustmentOptions):
        self.block, self.options = block, options
        self.fast = replace(options, covariance=False)
        self.k = float(stats.norm.ppf(1.0 - options.snooping_alpha / 2.0))
        self.delta0 = self.k + float(stats.norm.ppf(options.reliability_power))
        self.rejected: list[dict] = []
        self._partner: dict = {}  # (group, row) -> (label of the observation it cannot be told from, correlation)
        self.readmitted: dict = {}  # (group, row) -> its rejection record, with the predicted |w| that passed
        self.stopped = False
        self.fixed: dict[str, str] = {}
        self.log: list[dict] = []
        self.round = 0
        self.vce_iterations = 0
        self.vce_converged = False
        self.danish_info: dict = {"ran": False}
        self.estimability = None

    # ---- adjustments
    def _reweighting(self, start: AdjustmentResult | None) -> Reweighting:
        g = self.rows
        fac = {}
        for name, R in g.items():
            var = np.where(R.vce >= 0, self.vce_var[np.maximum(R.vce, 0)], 1.0)
            fac[name] = R.danish * R.accepted / var
        prior = {self.global_names[i]: float(fac["prior"][i]) for i in range(g["prior"].n)
                 if fac["prior"][i] != 1.0}
        return Reweighting(image=fac["image"], gnss=np.repeat(fac["gnss"][:, None], 3, 1),
                           imu=np.repeat(fac["imu"][:, None], 3, 1), gcp=np.repeat(fac["gcp"][:, None], 3, 1),
                           geodetic=fac["geodetic"] if g["geodetic"].n else None, prior=prior, start=start,
                           fixed=dict(self.fixed), estimability=self.estimability)

    def adjust(self, final: bool = False, influence: bool = True):
        """Re-adjust from the last solution with the current factors; computes the statistics (with the
        residuals of this adjustment and, without ``influence``, the redundancy of the previous one)."""
        opts = self.options if final else self.fast
        rw = self._reweighting(self.result)
        self.internals = None  # free the last linearisation before the next
        if influence:
            self.influence = None
        self.result, self.internals = adjust_internal(self.block, opts, rw)
        if influence:
            self.influence = compute_influence(self.internals, opts.covariance_method)
            self.stats = self._statistics()
        else:
            self._update_residuals()

    def run(self) -> AdjustmentResult:
        t0 = time.perf_counter()
        o = self.options
        self.result = None
        first, internals = adjust_internal(self.block, self.fast, Reweighting())
        # the estimability analysis of the first adjustment holds for every re-adjustment (its constraints
        # stay the same while observations are rejected and reweighted; bundle re-analyses if they no longer
        # make the block regular)
        self.estimability = internals.estimability
        self._init_rows(first, internals)
        self.result, self.internals = first, internals
        self.influence = compute_influence(internals, self.fast.covariance_method)
        self.stats = self._statistics()
        self._log("adjustment", 0)
        self.first_rows = {n: s.in_problem.copy() for n, s in self.stats.items()}
        if o.vce and self.vce_labels:
            est = self._robust_estimates()
            if np.any(self._grossly_off(est)):
                self._apply_vce(np.where(self._grossly_off(est), est, 1.0))
                self.round += 1
                self.adjust()
                self._log("vce (robust start)", int(self.vce_estimated.sum()), factors=self._vce_factors())
        if o.snooping and o.danish != DanishMode.OFF:
            n_fail = self._failing().total
            n_tested = sum(int(np.sum(self.rows[g].accepted & self.stats[g].in_problem)) for g in o.snooping_groups)
            if o.danish == DanishMode.ON or n_fail > max(o.danish_auto_min, o.danish_auto_fraction * n_tested):
                self._danish(n_fail, n_tested)
            else:
                self.danish_info = {"ran": False, "n_failing_first_test": n_fail, "n_tested": n_tested}
        while True:
            self._snoop_and_vce()
            if not (o.drop_aps and self._drop_one_ap()):
                break
        self.adjust(final=True)
        if o.vce:
            self.vce_final = self._vce_estimates()
        self._log("final", 0)
        res = self.result
        res.quality = self._report()
        res.timing_s = dict(res.timing_s, quality=time.perf_counter() - t0)
        return res

    # ---- rows and statistics
    def _init_rows(self, res: AdjustmentResult, I: Internals) -> None:
        b, P, o = self.block, I.problem, self.options
        obs = b.observations
        oi, op = np.asarray(obs.image_index, int), np.asarray(obs.point_index, int)
        n = len(obs)
        m = len(b.pos.image_index) if b.pos is not None else 0
        gi = np.asarray(b.ground.point_index, int)
        L = P.layout
        self.global_names = list(L.names)
        self.control_ray = np.isin(op, np.flatnonzero(np.isin(res.point_status, ["control", "fixed"])))
        self.global_kinds = list(L.kinds)
        strip_of_image = -np.ones(len(b.image_ids), int)
        if b.pos is not None:
            strip_of_image[np.asarray(b.pos.image_index, int)] = np.asarray(b.pos.strip, int)

        def base(n_rows, c, rows, w):
            a = np.zeros((n_rows, c))
            if rows.size:
                a[rows] = np.broadcast_to(np.asarray(w, float).reshape(rows.size, -1), (rows.size, c))
            return a

        lin = I.lin
        pos_img = np.asarray(b.pos.image_index, int) if b.pos is not None else np.zeros(0, int)
        geo = b.geodetic
        n_geo = len(geo) if geo is not None else 0
        geo_labels = [geo.label(i, b.point_ids) for i in range(n_geo)]
        geo_point = np.asarray(geo.point_a, int) if n_geo else np.zeros(0, int)  # its neighbourhood: the station
        self.rows = {
            "image": _Rows("image", ("x", "y"), "um", 1e3,
                           [f"{b.point_ids[p]} @ {b.image_ids[i]}" for p, i in zip(op, oi)], op, oi,
                           base(n, 2, P.obs_rows, P.obs_w), -np.ones(n, int), np.ones(n, bool), np.ones(n)),
            "gnss": _Rows("gnss", ("x", "y", "z"), "m", 1.0, [b.image_ids[i] for i in pos_img], -np.ones(m, int),
                          pos_img, base(m, 3, P.gnss_rows, P.gnss_w), -np.ones(m, int), np.ones(m, bool),
                          np.ones(m)),
            "imu": _Rows("imu", ("phi", "omega", "kappa"), "deg", DEG, [b.image_ids[i] for i in pos_img],
                         -np.ones(m, int), pos_img, base(m, 3, P.imu_rows, P.imu_w), -np.ones(m, int),
                         np.ones(m, bool), np.ones(m)),
            "gcp": _Rows("gcp", ("x", "y", "z"), "m", 1.0, [b.point_ids[p] for p in gi], gi, -np.ones(gi.size, int),
                         base(gi.size, 3, P.gcp_rows, P.gcp_w), -np.ones(gi.size, int), np.ones(gi.size, bool),
                         np.ones(gi.size)),
            "geodetic": _Rows("geodetic", ("value",), "m", 1.0, geo_labels, geo_point, -np.ones(n_geo, int),
                              base(n_geo, 1, P.geo_rows, P.geo_w), -np.ones(n_geo, int), np.ones(n_geo, bool),
                              np.ones(n_geo)),
            "prior": _Rows("prior", ("value",), "parameter unit", 1.0, list(L.names), -np.ones(len(L), int),
                           -np.ones(len(L), int), base(len(L), 1, lin["prior_index"], lin["prior_w"]),
                           -np.ones(len(L), int), np.ones(len(L), bool), np.ones(len(L))),
        }
        # variance components
        labels: list[str] = []

        def assign(R: _Rows, names: np.ndarray):
            for nm in np.unique(names):
                if nm == "":
                    continue
                if nm not in labels:
                    labels.append(nm)
                R.vce[names == nm] = labels.index(nm)

        def strip_suffix(img):
            if not o.vce_per_strip:
                return np.full(img.size, "", dtype=object)
            s = strip_of_image[img]
            return np.array([f" strip {v}" if v >= 0 else "" for v in s], dtype=object)

        R = self.rows["image"]
        if "image" in o.vce_groups:
            sig = np.round(1e3 / np.sqrt(np.maximum(R.base[:, 0], 1e-300)), 3)
            used = R.base[:, 0] > 0
            classes = np.unique(sig[used])
            nm = np.full(R.n, "", dtype=object)
            if o.vce_image_by_sigma and classes.size > 1:
                nm[used] = np.array([f"image {s:g}um" for s in sig[used]], dtype=object)
            else:
                nm[used] = "image"
            ctrl = np.zeros(R.n, bool)
            if o.vce_image_control:
                ctrl = used & self.control_ray
                nm[ctrl] = nm[ctrl] + " control"
            tie = used & ~ctrl  # (a few dozen manual rays split per strip would never reach vce_min_redundancy)
            nm[tie] = nm[tie] + strip_suffix(oi[tie])
            assign(R, nm)
        for g in ("gnss", "imu"):
            R = self.rows[g]
            if g in o.vce_groups and R.n:
                used = R.base[:, 0] > 0
                nm = np.full(R.n, "", dtype=object)
                nm[used] = g
                nm[used] = nm[used] + strip_suffix(R.image[used])
                assign(R, nm)
        R = self.rows["gcp"]
        if "gcp" in o.vce_groups and R.n:
            assign(R, np.where(np.any(R.base > 0, axis=1), "gcp", "").astype(object))
        R = self.rows["geodetic"]
        if "geodetic" in o.vce_groups and R.n:
            assign(R, np.where(R.base[:, 0] > 0, "geodetic", "").astype(object))
        R = self.rows["prior"]
        if R.n:
            kinds = np.array(self.global_kinds, dtype=object)
            nm = np.where(np.isin(kinds, AP_KINDS), "ap", "pos_prior").astype(object)
            nm[R.base[:, 0] <= 0] = ""
            for g in ("ap", "pos_prior"):
                if g not in o.vce_groups:
                    nm[nm == g] = ""
            assign(R, nm)
        self.vce_labels = labels
        self.vce_count = np.zeros(len(labels))
        for R in self.rows.values():
            ok = R.vce >= 0
            np.add.at(self.vce_count, R.vce[ok], (R.base[ok] > 0).sum(axis=1))
        self.vce_var = np.ones(len(labels))
        self.vce_estimated = np.zeros(len(labels), bool)
        self.vce_redundancy = np.zeros(len(labels))
        self.vce_final = None

    def _statistics(self) -> dict[str, _Stats]:
        I, infl = self.internals, self.influence
        P, lin = I.problem, I.lin
        out = {}
        spec = {
            "image": (P.obs_rows, -lin["image"], np.repeat(P.obs_w[:, None], 2, 1), infl.image_h, infl.image_effect),
            "gnss": (P.gnss_rows, -lin["gnss"] if "gnss" in lin else np.zeros((0, 3)), P.gnss_w, infl.gnss_h,
                     infl.gnss_effect),
            "imu": (P.imu_rows, -lin["imu"] if "imu" in lin else np.zeros((0, 3)), P.imu_w, infl.imu_h,
                    infl.imu_effect),
            "gcp": (P.gcp_rows, -lin["gcp"], P.gcp_w, infl.gcp_h, infl.gcp_effect),
            "geodetic": (P.geo_rows, -lin["geodetic"] if "geodetic" in lin else np.zeros((0, 1)), P.geo_w[:, None],
                         infl.geodetic_h, infl.geodetic_effect),
            "prior": (np.asarray(lin["prior_index"], int), -lin["prior"][:, None], lin["prior_w"][:, None],
                      infl.prior_h[:, None], np.zeros((infl.prior_h.size, 1))),
        }
        for name, (rows, v, p, h, eff) in spec.items():
            R = self.rows[name]
            c = len(R.comps)
            full = lambda a, fill=np.nan: _scatter(R.n, c, rows, a, fill)  # noqa: E731
            inp = np.zeros(R.n, bool)
            inp[rows] = True
            var = np.where(R.vce >= 0, self.vce_var[np.maximum(R.vce, 0)], 1.0)
            p0 = R.base / var[:, None]
            f = (R.danish * R.accepted)[:, None] * np.ones((1, c))
            V, Pw, Hh, Ef = full(v), full(p, 0.0), full(h), full(eff)
            r, w, mdb, ext, dbar = observation_statistics(V, Pw, np.where(inp[:, None], p0, 0.0), f, Hh, Ef,
                                                          self.delta0)
            rank = np.full(R.n, np.nan)
            Hb = infl.blocks.get(name)
            rej = inp & (f[:, 0] == 0) & (p0[:, 0] > 0)
            if Hb is not None and rej.any():
                where = -np.ones(R.n, int)
                where[rows] = np.arange(len(rows))
                w[rej] = readmission_w(V[rej], p0[rej], Hb[where[rej]])
            if Hb is not None and np.size(rows):
                rank[rows] = joint_test(np.asarray(v, float).reshape(len(rows), c), np.asarray(p, float).reshape(
                    len(rows), c), Hb)
            out[name] = _Stats(inp, V, Pw, p0, Hh, r, w, mdb, ext, dbar, rank)
        return out

    def _update_residuals(self) -> None:
        """Only the residuals of the last adjustment into the statistics (rows must not have changed)."""
        P, lin = self.internals.problem, self.internals.lin
        for name, rows, v in (("image", P.obs_rows, -lin["image"]), ("gnss", P.gnss_rows, -lin.get("gnss", 0)),
                              ("imu", P.imu_rows, -lin.get("imu", 0)), ("gcp", P.gcp_rows, -lin["gcp"]),
                              ("geodetic", P.geo_rows, -lin.get("geodetic", 0))):
            st = self.stats[name]
            inp = np.zeros(st.in_problem.size, bool)
            inp[rows] = True
            if not np.array_equal(inp, st.in_problem):
                raise RuntimeError("the observations in the adjustment changed during the reweighting")
            if np.size(rows):
                st.v[rows] = np.asarray(v, float).reshape(len(rows), -1)

    def _failing(self, est: np.ndarray | None = None, groups=None) -> "_Failing":
        """Mask per snooped group of the accepted observations whose |w| exceeds the critical value (with the
        w-values scaled to variance factors ``est`` about to be applied)."""
        out, ws = {}, {}
        for g in (self.options.snooping_groups if groups is None else groups):
            s, R = self.stats[g], self.rows[g]
            wmax = s.obs_w()
            if est is not None and est.size:
                wmax = wmax / np.sqrt(np.where(R.vce >= 0, est[np.maximum(R.vce, 0)], 1.0))
            out[g] = R.accepted & s.in_problem & np.isfinite(wmax) & (wmax > self.k)
            ws[g] = np.where(np.isfinite(s.rank), s.rank, 0.0) if s.rank is not None else wmax
        return _Failing(out, sum(int(m.sum()) for m in out.values()), ws)

    def _log(self, action: str, n: int, **kw) -> None:
        self.log.append({"round": self.round, "action": action, "n": int(n),
                         "sigma0": float(self.result.sigma0), **kw})

    # ---- variance components
    def _vce_estimates(self) -> np.ndarray:
        """Foerstner's estimate per component (1 where not estimated) with the current weights."""
        num = np.zeros(len(self.vce_labels))
        den = np.zeros(len(self.vce_labels))
        for name, R in self.rows.items():
            s = self.stats[name]
            ok = (R.vce >= 0) & s.in_problem & R.accepted
            if not ok.any():
                continue
            pv2 = np.nansum(s.p[ok] * s.v[ok] ** 2, axis=1)
            rr = np.nansum(s.r[ok], axis=1)
            np.add.at(num, R.vce[ok], pv2)
            np.add.at(den, R.vce[ok], rr)
        self.vce_redundancy = den
        est = np.ones(len(self.vce_labels))
        self.vce_estimated = den >= max(self.options.vce_min_redundancy, 1e-9)
        est[self.vce_estimated] = num[self.vce_estimated] / den[self.vce_estimated]
        return est

    def _robust_estimates(self) -> np.ndarray:
        """Variance factors from 1.4826 x the median |w| of each component (insensitive to blunders)."""
        est = self._vce_estimates()  # also sets vce_estimated / vce_redundancy
        for name, R in self.rows.items():
            s = self.stats[name]
            ok = (R.vce >= 0) & s.in_problem & R.accepted
            for g in np.unique(R.vce[ok]):
                if not self.vce_estimated[g]:
                    continue
                sel = ok & (R.vce == g)
                wv = np.abs(s.w[sel])[np.nan_to_num(s.r[sel], nan=0.0) > 0.05]
                if wv.size >= 10:
                    est[g] = (1.4826 * np.median(wv)) ** 2
        return est

    def _apply_vce(self, est: np.ndarray) -> None:
        self.vce_var = self.vce_var * est
        self.vce_iterations += 1

    def _vce_factors(self) -> dict:
        return {lb: float(np.sqrt(v)) for lb, v in zip(self.vce_labels, self.vce_var)}

    # ---- Danish method
    def _danish(self, n_fail: int, n_tested: int) -> None:
        """Iterative reweighting (Danish method) of the danish_groups, then rejection of what still fails.

        The statistic is w_D = v sqrt(p0) / sqrt(r0) with r0 the redundancy numbers of the full-weight adjustment
        before the reweighting (as in the classical method; with the current ones, two rays of a point that are
        both down-weighted would look consistent again and the weights would oscillate). Rays of control points
        are left to the snooping: their residuals carry errors of the control itself.
        """
        o = self.options
        groups = self._danish_groups()
        r0 = {g: self.stats[g].r.copy() for g in groups}

        def eligible(g):
            R, st = self.rows[g], self.stats[g]
            m = R.accepted & st.in_problem
            return m & ~self.control_ray if g == "image" else m

        def w_d(g):
            st = self.stats[g]
            with np.errstate(invalid="ignore", divide="ignore"):
                w = np.where(r0[g] > MIN_TESTABLE, np.abs(st.v) * np.sqrt(st.p0) / np.sqrt(r0[g]), np.nan)
            out = np.full(w.shape[0], np.nan)
            ok = np.any(np.isfinite(w), axis=1)
            out[ok] = np.nanmax(w[ok], axis=1)
            return out

        it, n_changed = 0, -1
        n_eligible = sum(int(eligible(g).sum()) for g in groups)
        for it in range(1, o.danish_max_iterations + 1):
            n_changed = 0
            for g in groups:
                R = self.rows[g]
                f = np.where(eligible(g), danish_weight(w_d(g), o.danish_c), 1.0)
                n_changed += int(np.sum(np.abs(f - R.danish) > DANISH_STABLE))
                R.danish = f
            if n_changed <= DANISH_SETTLED * n_eligible:
                break
            self.round += 1
            self.adjust(influence=False)  # w_D needs the residuals only
            self._log("danish", sum(int(np.sum(self.rows[g].danish < 1)) for g in groups), n_changed=n_changed)
        masks, ws = {}, {}
        for g in groups:
            ws[g] = w_d(g)
            # only the clear ones: the borderline are left to the snooping, which identifies them better
            masks[g] = eligible(g) & np.isfinite(ws[g]) & (ws[g] > self.k) & (self.rows[g].danish < DANISH_REJECT)
        picked = self._select(_Failing(masks, sum(int(m.sum()) for m in masks.values()), ws), local=True)
        self._reject(picked, "danish")
        for g in self.rows:
            self.rows[g].danish[:] = 1.0
        self.danish_info = {"ran": True, "iterations": it, "converged": n_changed <= DANISH_SETTLED * n_eligible,
                            "n_failing_first_test": n_fail, "n_tested": n_tested,
                            "n_rejected": int(sum(m.sum() for m in picked.values()))}
        self.round += 1
        self.adjust()
        self._log("danish rejections", self.danish_info["n_rejected"])

    def _danish_groups(self) -> list[str]:
        return [g for g in self.options.danish_groups if g in self.options.snooping_groups]

    # ---- snooping
    def _select(self, fail: "_Failing", local: bool) -> dict:
        """The failing observations to reject now: the worst of the block, or the worst of every neighbourhood
        (no larger failing |w| among the observations sharing its image or its point)."""
        cand = []
        for g, mask in fail.masks.items():
            idx = np.flatnonzero(mask)
            if idx.size:
                R = self.rows[g]
                cand.append((g, idx, fail.w[g][idx], R.image[idx], R.point[idx]))
        picked = {g: np.zeros(self.rows[g].n, bool) for g in fail.masks}
        if not cand:
            return picked
        if not local:
            g, idx, w, _, _ = max(cand, key=lambda c: c[2].max())
            picked[g][idx[np.argmax(w)]] = True
            return picked
        n_img, n_pt = len(self.block.image_ids), len(self.block.point_ids)
        best_img, best_pt = np.zeros(n_img + 1), np.zeros(n_pt + 1)
        for _, _, w, im, pt in cand:
            np.maximum.at(best_img, np.where(im >= 0, im, n_img), w)
            np.maximum.at(best_pt, np.where(pt >= 0, pt, n_pt), w)
        # POS and control residuals spread through shifts, drifts and the datum: per round only the worst of
        # the GNSS, of the IMU, and of the control (GCP coordinates and the image rays of control points)
        best_key: dict[str, float] = {}
        keys = []
        for g, idx, w, im, pt in cand:
            key = np.full(idx.size, GLOBAL_KEY.get(g, ""), dtype=object)
            if g == "image":
                key[self.control_ray[idx]] = "control"
            keys.append(key)
            for kname in set(key) - {""}:
                best_key[kname] = max(best_key.get(kname, 0.0), float(w[key == kname].max()))
        for (g, idx, w, im, pt), key in zip(cand, keys):
            ok = ((im < 0) | (w >= best_img[np.maximum(im, 0)])) & ((pt < 0) | (w >= best_pt[np.maximum(pt, 0)]))
            glob = key != ""
            if glob.any():
                ok[glob] &= w[glob] >= np.array([best_key[kk] for kk in key[glob]])
            picked[g][idx[ok]] = True
        if "image" in picked:
            for i in np.flatnonzero(picked["image"]):
                for j, rho in self._inseparable(i):
                    if not picked["image"][j]:
                        picked["image"][j] = True
                        self._partner[("image", j)] = (self.rows["image"].labels[i], rho)
        return picked

    def _inseparable(self, i: int) -> list[tuple[int, float]]:
        """Rays of the same point whose w-test correlates with the failing coordinate(s) of image row i by more
        than snooping_max_correlation (Q_vv(i, j) = -a_i^T Q_xx a_j)."""
        infl, P, st = self.influence, self.internals.problem, self.stats["image"]
        ba = P.obs_rows[infl.pair_a]
        lo, hi = np.searchsorted(ba, [i, i + 1])
        if hi <= lo:
            return []
        with np.errstate(invalid="ignore", divide="ignore"):
            qi = 1.0 / st.p[i] - st.h[i]
            fail_c = np.flatnonzero(np.abs(st.w[i]) > self.k) if np.isfinite(st.w[i]).any() else []
        out = []
        for idx in range(lo, hi):
            j = int(P.obs_rows[infl.pair_b[idx]])
            if not (self.rows["image"].accepted[j] and st.in_problem[j]):
                continue
            with np.errstate(invalid="ignore", divide="ignore"):
                qj = 1.0 / st.p[j] - st.h[j]
                rho = -infl.pair_h[idx] / np.sqrt(np.outer(qi, qj))
            ok = (st.r[i] > MIN_TESTABLE)[:, None] & (st.r[j] > MIN_TESTABLE)[None, :]
            rho = np.where(ok, rho, 0.0)[list(fail_c)] if len(fail_c) else np.zeros((0, 2))
            if rho.size and np.nanmax(np.abs(rho)) >= self.options.snooping_max_correlation:
                out.append((j, float(rho.flat[np.nanargmax(np.abs(rho))])))
        return out

    def _reject(self, picked: dict, reason: str) -> int:
        n = 0
        for g, mask in picked.items():
            R, s = self.rows[g], self.stats[g]
            for i in np.flatnonzero(mask):
                w = s.w[i]
                c = int(np.nanargmax(np.abs(w)))
                self.rejected.append({"group": g, "row": int(i), "observation": R.labels[i],
                                      "point": self.block.point_ids[R.point[i]] if R.point[i] >= 0 else "",
                                      "image": self.block.image_ids[R.image[i]] if R.image[i] >= 0 else "",
                                      "component": R.comps[c], "round": self.round + 1,
                                      "reason": reason if (g, i) not in self._partner else
                                      f"{reason}: not separable from {self._partner[(g, i)][0]} (correlation of "
                                      f"the w-tests {self._partner[(g, i)][1]:+.3f})",
                                      "w_at_rejection": float(w[c]),
                                      "v_at_rejection": float(s.v[i, c] * R.scale), "unit": R.unit})
                R.accepted[i] = False
                n += 1
        return n

    def _snoop_and_vce(self) -> None:
        """Snooping, VCE and re-admission until the variance factors are 1 and nothing fails or comes back.

        While observations fail, the components are corrected only when the robust estimate (median |w|) says
        they are more than 10 % off; else the failing observations are rejected. Foerstner's estimate, which
        blunders would inflate, runs once nothing fails. Then every rejected observation is re-tested with its
        predicted residual under the final weights and re-admitted (once) when it passes.
        """
        o = self.options
        vce_run = 0
        while True:
            fail = self._failing() if o.snooping else _Failing({}, 0)
            if fail.total and self._snoop_rounds() >= o.max_rejection_rounds:
                self._log("snooping stopped: max_rejection_rounds reached", fail.total)
                self.stopped = True
                fail = _Failing({}, 0)
            if fail.total:
                if o.vce and self.vce_labels and vce_run < o.vce_max_iterations:
                    est = self._robust_estimates()
                    if np.any(self._grossly_off(est)):
                        self._apply_vce(np.where(self._grossly_off(est), est, 1.0))
                        vce_run += 1
                        self.round += 1
                        self.adjust()
                        self._log("vce (robust)", int(self.vce_estimated.sum()), factors=self._vce_factors())
                        continue
                n = self._reject(self._select(fail, local=o.snooping_mode == SnoopingMode.LOCAL), "w-test")
                vce_run = 0
                self.round += 1
                self.adjust()
                self._log("w-test rejections", n)
                continue
            if not self.stopped and self._readmit():
                continue
            if o.vce and self.vce_labels and vce_run < o.vce_max_iterations:
                est = self._vce_estimates()
                if np.any(np.abs(est - 1.0) > self._vce_tolerance()):
                    self._apply_vce(est)
                    vce_run += 1
                    self.round += 1
                    self.adjust()
                    self._log("vce", int(self.vce_estimated.sum()), factors=self._vce_factors())
                    continue
                self.vce_converged = True
            return

    def _vce_tolerance(self) -> np.ndarray:
        """Convergence band of every component: vce_tolerance, or a tenth of the estimate's own standard
        deviation sqrt(2 / r_g) where that is wider (a group of little redundancy need not converge further)."""
        r = np.maximum(self.vce_redundancy, 1e-9)
        return np.maximum(self.options.vce_tolerance, 0.1 * np.sqrt(2.0 / r))

    def _grossly_off(self, est: np.ndarray) -> np.ndarray:
        """Components whose robust estimate is more than 10 % and more than two of its standard deviations
        (2.33 / sqrt(n) for a median-based variance, n observations) away from 1."""
        n = np.maximum(self.vce_count, 1)
        return self.vce_estimated & (np.abs(est - 1.0) > np.maximum(0.1, 2.0 * 2.33 / np.sqrt(n)))

    def _readmit(self) -> bool:
        """Re-admit (once) the rejected observations whose standardised predicted residual now passes."""
        back = []
        for d in self.rejected:
            g, i = d["group"], d["row"]
            key = (g, i)
            if key in self.readmitted or self.rows[g].accepted[i]:
                continue
            st = self.stats[g]
            if not st.in_problem[i]:
                continue
            w = np.abs(st.w[i])
            if np.isfinite(w).any() and np.nanmax(w) <= self.k:
                back.append(d)
        if not back:
            return False
        for d in back:
            self.rows[d["group"]].accepted[d["row"]] = True
            self.readmitted[(d["group"], d["row"])] = dict(d, w_predicted=float(np.nanmax(np.abs(
                self.stats[d["group"]].w[d["row"]]))))
        ids = {id(d) for d in back}
        self.rejected = [d for d in self.rejected if id(d) not in ids]
        self.round += 1
        self.adjust()
        self._log("re-admitted", len(back))
        return True

    def _snoop_rounds(self) -> int:
        return sum(1 for e in self.log if e["action"] == "w-test rejections")

    # ---- additional parameters
    def _ap_tests(self) -> tuple[list[dict], list[dict], float, np.ndarray]:
        res, L = self.result, self.internals.problem.layout
        free = np.flatnonzero(L.free)
        Qgg = self.influence.Qgg
        s2 = res.sigma0**2 if self.options.posterior_scaling else 1.0
        sig = np.sqrt(s2 * np.maximum(np.diag(Qgg), 0.0)) if free.size else np.zeros(0)
        df = max(res.redundancy, 1)
        tcrit = float(stats.t.ppf(1.0 - self.options.ap_alpha / 2.0, df))
        aps = []
        for c, i in enumerate(free):
            if L.kinds[i] in AP_KINDS:
                t = abs(float(res.global_values[i])) / sig[c] if sig[c] > 0 else np.inf
                aps.append({"name": L.names[i], "value": float(res.global_values[i]), "sigma": float(sig[c]),
                            "t": float(t), "significant": bool(t > tcrit), "status": "estimated", "column": c})
        for name, st in self.fixed.items():
            i = L.names.index(name)
            aps.append({"name": name, "value": float(res.global_values[i]), "sigma": 0.0, "t": None,
                        "significant": False, "status": st, "column": -1})
        corr = []
        if free.size:
            d = np.sqrt(np.maximum(np.diag(Qgg), 1e-300))
            C = Qgg / np.outer(d, d)
            a, b = np.nonzero(np.triu(np.abs(C) > self.options.ap_max_correlation, 1))
            for x, y in zip(a, b):
                corr.append({"a": L.names[free[x]], "b": L.names[free[y]], "correlation": float(C[x, y]),
                             "involves_ap": bool(L.kinds[free[x]] in AP_KINDS or L.kinds[free[y]] in AP_KINDS)})
        return aps, corr, tcrit, free

    def _drop_one_ap(self) -> bool:
        """Fix the most over-correlated AP, else the least significant one; False when every AP passes."""
        aps, corr, tcrit, _ = self._ap_tests()
        t_of = {a["name"]: a["t"] for a in aps if a["status"] == "estimated"}
        bad = [c for c in corr if c["a"] in t_of or c["b"] in t_of]
        if bad:
            c = max(bad, key=lambda c: abs(c["correlation"]))
            pair = [n for n in (c["a"], c["b"]) if n in t_of]
            name = min(pair, key=lambda n: t_of[n])
            self.fixed[name] = "correlated"
            why = f"|correlation| {abs(c['correlation']):.3f} with {c['b'] if name == c['a'] else c['a']}"
        else:
            weak = [a for a in aps if a["status"] == "estimated" and not a["significant"]]
            if not weak:
                return False
            a = min(weak, key=lambda a: a["t"])
            name = a["name"]
            self.fixed[name] = "insignificant"
            why = f"t = {a['t']:.2f} <= {tcrit:.2f}"
        self.round += 1
        self.adjust()
        self._log(f"fixed {name} ({why})", 1)
        return True

    # ---- report
    def _report(self) -> QualityReport:
        b = self.block
        groups = {}
        dropped_now = []
        for name, R in self.rows.items():
            s = self.stats[name]
            first = self.first_rows[name]
            status = np.full(R.n, "not used", dtype=object)
            status[s.in_problem & R.accepted] = "used"
            status[~R.accepted] = "rejected"
            lost = first & ~s.in_problem & R.accepted
            status[lost] = "dropped"
            ps = self.result.point_status
            if name == "image":
                chk = np.isin(np.asarray(b.observations.point_index, int), np.flatnonzero(ps == "check"))
                status[chk & (status == "not used")] = "check ray"
            if name == "gcp" and R.n:
                role = ps[R.point]
                status[(role == "check") & (status == "not used")] = "check point"
                status[(role == "fixed") & (status == "not used")] = "fixed control"
            if name == "geodetic" and R.n:
                role = np.asarray(self.result.geodetic_status, dtype=object)
                off = (status == "not used") & ~np.isin(role, ["used", "rejected"])
                status[off] = role[off]
            for i in np.flatnonzero(lost):
                dropped_now.append({"group": name, "row": int(i), "observation": R.labels[i],
                                    "point": b.point_ids[R.point[i]] if R.point[i] >= 0 else "",
                                    "image": b.image_ids[R.image[i]] if R.image[i] >= 0 else "", "component": "",
                                    "reason": "point lost its rays", "round": None, "w_at_rejection": None,
                                    "v_at_rejection": None, "unit": R.unit})
            var = np.where(R.vce >= 0, self.vce_var[np.maximum(R.vce, 0)], 1.0)
            with np.errstate(divide="ignore"):
                sigma = np.where(s.p0 > 0, 1.0 / np.sqrt(np.where(s.p0 > 0, s.p0, 1.0)), np.nan) * R.scale
            wf = np.where(R.base[:, 0] > 0, R.accepted / var, 0.0)
            scale = R.scale
            groups[name] = GroupQuality(
                name=name, unit=R.unit, components=R.comps, labels=list(R.labels),
                point=[b.point_ids[p] if p >= 0 else "" for p in R.point],
                image=[b.image_ids[i] if i >= 0 else "" for i in R.image], status=status.astype(str),
                sigma=sigma, v=s.v * scale, redundancy=np.where(status[:, None] == "used", s.r, np.nan),
                w=np.where(s.in_problem[:, None], s.w, np.nan), mdb=s.mdb * scale, ext_point_m=s.ext,
                ext_factor=s.dbar, weight_factor=wf,
                vce_group=[self.vce_labels[g] if g >= 0 else "" for g in R.vce])
        self._residuals_of_lost_points(groups["image"])
        # final residuals and w of the rejected observations
        for d in self.rejected:
            g = groups[d["group"]]
            c = g.components.index(d["component"])
            d["v_final"] = float(g.v[d["row"], c])
            d["w_final"] = float(self.stats[d["group"]].w[d["row"], c])
            d["sigma"] = float(self.rows[d["group"]].scale / np.sqrt(self.stats[d["group"]].p0[d["row"], c])) \
                if self.stats[d["group"]].p0[d["row"], c] > 0 else None
        rejected = self.rejected + dropped_now
        for d in dropped_now:
            d.update(v_final=None, w_final=None, sigma=None)
        # variance components
        vc = []
        est = self.vce_final if self.vce_final is not None else np.ones(len(self.vce_labels))
        for gi_, lb in enumerate(self.vce_labels):
            n_obs, unit, sig0 = self._component_info(gi_)
            r = float(self.vce_redundancy[gi_])
            vc.append({"group": lb, "unit": unit, "n": n_obs, "redundancy": r,
                       "sigma_apriori": sig0, "sigma_estimated": sig0 * float(np.sqrt(self.vce_var[gi_])),
                       "factor": float(np.sqrt(self.vce_var[gi_])),
                       "last_estimate": float(est[gi_]),
                       "relative_precision": float(np.sqrt(1.0 / (2.0 * r))) if r > 0 else None,
                       "estimated": bool(self.vce_estimated[gi_]),
                       "note": "" if self.vce_estimated[gi_] else
                       f"redundancy {r:.1f} < vce_min_redundancy {self.options.vce_min_redundancy:g}: a-priori "
                       f"sigma kept"})
        aps, corr, tcrit, _ = self._ap_tests()
        for a in aps:
            a.pop("column", None)
        red_sum = 0.0
        for name in self.rows:
            s = self.stats[name]
            red_sum += float(np.nansum(np.where(s.p > 0, s.r, 0.0)))
        # the minimal constraints and weak-direction priors (not tested: they define the datum)
        cw = self.internals.lin.get("constraint_w", np.zeros(0))
        red_sum += float(np.sum(1.0 - cw * self.influence.constraint_h)) if cw.size else 0.0
        o = self.options
        settings = {"snooping": o.snooping, "alpha": o.snooping_alpha, "mode": str(o.snooping_mode),
                    "groups": list(o.snooping_groups), "danish": str(o.danish), "danish_run": self.danish_info,
                    "vce": o.vce, "vce_groups": list(o.vce_groups), "vce_iterations": self.vce_iterations,
                    "vce_converged": bool(self.vce_converged) if o.vce else None,
                    "reliability_power": o.reliability_power, "drop_aps": o.drop_aps, "rounds": self.round}
        return QualityReport(alpha=o.snooping_alpha, critical_w=self.k, delta0=self.delta0, groups=groups,
                             rejected=rejected, variance_components=vc, additional_parameters=aps,
                             t_critical=tcrit, high_correlations=corr, redundancy_sum=red_sum, log=self.log,
                             settings=settings)

    def _residuals_of_lost_points(self, G: GroupQuality) -> None:
        """Residuals (um) of the rejected and dropped rays whose point left the adjustment, against the point
        intersected from all its rays with the final orientations (no w-value: nothing tests them)."""
        b, res, P = self.block, self.result, self.internals.problem
        obs = b.observations
        rows = np.flatnonzero(np.isin(G.status, ["rejected", "dropped"]) & ~np.all(np.isfinite(G.v), axis=1))
        if rows.size == 0:
            return
        pts = np.unique(np.asarray(obs.point_index, int)[rows])
        sel = np.flatnonzero(np.isin(obs.point_index, pts))
        L = P.layout
        ap = res.global_values[L.ap_idx] if L.ap_idx.size else np.zeros(0)
        interior = res.global_values[L.interior_idx] if L.interior_idx is not None else np.zeros(3)
        oi, op = np.asarray(obs.image_index, int)[sel], np.asarray(obs.point_index, int)[sel]
        X, _ = intersect_points(oi, op, obs.xy_film_mm[sel], obs.sigma_mm[sel], len(b.point_ids), res.centers_m,
                                res.angles_rad, res.convention, P.camera, P.aps, ap, interior)
        R = rotation_from_angles(*res.angles_rad.T, conv=res.convention)
        dR = rotation_derivatives(*res.angles_rad.T, conv=res.convention)
        k = np.flatnonzero(np.isin(sel, rows))
        ok = np.all(np.isfinite(X[op[k]]), axis=1)
        k = k[ok]
        if k.size == 0:
            return
        J = image_model(P.camera, P.aps, ap, interior, res.centers_m[oi[k]], R[oi[k]],
                        tuple(d[oi[k]] for d in dR), X[op[k]])
        G.v[sel[k]] = (J.xy_film_mm - obs.xy_film_mm[sel[k]]) * 1e3

    def _component_info(self, g: int) -> tuple[int, str, float]:
        """(number of observations, unit, median a-priori sigma in the unit) of a variance component."""
        n, sig, unit = 0, [], ""
        for name, R in self.rows.items():
            sel = (R.vce == g) & (R.base[:, 0] > 0)
            if sel.any():
                n += int(sel.sum())
                sig.append(R.scale / np.sqrt(R.base[sel, 0]))
                unit = R.unit if name != "prior" else "prior sigma"
        s = float(np.median(np.concatenate(sig))) if sig else float("nan")
        return n, unit, s


@dataclass
class _Failing:
    """Failing observations per group (masks over the rows), their number and the |w| they were judged by."""

    masks: dict
    total: int
    w: dict = field(default_factory=dict)


def _scatter(n: int, c: int, rows: np.ndarray, a: np.ndarray, fill=np.nan) -> np.ndarray:
    out = np.full((n, c), fill, float)
    if np.size(rows):
        out[rows] = np.asarray(a, float).reshape(len(rows), c)
    return out
