"""Sparse normal equations of the bundle adjustment: accumulation, elimination of the object points by a
Schur complement (3 x 3 blocks), sparse symmetric factorisation of the reduced system (exterior
orientations + global parameters) and the parts of its inverse that the accuracy figures need.

Unknowns: ``e`` = 6 EO elements per image, ``g`` = free global parameters (APs, interior, lever arm,
boresight, GNSS/IMU shifts and drifts), ``p`` = 3 coordinates per unknown object point (eliminated).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.linalg.lapack
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from .errors import RankDefectError
from .frontal import Frontal


CHUNK = 1 << 15  # observations accumulated at a time in `assemble`


def aggregator(index: np.ndarray, n: int) -> sp.csr_matrix:
    """Sparse (n, m) matrix that sums rows of an (m, ...) array into n bins by ``index`` (m,)."""
    index = np.asarray(index, int)
    m = index.shape[0]
    return sp.csr_matrix((np.ones(m), (index, np.arange(m))), shape=(n, m))


def tmm(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Batched A^T B for stacks (n, a, i) and (n, a, j) -> (n, i, j) (matmul; einsum is slower here)."""
    return np.matmul(A.transpose(0, 2, 1), B)


def tmv(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Batched A^T v for (n, a, i) and (n, a) -> (n, i)."""
    return np.matmul(A.transpose(0, 2, 1), v[:, :, None])[:, :, 0]


def segment_sum(agg: sp.csr_matrix, values: np.ndarray) -> np.ndarray:
    """Sum of ``values`` (m, ...) per bin of the aggregator: (n, ...)."""
    shape = values.shape
    if shape[0] == 0:  # nothing to sum (e.g. no usable ray): every bin is zero
        return np.zeros((agg.shape[0],) + shape[1:], dtype=values.dtype)
    return np.asarray(agg @ values.reshape(shape[0], -1)).reshape((agg.shape[0],) + shape[1:])


def compact_columns(J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows (m, r, n_g) of a Jacobian with few nonzero columns each (a POS row: the lever arm or boresight and
    its strip's shift and drift) as columns C (m, K) and values V (m, r, K), K the most any row has (padding:
    column 0 with zero values)."""
    m, r, _ = J.shape
    rows, cols = np.nonzero(np.any(J != 0, axis=1))
    counts = np.bincount(rows, minlength=m)
    K = int(counts.max()) if counts.size else 0
    C = np.zeros((m, K), int)
    V = np.zeros((m, r, K))
    if K:
        slot = np.arange(rows.size) - (np.cumsum(counts) - counts)[rows]
        C[rows, slot] = cols
        V[rows, :, slot] = J[rows, :, cols]
    return C, V


@dataclass
class ImageBlocks:
    """Linearised image observations: residuals l = observed - computed and Jacobian blocks."""

    image: np.ndarray  # (n,) image index
    point: np.ndarray  # (n,) unknown-point index, -1 for a fixed point
    weight: np.ndarray  # (n,) 1 / sigma^2 per coordinate (mm^-2)
    l: np.ndarray  # (n, 2)
    j_eo: np.ndarray  # (n, 2, 6)
    j_point: np.ndarray  # (n, 2, 3)
    j_glob: np.ndarray  # (n, 2, k) w.r.t. the free image-related globals
    glob_cols: np.ndarray  # (k,) their columns among the free globals


@dataclass
class RowBlocks:
    """Linearised per-exposure observations (GNSS or IMU): 3 rows each, diagonal weights."""

    image: np.ndarray  # (m,)
    weight: np.ndarray  # (m, 3)
    l: np.ndarray  # (m, 3)
    j_eo: np.ndarray  # (m, 3, 6)
    j_glob: np.ndarray  # (m, 3, n_g) w.r.t. all free globals


@dataclass
class Normals:
    """Normal equations N x = b of one linearisation, kept in blocks."""

    n_img: int
    n_pt: int
    n_g: int
    Nee: np.ndarray  # (n_img, 6, 6)
    be: np.ndarray  # (n_img, 6)
    Npp: np.ndarray  # (n_pt, 3, 3)
    bp: np.ndarray  # (n_pt, 3)
    obs_img: np.ndarray  # (n_o,) observations that link an image and an unknown point
    obs_pt: np.ndarray
    Nep: np.ndarray  # (n_o, 6, 3)
    Neg: np.ndarray  # (n_img, 6, n_g)
    Ngg: np.ndarray  # (n_g, n_g)
    bg: np.ndarray  # (n_g,)
    Npg: np.ndarray  # (n_pt, 3, k) for the image-related globals
    pg_cols: np.ndarray  # (k,)
    cost: float  # weighted sum of squared residuals, l^T P l

    def diagonal(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Diagonals of N for e (n_img, 6), p (n_pt, 3) and g (n_g,)."""
        return (np.einsum("nii->ni", self.Nee), np.einsum("nii->ni", self.Npp), np.diag(self.Ngg).copy())


def assemble(n_img: int, n_pt: int, n_g: int, image: ImageBlocks, rows: list[RowBlocks],
             gcp_point: np.ndarray, gcp_weight: np.ndarray, gcp_l: np.ndarray,
             prior_cols: np.ndarray, prior_weight: np.ndarray, prior_l: np.ndarray,
             constraint_coef: np.ndarray | None = None, constraint_weight: np.ndarray | None = None,
             constraint_l: np.ndarray | None = None, link: tuple | None = None) -> Normals:
    """Accumulate the normal equations from all observation groups (vectorised, no loop per observation).

    ``constraint_*``: pseudo-observations c^T dg = l of the free globals (rows of ``constraint_coef``,
    (k, n_g)) with weights (k,): the minimal constraints and weak-direction priors of adjustment.estimability.
    ``link``: (points (n_l,), columns (n_l, 3), weight, l (n_l, 3)): pseudo-observations 0 = X_point - g_cols
    that tie unknown points to copies among the globals (the points of geodetic observations); their columns
    are appended to the point-global coupling (``Npg``, ``pg_cols``) after the image-related globals.
    """
    w = image.weight
    Je, Jp, Jg = image.j_eo, image.j_point, image.j_glob
    wl = image.l * w[:, None]
    k = Jg.shape[2]
    Nee, be, NegI = np.zeros((n_img, 6, 6)), np.zeros((n_img, 6)), np.zeros((n_img, 6, k))
    for c0 in range(0, w.size, CHUNK):  # in chunks: the products stay in the cache (2x faster on 1.7M rays)
        c = slice(c0, c0 + CHUNK)
        agg_c = aggregator(image.image[c], n_img)
        Jew = Je[c] * w[c, None, None]
        Nee += segment_sum(agg_c, tmm(Jew, Je[c]))
        be += segment_sum(agg_c, tmv(Je[c], wl[c]))
        if k:
            NegI += segment_sum(agg_c, tmm(Jew, Jg[c]))
    Neg = np.zeros((n_img, 6, n_g))
    Ngg = np.zeros((n_g, n_g))
    bg = np.zeros(n_g)
    cols = np.asarray(image.glob_cols, int)
    if k:
        Neg[:, :, cols] += NegI
        Jg2 = Jg.reshape(-1, k)
        Ngg[np.ix_(cols, cols)] += (Jg2 * np.repeat(w, 2)[:, None]).T @ Jg2
        bg[cols] += Jg2.T @ wl.ravel()
    has_pt = image.point >= 0
    obs_img, obs_pt = image.image[has_pt], image.point[has_pt]
    agg_p = aggregator(obs_pt, n_pt)
    wp = w[has_pt]
    Jpp = Jp[has_pt]
    Jppw = Jpp * wp[:, None, None]
    Npp = segment_sum(agg_p, tmm(Jppw, Jpp))
    bp = segment_sum(agg_p, tmv(Jpp, wl[has_pt]))
    Nep = tmm(Je[has_pt], Jppw)
    Npg = segment_sum(agg_p, tmm(Jppw, Jg[has_pt])) if k else \
        np.zeros((n_pt, 3, 0))
    cost = float(np.sum(wl * image.l))
    for rb in rows:
        if rb.image.size == 0:
            continue
        W = rb.weight
        agg = aggregator(rb.image, n_img)
        JeW = rb.j_eo * W[:, :, None]
        Nee += segment_sum(agg, tmm(JeW, rb.j_eo))
        be += segment_sum(agg, tmv(rb.j_eo, W * rb.l))
        if n_g:
            # each row touches a few globals: accumulated on those (a dense j_glob^T W j_glob would cost
            # rows x n_g^2: 30,000 x 1,206^2 for the per-strip POS parameters of 100 strips)
            C, V = compact_columns(rb.j_glob)
            if C.shape[1]:
                NeV = tmm(JeW, V)  # (m, 6, K)
                if np.unique(rb.image).size == rb.image.size:  # a row per image: no index repeats in a slot
                    for k_ in range(C.shape[1]):
                        Neg[rb.image, :, C[:, k_]] += NeV[:, :, k_]
                else:
                    np.add.at(Neg, (rb.image[:, None, None], np.arange(6)[None, :, None], C[:, None, :]), NeV)
                flat = (C[:, :, None] * n_g + C[:, None, :]).ravel()
                Ngg += np.bincount(flat, tmm(V * W[:, :, None], V).ravel(), minlength=n_g * n_g).reshape(n_g, n_g)
                bg += np.bincount(C.ravel(), tmv(V, W * rb.l).ravel(), minlength=n_g)
        cost += float(np.sum(W * rb.l**2))
    if len(gcp_point):
        gp = np.asarray(gcp_point, int)
        idx = np.arange(3)
        Npp[gp[:, None], idx, idx] += gcp_weight
        bp[gp] += gcp_weight * gcp_l
        cost += float(np.sum(gcp_weight * gcp_l**2))
    if len(prior_cols):
        pc = np.asarray(prior_cols, int)
        Ngg[pc, pc] += prior_weight
        bg[pc] += prior_weight * prior_l
        cost += float(np.sum(prior_weight * prior_l**2))
    if constraint_coef is not None and len(constraint_coef):
        Cw = constraint_coef * constraint_weight[:, None]
        Ngg += Cw.T @ constraint_coef
        bg += Cw.T @ constraint_l
        cost += float(np.sum(constraint_weight * constraint_l**2))
    if link is not None and len(link[0]):
        lp, lc, lw, ll = np.asarray(link[0], int), np.asarray(link[1], int), float(link[2]), link[3]
        n_l = lp.size
        idx = np.arange(3)
        Npp[lp[:, None], idx, idx] += lw
        bp[lp] += lw * ll
        Ngg[lc.ravel(), lc.ravel()] += lw
        bg[lc.ravel()] -= lw * ll.ravel()
        cost += float(lw * np.sum(ll**2))
        wide = np.zeros((n_pt, 3, k + 3 * n_l))
        wide[:, :, :k] = Npg
        wide[lp[:, None], idx[None, :], k + 3 * np.arange(n_l)[:, None] + idx[None, :]] = -lw
        Npg, cols = wide, np.r_[cols, lc.ravel()].astype(int)
    return Normals(n_img, n_pt, n_g, Nee, be, Npp, bp, obs_img, obs_pt, Nep, Neg, Ngg, bg, Npg, cols, cost)


# from this many images on, the reduced normal matrix is factored by nested dissection with dense fronts
# (adjustment.frontal): superLU's minimum-degree order costs O(n^2) on a block that grows in both directions,
# and the n_g solves for the globals' Schur complement and covariances come free from the fronts
FRONTAL_MIN_IMAGES = 1000


class Factor:
    """Sparse symmetric factorisation of a Jacobi-scaled SPD matrix: superLU (MMD on A^T + A), or the
    multifrontal Cholesky of adjustment.frontal for a reduced normal matrix of ``n_img`` >= FRONTAL_MIN_IMAGES
    images (6 x 6 orientation blocks first, then the globals)."""

    frontal = None

    def __init__(self, A: sp.spmatrix, what: str = "reduced normal matrix", n_img: int | None = None):
        if n_img is not None and n_img >= FRONTAL_MIN_IMAGES:
            self._adopt(Frontal(A, n_img, what))
            return
        A = sp.csc_matrix(A)
        d = A.diagonal()
        if np.any(d <= 0):
            bad = int(np.flatnonzero(d <= 0)[0])
            raise RankDefectError(f"unknown {bad} of the {what} has no observation (zero diagonal); "
                                  f"fix it or add observations that determine it")
        self.scale = 1.0 / np.sqrt(d)
        As = sp.csc_matrix(A.multiply(self.scale[:, None]).multiply(self.scale[None, :]))
        self.n = A.shape[0]
        try:
            self.lu = splu(As, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                           options=dict(SymmetricMode=True))
        except RuntimeError as e:  # superLU: "Factor is exactly singular"
            raise RankDefectError(f"the {what} is singular ({e}): some unknowns are not determined by the "
                                  f"observations (a datum defect, or images or points without enough rays); "
                                  f"add control or POS, or remove the weakly connected images") from None
        # with unit diagonal, every pivot of a well-posed SPD matrix is in (0, 1]; a tiny one is a rank defect
        piv = np.abs(self.lu.U.diagonal())
        self.min_pivot = float(piv.min()) if piv.size else 1.0
        self.min_pivot_column = int(self.lu.perm_c[np.argmin(piv)]) if piv.size else -1

    def _adopt(self, fr: Frontal) -> None:
        self.frontal, self.scale, self.n = fr, fr.scale, fr.n
        self.min_pivot, self.min_pivot_column = fr.min_pivot, fr.min_pivot_column

    @classmethod
    def of_frontal(cls, fr: Frontal) -> "Factor":
        f = cls.__new__(cls)
        f._adopt(fr)
        return f

    def solve(self, b: np.ndarray) -> np.ndarray:
        """x = A^-1 b for b (n,) or (n, k)."""
        if self.frontal is not None:
            return self.frontal.solve(b)
        s = self.scale if b.ndim == 1 else self.scale[:, None]
        return s * self.lu.solve(np.ascontiguousarray(s * b))


def pairs_within(group: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All ordered pairs (a, b) of indices into ``group`` with group[a] == group[b] (a == b included)."""
    group = np.asarray(group, int)
    n = group.size
    if n == 0:
        return np.zeros(0, int), np.zeros(0, int)
    order = np.argsort(group, kind="stable")
    g = group[order]
    starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
    counts = np.diff(np.r_[starts, n])
    size = np.repeat(counts, counts)  # group size of each sorted element
    a = np.repeat(np.arange(n), size)
    first = np.repeat(np.repeat(starts, counts), size)
    offs = np.arange(a.size) - np.repeat(np.cumsum(size) - size, size)
    return order[a], order[first + offs]


@dataclass
class ReducePlan:
    """The fixed sparsity structure of the reduced matrix S and where every block lands in its CSC data."""

    n_img: int
    n_pt: int
    n_g: int
    block_keys: np.ndarray  # (n_blocks,) sorted i * n_img + j of the 6 x 6 EO blocks of S_ee
    block_of_diag: np.ndarray  # (n_img,)
    bsr_order: np.ndarray  # observations sorted by (image, point) for the block-sparse product
    bsr_cols: np.ndarray
    bsr_indptr: np.ndarray
    pos_block: np.ndarray  # (n_blocks, 36) positions in S.data
    eg_mask: np.ndarray  # (n_img, n_g) images coupled to globals (all 6 EO rows are kept)
    pos_eg: np.ndarray
    pos_ge: np.ndarray
    pos_gg: np.ndarray  # (n_g * n_g,)
    indptr: np.ndarray
    indices: np.ndarray
    nnz: int


def make_plan(ne: Normals, eg_mask: np.ndarray | None = None) -> ReducePlan:
    """Sparsity structure of S for the observation layout of ``ne`` (constant over the iterations)."""
    n_img, n_pt, n_g = ne.n_img, ne.n_pt, ne.n_g
    n_e = 6 * n_img
    pa, pb = pairs_within(ne.obs_pt)
    ukey = np.unique(ne.obs_img[pa] * n_img + ne.obs_img[pb])
    del pa, pb
    blocks, inv = np.unique(np.r_[ukey, np.arange(n_img) * (n_img + 1)], return_inverse=True)
    order = np.lexsort((ne.obs_pt, ne.obs_img))
    indptr = np.r_[0, np.cumsum(np.bincount(ne.obs_img, minlength=n_img))]
    bi, bj = blocks // n_img, blocks % n_img
    r6 = np.arange(6)
    rows = [((6 * bi)[:, None, None] + r6[None, :, None] + np.zeros((1, 1, 6), int)).ravel()]
    cols = [((6 * bj)[:, None, None] + r6[None, None, :] + np.zeros((1, 6, 1), int)).ravel()]
    if eg_mask is None:
        eg_mask = np.any(ne.Neg != 0, axis=1)  # (n_img, n_g): image i coupled to global k
        if ne.pg_cols.size:
            eg_mask[:, ne.pg_cols] = True
    er, ec = np.nonzero(np.repeat(eg_mask, 6, axis=0))
    rows += [er, n_e + ec]
    cols += [n_e + ec, er]
    gr, gc = np.meshgrid(np.arange(n_g), np.arange(n_g), indexing="ij")
    rows.append(n_e + gr.ravel())
    cols.append(n_e + gc.ravel())
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    n = n_e + n_g
    ids = np.arange(rows.size, dtype=float) + 1.0
    M = sp.csc_matrix((ids, (rows, cols)), shape=(n, n))
    M.sort_indices()
    pos = np.empty(rows.size, int)
    pos[M.data.astype(np.int64) - 1] = np.arange(M.nnz)
    nb = blocks.size * 36
    ne_ = er.size
    return ReducePlan(n_img, n_pt, n_g, blocks, inv[ukey.size:], order, ne.obs_pt[order], indptr,
                      pos[:nb].reshape(-1, 36), eg_mask, pos[nb:nb + ne_], pos[nb + ne_:nb + 2 * ne_],
                      pos[nb + 2 * ne_:], M.indptr.copy(), M.indices.copy(), M.nnz)


@dataclass
class Reduced:
    """The reduced system S (e, g) after eliminating the points, with what back-substitution needs."""

    S: sp.csc_matrix
    rhs: np.ndarray
    Pinv: np.ndarray  # (n_pt, 3, 3)
    Yb: np.ndarray  # (n_o, 6, 3) = N_ep Pinv per observation
    PgY: np.ndarray  # (n_pt, 3, k) = Pinv N_pg
    plan: ReducePlan


def reduce(ne: Normals, damping: float = 0.0, plan: ReducePlan | None = None) -> Reduced:
    """Eliminate the object points: S = N_rr - N_rp N_pp^-1 N_pr, rhs = b_r - N_rp N_pp^-1 b_p.

    The 6 x 6 image-pair blocks of N_ep N_pp^-1 N_pe come from one block-sparse (BSR, 6 x 3 blocks) product
    and land in the fixed CSC structure of ``plan`` (built on first use, rebuilt when the structure changed).
    """
    n_img, n_pt, n_g = ne.n_img, ne.n_pt, ne.n_g
    n_e = 6 * n_img
    if plan is None or plan.n_g != n_g or plan.n_img != n_img or plan.n_pt != n_pt:
        plan = make_plan(ne)
    Nee, Npp, Ngg = ne.Nee, ne.Npp, ne.Ngg
    if damping:
        Nee = Nee + damping * np.einsum("nii->ni", Nee)[:, :, None] * np.eye(6)
        Npp = Npp + damping * np.einsum("nii->ni", Npp)[:, :, None] * np.eye(3)
        Ngg = Ngg + damping * np.diag(np.diag(Ngg))
    Pinv = np.linalg.inv(Npp) if n_pt else np.zeros((0, 3, 3))
    Yb = ne.Nep @ Pinv[ne.obs_pt]
    Seg = ne.Neg.reshape(n_e, n_g).copy()
    k = ne.pg_cols.size
    agg_i = aggregator(ne.obs_img, n_img)
    PgY = Pinv @ ne.Npg if k else np.zeros((n_pt, 3, 0))
    Sgg = Ngg.copy()
    rhs_g = ne.bg.copy()
    if k:
        cols = ne.pg_cols
        Seg[:, cols] -= segment_sum(agg_i, Yb @ ne.Npg[ne.obs_pt]).reshape(n_e, k)
        Sgg[np.ix_(cols, cols)] -= ne.Npg.reshape(-1, k).T @ PgY.reshape(-1, k)
        rhs_g[cols] -= PgY.reshape(-1, k).T @ ne.bp.ravel()
    if n_g:
        coupled = np.any(Seg.reshape(n_img, 6, n_g) != 0, axis=1)
        if np.any(coupled & ~plan.eg_mask):
            plan = make_plan(ne, plan.eg_mask | coupled)
    blocks = np.zeros((plan.pos_block.shape[0], 36))
    blocks[plan.block_of_diag] += Nee.reshape(n_img, 36)
    if ne.obs_img.size:
        shape = (6 * n_img, 3 * n_pt)
        o = plan.bsr_order
        Ysp = sp.bsr_matrix((Yb[o], plan.bsr_cols, plan.bsr_indptr), shape=shape)
        Nsp = sp.bsr_matrix((ne.Nep[o], plan.bsr_cols, plan.bsr_indptr), shape=shape)
        prod = sp.bsr_matrix(Ysp @ Nsp.T, blocksize=(6, 6))
        rows = np.repeat(np.arange(n_img), np.diff(prod.indptr))
        where = np.searchsorted(plan.block_keys, rows * n_img + prod.indices)
        blocks[where] -= prod.data.reshape(-1, 36)
    data = np.empty(plan.nnz)
    data[plan.pos_block.ravel()] = blocks.ravel()
    if n_g:
        v = Seg[np.repeat(plan.eg_mask, 6, axis=0)]
        data[plan.pos_eg] = v
        data[plan.pos_ge] = v
        data[plan.pos_gg] = Sgg.ravel()
    S = sp.csc_matrix((data, plan.indices, plan.indptr), shape=(n_e + n_g, n_e + n_g))
    rhs_e = ne.be - segment_sum(agg_i, (Yb @ ne.bp[ne.obs_pt][:, :, None])[:, :, 0])
    return Reduced(S, np.concatenate([rhs_e.ravel(), rhs_g]), Pinv, Yb, PgY, plan)


def back_substitute(ne: Normals, red: Reduced, dr: np.ndarray) -> np.ndarray:
    """Point corrections dp = N_pp^-1 (b_p - N_pe de - N_pg dg), (n_pt, 3)."""
    de = dr[: 6 * ne.n_img].reshape(-1, 6)
    t = ne.bp - segment_sum(aggregator(ne.obs_pt, ne.n_pt), tmv(ne.Nep, de[ne.obs_img]))
    if ne.pg_cols.size:
        t = t - ne.Npg @ dr[6 * ne.n_img:][ne.pg_cols]
    return (red.Pinv @ t[:, :, None])[:, :, 0]


def selected_inverse(factor: Factor, S: sp.csc_matrix, n_img: int, pair_i: np.ndarray, pair_j: np.ndarray,
                     method: str = "banded", chunk: int = 600, image_pairs=None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Blocks of Q = S^-1 without forming it.

    Returns the EO blocks Q_ee(i, j) (n_pairs, 6, 6) for the image pairs (pair_i, pair_j), the diagonal EO
    blocks (n_img, 6, 6), the EO-global blocks Q_eg (n_img, 6, n_g) and the global block Q_gg (n_g, n_g).
    Methods: "banded" (Takahashi recurrences on a banded Cholesky, O(n bw^2), the default), "dense"
    (Cholesky inverse, for checks) and "solves" (chunks of unit columns through the sparse factor).
    """
    n = S.shape[0]
    n_e = 6 * n_img
    n_g = n - n_e
    pair_i = np.asarray(pair_i, int)
    pair_j = np.asarray(pair_j, int)
    r6 = np.arange(6)
    if method == "banded" and factor.frontal is not None:
        fr = factor.frontal
        missing = fr.missing_pairs(pair_i, pair_j)
        if len(missing):  # images that share no tie point (e.g. a check point's rays): factored with them in
            fr = Frontal(S, n_img, extra_pairs=missing)
        return fr.selected_inverse(pair_i, pair_j)
    if method == "banded":
        if image_pairs is None:
            image_pairs = (pair_i, pair_j)
        return selected_inverse_banded(S, n_img, image_pairs, pair_i, pair_j, factor)
    if method == "dense":
        d = factor.scale
        Sd = (S.multiply(d[:, None]).multiply(d[None, :])).toarray()
        c, info = scipy.linalg.lapack.dpotrf(Sd, lower=1, clean=0, overwrite_a=1)
        if info != 0:
            raise RankDefectError(f"the reduced normal matrix is not positive definite (LAPACK info {info}); "
                                  f"the adjustment has an undiagnosed rank defect")
        Q, info = scipy.linalg.lapack.dpotri(c, lower=1, overwrite_c=1)
        Q = np.tril(Q) + np.tril(Q, -1).T
        Q *= d[:, None]
        Q *= d[None, :]
        Qee = Q[(6 * pair_i)[:, None, None] + r6[None, :, None], (6 * pair_j)[:, None, None] + r6[None, None, :]]
        diag = Q[(6 * np.arange(n_img))[:, None, None] + r6[None, :, None],
                 (6 * np.arange(n_img))[:, None, None] + r6[None, None, :]]
        Qeg = Q[:n_e, n_e:].reshape(n_img, 6, n_g).copy()
        Qgg = Q[n_e:, n_e:].copy()
        return Qee, diag, Qeg, Qgg
    # large: the global columns first, then chunks of image columns, keeping only the needed entries
    Eg = np.zeros((n, n_g))
    Eg[n_e + np.arange(n_g), np.arange(n_g)] = 1.0
    Xg = factor.solve(Eg) if n_g else np.zeros((n, 0))
    Qeg = Xg[:n_e].reshape(n_img, 6, n_g)
    Qgg = Xg[n_e:]
    Qee = np.zeros((pair_i.size, 6, 6))
    diag = np.zeros((n_img, 6, 6))
    order = np.argsort(pair_j, kind="stable")
    pj_sorted = pair_j[order]
    step = max(1, chunk // 6)
    for j0 in range(0, n_img, step):
        j1 = min(n_img, j0 + step)
        cols = np.arange(6 * j0, 6 * j1)
        E = np.zeros((n, cols.size))
        E[cols, np.arange(cols.size)] = 1.0
        X = factor.solve(E)
        lo, hi = np.searchsorted(pj_sorted, [j0, j1])
        sel = order[lo:hi]
        if sel.size:
            rows = (6 * pair_i[sel])[:, None, None] + r6[None, :, None]
            cc = (6 * (pair_j[sel] - j0))[:, None, None] + r6[None, None, :]
            Qee[sel] = X[rows, cc]
        imgs = np.arange(j0, j1)
        diag[imgs] = X[(6 * imgs)[:, None, None] + r6[None, :, None],
                       (6 * (imgs - j0))[:, None, None] + r6[None, None, :]]
    return Qee, diag, Qeg, Qgg


def _banded_lower(A: sp.spmatrix, bw: int) -> np.ndarray:
    """LAPACK lower band storage ab[d, j] = A[j + d, j] of a symmetric sparse matrix with half-bandwidth bw."""
    C = sp.tril(A).tocoo()
    ab = np.zeros((bw + 1, A.shape[0]))
    ab[C.row - C.col, C.col] = C.data
    return ab


def _gather_band(Zb: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Entries Z[a, b] of a symmetric matrix held in lower band storage (a, b broadcast)."""
    hi, lo = np.maximum(a, b), np.minimum(a, b)
    return Zb[hi - lo, lo]


def banded_inverse_band(ab_chol: np.ndarray, block: int = 64) -> np.ndarray:
    """Entries of A^-1 inside the band of A, from A's banded Cholesky factor (Takahashi recurrences).

    With A = L L^T: L^T Z = L^-1, so for a block of columns J and the next bw rows K,
    Z_JK = -L_JJ^-T L_KJ^T Z_KK and Z_JJ = L_JJ^-T (L_JJ^-1 - L_KJ^T Z_KJ); O(n bw^2) work.
    Returns Z in the same lower band storage.
    """
    bw = ab_chol.shape[0] - 1
    n = ab_chol.shape[1]
    Zb = np.zeros_like(ab_chol)
    for j1 in range(n, 0, -block):
        j0 = max(0, j1 - block)
        J = np.arange(j0, j1)
        K = np.arange(j1, min(n, j1 + bw))
        k = J.size
        # L_JJ (lower triangular) and L_KJ from the band
        dJ = J[:, None] - J[None, :]
        LJJ = np.where((dJ >= 0) & (dJ <= bw), ab_chol[np.clip(dJ, 0, bw), J[None, :]], 0.0)
        LJJinv = scipy.linalg.solve_triangular(LJJ, np.eye(k), lower=True, check_finite=False)
        if K.size:
            dK = K[:, None] - J[None, :]
            LKJ = np.where(dK <= bw, ab_chol[np.clip(dK, 0, bw), J[None, :]], 0.0)
            ZKK = _gather_band(Zb, K[:, None], K[None, :])
            ZJK = -LJJinv.T @ (LKJ.T @ ZKK)
            ZJJ = LJJinv.T @ (LJJinv - LKJ.T @ ZJK.T)
        else:
            ZJK = np.zeros((k, 0))
            ZJJ = LJJinv.T @ LJJinv
        # store the column block J: rows J (lower part) and rows K, within the band
        C = np.vstack([ZJJ, ZJK.T])  # rows j0 .. j0 + k + |K| - 1, columns J
        d = np.arange(bw + 1)[:, None]
        rows = J[None, :] + d  # (bw + 1, k) absolute rows of Zb[:, J]
        local = rows - j0
        ok = rows < min(n, j1 + bw)
        Zb[:, J] = np.where(ok, C[np.clip(local, 0, C.shape[0] - 1), np.arange(k)[None, :]], 0.0)
    return Zb


def selected_inverse_banded(S: sp.csc_matrix, n_img: int, image_pairs: tuple[np.ndarray, np.ndarray],
                            pair_i: np.ndarray, pair_j: np.ndarray, factor: Factor):
    """Blocks of Q = S^-1 for S = [[S_ee, S_eg], [S_ge, S_gg]] via a banded Cholesky of S_ee.

    The images are renumbered by reverse Cuthill-McKee so that S_ee is banded; with the Schur complement of
    the globals G = S_gg - S_ge S_ee^-1 S_eg: Q_gg = G^-1, Q_eg = -S_ee^-1 S_eg G^-1 and
    Q_ee = Z + Q_eg Q_gg^-1 Q_ge with Z = S_ee^-1 known inside the band (Takahashi). Q_eg and Q_gg come
    from n_g solves with the sparse factor of S.
    """
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    n = S.shape[0]
    n_e = 6 * n_img
    n_g = n - n_e
    S = sp.csc_matrix(S)
    d = 1.0 / np.sqrt(S.diagonal())
    Ss = sp.csc_matrix(S.multiply(d[:, None]).multiply(d[None, :]))
    gi, gj = image_pairs
    graph = sp.csr_matrix((np.ones(gi.size), (gi, gj)), shape=(n_img, n_img))
    order = np.asarray(reverse_cuthill_mckee(graph + graph.T + sp.eye(n_img, format="csr"), symmetric_mode=True))
    where = np.empty(n_img, int)
    where[order] = np.arange(n_img)
    p = (6 * order[:, None] + np.arange(6)[None, :]).ravel()
    See = Ss[p][:, p]
    Cc = See.tocoo()
    bw = int(np.abs(Cc.row - Cc.col).max()) if Cc.nnz else 0
    if np.size(pair_i):  # the band must also hold every requested block (e.g. images sharing a check point)
        bw = max(bw, int(6 * np.abs(where[np.asarray(pair_i)] - where[np.asarray(pair_j)]).max()) + 5)
    ab = _banded_lower(See, bw)
    try:
        cb = scipy.linalg.cholesky_banded(ab, lower=True, check_finite=False)
    except np.linalg.LinAlgError:
        raise RankDefectError("the reduced normal matrix of the orientations is not positive definite; "
                              "the adjustment has an undiagnosed rank defect") from None
    Zb = banded_inverse_band(cb)
    if n_g:
        # scaled Q_eg and Q_gg from n_g solves with the sparse factor of S
        Eg = np.zeros((n, n_g))
        Eg[n_e + np.arange(n_g), np.arange(n_g)] = 1.0
        X = factor.solve(Eg) / d[:, None] / d[n_e:][None, :]
        Ginv = 0.5 * (X[n_e:] + X[n_e:].T)
        HG = -X[:n_e][p]  # = H G^-1 (scaled, RCM order)
        H = np.linalg.solve(Ginv, HG.T).T
    else:
        H = np.zeros((n_e, 0))
        HG = H
        Ginv = np.zeros((0, 0))
    r6 = np.arange(6)
    de = d[:n_e].reshape(n_img, 6)
    dg = d[n_e:]

    H3 = H.reshape(n_img, 6, n_g)
    HG3 = HG.reshape(n_img, 6, n_g)

    def eo_blocks(ii, jj, chunk=4096):
        """Q_ee(i, j) blocks (unscaled) for image index pairs, in chunks to bound the memory."""
        out = np.empty((ii.size, 6, 6))
        for c0 in range(0, ii.size, chunk):
            i, j = ii[c0:c0 + chunk], jj[c0:c0 + chunk]
            a = (6 * where[i])[:, None, None] + r6[None, :, None]
            b = (6 * where[j])[:, None, None] + r6[None, None, :]
            Q = _gather_band(Zb, a, b)
            if n_g:
                Q += H3[where[i]] @ HG3[where[j]].transpose(0, 2, 1)
            out[c0:c0 + chunk] = Q * de[i][:, :, None] * de[j][:, None, :]
        return out

    pair_i, pair_j = np.asarray(pair_i, int), np.asarray(pair_j, int)
    Qee = eo_blocks(pair_i, pair_j)
    diag = eo_blocks(np.arange(n_img), np.arange(n_img))
    Qeg = (-HG.reshape(n_img, 6, n_g)[where]) * de[:, :, None] * dg[None, None, :]
    Qgg = Ginv * dg[:, None] * dg[None, :]
    return Qee, diag, Qeg, Qgg
