"""Multifrontal Cholesky of the reduced normal matrix in a nested-dissection order of the image graph, and the
selected inverse of it (Takahashi) on the same fronts.

The reduced normal matrix S of a block (6 x 6 exterior-orientation blocks of the images that share points, then
the globals) is sparse along the image graph: two images are linked when they see a common point. A block flown
in n_s strips of n_i images is a grid of images. A band order (reverse Cuthill-McKee) or minimum degree costs
O(n bw^2) with a bandwidth of a strip's length, O(n^2) for a block that grows in both directions; nested
dissection costs O(n^1.5) flops (George 1973), done here with dense fronts (BLAS 3):

- the images are split recursively by a level of a breadth-first search from a pseudo-peripheral image (the
  level, thinned to the images that touch the far side, separates the two halves: edges join neighbouring
  levels only), down to parts of ``leaf_images`` images; the globals (POS calibration, additional parameters)
  are eliminated last, in the root front;
- each front holds its pivots J (the separator's or the part's unknowns) and the unknowns U of later fronts they
  are linked to; the children's update matrices are added in (extend-add), J is factored (Cholesky), and
  F_UU - L_UJ L_UJ^T goes to the parent;
- the selected inverse runs top-down: with W = L_UJ L_JJ^-1, Z_UJ = -Z_UU W and Z_JJ = (L_JJ L_JJ^T)^-1 - W^T Z_UJ
  (Takahashi, Fagan and Chin 1973), Z_UU taken from the parent's front, so every block of S^-1 inside the
  fronts (the image pairs that share a point, the images with their globals, all globals) comes without
  forming S^-1.

The symbolic part (order, fronts) depends on the sparsity structure only and is kept for the next factorisation
of a matrix with the same structure (the iterations of an adjustment).
"""

from __future__ import annotations

import copy
import hashlib
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, shortest_path

from .errors import RankDefectError

LEAF_IMAGES = 24  # images of a part that is not dissected further (a front of ~150 pivots)


@dataclass
class _Node:
    images: np.ndarray  # the images eliminated in this front (empty for the globals' root)
    children: list[int] = field(default_factory=list)
    parent: int = -1
    a: int = 0  # its pivots: positions a .. b - 1 of the elimination order
    b: int = 0
    upd: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # positions of its update set


@dataclass
class _Symbolic:
    n: int
    n_img: int
    nodes: list[_Node]
    postorder: list[int]
    perm: np.ndarray  # unknown at each position of the elimination order
    data_map: np.ndarray  # data of the permuted CSC = data of S[map]
    indptr: np.ndarray
    indices: np.ndarray
    image_front: np.ndarray  # (n_img,) front of each image


_SYMBOLIC_CACHE: dict[bytes, _Symbolic] = {}


def _digest(S: sp.csc_matrix, n_img: int, extra: np.ndarray | None) -> bytes:
    h = hashlib.blake2b(digest_size=16)
    h.update(np.asarray([S.shape[0], n_img], np.int64).tobytes())
    h.update(S.indptr.tobytes())
    h.update(S.indices.tobytes())
    if extra is not None:
        h.update(np.ascontiguousarray(extra, np.int64).tobytes())
    return h.digest()


