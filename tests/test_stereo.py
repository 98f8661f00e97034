"""Direct georeferencing and stereo models against the simulator's known truth (adjustment/stereo.py)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from adjustment.rotation import rotation_from_angles
from adjustment.stereo import (StereoError, dg_comparison, eo_from_block_pos, eo_from_pos, evaluate_models,
                               intersect_rays, make_model, space_intersection)
from sample_data.block import simulate_block

from conftest import SMALL

NO_POS_ERRORS = dict(gnss_shift_sigma_m=0.0, gnss_drift_sigma_m_s=0.0, imu_shift_sigma_deg=0.0,
                     imu_drift_sigma_deg_s=0.0, gnss_sigma_m=0.0, imu_sigma_deg=0.0)


def _true_eo(sim):
    return sim.truth.centers_m, rotation_from_angles(*sim.truth.angles_rad.T)


def _noise_py_um(sim) -> float:
    """Expected RMS y-parallax from image noise alone: two independent coordinates of sigma each."""
    return np.sqrt(2.0) * sim.params.image_sigma_um


def test_eo_from_pos_inverts_the_simulated_pos():
    sim = simulate_block(replace(SMALL, **NO_POS_ERRORS))
    c, R = eo_from_block_pos(sim.block, sim.truth.lever_arm_m, sim.truth.boresight_rad)
    c_true, R_true = _true_eo(sim)
    assert np.abs(c - c_true).max() < 1e-9
    assert np.abs(R - R_true).max() < 1e-12
    # without the calibration the centres are off by the lever arm R u (seed eq. 3)
    c0, _ = eo_from_block_pos(sim.block)
    lever = np.einsum("nij,j->ni", R_true, sim.truth.lever_arm_m)
    assert np.abs((c0 - c_true) - lever).max() < 1e-9


def test_space_intersection_recovers_true_points_without_noise():
    sim = simulate_block(replace(SMALL, image_sigma_um=0.0))
    xyz, n = space_intersection(sim.block, *_true_eo(sim))
    assert np.all(n >= 2)
    assert np.abs(xyz - sim.truth.points_m).max() < 1e-6


def test_intersect_rays_rejects_parallel_and_single_rays():
    o = np.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 5, 5]])
    d = np.array([[0.0, 0, -1], [0.0, 0, -1], [0.0, 0, -1]])
    xyz, n = intersect_rays(o, d, np.array([0, 0, 1]))
    assert n.tolist() == [2, 1]
    assert np.all(np.isnan(xyz))


def test_adjusted_models_y_parallax_at_image_noise(small_sim):
    evals = evaluate_models(small_sim.block, *_true_eo(small_sim))
    py = np.concatenate([e.y_parallax_um for e in evals])
    rms = np.sqrt(np.mean(py**2))
    expected = _noise_py_um(small_sim)
    # the RMS of n normal values scatters by 1/sqrt(2n); normalisation changes the scale by a few percent
    band = 0.05 + 3.0 / np.sqrt(2 * py.size)
    assert abs(rms / expected - 1.0) < band, (rms, expected)


def test_dg_models_fall_to_noise_without_pos_errors():
    sim = simulate_block(replace(SMALL, **NO_POS_ERRORS))
    dg = evaluate_models(sim.block, *eo_from_block_pos(sim.block, sim.truth.lever_arm_m, sim.truth.boresight_rad))
    adj = evaluate_models(sim.block, *_true_eo(sim))
    for a, b in zip(dg, adj):
        assert np.abs(a.y_parallax_um - b.y_parallax_um).max() < 1e-6
        assert np.allclose(a.ground_error_m, b.ground_error_m, rtol=0, atol=1e-6)
    py = np.concatenate([e.y_parallax_um for e in dg])
    assert np.sqrt(np.mean(py**2)) < 1.2 * _noise_py_um(sim)


def test_kappa_boresight_error_gives_y_parallax_proportional_to_x_parallax():
    """Both bundles turned by kappa_I about their axes: y_n' = cos k y_n - sin k x_n in each image."""
    kappa_deg = 0.25
    p = replace(SMALL, boresight_deg=(0.0, 0.0, kappa_deg), attitude_sigma_deg=0.0, position_sigma_m=(0, 0, 0),
                lever_arm_m=(0.0, 0.0, 0.0), **NO_POS_ERRORS)
    sim = simulate_block(p)
    evals = evaluate_models(sim.block, *eo_from_block_pos(sim.block))  # no calibration applied
    k = np.deg2rad(kappa_deg)
    py = np.concatenate([e.y_parallax_um for e in evals])
    px_um = np.concatenate([e.x_parallax_mm for e in evals]) * 1e3
    true_py = np.cos(k) * py + np.sin(k) * px_um  # undo the rotation: what remains is measurement noise
    assert np.sqrt(np.mean(py**2)) > 30 * _noise_py_um(sim)
    assert np.sqrt(np.mean(true_py**2)) < 1.2 * _noise_py_um(sim)


