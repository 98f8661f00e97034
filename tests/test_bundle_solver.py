"""The sparse Schur-complement solver against the dense normal equations of a random problem."""

from __future__ import annotations

import numpy as np
import pytest

from adjustment.accuracy import check_statistics, point_covariances, theoretical_accuracy
from adjustment.solver import (Factor, ImageBlocks, RowBlocks, assemble, back_substitute, pairs_within, reduce,
                               selected_inverse)


def _random_problem(seed=0, n_img=6, n_pt=40, k_img=3, n_g=8):
    rng = np.random.default_rng(seed)
    img, pt = [], []
    for p in range(n_pt):
        ims = rng.choice(n_img, size=rng.integers(2, 5), replace=False)
        img += list(ims)
        pt += [p] * len(ims)
    img, pt = np.array(img), np.array(pt)
    n = img.size
    # a few observations of fixed points (EO only)
    img = np.r_[img, rng.integers(0, n_img, 10)]
    pt = np.r_[pt, -np.ones(10, int)]
    n = img.size
    cols = np.array([0, 2, 5])[:k_img]
    image = ImageBlocks(img, pt, rng.uniform(0.5, 2.0, n), rng.normal(size=(n, 2)), rng.normal(size=(n, 2, 6)),
                        rng.normal(size=(n, 2, 3)), rng.normal(size=(n, 2, k_img)), cols)
    m = n_img
    rows = RowBlocks(np.arange(m), rng.uniform(0.5, 2, (m, 3)), rng.normal(size=(m, 3)), rng.normal(size=(m, 3, 6)),
                     rng.normal(size=(m, 3, n_g)))
    rows2 = RowBlocks(np.arange(m), rng.uniform(0.5, 2, (m, 3)), rng.normal(size=(m, 3)),
                      rng.normal(size=(m, 3, 6)), rng.normal(size=(m, 3, n_g)))
    gcp = np.array([1, 7])
    ne = assemble(n_img, n_pt, n_g, image, [rows, rows2], gcp, np.full((2, 3), 3.0), rng.normal(size=(2, 3)),
                  np.array([1, 3]), np.array([4.0, 2.0]), rng.normal(size=2))
    return ne


def _dense(ne):
    ni, npt, ng = ne.n_img, ne.n_pt, ne.n_g
    n = 6 * ni + ng + 3 * npt
    N = np.zeros((n, n))
    b = np.zeros(n)
    o = 6 * ni + ng
    for i in range(ni):
        N[6 * i:6 * i + 6, 6 * i:6 * i + 6] = ne.Nee[i]
        b[6 * i:6 * i + 6] = ne.be[i]
    N[:6 * ni, 6 * ni:o] = ne.Neg.reshape(6 * ni, ng)
    N[6 * ni:o, :6 * ni] = N[:6 * ni, 6 * ni:o].T
    N[6 * ni:o, 6 * ni:o] = ne.Ngg
    b[6 * ni:o] = ne.bg
    for p in range(npt):
        N[o + 3 * p:o + 3 * p + 3, o + 3 * p:o + 3 * p + 3] = ne.Npp[p]
        b[o + 3 * p:o + 3 * p + 3] = ne.bp[p]
    for a, (i, p) in enumerate(zip(ne.obs_img, ne.obs_pt)):
        N[6 * i:6 * i + 6, o + 3 * p:o + 3 * p + 3] += ne.Nep[a]
        N[o + 3 * p:o + 3 * p + 3, 6 * i:6 * i + 6] += ne.Nep[a].T
    gc = 6 * ni + ne.pg_cols
    for p in range(npt):
        N[o + 3 * p:o + 3 * p + 3, gc] += ne.Npg[p]
        N[gc, o + 3 * p:o + 3 * p + 3] += ne.Npg[p].T
    return N, b


