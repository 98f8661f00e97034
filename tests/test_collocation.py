"""Registration by least-squares collocation (adjustment/collocation.py) against known truth.

The geometry is the simulator's Test 1 block (9 strips x 21 images at 1:2500, 5.1 x 3.7 km, 38 m relief): its
ground points are the truth. A "POS-only adjustment" of it is simulated as the truth moved into a block frame
by a known similarity, plus a smooth deformation (a twist and broad Gaussian bumps, 0.3 m peak to peak in
planimetry and 0.8 m in height, the scale of an IMU/GNSS drift deformation), plus white noise (the block's own
precision). GCPs in three control plans (4 corners, 6 = corners + the middles of the long sides, 9 = 3 x 3) are
surveyed with noise; the simulator's 60 check points are registered and compared with the truth.

The margin of "collocation is better" is the chance effect of the check points' own noise: the improvement of
the mean square error (MSE) at N check points, MSE_sim - MSE_col = (1/N) sum (2 r_j . D_j - |D_j|^2) with D_j
the collocation's correction and r_j the similarity's error, contains (2/N) sum e_j . D_j from the check
points' noise e_j (independent of D), of standard deviation (2/N) sqrt(sum_jk D_jk^2 sigma_k^2). The
improvement must exceed three of them.
"""

from __future__ import annotations

import numpy as np
import pytest

from adjustment.bundle import adjust
from adjustment.collocation import CovarianceFunction, SimilarityTransform, register_by_collocation
from adjustment.errors import AdjustmentInputError, RankDefectError
from adjustment.options import AdjustmentOptions
from sample_data.block import TEST1, simulate_block

BLOCK_SIGMA_M = np.array([0.015, 0.015, 0.03])  # the adjusted block's random error (1:2500, 6 um)
GCP_SIGMA_M = np.array([0.02, 0.02, 0.03])  # the simulator's GCP survey
DEFORMATION_PTP_M = np.array([0.3, 0.3, 0.8])
TWIST_SHARE = 0.3
PLANS = {4: ([0.07, 0.93], [0.07, 0.93]), 6: ([0.07, 0.5, 0.93], [0.07, 0.93]),
         9: ([0.07, 0.5, 0.93], [0.07, 0.5, 0.93])}
SEEDS = (1, 2, 3)
# block frame -> GCP frame: a datum difference of a POS-only block
TRUE_SHIFT_M = [12.0, -7.0, 3.0]
TRUE_ROTATION_ARCSEC = [20.0, -15.0, 30.0]
TRUE_SCALE_PPM = 40.0


@pytest.fixture(scope="module")
def geometry():
    sb = simulate_block(TEST1)
    ids = sb.block.point_ids
    truth = sb.truth.points_m
    tie = np.array([i for i, n in enumerate(ids) if n.startswith("T")])
    chk = np.array([i for i, n in enumerate(ids) if n.startswith("CHK")])
    x0, y0, x1, y1 = sb.extent_m
    plans = {}
    for k, (fx, fy) in PLANS.items():
        want = np.array([[x0 + a * (x1 - x0), y0 + b * (y1 - y0)] for a in fx for b in fy])
        d = np.linalg.norm(truth[tie][None, :, :2] - want[:, None], axis=2)
        plans[k] = tie[np.argmin(d, axis=1)]
    return {"truth": truth, "chk": chk, "plans": plans, "extent": sb.extent_m}


def _true_similarity(truth):
    centre = truth.mean(axis=0)
    return SimilarityTransform.from_parameters(centre, TRUE_SHIFT_M, TRUE_ROTATION_ARCSEC, TRUE_SCALE_PPM)


def _deformation(rng, xyz, extent, ptp_m=DEFORMATION_PTP_M, twist_share=TWIST_SHARE):
    """Per component: a twist u v (per-strip attitude drifts) and four Gaussian bumps 0.5-1 block lengths wide,
    scaled to ptp_m peak to peak over the points."""
    x0, y0, x1, y1 = extent
    u = (xyz[:, 0] - 0.5 * (x0 + x1)) / (x1 - x0)
    v = (xyz[:, 1] - 0.5 * (y0 + y1)) / (y1 - y0)
    size = max(x1 - x0, y1 - y0)
    out = np.zeros_like(xyz)
    for k in range(3):
        bumps = np.zeros(len(xyz))
        for _ in range(4):
            c = rng.uniform([x0 - 0.3 * size, y0 - 0.3 * size], [x1 + 0.3 * size, y1 + 0.3 * size])
            w = rng.uniform(0.5, 1.0) * size
            bumps += rng.normal() * np.exp(-0.5 * np.sum((xyz[:, :2] - c) ** 2, axis=1) / w**2)
        f = (1.0 - twist_share) * bumps / np.ptp(bumps) + twist_share * rng.choice([-1, 1]) * u * v / np.ptp(u * v)
        out[:, k] = ptp_m[k] * f / np.ptp(f)
    return out


