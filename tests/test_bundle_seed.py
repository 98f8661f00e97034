"""The seed's headline (Table 2) on simulated blocks of its Test 1 and Test 2 layouts.

* Test 1 (1:2500, flat): with 4 corner GCPs the self-calibrating adjustment of the *uncalibrated* POS gives
  the same check-point accuracy as the same adjustment of the POS corrected with the true calibration (the
  seed's comparison: no essential difference), and its practical accuracy matches its theoretical one, so
  the POS systematic errors are eliminated; without the drift and boresight parameters it is clearly worse.
  The truth-calibrated POS without any POS parameters is reported alongside (it is better: its datum rests
  on 189 GNSS positions instead of 4 GCPs).
* Test 2 (1:32,000, 723 m relief): per-strip heights are only weakly tied by the block; with the POS
  parameters as weighted observations (a-priori sigmas) the height error stays near the calibrated case.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from adjustment.bundle import AdjustmentOptions, adjust
from adjustment.posmodel import PosCalibration, apply_pos_calibration
from sample_data.block import TEST1, TEST2, simulate_block

DEG = np.pi / 180


def truth_calibration(sim, with_system=True) -> PosCalibration:
    """The simulation's true POS errors as a calibration (per strip)."""
    t = sim.truth
    kw = dict(lever_arm_m=tuple(t.lever_arm_m), boresight_rad=tuple(t.boresight_rad)) if with_system else {}
    return PosCalibration(grouping="strip", gnss_shift_m=t.gnss_shift_m, gnss_drift_m_s=t.gnss_drift_m_s,
                          imu_shift_rad=t.imu_shift_rad, imu_drift_rad_s=t.imu_drift_rad_s, **kw)


def pos_priors(p) -> dict:
    """A-priori sigmas of the POS parameters from the POS error model (weighted virtual observations)."""
    return dict(gnss_shift_sigma_m=p.gnss_shift_sigma_m, gnss_drift_sigma_m_s=p.gnss_drift_sigma_m_s,
                imu_shift_sigma_rad=p.imu_shift_sigma_deg * DEG, imu_drift_sigma_rad_s=p.imu_drift_sigma_deg_s * DEG)


@pytest.fixture(scope="module")
def runs_test1():
    sim = simulate_block(TEST1)
    lever = tuple(sim.truth.lever_arm_m)
    plan = "corners4"
    corrected = replace(sim.block, pos=apply_pos_calibration(sim.block.pos, truth_calibration(sim, False)))
    m_block = dict(imu_shift="block", imu_drift="block")
    runs = {
        "truth_calibrated": adjust(sim.block, AdjustmentOptions(control_plan=plan, pos_mode="calibrated",
                                                                pos_calibration=truth_calibration(sim))),
        "uncalibrated": adjust(sim.block, AdjustmentOptions(control_plan=plan, lever_arm_m=lever)),
        # the seed's "calibrated" run: POS corrected by the calibration, lever arm known, and the same
        # compensation model as the uncalibrated run (shift/drift per strip and the boresight, starting from
        # the true boresight)
        "calibrated_selfcal": adjust(corrected, AdjustmentOptions(
            control_plan=plan, lever_arm_m=lever, boresight_rad=tuple(sim.truth.boresight_rad))),
        "uncal_imu_block": adjust(sim.block, AdjustmentOptions(control_plan=plan, lever_arm_m=lever, **m_block)),
        "uncal_imu_block_no_drift_boresight": adjust(sim.block, AdjustmentOptions(
            control_plan=plan, lever_arm_m=lever, imu_shift="block", imu_drift="none", gnss_drift="none",
            estimate_boresight=False)),
    }
    return sim, {k: r.summary() for k, r in runs.items()}


@pytest.mark.slow
def test_test1_uncalibrated_equals_calibrated_with_the_same_model(runs_test1):
    sim, s = runs_test1
    # weak directions estimated as they are: the two runs are one linear model with other values of the
    # systematic errors, so everything estimable is the same (minimal constraints change nothing estimable)
    lever = tuple(sim.truth.lever_arm_m)
    corrected = replace(sim.block, pos=apply_pos_calibration(sim.block.pos, truth_calibration(sim, False)))
    opts = dict(control_plan="corners4", lever_arm_m=lever, weak_parameters="estimate")
    u = adjust(sim.block, AdjustmentOptions(**opts)).summary()
    c = adjust(corrected, AdjustmentOptions(boresight_rad=tuple(sim.truth.boresight_rad), **opts)).summary()
    for k in ("xy", "z"):  # planimetry and height, as in the seed's Table 2
        assert abs(u[f"check_rmse_{k}_m"] / c[f"check_rmse_{k}_m"] - 1) <= 0.02, k
    assert abs(u["sigma0_um"] / c["sigma0_um"] - 1) < 1e-4
    # the default holds the weak directions by priors at zero, which the corrected POS meets and the raw POS
    # (errors of the size of the priors) does not quite: no essential difference, as in the seed
    u, c = s["uncalibrated"], s["calibrated_selfcal"]
    for k in ("xy", "z"):
        assert abs(u[f"check_rmse_{k}_m"] / c[f"check_rmse_{k}_m"] - 1) <= 0.25, k
    assert abs(u["sigma0_um"] / c["sigma0_um"] - 1) < 0.01