def test_uncalibrated_lever_arm_shifts_intersected_check_points_by_R_u():
    p = replace(SMALL, boresight_deg=(0.0, 0.0, 0.0), **NO_POS_ERRORS)
    sim = simulate_block(p)
    evals = evaluate_models(sim.block, *eo_from_block_pos(sim.block))
    resid = []
    for e in evals:
        shift = 0.5 * (e.model.R_left + e.model.R_right) @ sim.truth.lever_arm_m
        resid.append(e.ground_error_m - shift)
    resid = np.vstack(resid)
    # what is left is intersection noise plus survey noise: a few cm to a decimetre at 1:8000
    h = sim.params.focal_mm * 1e-3 * sim.params.photo_scale
    sigma_xy = sim.params.image_sigma_um * 1e-6 * sim.params.photo_scale
    sigma_z = sigma_xy * h / (0.4 * sim.params.format_mm * 1e-3 * sim.params.photo_scale)
    assert np.all(np.abs(resid.mean(axis=0)) < 4 * np.array([sigma_xy, sigma_xy, sigma_z]) / np.sqrt(len(resid)) + 0.03)
    assert np.linalg.norm(sim.truth.lever_arm_m) > 20 * np.sqrt(np.mean(resid[:, 2] ** 2)) / 2


def test_dg_comparison_table_reflects_pos_errors(small_sim):
    b, t = small_sim.block, small_sim.truth
    table = dg_comparison(b, {"dg_uncalibrated": eo_from_block_pos(b),
                              "dg_calibrated": eo_from_block_pos(b, t.lever_arm_m, t.boresight_rad),
                              "adjusted": _true_eo(small_sim)})
    json.dumps(table)  # plain JSON for the stage summary
    o = table["orientations"]
    assert set(o) == {"dg_uncalibrated", "dg_calibrated", "adjusted"}
    assert len(table["models"]) == 3 * 5 == o["adjusted"]["n_models"]
    noise = _noise_py_um(small_sim)
    assert o["dg_uncalibrated"]["y_parallax_rms_um"] > 20 * noise
    assert 1.3 * noise < o["dg_calibrated"]["y_parallax_rms_um"] < o["dg_uncalibrated"]["y_parallax_rms_um"]
    assert o["adjusted"]["y_parallax_rms_um"] < 1.2 * noise
    # check points: uncalibrated DG is off by about the lever arm (2 m in Z); adjusted is at noise level
    assert o["dg_uncalibrated"]["check_points"]["rmse_m"][2] > 1.0
    assert o["adjusted"]["check_points"]["rmse_m"][2] < o["dg_calibrated"]["check_points"]["rmse_m"][2]
    per_model = o["dg_uncalibrated"]["y_parallax_rms_um_per_model"]
    assert list(per_model) == table["models"]
    assert o["adjusted"]["check_points"]["n"] > 0


def test_input_checks_raise():
    with pytest.raises(StereoError, match="one row per exposure"):
        eo_from_pos(np.zeros((3, 3)), np.zeros((2, 3)))
    sim = simulate_block(SMALL)
    c, R = _true_eo(sim)
    c[1] = np.nan
    with pytest.raises(StereoError, match=sim.block.image_ids[1]):
        make_model(0, 1, c, R, sim.block.image_ids)
    b = replace(sim.block, pos=None)
    with pytest.raises(StereoError, match="pos.csv"):
        eo_from_block_pos(b)
    with pytest.raises(StereoError, match="no stereo models"):
        evaluate_models(sim.block, *_true_eo(sim), strips=[[0], [1]])


def test_models_from_the_bundle_adjustment_are_at_noise_level(small_sim):
    from adjustment.bundle import adjust
    from adjustment.options import AdjustmentOptions

    b, t = small_sim.block, small_sim.truth
    res = adjust(b, AdjustmentOptions(control_plan="corners4", lever_arm_m=tuple(t.lever_arm_m)))
    assert res.converged
    R = rotation_from_angles(*res.angles_rad.T, conv=res.convention)
    table = dg_comparison(b, {"dg_calibrated": eo_from_block_pos(b, t.lever_arm_m, t.boresight_rad),
                              "adjusted": (res.centers_m, R)})
    o = table["orientations"]
    noise = _noise_py_um(small_sim)
    # the adjusted EO absorbs part of the image noise: the residual y-parallax is at or below sqrt(2) sigma
    assert 0.6 * noise < o["adjusted"]["y_parallax_rms_um"] < 1.2 * noise
    assert o["dg_calibrated"]["y_parallax_rms_um"] > 1.5 * o["adjusted"]["y_parallax_rms_um"]
    for axis in range(3):
        assert o["adjusted"]["check_points"]["rmse_m"][axis] < o["dg_calibrated"]["check_points"]["rmse_m"][axis]
