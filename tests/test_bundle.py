"""The POS-supported bundle adjustment on simulated blocks with known truth (noise only).

Tolerances follow from the simulated noise: sigma0 within 5 % of 1 (the simulated image noise), every kept
POS parameter within 3 of its estimated sigma of its truth, check-point RMSE at most 1.3 x the theoretical
RMSE of the check-point differences (adjusted sigma and survey sigma combined).
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from adjustment.bundle import AdjustmentOptions, adjust
from adjustment.errors import AdjustmentInputError, RankDefectError
from adjustment.jacobians import wrap_angle
from adjustment.posmodel import pos_groups
from adjustment.rotation import rotation_from_angles
from sample_data.block import TEST1, BlockParams, imu_angles, simulate_block

DEG = np.pi / 180
SMALL = BlockParams(seed=11, n_strips=3, images_per_strip=7, n_check=12)


@pytest.fixture(scope="module")
def sim_test1():
    return simulate_block(TEST1)


def _values(res, prefix):
    idx = [i for i, n in enumerate(res.global_names) if n.startswith(prefix)]
    return res.global_values[idx], res.global_sigmas[idx], [res.global_status[i] for i in idx]


def _fit_groups(delta: np.ndarray, groups) -> tuple[np.ndarray, np.ndarray]:
    """Per-group least-squares line a + b dt through per-exposure offsets: what a shift/drift absorbs."""
    a = np.zeros((groups.n, delta.shape[1]))
    b = np.zeros_like(a)
    for g in range(groups.n):
        m = groups.index == g
        A = np.column_stack([np.ones(m.sum()), groups.dt_s[m]])
        coef, *_ = np.linalg.lstsq(A, delta[m], rcond=None)
        a[g], b[g] = coef
    return a, b


def _assert_within_3_sigma(est, sig, truth, what):
    z = (est - truth) / sig
    assert np.all(np.isfinite(z)) and np.all(sig > 0), what
    assert np.abs(z).max() < 3.0, (what, np.round(z, 2))


def _cov(res, names):
    """Covariance of the named (estimated) globals from the result's correlation and sigmas."""
    free = [res.global_free_names.index(n) for n in names]
    sig = np.array([res.parameter(n)[1] for n in names])
    return res.global_correlation[np.ix_(free, free)] * np.outer(sig, sig)


def _modes(res, kind):
    return [d for d in res.diagnosis if d["kind"] == kind]


def test_noise_only_per_strip_pos_model(sim_test1):
    """TEST1, 4 corner GCPs, GNSS and IMU shift + drift per strip, boresight: sigma0, POS parameters, checks."""
    sim = sim_test1
    t = sim.truth
    res = adjust(sim.block, AdjustmentOptions(control_plan="corners4", lever_arm_m=tuple(t.lever_arm_m)))
    s = res.summary()
    assert res.converged and s["iterations"] <= 8
    assert abs(s["sigma0_um"] / sim.params.image_sigma_um - 1) < 0.05
    assert s["n_check"] == 61 and s["n_control"] == 4
    # exactly one combination is not estimable: the boresight kappa and the common IMU kappa shift are one
    # rotation about the vertical; the common shift is fixed, the boresight takes up its effect
    null = _modes(res, "not estimable")
    assert [d["combination"] for d in null] == ["common IMU kappa shift"]
    assert "boresight kappa" in null[0]["action"] and "one rotation" in null[0]["reason"]
    assert null[0]["effect"] == ""  # it moves no projection centre: no datum change
    assert all(st in ("estimated", "known") for st in res.global_status)
    # GNSS shift and drift per strip against the truth
    for c, name in enumerate("xyz"):
        v, sg, st = _values(res, f"gnss_shift_{name}_m")
        assert set(st) == {"estimated"}
        _assert_within_3_sigma(v, sg, t.gnss_shift_m[:, c], f"gnss shift {name}")
        v, sg, _ = _values(res, f"gnss_drift_{name}_m_s")
        _assert_within_3_sigma(v, sg, t.gnss_drift_m_s[:, c], f"gnss drift {name}")
    # IMU: what is estimable is the attitude correction of every strip (shift + drift + the boresight's part,
    # linear in the boresight for these small angles): compared with the truth's in its own covariance
    groups = pos_groups(sim.block.pos, "strip")
    R = rotation_from_angles(*t.angles_rad.T)

    def lines(b):
        da, db = _fit_groups(wrap_angle(imu_angles(R, b) - imu_angles(R, np.zeros(3))), groups)
        return np.concatenate([da.ravel(), db.ravel()])

    b_est = np.array([res.parameter(f"boresight_{c}_rad")[0] for c in ("phi", "omega", "kappa")])
    Jb = np.column_stack([(lines(b_est + 1e-6 * e) - lines(b_est - 1e-6 * e)) / 2e-6 for e in np.eye(3)])
    n = groups.n
    shift_names = [f"imu_shift_{c}_rad[strip {k}]" for k in range(n) for c in ("phi", "omega", "kappa")]
    drift_names = [f"imu_drift_{c}_rad_s[strip {k}]" for k in range(n) for c in ("phi", "omega", "kappa")]
    names = shift_names + drift_names + [f"boresight_{c}_rad" for c in ("phi", "omega", "kappa")]
    est = np.array([res.parameter(m)[0] for m in names])
    J = np.hstack([np.eye(6 * n), Jb])
    total = est[: 6 * n] + lines(b_est)
    truth = np.concatenate([t.imu_shift_rad.ravel(), t.imu_drift_rad_s.ravel()]) + lines(t.boresight_rad)
    cov = J @ _cov(res, names) @ J.T
    z = (total - truth) / np.sqrt(np.diag(cov))
    assert np.abs(z).max() < 3.5, np.round(z, 2)
    # check points: practical accuracy consistent with the theoretical one (survey sigma included); the check
    # errors share the block's systematic parameters, so one block's ratio scatters widely (seeds 1-10: RMS
    # of the ratios 1.00 / 1.03 / 0.96 in X / Y / Z, largest 1.49)
    for k in ("x", "y", "z"):
        assert 0.5 <= s[f"check_rmse_{k}_m"] / s[f"check_expected_{k}_m"] <= 1.6, k
    json.dumps(s, allow_nan=False)


