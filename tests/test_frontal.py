"""The multifrontal Cholesky of adjustment.frontal against dense linear algebra and against the superLU path:
solves, the globals' Schur complement, the selected inverse (image pairs, diagonal blocks, image-global blocks,
globals), pairs outside the matrix's structure, rank defects named, and a whole adjustment equal either way."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

import adjustment.solver as solver
from adjustment.errors import RankDefectError
from adjustment.frontal import Frontal, image_graph


def _grid_matrix(n_strips=7, per=9, g_per_strip=2, n_common=3, seed=1):
    """An SPD matrix shaped like a block's reduced normal matrix: images on a strips x images grid linked to
    their neighbours (2 along the strip, 1 across), per-strip globals, globals common to all images."""
    rng = np.random.default_rng(seed)
    n_img = n_strips * per
    n_e = 6 * n_img
    n_g = n_strips * g_per_strip + n_common
    n = n_e + n_g
    A = np.zeros((n, n))
    for s in range(n_strips):
        for k in range(per):
            a = s * per + k
            for t in range(max(0, s - 1), min(n_strips, s + 2)):
                for m in range(max(0, k - 2), min(per, k + 3)):
                    b = t * per + m
                    if b > a:
                        B = 0.1 * rng.normal(size=(6, 6))
                        A[6 * a:6 * a + 6, 6 * b:6 * b + 6], A[6 * b:6 * b + 6, 6 * a:6 * a + 6] = B, B.T
            g = np.r_[n_e + s * g_per_strip + np.arange(g_per_strip),
                      n_e + n_strips * g_per_strip + np.arange(n_common)]
            B = 0.1 * rng.normal(size=(6, g.size))
            A[6 * a:6 * a + 6, g], A[g, 6 * a:6 * a + 6] = B, B.T
    A += np.diag(np.abs(A).sum(axis=1) + 1.0)  # diagonally dominant: positive definite
    d = np.exp(2.0 * rng.normal(size=n))  # and badly scaled, as real ones are
    return 0.5 * (A + A.T) * d[:, None] * d[None, :], n_img


def _blocks(Q, i, j):
    r6 = np.arange(6)
    rows = (6 * np.asarray(i))[:, None, None] + r6[None, :, None]
    return Q[rows, (6 * np.asarray(j))[:, None, None] + r6[None, None, :]]


@pytest.mark.parametrize("leaf", [1, 4, 1000])
def test_solve_schur_and_selected_inverse_equal_dense(leaf):
    A, n_img = _grid_matrix()
    n_e = 6 * n_img
    S = sp.csc_matrix(A)
    Q = np.linalg.inv(A)
    fr = Frontal(S, n_img, leaf=leaf)
    if leaf < 1000:
        assert len(fr.sym.nodes) > 3  # dissected
    b = np.random.default_rng(2).normal(size=(A.shape[0], 3))
    assert np.abs(A @ fr.solve(b) - b).max() < 1e-10
    assert np.abs(A @ fr.solve(b[:, 0]) - b[:, 0]).max() < 1e-10
    G = image_graph(S, n_img)
    pi, pj = G.nonzero()
    Qee, diag, Qeg, Qgg = fr.selected_inverse(pi, pj)
    scale = np.abs(Q).max()
    assert np.abs(Qee - _blocks(Q, pi, pj)).max() < 1e-10 * scale
    assert np.abs(diag - _blocks(Q, np.arange(n_img), np.arange(n_img))).max() < 1e-10 * scale
    assert np.abs(Qgg - Q[n_e:, n_e:]).max() < 1e-10 * scale
    ref = Q[:n_e, n_e:].reshape(n_img, 6, -1)
    coupled = np.abs(A[:n_e, n_e:]).reshape(n_img, 6, -1).max(axis=1) > 0
    coupled = coupled[:, None, :].repeat(6, axis=1)
    read = fr.qeg_read[:, None, :].repeat(6, axis=1)
    assert np.all(read[coupled])  # every image-global block the observations link is there
    assert np.abs(Qeg[read] - ref[read]).max() < 1e-10 * scale
    assert np.all(Qeg[~read] == 0)
    # the factor of S_ee with G = S_gg - S_ge S_ee^-1 S_eg in the globals' front
    fe = Frontal(S, n_img, globals_last=False, leaf=leaf)
    Gs = A[n_e:, n_e:] - A[n_e:, :n_e] @ np.linalg.solve(A[:n_e, :n_e], A[:n_e, n_e:])
    assert np.abs(fe.schur - Gs).max() < 1e-10 * np.abs(Gs).max()
    be = b[:n_e, 0]
    assert np.abs(A[:n_e, :n_e] @ fe.solve(be) - be).max() < 1e-10
    # completed by the globals' front: the factor of the whole matrix, as one factorisation of it
    full = fe.complete()
    assert np.abs(A @ full.solve(b) - b).max() < 1e-10
    assert full.min_pivot == pytest.approx(fr.min_pivot, rel=1e-12)
    np.testing.assert_allclose(full.selected_inverse(pi, pj)[3], Qgg, rtol=1e-9, atol=1e-12 * scale)
    assert np.abs(A[:n_e, :n_e] @ fe.solve(be) - be).max() < 1e-10  # (the S_ee factor is left as it was)


def test_pairs_outside_the_structure_come_through_the_solver_api():
    """Images that share no point (a check point's rays far apart): solver.selected_inverse factors again with
    the pairs in the fronts; the superLU path and the frontal path agree."""
    A, n_img = _grid_matrix(seed=3)
    S = sp.csc_matrix(A)
    Q = np.linalg.inv(A)
    far = np.array([[0, n_img - 1], [3, n_img - 5], [7, 7]])
    np.testing.assert_array_equal(Frontal(S, n_img).missing_pairs(far[:, 0], far[:, 1]), far[:2])
    old = solver.FRONTAL_MIN_IMAGES
    try:
        solver.FRONTAL_MIN_IMAGES = 1
        F = solver.Factor(S, n_img=n_img)
        assert F.frontal is not None
        q = solver.selected_inverse(F, S, n_img, far[:, 0], far[:, 1])[0]
    finally:
        solver.FRONTAL_MIN_IMAGES = old
    assert np.abs(q - _blocks(Q, far[:, 0], far[:, 1])).max() < 1e-10 * np.abs(Q).max()
    q2 = solver.selected_inverse(solver.Factor(S), S, n_img, far[:, 0], far[:, 1])[0]  # superLU + band
    assert np.abs(q - q2).max() < 1e-10 * np.abs(Q).max()


def test_a_datum_defect_shows_as_a_rank_defect():
    """A singular matrix: an error naming it, or (rounding) a pivot that the callers' tests see (min_pivot, on
    the Jacobi-scaled matrix, as superLU's Factor reports it)."""
    A, n_img = _grid_matrix(n_strips=3, per=4)
    v = np.zeros(A.shape[0])
    v[6 * 5:6 * 5 + 6] = 1.0  # an image whose orientation moves freely along a direction
    A = A - np.outer(A @ v, A @ v) / (v @ A @ v)  # A v = 0 now
    try:
        fr = Frontal(sp.csc_matrix(A), n_img, leaf=2)
    except RankDefectError as e:
        assert "singular or not positive definite" in str(e)
    else:
        assert fr.min_pivot < 1e-10, fr.min_pivot
    assert solver.Factor(sp.csc_matrix(A)).min_pivot < 1e-10  # (superLU says the same)
    Ar, _ = _grid_matrix(n_strips=3, per=4)
    assert Frontal(sp.csc_matrix(Ar), n_img, leaf=2).min_pivot > 1e-3


def test_an_adjustment_is_the_same_with_either_factor():
    """A simulated 5 x 12 block adjusted with superLU (the default below FRONTAL_MIN_IMAGES images) and with
    the multifrontal factor forced: the same solution and the same sigmas (rounding)."""
    from adjustment.bundle import AdjustmentOptions, adjust
    from benchmarks.bench_adjustment import simulate_large_block
    from sample_data.block import BlockParams

    big = simulate_large_block(BlockParams(seed=3, n_strips=5, images_per_strip=12, points_per_footprint=10,
                                           n_check=20))
    opts = AdjustmentOptions(control_plan="corners4", lever_arm_m=tuple(big.lever_arm_m),
                             additional_parameters=("ebner",))  # globals linked to the points too
    a = adjust(big.block, opts)
    old = solver.FRONTAL_MIN_IMAGES
    try:
        solver.FRONTAL_MIN_IMAGES = 1
        b = adjust(big.block, opts)
    finally:
        solver.FRONTAL_MIN_IMAGES = old
    assert np.abs(a.centers_m - b.centers_m).max() < 1e-6
    np.testing.assert_allclose(b.sigma_centers_m, a.sigma_centers_m, rtol=1e-8)
    np.testing.assert_allclose(b.sigma_angles_rad, a.sigma_angles_rad, rtol=1e-8)
    ok = np.isfinite(a.sigma_points_m)
    np.testing.assert_allclose(b.sigma_points_m[ok], a.sigma_points_m[ok], rtol=1e-8)
    free = a.global_sigmas > 0
    np.testing.assert_allclose(b.global_sigmas[free], a.global_sigmas[free], rtol=1e-8)
    np.testing.assert_allclose(b.check_sigma_m, a.check_sigma_m, rtol=1e-8)


def test_quality_control_is_the_same_with_either_factor():
    """Redundancy numbers and w-tests (the influence of every observation, from the selected inverse) of the
    POS-supported block with Ebner parameters: the superLU/band path and the frontal path agree."""
    from adjustment.bundle import AdjustmentOptions
    from adjustment.quality import adjust_with_quality
    from benchmarks.bench_adjustment import simulate_large_block
    from sample_data.block import BlockParams

    big = simulate_large_block(BlockParams(seed=4, n_strips=4, images_per_strip=10, points_per_footprint=8,
                                           n_check=10))
    opts = AdjustmentOptions(control_plan="corners4", lever_arm_m=tuple(big.lever_arm_m),
                             additional_parameters=("ebner",))
    a = adjust_with_quality(big.block, opts).quality
    old = solver.FRONTAL_MIN_IMAGES
    try:
        solver.FRONTAL_MIN_IMAGES = 1
        b = adjust_with_quality(big.block, opts).quality
    finally:
        solver.FRONTAL_MIN_IMAGES = old
    for g in ("image", "gnss", "imu"):
        ga, gb = a.groups[g], b.groups[g]
        np.testing.assert_array_equal(ga.status, gb.status)
        ok = np.isfinite(ga.w)
        assert ok.any()
        np.testing.assert_allclose(gb.w[ok], ga.w[ok], rtol=1e-6, atol=1e-9)