def _scenario(geometry, seed, n_gcp, deformed=True, **kw):
    """The simulated POS-only block registered with n_gcp GCPs; returns the result."""
    truth, chk, extent = geometry["truth"], geometry["chk"], geometry["extent"]
    rng = np.random.default_rng(seed)
    defo = _deformation(rng, truth, extent) if deformed else np.zeros_like(truth)
    block = _true_similarity(truth).inverse_apply(truth) + defo + rng.normal(0.0, 1.0, truth.shape) * BLOCK_SIGMA_M
    g = geometry["plans"][n_gcp]
    rng_gcp = np.random.default_rng(1000 * seed + n_gcp)
    gcp = truth[g] + rng_gcp.normal(0.0, 1.0, (n_gcp, 3)) * GCP_SIGMA_M
    return register_by_collocation(block[g], gcp, np.tile(GCP_SIGMA_M, (n_gcp, 1)), block[chk],
                                   block_sigma_m=np.tile(BLOCK_SIGMA_M, (n_gcp, 1)), check_xyz_m=truth[chk], **kw)


def _mse(d):
    return float(np.mean(np.sum(d**2, axis=1)))


def _chance_sd_m2(res):
    """SD of the check points' noise term of MSE_sim - MSE_col: (2/N) sqrt(sum_jk D_jk^2 sigma_k^2)."""
    D = res.check_correction_xyz_m
    return 2.0 * float(np.sqrt(np.sum(D**2 * BLOCK_SIGMA_M**2))) / D.shape[0]


# ------------------------------------------------------------------------------------------------ the gain
@pytest.mark.parametrize("n_gcp", sorted(PLANS))
def test_collocation_lowers_the_check_rmse_of_a_smoothly_deformed_block(geometry, n_gcp):
    """Every seed: MSE_sim - MSE_col beyond three SDs of the check points' noise term; the reported figures are
    the check errors against the truth."""
    for seed in SEEDS:
        res = _scenario(geometry, seed, n_gcp)
        assert res.collocated, res.status
        gain = _mse(res.check_discrepancy_similarity_xyz_m) - _mse(res.check_discrepancy_collocation_xyz_m)
        assert gain > 3.0 * _chance_sd_m2(res), (seed, res.report["check_rmse_similarity_3d_m"],
                                                  res.report["check_rmse_collocation_3d_m"])
        r = res.report
        assert r["check_rmse_collocation_3d_m"] < r["check_rmse_similarity_3d_m"]
        # the report's figures are those of the arrays
        assert r["check_rmse_collocation_3d_m"] == pytest.approx(np.sqrt(_mse(res.check_discrepancy_collocation_xyz_m)))


def test_the_gain_grows_with_the_number_of_gcps(geometry):
    """The mean ratio col/sim of the check RMSE over the seeds falls from 4 to 6 to 9 GCPs (each plan sees more of
    the deformation)."""
    ratios = []
    for n_gcp in sorted(PLANS):
        r = [_scenario(geometry, s, n_gcp).report for s in SEEDS]
        ratios.append(np.mean([x["check_rmse_collocation_3d_m"] / x["check_rmse_similarity_3d_m"] for x in r]))
    assert ratios[0] > ratios[1] > ratios[2], ratios


def _rmse_se_m(rmse_m, n_check):
    """Standard error of a 3-D RMSE of n_check points with normal errors: rmse / sqrt(2 * 3 n_check)."""
    return rmse_m / np.sqrt(6.0 * n_check)