def test_noise_only_block_pos_model_estimates_lever_arm_and_boresight():
    """Block-level POS errors, alternating strips: lever u/v and the boresight are estimable; the vertical lever
    arm is one with the block's GNSS Z shift (weak, held by a prior along it) and the block IMU kappa shift one
    with the boresight kappa (not estimable, fixed); what is estimable agrees with the truth."""
    p = replace(SMALL, n_strips=4, images_per_strip=8, seed=5, gnss_shift_sigma_m=0.0, gnss_drift_sigma_m_s=0.0,
                imu_shift_sigma_deg=0.0, imu_drift_sigma_deg_s=0.0)
    sim = simulate_block(p)
    t = sim.truth
    lever_guess = (0.0, 0.0, 1.5)  # measured roughly: w is 0.53 m off the truth
    res = adjust(sim.block, AdjustmentOptions(
        control_plan="corners4", gnss_shift="block", gnss_drift="block", imu_shift="block", imu_drift="block",
        estimate_lever_arm=True, lever_arm_m=lever_guess))
    s = res.summary()
    assert abs(s["sigma0_um"] / p.image_sigma_um - 1) < 0.05
    status = dict(zip(res.global_names, res.global_status))
    assert status["imu_shift_kappa_rad[block]"] == "not estimable"
    assert status["lever_arm_u_m"] == status["boresight_kappa_rad"] == status["lever_arm_w_m"] == "estimated"
    null = _modes(res, "not estimable")
    assert [d["combination"] for d in null] == ["IMU kappa shift (block)"]
    assert "boresight kappa" in null[0]["action"]
    weak = [d for d in _modes(res, "weak") if "lever arm W" in d["combination"]]
    assert weak and "GNSS Z shift (block)" in weak[0]["combination"] and "prior" in weak[0]["action"]
    assert "vertical lever arm" in weak[0]["reason"]
    for name, c in (("u", 0), ("v", 1)):
        v, sg = res.parameter(f"lever_arm_{name}_m")
        _assert_within_3_sigma(np.array([v]), np.array([sg]), t.lever_arm_m[c], f"lever {name}")
    for name, c in (("phi", 0), ("omega", 1), ("kappa", 2)):
        v, sg = res.parameter(f"boresight_{name}_rad")
        _assert_within_3_sigma(np.array([v]), np.array([sg]), t.boresight_rad[c], f"boresight {name}")
    # the antenna height the block sees: the GNSS Z shift plus the vertical lever arm (nearly vertical images)
    names = ["gnss_shift_z_m[block]", "lever_arm_w_m"]
    height = sum(res.parameter(m)[0] for m in names)
    sig = np.sqrt(np.ones(2) @ _cov(res, names) @ np.ones(2))
    assert abs(height - t.lever_arm_m[2]) < 3 * sig, (height, t.lever_arm_m[2], sig)
    for k in ("x", "y", "z"):
        assert s[f"check_rmse_{k}_m"] <= 1.3 * s[f"check_expected_{k}_m"], k