def image_graph(S: sp.csc_matrix, n_img: int, extra_pairs: np.ndarray | None = None) -> sp.csr_matrix:
    """The images linked by a stored 6 x 6 block of S (and by ``extra_pairs``, (k, 2)), without the diagonal."""
    n_e = 6 * n_img
    See = S[:n_e, :n_e].tocoo()
    i, j = See.row // 6, See.col // 6
    if extra_pairs is not None and len(extra_pairs):
        ep = np.asarray(extra_pairs, np.int64).reshape(-1, 2)
        i, j = np.r_[i, ep[:, 0], ep[:, 1]], np.r_[j, ep[:, 1], ep[:, 0]]
    keep = i != j
    key = np.unique(i[keep].astype(np.int64) * n_img + j[keep])
    G = sp.csr_matrix((np.ones(key.size), (key // n_img, key % n_img)), shape=(n_img, n_img))
    return G


def _separator(sub: sp.csr_matrix) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(A, separator, B) local indices of a connected graph split at a middle breadth-first level, or None when
    no level splits it (a dense cluster)."""
    n = sub.shape[0]
    d = shortest_path(sub, unweighted=True, indices=0)
    start = int(np.argmax(d))  # a pseudo-peripheral image: the far end of a first search
    d = shortest_path(sub, unweighted=True, indices=start).astype(np.int64)
    counts = np.bincount(d)
    cum = np.cumsum(counts)
    m = int(np.searchsorted(cum, 0.5 * n))
    if m <= 0 or m >= counts.size - 1:
        return None
    sep = np.flatnonzero(d == m)
    # thin the level to the images that touch the far side; the rest joins the near side
    far = np.zeros(n, bool)
    far[d > m] = True
    touches = np.asarray(sub[sep].multiply(far[None, :]).sum(axis=1)).ravel() > 0
    A = np.flatnonzero(d < m)
    A = np.r_[A, sep[~touches]]
    sep = sep[touches]
    B = np.flatnonzero(d > m)
    if sep.size >= 0.5 * n or A.size == 0 or B.size == 0:
        return None
    return A, sep, B


def _dissect(G: sp.csr_matrix, nodes: np.ndarray, tree: list[_Node], leaf: int) -> list[int]:
    """Nested dissection of the images ``nodes``: appends their fronts to ``tree`` (children before parents) and
    returns the roots of the forest they form."""
    sub = G[nodes][:, nodes]
    ncomp, lab = connected_components(sub, directed=False)
    if ncomp > 1:
        roots = []
        for c in range(ncomp):
            roots += _dissect(G, nodes[lab == c], tree, leaf)
        return roots
    split = _separator(sub) if nodes.size > leaf else None
    if split is None:
        tree.append(_Node(images=np.sort(nodes)))
        return [len(tree) - 1]
    A, sep, B = split
    children = _dissect(G, nodes[A], tree, leaf) + _dissect(G, nodes[B], tree, leaf)
    tree.append(_Node(images=np.sort(nodes[sep]), children=children))
    k = len(tree) - 1
    for c in children:
        tree[c].parent = k
    return [k]


def symbolic(S: sp.csc_matrix, n_img: int, extra_pairs: np.ndarray | None = None,
             leaf: int = LEAF_IMAGES) -> _Symbolic:
    """Elimination order and fronts of S (cached by its sparsity structure)."""
    key = _digest(S, n_img, extra_pairs)
    hit = _SYMBOLIC_CACHE.get(key)
    if hit is not None:
        return hit
    n = S.shape[0]
    n_e = 6 * n_img
    G = image_graph(S, n_img, extra_pairs)
    tree: list[_Node] = []
    roots = _dissect(G, np.arange(n_img), tree, leaf) if n_img else []
    tree.append(_Node(images=np.zeros(0, np.int64), children=roots))  # the globals' root (maybe no pivots)
    top = len(tree) - 1
    for r in roots:
        tree[r].parent = top
    # the list is in postorder already (children appended before their parent)
    order = list(range(len(tree)))
    perm_parts, a = [], 0
    image_front = np.zeros(n_img, np.int64)
    r6 = np.arange(6)
    for k in order:
        node = tree[k]
        if k == top:
            unk = np.arange(n_e, n)
        else:
            unk = (6 * node.images[:, None] + r6[None, :]).ravel()
            image_front[node.images] = k
        node.a, node.b = a, a + unk.size
        a = node.b
        perm_parts.append(unk)
    perm = np.concatenate(perm_parts).astype(np.int64) if perm_parts else np.zeros(0, np.int64)
    assert perm.size == n
    where = np.empty(n, np.int64)
    where[perm] = np.arange(n)
    # the permuted structure and where its data comes from
    Sm = sp.csc_matrix((np.arange(1, S.nnz + 1, dtype=np.float64), S.indices, S.indptr), shape=S.shape)
    P = Sm[perm][:, perm].tocsc()
    P.sort_indices()
    data_map = P.data.astype(np.int64) - 1
    # update sets: the later positions linked to a front's pivots, directly or through its children (and the
    # extra pairs: blocks of the inverse wanted where the matrix has none)
    extra_rows: dict[int, list[np.ndarray]] = {}
    if extra_pairs is not None and len(extra_pairs):
        ep = np.asarray(extra_pairs, np.int64).reshape(-1, 2)
        ep = ep[ep[:, 0] != ep[:, 1]]
        for i, j in np.r_[ep, ep[:, ::-1]]:
            extra_rows.setdefault(int(image_front[i]), []).append(where[6 * j + r6])
    for k in order:
        node = tree[k]
        rows = P.indices[P.indptr[node.a]:P.indptr[node.b]]
        if k in extra_rows:
            rows = np.r_[rows, np.concatenate(extra_rows[k])]
        parts = [rows[rows >= node.b]] + [tree[c].upd[tree[c].upd >= node.b] for c in node.children]
        node.upd = np.unique(np.concatenate(parts)) if parts else np.zeros(0, np.int64)
    out = _Symbolic(n=n, n_img=n_img, nodes=tree, postorder=order, perm=perm, data_map=data_map,
                    indptr=P.indptr, indices=P.indices, image_front=image_front)
    if len(_SYMBOLIC_CACHE) >= 3:  # (a structure per quality-control round: ~120 MB each at 10,000 images)
        _SYMBOLIC_CACHE.clear()
    _SYMBOLIC_CACHE[key] = out
    return out


class Frontal:
    """The multifrontal Cholesky factor of a Jacobi-scaled SPD matrix S with image blocks (module docstring).

    With ``globals_last=False`` the globals' root is assembled but not factored: the factor is that of S_ee (its
    ``solve`` solves with S_ee) and ``schur`` is G = S_gg - S_ge S_ee^-1 S_eg, unscaled.
    """

    def __init__(self, S: sp.spmatrix, n_img: int, what: str = "reduced normal matrix",
                 extra_pairs: np.ndarray | None = None, globals_last: bool = True, leaf: int = LEAF_IMAGES):
        S = sp.csc_matrix(S)
        S.sort_indices()
        d = S.diagonal()
        n_f = S.shape[0] if globals_last else 6 * n_img  # the unknowns factored
        if np.any(d[:n_f] <= 0):
            bad = int(np.flatnonzero(d[:n_f] <= 0)[0])
            raise RankDefectError(f"unknown {bad} of the {what} has no observation (zero diagonal); "
                                  f"fix it or add observations that determine it")
        self.n, self.n_img, self.what = S.shape[0], n_img, what
        self.scale = 1.0 / np.sqrt(np.where(d > 0, d, 1.0))  # (a global no observation touches: left at 1)
        self._diag = d
        self.sym = sym = symbolic(S, n_img, extra_pairs, leaf)
        self.n_e = 6 * n_img
        self._where = np.empty(self.n, np.int64)  # position of each unknown in the elimination order
        self._where[sym.perm] = np.arange(self.n)
        rows_orig = sym.perm[sym.indices]  # the unknown of every stored entry of the permuted matrix
        cols_orig = np.repeat(sym.perm, np.diff(sym.indptr))
        self.data = S.data[sym.data_map] * self.scale[rows_orig] * self.scale[cols_orig]
        self.globals_last = globals_last
        self.L: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.min_pivot, self.min_pivot_column = 1.0, -1
        self.schur = None
        self._factor()

    def _front_index(self, k: int) -> np.ndarray:
        node = self.sym.nodes[k]
        return np.r_[np.arange(node.a, node.b), node.upd]

    def _factor(self) -> None:
        sym = self.sym
        top = len(sym.nodes) - 1
        updates: dict[int, np.ndarray] = {}
        for k in sym.postorder:
            node = sym.nodes[k]
            p = node.b - node.a
            I = self._front_index(k)
            m = I.size
            F = np.zeros((m, m))
            lo, hi = sym.indptr[node.a], sym.indptr[node.b]
            rows = sym.indices[lo:hi]
            cols = np.repeat(np.arange(p), np.diff(sym.indptr[node.a:node.b + 1]))
            vals = self.data[lo:hi]
            low = rows >= node.a  # the lower triangle (entries above come from earlier fronts' columns)
            loc = np.searchsorted(I, rows[low])
            if np.any(loc >= m) or np.any(I[np.minimum(loc, m - 1)] != rows[low]):
                raise AssertionError("an entry of the matrix lies outside its front (symbolic analysis)")
            F[loc, cols[low]] = vals[low]
            F[:p, p:] = F[p:, :p].T
            for c in node.children:
                U = updates.pop(c, None)
                if U is not None and U.size:
                    q = np.searchsorted(I, sym.nodes[c].upd)
                    F[np.ix_(q, q)] += U
            if k == top and not self.globals_last:
                self._top_front = F  # (scaled: `complete` factors it)
                sg = self.scale[self.n_e:]
                self.schur = F / np.outer(sg, sg)
                self.schur = 0.5 * (self.schur + self.schur.T)
                continue
            upd = self._eliminate(k, F)
            if upd is not None:
                updates[k] = upd

    def _eliminate(self, k: int, F: np.ndarray) -> np.ndarray | None:
        """Factor the pivots of front k from its assembled matrix F; returns the update matrix for its parent."""
        sym = self.sym
        node = sym.nodes[k]
        p, m = node.b - node.a, F.shape[0]
        if p == 0:
            return None
        L, info = scipy.linalg.lapack.dpotrf(F[:p, :p], lower=1, clean=1, overwrite_a=0)
        if info != 0:
            col = int(sym.perm[node.a + max(info - 1, 0)])
            raise RankDefectError(f"the {self.what} is singular or not positive definite (at unknown {col}): "
                                  f"some unknowns are not determined by the observations (a datum defect, or "
                                  f"images or points without enough rays); add control or POS, or remove "
                                  f"the weakly connected images")
        piv = np.diag(L) ** 2
        j = int(np.argmin(piv))
        if piv[j] < self.min_pivot:
            self.min_pivot, self.min_pivot_column = float(piv[j]), int(sym.perm[node.a + j])
        upd = None
        if m > p:
            LUJ = scipy.linalg.solve_triangular(L, F[p:, :p].T, lower=True, check_finite=False).T
            upd = F[p:, p:] - LUJ @ LUJ.T
        else:
            LUJ = np.zeros((0, p))
        self.L[k] = (L, np.ascontiguousarray(LUJ))
        return upd

    def complete(self) -> "Frontal":
        """The factor of the whole matrix from this factor of S_ee (globals_last=False): only the globals' front
        is left to factor (the orientations' fronts are the same), so the estimability analysis and the first
        iteration share one factorisation."""
        if self.globals_last:
            return self
        bad = np.flatnonzero(self._diag[self.n_e:] <= 0)
        if bad.size:
            raise RankDefectError(f"unknown {self.n_e + int(bad[0])} of the {self.what} has no observation (zero "
                                  f"diagonal); fix it or add observations that determine it")
        full = copy.copy(self)
        full.L = dict(self.L)
        full.globals_last, full.schur = True, None
        full._eliminate(len(self.sym.nodes) - 1, self._top_front)
        return full

    def solve(self, b: np.ndarray) -> np.ndarray:
        """x = S^-1 b for b (n,) or (n, k) (S_ee^-1 b on the orientations when the globals were left out)."""
        sym = self.sym
        b = np.asarray(b, float)
        one = b.ndim == 1
        B = b[:, None] if one else b
        short = B.shape[0] == self.n_e < self.n  # orientations only (the factor of S_ee)
        if short:
            if self.globals_last:
                raise ValueError("a right-hand side of the orientations only needs the factor of S_ee")
            B = np.concatenate([B, np.zeros((self.n - self.n_e, B.shape[1]))])
        s = self.scale[:, None]
        y = (s * B)[sym.perm].copy()
        if not self.globals_last:
            y[self.n_e:] = 0.0
        for k in sym.postorder:
            if k not in self.L:
                continue
            node = sym.nodes[k]
            L, LUJ = self.L[k]
            yJ = scipy.linalg.solve_triangular(L, y[node.a:node.b], lower=True, check_finite=False)
            y[node.a:node.b] = yJ
            if node.upd.size:
                y[node.upd] -= LUJ @ yJ
        if not self.globals_last:
            y[self.n_e:] = 0.0
        for k in reversed(sym.postorder):
            if k not in self.L:
                continue
            node = sym.nodes[k]
            L, LUJ = self.L[k]
            r = y[node.a:node.b]
            if node.upd.size:
                r = r - LUJ.T @ y[node.upd]
            y[node.a:node.b] = scipy.linalg.solve_triangular(L, r, lower=True, trans="T", check_finite=False)
        x = np.empty_like(y)
        x[sym.perm] = y
        x *= s
        if short:
            x = x[:self.n_e]
        return x[:, 0] if one else x

    def _pair_reading(self, pair_i: np.ndarray, pair_j: np.ndarray):
        """For image pairs: the earlier-eliminated image, the other, whether they were swapped, and whether the
        other's unknowns are in the earlier one's front (the block of S^-1 is then among the fronts')."""
        sym = self.sym
        first = self._where[6 * np.arange(self.n_img)]  # position of each image's first unknown
        swap = first[pair_i] > first[pair_j]
        lo_img, hi_img = np.where(swap, pair_j, pair_i), np.where(swap, pair_i, pair_j)
        inside = np.ones(pair_i.size, bool)
        fr = sym.image_front[lo_img]
        for k in np.unique(fr):
            sel = np.flatnonzero(fr == k)
            I = self._front_index(k)
            pos = self._where[6 * hi_img[sel]]
            at = np.minimum(np.searchsorted(I, pos), I.size - 1)
            inside[sel] = I[at] == pos
        return lo_img, hi_img, swap, inside

    def missing_pairs(self, pair_i: np.ndarray, pair_j: np.ndarray) -> np.ndarray:
        """The image pairs (k, 2) whose blocks of S^-1 lie outside the fronts (images that share no point)."""
        pair_i, pair_j = np.asarray(pair_i, np.int64), np.asarray(pair_j, np.int64)
        inside = self._pair_reading(pair_i, pair_j)[3]
        return np.column_stack([pair_i[~inside], pair_j[~inside]])

    def selected_inverse(self, pair_i: np.ndarray, pair_j: np.ndarray):
        """Blocks of S^-1 inside the fronts: Q_ee(i, j) (n_pairs, 6, 6) for image pairs linked in S (or given as
        ``extra_pairs``), the diagonal blocks (n_img, 6, 6), Q_eg (n_img, 6, n_g) where image and global share a
        front and Q_gg (n_g, n_g).

        Q_eg is 0 where an image and a global share no front: no observation links them, and every use of Q_eg
        (point covariances, redundancy numbers) multiplies such a block by a zero coupling (a point's N_pg with
        a global that none of its images' observations involve), so those terms vanish as they should (a NaN
        there would poison the sums; the true value is not zero and is not computed)."""
        if not self.globals_last:
            raise ValueError("the selected inverse needs the factor of the whole matrix")
        sym = self.sym
        n_img, n_e, n = self.n_img, self.n_e, self.n
        n_g = n - n_e
        top = len(sym.nodes) - 1
        pair_i, pair_j = np.asarray(pair_i, np.int64), np.asarray(pair_j, np.int64)
        where = self._where
        # each pair is read in the front of its earlier-eliminated image
        lo_img, hi_img, swap, inside = self._pair_reading(pair_i, pair_j)
        if not inside.all():
            raise ValueError("image pairs outside the fronts: factor with them as extra_pairs (missing_pairs)")
        pair_front = sym.image_front[lo_img]
        by_front = np.argsort(pair_front, kind="stable")
        bounds = np.searchsorted(pair_front[by_front], np.arange(len(sym.nodes) + 1))
        r6 = np.arange(6)
        Qee = np.full((pair_i.size, 6, 6), np.nan)
        diag = np.full((n_img, 6, 6), np.nan)
        Qeg = np.zeros((n_img, 6, n_g))
        have = np.zeros((n_img, n_g), bool)  # where Q_eg was read
        Qgg = np.zeros((n_g, n_g))
        Z: dict[int, np.ndarray] = {}
        pending = {k: len(sym.nodes[k].children) for k in range(len(sym.nodes))}
        for k in reversed(sym.postorder):  # parents before children
            node = sym.nodes[k]
            I = self._front_index(k)
            if k in self.L:
                L, LUJ = self.L[k]
                Linv, _ = scipy.linalg.lapack.dtrtri(L, lower=1)
                ZJJ = Linv.T @ Linv
                if node.upd.size:
                    par = node.parent
                    q = np.searchsorted(self._front_index(par), node.upd)
                    ZUU = Z[par][np.ix_(q, q)]
                    W = LUJ @ Linv  # L_UJ L_JJ^-1
                    ZUJ = -ZUU @ W
                    ZJJ = ZJJ - W.T @ ZUJ
                    ZF = np.block([[ZJJ, ZUJ.T], [ZUJ, ZUU]])
                else:
                    ZF = ZJJ
            else:
                ZF = np.zeros((I.size, I.size))
            if node.children:
                Z[k] = ZF
            par = node.parent
            if par >= 0:
                pending[par] -= 1
                if pending[par] == 0:
                    Z.pop(par, None)
            if k == top:
                gl = np.arange(n_e, n)
                Qgg = ZF[np.ix_(where[gl] - node.a, where[gl] - node.a)] if n_g else Qgg
                continue
            # this front's images: their diagonal blocks, their pairs, their globals
            imgs = node.images
            li = (where[6 * imgs[:, None] + r6[None, :]] - node.a)  # (m, 6) local rows (pivots come first)
            diag[imgs] = ZF[li[:, :, None], li[:, None, :]]
            sel = by_front[bounds[k]:bounds[k + 1]]
            if sel.size:
                ra = np.searchsorted(I, where[6 * lo_img[sel][:, None] + r6[None, :]])
                rb = np.searchsorted(I, where[6 * hi_img[sel][:, None] + r6[None, :]])
                blk = ZF[ra[:, :, None], rb[:, None, :]]  # (lo, hi) blocks
                s_ = swap[sel]
                blk[s_] = blk[s_].transpose(0, 2, 1)
                Qee[sel] = blk
            g_loc = np.flatnonzero(I >= n - n_g) if n_g else np.zeros(0, np.int64)
            if g_loc.size:
                g_idx = sym.perm[I[g_loc]] - n_e
                Qeg[imgs[:, None, None], r6[None, :, None], g_idx[None, None, :]] = \
                    ZF[li[:, :, None], g_loc[None, None, :]]
                have[imgs[:, None], g_idx[None, :]] = True
        # unscale
        de = self.scale[:n_e].reshape(n_img, 6)
        dg = self.scale[n_e:]
        Qee *= de[pair_i][:, :, None] * de[pair_j][:, None, :]
        diag *= de[:, :, None] * de[:, None, :]
        Qeg *= de[:, :, None] * dg[None, None, :]
        Qgg = Qgg * np.outer(dg, dg)
        self.qeg_read = have
        return Qee, diag, Qeg, Qgg