def test_pure_noise_is_not_collocated_or_does_no_harm(geometry):
    """Without deformation the residuals are noise: the chi-square test (or the cross-validation) switches the
    collocation off (C0 = 0, the similarity alone, reported), or the check RMSE changes by less than three of
    its standard errors (a false alarm of the tests: 1 in 20 runs per control plan, +5-10 %)."""
    n_off = 0
    for seed in SEEDS:
        for n_gcp in sorted(PLANS):
            res = _scenario(geometry, seed, n_gcp, deformed=False)
            r = res.report
            tol = 3.0 * _rmse_se_m(r["check_rmse_similarity_3d_m"], r["n_check"])
            assert r["check_rmse_collocation_3d_m"] <= r["check_rmse_similarity_3d_m"] + tol, (seed, n_gcp)
            if not res.collocated:
                n_off += 1
                assert np.all(res.covariance.c0_m2 == 0.0)
                assert res.status.startswith("similarity only")
                np.testing.assert_array_equal(res.corrected_xyz_m, res.similarity_only_xyz_m)
                assert r["check_rmse_collocation_3d_m"] == r["check_rmse_similarity_3d_m"]
    assert n_off >= len(SEEDS) * len(PLANS) - 2, n_off


def test_a_deformation_shorter_than_the_gcp_spacing_gains_nothing():
    """The simulator's POS-only adjustment of Test 1 (per-strip GNSS and IMU errors): after the similarity its
    points are deformed strip by strip (a few cm, the across-strip wavelength two strip spacings of 390 m), much
    shorter than the spacing of 4-9 GCPs. The collocation cannot recover it: the check RMSE is never lower by
    three of its standard errors. With 6 and 9 GCPs (the cross-validation guards) it is not higher by more than
    three either; with 4 (the chi-square test alone) it may be (here by 20 %), but by less than the similarity's
    own propagated error."""
    sb = simulate_block(TEST1)
    res = adjust(sb.block, AdjustmentOptions(control_plan="none"))
    ids = list(res.point_ids)
    truth = sb.truth.points_m[[list(sb.block.point_ids).index(i) for i in ids]]
    ok = np.all(np.isfinite(res.points_m), axis=1)
    tie = np.array([i for i, n in enumerate(ids) if n.startswith("T") and ok[i]])
    chk = np.array([i for i, n in enumerate(ids) if n.startswith("CHK") and ok[i]])
    x0, y0, x1, y1 = sb.extent_m
    rng = np.random.default_rng(5)
    for k, (fx, fy) in PLANS.items():
        want = np.array([[x0 + a * (x1 - x0), y0 + b * (y1 - y0)] for a in fx for b in fy])
        g = tie[np.argmin(np.linalg.norm(truth[tie][None, :, :2] - want[:, None], axis=2), axis=1)]
        gcp = truth[g] + rng.normal(0.0, 1.0, (k, 3)) * GCP_SIGMA_M
        out = register_by_collocation(res.points_m[g], gcp, np.tile(GCP_SIGMA_M, (k, 1)), res.points_m[chk],
                                      block_sigma_m=np.tile([0.01, 0.01, 0.02], (k, 1)), check_xyz_m=truth[chk])
        r = out.report
        se = _rmse_se_m(r["check_rmse_similarity_3d_m"], r["n_check"])
        change = r["check_rmse_collocation_3d_m"] - r["check_rmse_similarity_3d_m"]
        assert change > -3.0 * se, (k, r["status"])
        if k >= 6:
            assert change < 3.0 * se, (k, r["status"])
        else:
            assert change < np.sqrt(np.mean(np.sum(out.similarity_only_sigma_xyz_m**2, axis=1))), (k, r["status"])


# ------------------------------------------------------------------------------------------------ similarity
@pytest.mark.parametrize("model", ["similarity_3d", "horizontal_height_shift"])
def test_similarity_round_trip_without_deformation(geometry, model):
    """No deformation, no noise, a large rotation and a projected-coordinate offset: the similarity is
    recovered exactly, and the points go back onto the truth."""
    truth = geometry["truth"] + np.array([500000.0, 5400000.0, 0.0])
    rot = [20.0, -15.0, 30.0 * 3600.0] if model == "similarity_3d" else [0.0, 0.0, -40.0 * 3600.0]
    true = SimilarityTransform.from_parameters(truth.mean(axis=0) + [300.0, -200.0, 10.0], [2.0e5, -3.0e5, 120.0],
                                               rot, -250.0, model)
    block = true.inverse_apply(truth)
    np.testing.assert_allclose(true.apply(block), truth, atol=1e-6)
    g = geometry["plans"][4]
    res = register_by_collocation(block[g], truth[g], np.full((4, 3), 0.02), block, check_xyz_m=truth, model=model)
    assert not res.collocated
    sim = res.similarity_only
    assert sim.scale_ppm == pytest.approx(-250.0, abs=1e-6)
    np.testing.assert_allclose(sim.rotation, true.rotation, atol=1e-12)
    np.testing.assert_allclose(sim.rotation_xyz_arcsec, rot, atol=1e-5)
    np.testing.assert_allclose(sim.translation_at_origin_m, true.translation_at_origin_m, atol=1e-5)
    np.testing.assert_allclose(res.corrected_xyz_m, truth, atol=1e-6)
    np.testing.assert_allclose(res.gcp_residual_similarity_xyz_m, 0.0, atol=1e-6)
    assert res.report["check_rmse_similarity_3d_m"] < 1e-6