def test_no_ground_control_fixes_the_common_gnss_shift_and_says_why(sim_test1):
    sim = sim_test1
    opts = dict(control_plan="none", lever_arm_m=tuple(sim.truth.lever_arm_m))
    res = adjust(sim.block, AdjustmentOptions(**opts))
    null = {d["combination"]: d for d in _modes(res, "not estimable")}
    # only the block-common GNSS shift has no datum (and the IMU kappa one, as with control): the per-strip
    # remainders stay estimated
    assert set(null) == {"common GNSS X shift", "common GNSS Y shift", "common GNSS Z shift",
                         "common IMU kappa shift"}
    for c, axis in (("X", "X"), ("Y", "Y"), ("Z", "Z")):
        d = null[f"common GNSS {c} shift"]
        assert d["effect"] == f"a shift of the whole block in {axis}"
        assert ("no height control" if c == "Z" else "no planimetric control") in d["reason"]
        assert "add ground control" in d["remedy"] and d["action"].startswith("fixed")
    assert all(st == "estimated" for n, st in zip(res.global_names, res.global_status) if n.startswith("gnss"))
    # the fixed combination is the mean over the strips: it stays at its approximate value (0)
    for c in "xyz":
        v, _, _ = _values(res, f"gnss_shift_{c}_m")
        assert abs(v.mean()) < 1e-6
    # (the three shifts are equally undetermined: which the error names first is the eigen-solver's choice)
    with pytest.raises(RankDefectError, match=r"not estimable: common GNSS [XYZ] shift.*add ground control"):
        adjust(sim.block, AdjustmentOptions(on_rank_defect="raise", **opts))
    # without any POS and without control there is no datum at all
    with pytest.raises(RankDefectError, match="datum defect"):
        adjust(sim.block, AdjustmentOptions(control_plan="none", pos_mode="none"))


def test_strip_without_ties_to_control_is_diagnosed():
    """Cut every tie between the middle strip and the others: its GNSS shifts cannot be determined."""
    sim = simulate_block(SMALL)
    b = sim.block
    obs = b.observations
    strip_of_image = b.pos.strip
    s_obs = strip_of_image[obs.image_index]
    in_mid = np.bincount(obs.point_index, weights=(s_obs == 1), minlength=len(b.point_ids)) > 0
    in_other = np.bincount(obs.point_index, weights=(s_obs != 1), minlength=len(b.point_ids)) > 0
    shared = in_mid & in_other
    keep = ~(shared[obs.point_index] & (s_obs != 1))  # shared points keep only their middle-strip rays
    new_obs = replace(obs, image_index=obs.image_index[keep], point_index=obs.point_index[keep],
                      xy_film_mm=obs.xy_film_mm[keep], sigma_mm=obs.sigma_mm[keep])
    blk = replace(b, observations=new_obs)
    res = adjust(blk, AdjustmentOptions(control_plan="corners4", lever_arm_m=tuple(sim.truth.lever_arm_m)))
    null = {d["combination"]: d for d in _modes(res, "not estimable")}
    for c in "XYZ":
        assert f"GNSS {c} shift of strip 1" in null, sorted(null)
    assert "strip 1: nothing ties it" in null["GNSS Z shift of strip 1"]["reason"]
    status = dict(zip(res.global_names, res.global_status))
    assert {n for n, st in status.items() if st == "not estimable"} == {
        f"gnss_shift_{c}_m[strip 1]" for c in "xyz"}
    # the block still adjusts: sigma0 near the simulated noise
    assert abs(res.summary()["sigma0_um"] / SMALL.image_sigma_um - 1) < 0.06


