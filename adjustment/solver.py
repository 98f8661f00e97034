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
    return np.asarray(agg @ values.reshape(shape[0], -1)).reshape((agg.shape[0],) + shape[1:])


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
             prior_cols: np.ndarray, prior_weight: np.ndarray, prior_l: np.ndarray) -> Normals:
    """Accumulate the normal equations from all observation groups (vectorised, no loop per observation)."""
    w = image.weight
    Je, Jp, Jg = image.j_eo, image.j_point, image.j_glob
    wl = image.l * w[:, None]
    agg_i = aggregator(image.image, n_img)
    Jew = Je * w[:, None, None]
    Nee = segment_sum(agg_i, tmm(Jew, Je))
    be = segment_sum(agg_i, tmv(Je, wl))
    k = Jg.shape[2]
    Neg = np.zeros((n_img, 6, n_g))
    Ngg = np.zeros((n_g, n_g))
    bg = np.zeros(n_g)
    cols = np.asarray(image.glob_cols, int)
    if k:
        Neg[:, :, cols] += segment_sum(agg_i, tmm(Jew, Jg))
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
            Neg += segment_sum(agg, tmm(JeW, rb.j_glob))
            Jg2 = rb.j_glob.reshape(-1, n_g)
            Ngg += (Jg2 * W.reshape(-1)[:, None]).T @ Jg2
            bg += Jg2.T @ (W * rb.l).ravel()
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
    return Normals(n_img, n_pt, n_g, Nee, be, Npp, bp, obs_img, obs_pt, Nep, Neg, Ngg, bg, Npg, cols, cost)


class Factor:
    """Sparse symmetric factorisation of a Jacobi-scaled SPD matrix with superLU (MMD on A^T + A)."""

    def __init__(self, A: sp.spmatrix, what: str = "reduced normal matrix"):
        A = sp.csc_matrix(A)
        d = A.diagonal()
        if np.any(d <= 0):
            bad = int(np.flatnonzero(d <= 0)[0])
            raise RankDefectError(f"unknown {bad} of the {what} has no observation (zero diagonal); "
                                  f"fix it or add observations that determine it")
        self.scale = 1.0 / np.sqrt(d)
        As = sp.csc_matrix(A.multiply(self.scale[:, None]).multiply(self.scale[None, :]))
        self.n = A.shape[0]
        self.lu = splu(As, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options=dict(SymmetricMode=True))
        # with unit diagonal, every pivot of a well-posed SPD matrix is in (0, 1]; a tiny one is a rank defect
        piv = np.abs(self.lu.U.diagonal())
        self.min_pivot = float(piv.min()) if piv.size else 1.0
        self.min_pivot_column = int(self.lu.perm_c[np.argmin(piv)]) if piv.size else -1

    def solve(self, b: np.ndarray) -> np.ndarray:
        """x = A^-1 b for b (n,) or (n, k)."""
        s = self.scale if b.ndim == 1 else self.scale[:, None]
        return s * self.lu.solve(np.ascontiguousarray(s * b))


@dataclass
class Reduced:
    """The reduced system S (e, g) after eliminating the points, with what back-substitution needs."""

    S: sp.csc_matrix
    rhs: np.ndarray
    Pinv: np.ndarray  # (n_pt, 3, 3)
    Y: sp.csr_matrix  # (6 n_img, 3 n_pt) = N_ep Pinv
    Nep: sp.csr_matrix  # (6 n_img, 3 n_pt)
    PgY: np.ndarray  # (n_pt, 3, k) = Pinv N_pg


def _block_sparse(rows_blk: np.ndarray, cols_blk: np.ndarray, blocks: np.ndarray, shape) -> sp.csr_matrix:
    """Sparse matrix from (n, a, b) blocks placed at block-row rows_blk and block-column cols_blk."""
    n, a, b = blocks.shape
    r = (rows_blk[:, None, None] * a + np.arange(a)[None, :, None]) + np.zeros((1, 1, b), int)
    c = (cols_blk[:, None, None] * b + np.arange(b)[None, None, :]) + np.zeros((1, a, 1), int)
    return sp.csr_matrix((blocks.ravel(), (r.ravel(), c.ravel())), shape=shape)