def test_similarity_of_a_deformed_block_is_near_the_true_one(geometry):
    """With the deformation the similarity is biased by the deformation's own similarity part: at most its
    peak-to-peak over the block's size in scale and in rotation, from the truth."""
    x0, y0, x1, y1 = geometry["extent"]
    bound_rad = DEFORMATION_PTP_M.max() / min(x1 - x0, y1 - y0)
    for n_gcp in sorted(PLANS):
        res = _scenario(geometry, 1, n_gcp)
        for sim in (res.similarity_only, res.similarity):
            assert abs(sim.scale_ppm - TRUE_SCALE_PPM) < bound_rad * 1e6
            assert np.all(np.abs(sim.rotation_xyz_arcsec - TRUE_ROTATION_ARCSEC) < bound_rad * 206264.8)
            assert np.all(np.isfinite(sim.sigma_shift_m)) and np.all(sim.sigma_shift_m > 0)


# ------------------------------------------------------------------------------------------------ collocation
def test_error_variance_is_smallest_at_the_gcps(geometry):
    """With a correlation length of the GCP spacing, the predicted error of a registered point at a GCP is below
    that of a point between the GCPs and of one far outside the block, where the signal's prediction error is
    its whole sigma sqrt(C0)."""
    res0 = _scenario(geometry, 2, 9, min_points_cv=10)  # a correlation length of the GCP spacing
    assert res0.covariance.length_method == "gcp_spacing"
    truth, g = geometry["truth"], geometry["plans"][9]
    x0, y0, x1, y1 = geometry["extent"]
    rng = np.random.default_rng(2)
    defo = _deformation(rng, truth, geometry["extent"])
    block = _true_similarity(truth).inverse_apply(truth) + defo
    far = np.array([[0.5 * (x0 + x1) - 1200.0, 0.5 * (y0 + y1) + 900.0, 50.0],  # between GCPs
                    [x1 + 200000.0, y1 + 200000.0, 50.0]])  # far outside
    far_block = _true_similarity(truth).inverse_apply(far)
    pts = np.vstack([block[g], far_block])
    res = register_by_collocation(block[g], truth[g], np.tile(GCP_SIGMA_M, (9, 1)), pts,
                                  block_sigma_m=np.tile(BLOCK_SIGMA_M, (9, 1)), covariance=res0.covariance)
    assert res.collocated
    active = res.covariance.c0_m2 > 0
    sig, sig_s = res.sigma_xyz_m[:, active], res.signal_sigma_xyz_m[:, active]
    # the registered point's error (signal and similarity): every GCP below the far point, the centre GCP
    # (index 4 of the 3 x 3 plan) below the point between the GCPs
    assert np.all(sig[:9] < sig[10])
    assert np.all(sig[4] < sig[9])
    # the signal's prediction error alone: every GCP below the point between them, that below the far point,
    # which has the signal's whole variance C0
    assert np.all(sig_s[:9] < sig_s[9]) and np.all(sig_s[9] < sig_s[10])
    np.testing.assert_allclose(sig_s[10], np.sqrt(res.covariance.c0_m2[active]), rtol=1e-6)
    # at a GCP the signal is known better than its noise (filtering)
    noise = np.sqrt(GCP_SIGMA_M**2 + BLOCK_SIGMA_M**2)
    assert np.all(sig_s[:9] < noise[active])