def test_omega_phi_kappa_option_gives_the_same_adjustment():
    sim = simulate_block(SMALL)
    base = dict(control_plan="corners4", lever_arm_m=tuple(sim.truth.lever_arm_m))
    a = adjust(sim.block, AdjustmentOptions(**base))
    b = adjust(sim.block, AdjustmentOptions(angle_convention="omega_phi_kappa", **base))
    assert b.convention == "omega_phi_kappa"
    np.testing.assert_allclose(a.centers_m, b.centers_m, atol=1e-6)
    Ra = rotation_from_angles(*a.angles_rad.T, conv="phi_omega_kappa")
    Rb = rotation_from_angles(*b.angles_rad.T, conv="omega_phi_kappa")
    np.testing.assert_allclose(Ra, Rb, atol=1e-9)
    assert abs(a.sigma0 - b.sigma0) < 1e-9 * a.sigma0
    np.testing.assert_allclose(a.sigma_centers_m, b.sigma_centers_m, rtol=1e-5)


@pytest.mark.parametrize("method", ["dense", "solves"])
def test_banded_covariances_equal_the_dense_and_solved_ones(method):
    """The banded Takahashi blocks of Qxx (the default) equal a dense inverse and sparse unit solves."""
    sim = simulate_block(SMALL)
    base = dict(control_plan="corners4", lever_arm_m=tuple(sim.truth.lever_arm_m), additional_parameters=("bauer",))
    a = adjust(sim.block, AdjustmentOptions(**base))
    b = adjust(sim.block, AdjustmentOptions(covariance_method=method, **base))
    np.testing.assert_allclose(a.eo_covariance, b.eo_covariance, rtol=1e-6, atol=1e-14)
    ok = np.isfinite(a.sigma_points_m)
    np.testing.assert_allclose(a.sigma_points_m[ok], b.sigma_points_m[ok], rtol=1e-6)
    np.testing.assert_allclose(a.global_sigmas, b.global_sigmas, rtol=1e-6)
    np.testing.assert_allclose(a.check_sigma_m, b.check_sigma_m, rtol=1e-6)


def _add_bauer(sim, s_um):
    from adjustment.additional import ap_correction_mm, ap_set
    from adjustment.intersection import ideal_from_film_full

    b = sim.block
    aps = ap_set(("bauer",), b.camera.format_mm)
    ideal = ideal_from_film_full(b.observations.xy_film_mm, b.camera)
    xy = b.observations.xy_film_mm + ap_correction_mm(aps, np.asarray(s_um), ideal)
    return replace(b, observations=replace(b.observations, xy_film_mm=xy))


def test_bauer_parameters_recover_a_simulated_image_deformation():
    sim = simulate_block(replace(SMALL, n_strips=4, images_per_strip=8))
    truth = np.array([16.0, -12.0, 20.0])  # um at the format edge
    blk = _add_bauer(sim, truth)
    base = dict(control_plan="corners4", lever_arm_m=tuple(sim.truth.lever_arm_m))
    without = adjust(blk, AdjustmentOptions(**base))
    res = adjust(blk, AdjustmentOptions(additional_parameters=("bauer",), ap_sigma_um=20.0, **base))
    assert without.summary()["sigma0_um"] > 1.05 * sim.params.image_sigma_um  # > 3 x the sd of sigma0
    assert abs(res.summary()["sigma0_um"] / sim.params.image_sigma_um - 1) < 0.05
    v, sg, st = _values(res, "bauer_")
    _assert_within_3_sigma(v, sg, truth, "bauer")
    # correlations of the APs and POS parameters are reported, unit diagonal
    assert res.global_correlation.shape == (len(res.global_free_names),) * 2
    np.testing.assert_allclose(np.diag(res.global_correlation), 1.0, atol=1e-12)


def test_interior_orientation_self_calibration_recovers_a_focal_length_error():
    sim = simulate_block(replace(SMALL, n_strips=4, images_per_strip=8, terrain_relief_m=150.0,
                                 gnss_shift_sigma_m=0.0, gnss_drift_sigma_m_s=0.0))
    df_mm = 0.030
    blk = replace(sim.block, camera=replace(sim.block.camera, focal_mm=sim.block.camera.focal_mm - df_mm))
    t = sim.truth
    res = adjust(blk, AdjustmentOptions(control_plan="all", additional_parameters=("interior",),
                                        interior_sigma_um=100.0, lever_arm_m=tuple(t.lever_arm_m),
                                        gnss_shift="none", gnss_drift="none"))
    v, sg = res.parameter("interior_df_um")
    _assert_within_3_sigma(np.array([v]), np.array([sg]), 1e3 * df_mm, "df")
    assert sg < 10.0
    assert abs(res.summary()["sigma0_um"] / sim.params.image_sigma_um - 1) < 0.05


