"""Monte Carlo: the 95 % intervals (1.96 sigma) of the estimated orientation elements cover the truth."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from adjustment.bundle import AdjustmentOptions, adjust
from adjustment.jacobians import wrap_angle
from sample_data.block import BlockParams, simulate_block

BASE = BlockParams(n_strips=3, images_per_strip=6, n_check=9)
RUNS = 50


@pytest.mark.slow
def test_orientation_intervals_cover_the_truth_95_percent():
    inside = []
    sigma0 = []
    for k in range(RUNS):
        sim = simulate_block(replace(BASE, seed=1000 + k))
        t = sim.truth
        res = adjust(sim.block, AdjustmentOptions(control_plan="corners4", lever_arm_m=tuple(t.lever_arm_m)))
        z = np.concatenate([(res.centers_m - t.centers_m) / res.sigma_centers_m,
                            wrap_angle(res.angles_rad - t.angles_rad) / res.sigma_angles_rad], axis=1)
        inside.append(np.abs(z) <= 1.959964)
        sigma0.append(res.sigma0)
    inside = np.array(inside)  # (runs, images, 6)
    coverage = inside.mean()
    per_element = inside.mean(axis=(0, 1))
    assert 0.91 <= coverage <= 0.99, coverage
    assert np.all((per_element >= 0.88) & (per_element <= 0.995)), per_element
    # sigma0 scatters about 1 with the sd of a chi distribution of this redundancy
    assert abs(np.mean(sigma0) - 1.0) < 0.02


ONE_GCP = BlockParams(n_strips=4, images_per_strip=8, n_check=30)


@pytest.mark.slow
def test_one_gcp_self_calibration_check_point_intervals_cover_the_truth():
    """1 centre GCP, uncalibrated POS with free per-strip shift + drift and the boresight, data snooping and
    variance components at their defaults: every seed converges, and the 95 % intervals of the check points
    (adjusted by intersection, against the simulated truth) cover it 91-99 % of the time, per axis too. With
    one GCP the per-strip tilts and heights are weak combinations held by priors of their nominal size
    (weak_parameters = "prior"): these intervals are what says that their sigmas are honest."""
    from adjustment.quality import adjust_with_quality

    inside = []
    for k in range(30):
        sim = simulate_block(replace(ONE_GCP, seed=2000 + k))
        t = sim.truth
        res = adjust_with_quality(sim.block, AdjustmentOptions(control_plan="centre1",
                                                               lever_arm_m=tuple(t.lever_arm_m)))
        assert res.converged, k
        assert res.summary()["n_control"] == 1
        rows = {p: i for i, p in enumerate(res.point_ids)}
        X = res.points_m[[rows[c] for c in res.check_ids]]
        truth = t.points_m[[sim.block.point_ids.index(c) for c in res.check_ids]]
        inside.append(np.abs(X - truth) / res.check_sigma_m <= 1.959964)
    inside = np.concatenate(inside)  # (check points of every run, 3)
    assert 0.91 <= inside.mean() <= 0.99, inside.mean()
    assert np.all((inside.mean(axis=0) >= 0.90) & (inside.mean(axis=0) <= 0.995)), inside.mean(axis=0)
