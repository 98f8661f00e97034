"""Monte Carlo: the 95 % intervals (1.96 sigma) of the estimated orientation elements cover the truth."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from adjustment.bundle import AdjustmentOptions, adjust
from adjustment.jacobians import wrap_angle
from sample_data.block import BlockParams, simulate_block

BASE = BlockParams(n_strips=3, images_per_strip=6, n_check=9)
RUNS = 50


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