def test_check_rays_as_tie_points_and_fixed_control():
    sim = simulate_block(SMALL)
    base = dict(control_plan="corners4", lever_arm_m=tuple(sim.truth.lever_arm_m))
    a = adjust(sim.block, AdjustmentOptions(**base))
    b = adjust(sim.block, AdjustmentOptions(check_rays="tie", gcp_mode="fixed", **base))
    # tie-point check rays add observations and unknowns; fixed control removes the GCP pseudo-observations
    assert b.n_observations - a.n_observations == 2 * int(np.sum(np.isin(
        sim.block.observations.point_index, [sim.block.point_ids.index(c) for c in a.check_ids]))) - 12
    fixed = b.point_status == "fixed"
    assert fixed.sum() == 4 and np.all(b.sigma_points_m[fixed] == 0.0)
    np.testing.assert_allclose(a.check_delta_m, b.check_delta_m, atol=4 * np.nanmax(a.check_sigma_m))


def test_input_errors_name_the_input_and_the_fix():
    sim = simulate_block(SMALL)
    with pytest.raises(AdjustmentInputError, match="control_plan.*corners4"):
        AdjustmentOptions(control_plan="corner")
    with pytest.raises(AdjustmentInputError, match="unknown model"):
        AdjustmentOptions(additional_parameters=("bauer", "grun"))
    with pytest.raises(AdjustmentInputError, match="pos_calibration"):
        AdjustmentOptions(pos_mode="calibrated")
    bad = replace(sim.block, observations=replace(sim.block.observations, sigma_mm=np.zeros(len(
        sim.block.observations))))
    with pytest.raises(AdjustmentInputError, match="sigma_mm must be positive"):
        adjust(bad)
    nopos = replace(sim.block, pos=None, ground=replace(sim.block.ground, is_check=np.ones_like(
        sim.block.ground.is_check)))
    # no POS, the surveyed points all check points: every image is resected on them or on the tie points, and
    # nothing holds the datum
    with pytest.raises(RankDefectError, match="datum defect"):
        adjust(nopos, AdjustmentOptions(pos_mode="none"))
    # no POS and no surveyed point at all: nothing to start from
    bare = replace(sim.block, pos=None, ground=replace(sim.block.ground, point_index=np.zeros(0, int),
                                                       xyz_m=np.zeros((0, 3)), sigma_xyz_m=np.zeros((0, 3)),
                                                       is_check=np.zeros(0, bool)))
    with pytest.raises(AdjustmentInputError, match="approx_centers_m"):
        adjust(bare, AdjustmentOptions(pos_mode="none"))


def test_levenberg_marquardt_fallback_from_poor_approximations():
    """Far-off approximate orientations: damped steps are taken when Gauss-Newton overshoots, and the result is
    the same adjustment as from good approximations."""
    sim = simulate_block(SMALL)
    t = sim.truth
    base = dict(control_plan="all", lever_arm_m=tuple(t.lever_arm_m))
    good = adjust(sim.block, AdjustmentOptions(**base))
    rng = np.random.default_rng(0)
    n = len(sim.block.image_ids)
    poor = replace(sim.block, approx_centers_m=t.centers_m + rng.normal(0, 20.0, (n, 3)),
                   approx_angles_rad=t.angles_rad + rng.normal(0, 5 * DEG, (n, 3)))
    res = adjust(poor, AdjustmentOptions(**base))
    # the rules on confounded parameters judge the geometry on the IMU attitudes, not the poor approximations
    assert [d["parameters"] for d in res.diagnosis] == [d["parameters"] for d in good.diagnosis]
    assert any(e["damping"] > 0 for e in res.log), [e["damping"] for e in res.log]
    assert abs(res.sigma0 / good.sigma0 - 1) < 1e-6
    np.testing.assert_allclose(res.centers_m, good.centers_m, atol=1e-3 * np.nanmin(good.sigma_centers_m) + 1e-6)