def test_filtering_splits_the_residuals_into_signal_and_noise(geometry):
    """At the GCPs, l - A x^ = s^ + n^ (Moritz), and the registered GCPs are their survey minus the noise."""
    res = _scenario(geometry, 3, 9)
    truth, g = geometry["truth"], geometry["plans"][9]
    rng = np.random.default_rng(3)
    defo = _deformation(rng, truth, geometry["extent"])
    noise = rng.normal(0.0, 1.0, truth.shape) * BLOCK_SIGMA_M
    block = _true_similarity(truth).inverse_apply(truth) + defo + noise
    gcp = truth[g] + np.random.default_rng(1000 * 3 + 9).normal(0.0, 1.0, (9, 3)) * GCP_SIGMA_M
    res = register_by_collocation(block[g], gcp, np.tile(GCP_SIGMA_M, (9, 1)), block[g],
                                  block_sigma_m=np.tile(BLOCK_SIGMA_M, (9, 1)), covariance=res.covariance)
    l = gcp - res.similarity.apply(block[g])
    np.testing.assert_allclose(res.gcp_signal_xyz_m + res.gcp_noise_xyz_m, l, atol=1e-9)
    np.testing.assert_allclose(res.corrected_xyz_m, gcp - res.gcp_noise_xyz_m, atol=1e-9)
    np.testing.assert_allclose(res.signal_xyz_m, res.gcp_signal_xyz_m, atol=1e-9)


def test_leave_one_out_equals_an_explicit_refit(geometry):
    """The closed-form leave-one-out errors e_i = Q_ii^-1 (Q l)_i equal registering without GCP i (same
    covariance function) and comparing its prediction with its survey."""
    res = _scenario(geometry, 1, 9)
    truth, g = geometry["truth"], geometry["plans"][9]
    rng = np.random.default_rng(1)
    defo = _deformation(rng, truth, geometry["extent"])
    block = _true_similarity(truth).inverse_apply(truth) + defo + rng.normal(0.0, 1.0, truth.shape) * BLOCK_SIGMA_M
    gcp = truth[g] + np.random.default_rng(1000 + 9).normal(0.0, 1.0, (9, 3)) * GCP_SIGMA_M
    sig, bsig = np.tile(GCP_SIGMA_M, (9, 1)), np.tile(BLOCK_SIGMA_M, (9, 1))
    full = register_by_collocation(block[g], gcp, sig, block[g], block_sigma_m=bsig, covariance=res.covariance)
    for i in range(9):
        keep = np.arange(9) != i
        part = register_by_collocation(block[g][keep], gcp[keep], sig[keep], block[g][i:i + 1],
                                       block_sigma_m=bsig[keep], covariance=res.covariance)
        np.testing.assert_allclose(full.gcp_loo_collocation_xyz_m[i], gcp[i] - part.corrected_xyz_m[0], atol=1e-5)
        sim_only = register_by_collocation(block[g][keep], gcp[keep], sig[keep], block[g][i:i + 1],
                                           block_sigma_m=bsig[keep])
        np.testing.assert_allclose(full.gcp_loo_similarity_xyz_m[i], gcp[i] - sim_only.similarity_only_xyz_m[0],
                                   atol=1e-5)
    # with 9 GCPs the cross-validation prefers the collocation, as the check points do
    r = res.report
    cv_sim = np.sqrt(sum(r[f"cv_rmse_similarity_{c}_m"] ** 2 for c in "xyz"))
    cv_col = np.sqrt(sum(r[f"cv_rmse_collocation_{c}_m"] ** 2 for c in "xyz"))
    assert cv_col < cv_sim


def test_fallbacks_of_the_correlation_length(geometry):
    """4-5 GCPs cannot determine a correlation length: it is tied to the GCP spacing; 6 and more: by
    cross-validation; a given length is kept."""
    r4 = _scenario(geometry, 1, 4)
    assert r4.covariance.length_method == "gcp_spacing"
    np.testing.assert_allclose(r4.covariance.length_m[r4.covariance.c0_m2 > 0], r4.report["gcp_spacing_m"])
    assert _scenario(geometry, 1, 9).covariance.length_method == "cross_validation"
    rg = _scenario(geometry, 1, 9, correlation_length_m=2500.0)
    assert rg.covariance.length_method == "given"
    np.testing.assert_allclose(rg.covariance.length_m, 2500.0)


