"""Rank-defect diagnosis helpers: compact names of parameter lists, and the normal matrix of the global
parameters with the orientations and points eliminated (its Schur complement), which
`adjustment.estimability` analyses."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import scipy.sparse as sp

from .errors import RankDefectError
from scipy.sparse.linalg import splu

from .frontal import Frontal
from . import solver
from .solver import Factor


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


def global_schur(S: sp.csc_matrix, n_img: int) -> tuple[np.ndarray, Factor]:
    """Normal matrix of the globals with EO and points eliminated, G = S_gg - S_ge S_ee^-1 S_eg, and the factor
    of S_ee. Always from S_ee, never from the inverse of S: a nearly singular S passes a pivot test with
    rounding noise, and its inverse turns exact rank defects into spurious weak directions.
    """
    n_e = 6 * n_img
    S = sp.csc_matrix(S)
    fr = None
    if n_img >= solver.FRONTAL_MIN_IMAGES:  # G: the globals' front of a multifrontal factor of S_ee (frontal.py)
        fr = Frontal(S, n_img, "exterior-orientation normal matrix", globals_last=False)
        fe = Factor.of_frontal(fr)
    else:
        fe = Factor(S[:n_e, :n_e], "exterior-orientation normal matrix")
    if fe.min_pivot < 1e-12:
        img = fe.min_pivot_column // 6
        raise RankDefectError(
            f"the exterior orientations have a datum defect (the orientation of image #{img} and others is not "
            f"determined, pivot {fe.min_pivot:.1e}): the observations fix neither the block's position, "
            f"scale and rotation nor every image; add ground control (at least 2 full GCPs and 1 height GCP "
            f"spread over the block) or GNSS/IMU observations, and check that every image has tie points")
    if S.shape[0] == n_e:
        return np.zeros((0, 0)), fe
    if fr is not None:
        return fr.schur, fe
    G = _schur_by_factor(S, n_e, fe)
    if G is None:  # (superLU refused the bordered matrix: the dense way)
        Seg = S[:n_e, n_e:].toarray()
        Sgg = S[n_e:, n_e:].toarray()
        G = Sgg - Seg.T @ fe.solve(Seg)
    return 0.5 * (G + G.T), fe


def _schur_by_factor(S: sp.csc_matrix, n_e: int, fe: Factor) -> np.ndarray | None:
    """G = S_gg - S_ge S_ee^-1 S_eg from one sparse LU of S, ordered as S_ee's factor with the globals last and
    their diagonal raised by one (Jacobi-scaled): the trailing block of L U is then G + I, without S_ee^-1 S_eg's
    n_g dense right-hand sides (1,200 per-strip POS parameters of a 10,000-image block: most of its time). The
    shift keeps the trailing block regular where G is not (the datum defects the analysis looks for); it is
    taken off again, an absolute error of rounding size in the scaled G, below the analysis' thresholds."""
    n = S.shape[0]
    n_g = n - n_e
    d = S.diagonal()
    scale = np.ones(n)
    scale[:n_e] = fe.scale
    dg = d[n_e:]
    scale[n_e:] = np.where(dg > 0, 1.0 / np.sqrt(np.where(dg > 0, dg, 1.0)), 1.0)
    q = np.r_[np.argsort(fe.lu.perm_c), n_e + np.arange(n_g)]
    As = sp.csc_matrix(S.multiply(scale[:, None]).multiply(scale[None, :]))[q][:, q]
    As = sp.csc_matrix(As + sp.diags(np.r_[np.zeros(n_e), np.ones(n_g)]))
    try:
        lu = splu(As, permc_spec="NATURAL", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
    except RuntimeError:
        return None
    if not (np.array_equal(lu.perm_r, np.arange(n)) and np.array_equal(lu.perm_c, np.arange(n))):
        return None
    Lg = lu.L[n_e:, n_e:].toarray()
    Ug = lu.U[n_e:, n_e:].toarray()
    Gs = Lg @ Ug - np.eye(n_g)
    inv = 1.0 / scale[n_e:]
    return Gs * inv[:, None] * inv[None, :]