@pytest.mark.parametrize("seed", [0, 1])
def test_reduced_solve_and_back_substitution_equal_the_dense_solution(seed):
    ne = _random_problem(seed)
    N, b = _dense(ne)
    x = np.linalg.solve(N, b)
    red = reduce(ne)
    fac = Factor(red.S)
    dr = fac.solve(red.rhs)
    dp = back_substitute(ne, red, dr)
    nr = 6 * ne.n_img + ne.n_g
    scale = np.abs(x).max()
    np.testing.assert_allclose(dr, x[:nr], atol=1e-9 * scale)
    np.testing.assert_allclose(dp.ravel(), x[nr:], atol=1e-9 * scale)


@pytest.mark.parametrize("method", ["banded", "dense", "solves"])
def test_point_covariances_equal_the_blocks_of_the_dense_inverse(method):
    ne = _random_problem(3)
    N, _ = _dense(ne)
    Q = np.linalg.inv(N)
    red = reduce(ne)
    fac = Factor(red.S)
    # check points: rays that stayed out of the adjustment, intersected with its orientations and globals
    rng = np.random.default_rng(9)
    n_c, img_c = 5, rng.integers(0, ne.n_img, 15)
    pt_c = np.repeat(np.arange(n_c), 3)
    ib = ImageBlocks(img_c, pt_c, rng.uniform(0.5, 2, 15), np.zeros((15, 2)), rng.normal(size=(15, 2, 6)),
                     rng.normal(size=(15, 2, 3)), rng.normal(size=(15, 2, ne.pg_cols.size)), ne.pg_cols)
    cne = assemble(ne.n_img, n_c, ne.n_g, ib, [], np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3)),
                   np.zeros(0, int), np.zeros(0), np.zeros(0))
    cov, (chk_pts, cov_c), eo_diag, Qgg = point_covariances(ne, red, fac, (np.arange(n_c), cne), method)
    Qrr = np.linalg.inv(red.S.toarray())
    Nc, _ = _dense(cne)
    ncr = 6 * ne.n_img + ne.n_g
    for p in range(n_c):
        sl = slice(ncr + 3 * p, ncr + 3 * p + 3)
        Pinv = np.linalg.inv(Nc[sl, sl])
        Z = Nc[:ncr, sl] @ Pinv
        np.testing.assert_allclose(cov_c[p], Pinv + Z.T @ Qrr @ Z, rtol=1e-7, atol=1e-12)
    nr = 6 * ne.n_img + ne.n_g
    for p in range(ne.n_pt):
        np.testing.assert_allclose(cov[p], Q[nr + 3 * p:nr + 3 * p + 3, nr + 3 * p:nr + 3 * p + 3], rtol=1e-7,
                                   atol=1e-12)
    for i in range(ne.n_img):
        np.testing.assert_allclose(eo_diag[i], Q[6 * i:6 * i + 6, 6 * i:6 * i + 6], rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(Qgg, Q[6 * ne.n_img:nr, 6 * ne.n_img:nr], rtol=1e-7, atol=1e-12)


@pytest.mark.parametrize("method", ["banded", "solves"])
def test_selected_inverse_blocks(method):
    ne = _random_problem(4, n_img=9)
    red = reduce(ne)
    fac = Factor(red.S)
    Q = np.linalg.inv(red.S.toarray())
    pi, pj = np.array([0, 3, 8, 2, 5]), np.array([1, 3, 0, 7, 5])
    Qee, diag, Qeg, Qgg = selected_inverse(fac, red.S, ne.n_img, pi, pj, method=method, chunk=12)
    for k, (i, j) in enumerate(zip(pi, pj)):
        np.testing.assert_allclose(Qee[k], Q[6 * i:6 * i + 6, 6 * j:6 * j + 6], rtol=1e-7, atol=1e-12)
    n_e = 6 * ne.n_img
    np.testing.assert_allclose(Qeg.reshape(n_e, -1), Q[:n_e, n_e:], rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(Qgg, Q[n_e:, n_e:], rtol=1e-7, atol=1e-12)


def test_takahashi_band_of_the_inverse():
    """Band entries of A^-1 from the banded Cholesky, for several block sizes, against numpy."""
    from adjustment.solver import _banded_lower, banded_inverse_band

    rng = np.random.default_rng(2)
    n, bw = 57, 7
    A = np.zeros((n, n))
    for d in range(bw + 1):
        v = rng.normal(size=n - d) * (0.3 if d else 0.0)
        A += np.diag(v, -d) + (np.diag(v, d) if d else 0)
    A += np.eye(n) * (bw + 2.0)
    import scipy.linalg
    import scipy.sparse as sps
    cb = scipy.linalg.cholesky_banded(_banded_lower(sps.csc_matrix(A), bw), lower=True)
    Q = np.linalg.inv(A)
    for block in (1, 5, 64):
        Zb = banded_inverse_band(cb, block=block)
        for d in range(bw + 1):
            np.testing.assert_allclose(Zb[d, :n - d], np.diag(Q, -d), rtol=1e-10, atol=1e-14)


def test_pairs_within_groups():
    a, b = pairs_within(np.array([2, 0, 2, 1, 2]))
    pairs = set(zip(a.tolist(), b.tolist()))
    expect = {(i, j) for i in (0, 2, 4) for j in (0, 2, 4)} | {(1, 1), (3, 3)}
    assert pairs == expect and len(a) == len(expect)


def test_accuracy_formulas_seed_eqs_10_and_11():
    d = np.array([[0.1, -0.2, 0.3], [-0.3, 0.1, -0.1]])
    st = check_statistics(d)
    assert st["n"] == 2
    assert st["rmse_xy_m"] == pytest.approx(np.sqrt((0.01 + 0.04 + 0.09 + 0.01) / 2))
    assert st["rmse_z_m"] == pytest.approx(np.sqrt((0.09 + 0.01) / 2))
    assert st["max_x_m"] == -0.3 and st["max_z_m"] == 0.3
    assert st["max_xy_m"] == pytest.approx(np.hypot(0.3, 0.1))
    # per axis: a point without a planimetric sigma (a height check point) counts in the height only
    th = theoretical_accuracy(np.array([[0.1, 0.2, 0.3], [0.3, 0.2, 0.1], [np.nan, np.inf, 1]]))
    assert th["xy"] == pytest.approx(np.sqrt((0.01 + 0.04 + 0.09 + 0.04) / 2))
    assert th["z"] == pytest.approx(np.sqrt((0.09 + 0.01 + 1.0) / 3))
    st = check_statistics(np.array([[0.1, -0.2, np.nan], [-0.3, 0.1, -0.1], [np.nan, np.nan, 0.5]]))
    assert st["n"] == 3 and st["rmse_z_m"] == pytest.approx(np.sqrt((0.01 + 0.25) / 2))
    assert st["rmse_xy_m"] == pytest.approx(np.sqrt((0.01 + 0.04 + 0.09 + 0.01) / 2)) and st["max_z_m"] == 0.5


def test_blas_threads_are_limited_inside_and_restored_after():
    from adjustment.threads import _openblas_libraries, blas_threads

    libs = _openblas_libraries()
    if not libs:
        pytest.skip("no bundled OpenBLAS found")
    before = [int(get()) for _, _, get in libs]
    with blas_threads(1) as ctx:
        assert ctx.libraries and all(int(get()) == 1 for _, _, get in libs)
    assert [int(get()) for _, _, get in libs] == before
    with blas_threads(None):
        assert [int(get()) for _, _, get in libs] == before


def test_an_exactly_singular_matrix_is_a_rank_defect_not_a_runtime_error():
    """superLU's "Factor is exactly singular" (seen from the rank-defect diagnosis on real blocks) becomes the
    adjustment's own RankDefectError, which the stage reports in one line."""
    import scipy.sparse as sp

    from adjustment.errors import RankDefectError
    from adjustment.solver import Factor

    with pytest.raises(RankDefectError, match="is singular"):
        Factor(sp.csc_matrix(np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 2.0]])))