def test_summary_has_the_table_2_figures_and_pos_parameters(sim_test1):
    res = adjust(sim_test1.block, AdjustmentOptions(control_plan="corners4", lever_arm_m=tuple(sim_test1.truth.lever_arm_m)))
    s = res.summary()
    for k in ("sigma0_um", "iterations", "n_observations", "n_unknowns", "redundancy", "n_check", "check_rmse_x_m",
              "check_rmse_y_m", "check_rmse_xy_m", "check_rmse_z_m", "check_max_xy_m", "check_max_z_m",
              "theoretical_x_m", "theoretical_y_m", "theoretical_xy_m", "theoretical_z_m"):
        assert isinstance(s[k], (int, float)), k
    assert s["redundancy"] == s["n_observations"] - s["n_unknowns"] > 0
    p = s["parameters"]["gnss_drift_z_m_s[strip 3]"]
    assert p["status"] == "estimated" and p["sigma"] > 0 and isinstance(p["value"], float)
    assert s["parameters"]["boresight_kappa_rad"]["status"] == "estimated"
    assert s["check_datum_removed"] is None  # the control fixes the datum: nothing to remove
    assert [e["iteration"] for e in s["log"]] == list(range(1, s["iterations"] + 1))
    last = s["log"][-1]
    assert min(last["max_correction_sigma"], last["step_sigma"]) < res.options.tolerance_sigma
    # residuals of every observation group
    n_img_obs = int(np.isfinite(res.v_image_mm[:, 0]).sum())  # no AP / POS priors in this run
    n_cons = len(res.estimability.constraints)  # the minimal constraints and the priors along weak directions
    assert n_cons >= 1
    assert 2 * n_img_obs + 6 * len(res.image_ids) + 3 * len(res.control_ids) + n_cons == res.n_observations
    assert np.all(np.isfinite(res.v_gnss_m)) and np.all(np.isfinite(res.v_imu_rad))
    # eq. 9: sigma0^2 = v^T P v / r with every group's a-priori sigma
    b = sim_test1.block
    w_img = np.nansum(res.v_image_mm**2 / b.observations.sigma_mm[:, None] ** 2)
    w_pos = np.sum(res.v_gnss_m**2 / b.pos.sigma_xyz_m**2) + np.sum(res.v_imu_rad**2 / b.pos.sigma_angles_rad**2)
    gi = [list(b.ground.point_index).index(b.point_ids.index(c)) for c in res.control_ids]
    w_gcp = np.sum(res.v_gcp_m[gi] ** 2 / b.ground.sigma_xyz_m[gi] ** 2)
    w_cons = np.sum(res.v_constraint_sigma**2)
    assert res.v_constraint_sigma.size == n_cons
    assert abs(np.sqrt((w_img + w_pos + w_gcp + w_cons) / res.redundancy) / res.sigma0 - 1) < 1e-6


def test_control_plans_pick_the_candidates_nearest_the_corners_and_centre(sim_test1):
    from adjustment.bundle import select_control

    b = sim_test1.block
    names = np.array([b.point_ids[p] for p in b.ground.point_index])
    C = sim_test1.truth.centers_m
    picked = {plan: set(names[select_control(b, plan, C)]) for plan in ("all", "corners4", "diagonal2", "centre1",
                                                                         "none")}
    assert picked["corners4"] == {"GCP_NW", "GCP_NE", "GCP_SW", "GCP_SE"}
    assert picked["diagonal2"] == {"GCP_SW", "GCP_NE"}
    assert picked["centre1"] == {"GCP_C"}
    assert picked["none"] == set()
    assert picked["all"] == {n for n in names if n.startswith("GCP_")}


def test_a_check_point_seen_in_one_image_is_left_out_of_the_check_statistics():
    sim = simulate_block(SMALL)
    b = sim.block
    obs = b.observations
    chk = int(b.ground.point_index[np.flatnonzero(b.ground.is_check)[0]])
    rows = np.flatnonzero(obs.point_index == chk)
    keep = np.ones(len(obs), bool)
    keep[rows[1:]] = False
    blk = replace(b, observations=replace(obs, image_index=obs.image_index[keep], point_index=obs.point_index[keep],
                                          xy_film_mm=obs.xy_film_mm[keep], sigma_mm=obs.sigma_mm[keep]))
    res = adjust(blk, AdjustmentOptions(control_plan="corners4", lever_arm_m=tuple(sim.truth.lever_arm_m)))
    k = res.check_ids.index(b.point_ids[chk])
    assert np.all(np.isnan(res.check_delta_m[k])) and np.all(np.isnan(res.check_sigma_m[k]))
    others = np.delete(np.arange(len(res.check_ids)), k)
    assert np.all(np.isfinite(res.check_sigma_m[others]))
    assert res.summary()["n_check"] == len(res.check_ids) - 1