def reduce(ne: Normals, damping: float = 0.0) -> Reduced:
    """Eliminate the object points: S = N_rr - N_rp N_pp^-1 N_pr, rhs = b_r - N_rp N_pp^-1 b_p."""
    n_img, n_pt, n_g = ne.n_img, ne.n_pt, ne.n_g
    Nee, Npp, Ngg = ne.Nee, ne.Npp, ne.Ngg
    if damping:
        Nee = Nee + damping * np.einsum("nii->ni", Nee)[:, :, None] * np.eye(6)
        Npp = Npp + damping * np.einsum("nii->ni", Npp)[:, :, None] * np.eye(3)
        Ngg = Ngg + damping * np.diag(np.diag(Ngg))
    Pinv = np.linalg.inv(Npp) if n_pt else np.zeros((0, 3, 3))
    Yb = ne.Nep @ Pinv[ne.obs_pt]
    shape = (6 * n_img, 3 * n_pt)
    Y = _block_sparse(ne.obs_img, ne.obs_pt, Yb, shape)
    Nep = _block_sparse(ne.obs_img, ne.obs_pt, ne.Nep, shape)
    diag = _block_sparse(np.arange(n_img), np.arange(n_img), Nee, (6 * n_img, 6 * n_img))
    See = (diag - Y @ Nep.T).tocsr()
    rhs_e = ne.be.ravel() - Y @ ne.bp.ravel()
    Seg = ne.Neg.reshape(6 * n_img, n_g).copy()
    Sgg = Ngg.copy()
    rhs_g = ne.bg.copy()
    k = ne.pg_cols.size
    PgY = Pinv @ ne.Npg if k else np.zeros((n_pt, 3, 0))
    if k:
        cols = ne.pg_cols
        Seg[:, cols] -= Y @ ne.Npg.reshape(3 * n_pt, k)
        Sgg[np.ix_(cols, cols)] -= ne.Npg.reshape(-1, k).T @ PgY.reshape(-1, k)
        rhs_g[cols] -= PgY.reshape(-1, k).T @ ne.bp.ravel()
    Seg_s = sp.csr_matrix(Seg)
    S = sp.bmat([[See, Seg_s], [Seg_s.T, sp.csr_matrix(Sgg)]], format="csc")
    return Reduced(S, np.concatenate([rhs_e, rhs_g]), Pinv, Y, Nep, PgY)


def back_substitute(ne: Normals, red: Reduced, dr: np.ndarray) -> np.ndarray:
    """Point corrections dp = N_pp^-1 (b_p - N_pe de - N_pg dg), (n_pt, 3)."""
    de = dr[: 6 * ne.n_img]
    t = ne.bp.ravel() - red.Nep.T @ de
    if ne.pg_cols.size:
        t = t - (ne.Npg @ dr[6 * ne.n_img:][ne.pg_cols]).ravel()
    return np.einsum("pij,pj->pi", red.Pinv, t.reshape(-1, 3))


def selected_inverse(factor: Factor, S: sp.csc_matrix, n_img: int, pair_i: np.ndarray, pair_j: np.ndarray,
                     dense_limit: int = 6000, chunk: int = 600) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                          np.ndarray]:
    """Blocks of Q = S^-1 without forming it when S is large.

    Returns the EO blocks Q_ee(i, j) (n_pairs, 6, 6) for the image pairs (pair_i, pair_j), the diagonal EO
    blocks (n_img, 6, 6), the EO-global blocks Q_eg (n_img, 6, n_g) and the global block Q_gg (n_g, n_g).
    Small systems are inverted densely (Cholesky); large ones by solving for chunks of unit columns.
    """
    n = S.shape[0]
    n_e = 6 * n_img
    n_g = n - n_e
    pair_i = np.asarray(pair_i, int)
    pair_j = np.asarray(pair_j, int)
    r6 = np.arange(6)
    if n <= dense_limit:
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