def test_test1_self_calibration_eliminates_the_pos_errors(runs_test1):
    sim, s = runs_test1
    for name in ("uncalibrated", "truth_calibrated", "uncal_imu_block"):
        r = s[name]
        assert abs(r["sigma0_um"] / sim.params.image_sigma_um - 1) < 0.05, name
        for k in ("x", "y", "z"):  # one block's ratio scatters (tests/test_bundle.py: 10 seeds, up to 1.49)
            assert 0.5 <= r[f"check_rmse_{k}_m"] / r[f"check_expected_{k}_m"] <= 1.6, (name, k)


def test_test1_without_drift_and_boresight_is_clearly_worse(runs_test1):
    sim, s = runs_test1
    full, reduced = s["uncal_imu_block"], s["uncal_imu_block_no_drift_boresight"]
    assert reduced["sigma0_um"] > 2.0 * full["sigma0_um"]
    assert reduced["check_rmse_z_m"] > 1.5 * full["check_rmse_z_m"]
    assert reduced["check_max_z_m"] != 0 and abs(reduced["check_max_z_m"]) > abs(full["check_max_z_m"])


def test_test2_weighted_pos_parameters_keep_the_height_near_the_calibrated_case():
    sim = simulate_block(TEST2)
    lever = tuple(sim.truth.lever_arm_m)
    out = {}
    for plan in ("corners4", "centre1"):
        cal = adjust(sim.block, AdjustmentOptions(control_plan=plan, pos_mode="calibrated",
                                                  pos_calibration=truth_calibration(sim))).summary()
        weighted = adjust(sim.block, AdjustmentOptions(control_plan=plan, lever_arm_m=lever,
                                                       **pos_priors(sim.params))).summary()
        out[plan] = (cal, weighted)
        assert weighted["check_rmse_z_m"] <= 1.15 * cal["check_rmse_z_m"], plan
        assert weighted["check_rmse_xy_m"] <= 1.15 * cal["check_rmse_xy_m"], plan
        assert weighted["check_rmse_z_m"] <= 1.3 * weighted["check_expected_z_m"], plan
    # free per-strip parameters with a single GCP: the strips' heights and tilts are only weakly tied, which
    # the diagnosis reports; held by priors of their nominal size, the height stays honestly predicted
    free = adjust(sim.block, AdjustmentOptions(control_plan="centre1", lever_arm_m=lever))
    fs = free.summary()
    weak = [d for d in free.diagnosis if d["kind"] == "weak"]
    assert any(any(p.startswith("gnss_drift_z") for p in d["parameters"]) for d in weak)
    assert all("prior" in d["action"] for d in weak)
    for k in ("x", "y", "z"):
        assert 0.5 <= fs[f"check_rmse_{k}_m"] / fs[f"check_expected_{k}_m"] <= 2.0, k
    assert fs["check_rmse_z_m"] < 2.0 * out["corners4"][0]["check_rmse_z_m"]


@pytest.mark.slow
def test_test1_self_calibration_holds_with_2_1_and_0_gcps():
    """Test 1, uncalibrated POS, free per-strip shift + drift, lever arm known, data snooping and VCE at their
    defaults: 2 diagonal and 1 centre GCP stay within 1.6 x the 4-GCP check RMSE per axis, every run predicts
    its practical accuracy (0.5-2 x the theoretical); without GCPs sigma0 equals the calibrated run's within
    2 %, no good GNSS fix is rejected beyond the alpha rate, the height is within 2 x the 4-GCP figure and the
    planimetry, shifted by the undetermined common GNSS shift, is reported with that shift removed."""
    from adjustment.quality import adjust_with_quality

    sim = simulate_block(TEST1)
    lever = tuple(sim.truth.lever_arm_m)
    runs = {plan: adjust_with_quality(sim.block, AdjustmentOptions(control_plan=plan, lever_arm_m=lever))
            for plan in ("corners4", "diagonal2", "centre1", "none")}
    s = {k: r.summary() for k, r in runs.items()}
    for plan in ("diagonal2", "centre1"):
        for k in ("x", "y", "z"):
            assert s[plan][f"check_rmse_{k}_m"] <= 1.6 * s["corners4"][f"check_rmse_{k}_m"], (plan, k)
    for plan in ("corners4", "diagonal2", "centre1"):
        for k in ("x", "y", "z"):
            assert 0.5 <= s[plan][f"check_rmse_{k}_m"] / s[plan][f"check_expected_{k}_m"] <= 2.0, (plan, k)
    cal = adjust_with_quality(sim.block, AdjustmentOptions(control_plan="none", pos_mode="calibrated",
                                                           pos_calibration=truth_calibration(sim))).summary()
    none = s["none"]
    assert abs(none["sigma0_um"] / cal["sigma0_um"] - 1) < 0.02
    gnss = runs["none"].quality.groups["gnss"]
    n_gnss = int(np.sum(np.isfinite(runs["none"].v_gnss_m)))
    assert int(np.sum(gnss.status == "rejected")) <= max(2, 3 * 0.001 * n_gnss)
    assert none["check_rmse_z_m"] <= 2.0 * s["corners4"]["check_rmse_z_m"]
    dr = none["check_datum_removed"]
    assert dr is not None and {m["combination"] for m in dr["modes"]} >= {"common GNSS X shift",
                                                                        "common GNSS Y shift"}
    for k in ("x", "y", "z"):
        assert 0.5 <= dr[f"check_rmse_{k}_m"] / none[f"check_expected_{k}_m"] <= 2.0, k