def test_the_report_names_its_units(geometry):
    """Every number of the report carries its unit in its key (or is a count or a ratio)."""
    res = _scenario(geometry, 1, 6)
    units = ("_m", "_m2", "_ppm", "_arcsec")
    unitless = {"n_gcp", "n_points", "n_check", "n_parameters", "redundancy", "variance_factor_similarity",
                "collocated", "test_statistic", "critical_value", "significant", "index", "index"}

    def walk(d):
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v)
            elif isinstance(v, list):
                for item in v:
                    if isinstance(item, dict):
                        walk(item)
                    else:
                        assert k.endswith(units), k
            elif isinstance(v, (int, float, np.floating)) and not isinstance(v, bool):
                assert k.endswith(units) or k in unitless, k

    walk(res.report)
    assert res.report["n_check"] == 60 and len(res.report["check_points"]) == 60
    assert set(res.report["check_points"][0]) >= {"correction_xyz_m", "discrepancy_collocation_xyz_m"}


# ------------------------------------------------------------------------------------------------ inputs
def test_bad_inputs_raise_adjustment_input_errors():
    rng = np.random.default_rng(0)
    b = rng.uniform(0, 1000, (5, 3))
    s = np.full((5, 3), 0.02)
    with pytest.raises(AdjustmentInputError, match="shape"):
        register_by_collocation(b[:, :2], b, s, b)
    with pytest.raises(AdjustmentInputError, match="shape"):
        register_by_collocation(b, b[:4], s, b)
    with pytest.raises(AdjustmentInputError, match="> 0"):
        register_by_collocation(b, b, np.zeros((5, 3)), b)
    with pytest.raises(AdjustmentInputError, match="non-finite"):
        register_by_collocation(b, np.where(b > 900, np.nan, b), s, b)
    with pytest.raises(AdjustmentInputError, match="model"):
        register_by_collocation(b, b, s, b, model="affine")
    with pytest.raises(AdjustmentInputError, match="kind"):
        register_by_collocation(b, b, s, b, kind="exponential")
    with pytest.raises(AdjustmentInputError, match="correlation_length_m"):
        register_by_collocation(b, b, s, b, correlation_length_m=-5.0)
    with pytest.raises(AdjustmentInputError, match="c0_m2"):
        CovarianceFunction("markov2", "planimetric_height", np.array([-1.0, -1.0, 0.0]), np.ones(3))
    line = np.column_stack([np.arange(5.0) * 100, np.arange(5.0) * 50, np.zeros(5)])
    with pytest.raises(RankDefectError, match="not on a line"):
        register_by_collocation(line, line, s, line)
    # check coordinates: a row is either surveyed (finite) or not (all NaN)
    chk = b.copy()
    chk[1] = np.nan
    register_by_collocation(b, b + 0.01, s, b, check_xyz_m=chk)
    chk[2, 0] = np.nan
    with pytest.raises(AdjustmentInputError, match="all NaN"):
        register_by_collocation(b, b, s, b, check_xyz_m=chk)


def test_the_adjustment_stage_registers_a_pos_only_block(tmp_path, small_sim):
    """[adjustment] registration = 'collocation' after a POS-only adjustment (control_plan = 'none'):
    registration.csv has every control and check point, the check discrepancies of the similarity alone and with
    the collocation, and summary.json the report; control_plan left at 'all' is refused naming the option."""
    import csv
    import json
    import subprocess
    import sys
    from pathlib import Path

    from conftest import write_project

    root = Path(__file__).resolve().parents[1]
    project = write_project(tmp_path / "p", small_sim, extra='[adjustment]\ncontrol_plan = "none"\n'
                                                              'registration = "collocation"\n')
    p = subprocess.run([sys.executable, "-m", "pipeline", "--json", "run", str(project), "--until", "adjustment"],
                       cwd=root, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    folder = Path(json.loads(p.stdout)["work_dir"]) / "adjustment"
    with open(folder / "registration.csv") as f:
        rows = list(csv.DictReader(x for x in f if not x.startswith("#")))
    roles = [r["role"] for r in rows]
    assert roles.count("control") == 5 and roles.count("check") == 12
    rep = json.loads((folder / "summary.json").read_text())["registration"]
    assert rep["n_control"] == 5 and rep["n_check"] == 12 and rep["check_rmse_similarity_3d_m"] > 0
    assert (folder / "registered_points.csv").is_file()
    bad = write_project(tmp_path / "q", small_sim, extra='[adjustment]\nregistration = "collocation"\n')
    p = subprocess.run([sys.executable, "-m", "pipeline", "run", str(bad), "--until", "adjustment"], cwd=root,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 2 and "control_plan = 'none'" in p.stderr
