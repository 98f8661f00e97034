"""Quality control on the DBAT SXB real block (5 aerial frames over Strasbourg, ../shared/data/dbat-sxb): the
automatic tie points (PhotoModeler SmartPoints, 1 px) and the manual marks (0.5 px) are snooped, the report
lists what was rejected, and the check points come out no worse than without snooping.

Set-up as DBAT's and tests/test_dbat_sxb.py: 14 control points, check points 351 and 410 whose rays are tie
observations, no POS, one variance component for all image points.
"""

from __future__ import annotations

import numpy as np
import pytest

from adjustment.bundle import AdjustmentOptions
from adjustment.quality import adjust_with_quality
from test_dbat_sxb import DATA, PIXEL_MM, sxb_block

pytestmark = pytest.mark.shared_data

BASE = dict(angle_convention="omega_phi_kappa", check_rays="tie", pos_mode="none")


@pytest.fixture(scope="module")
def runs():
    if not DATA.is_dir():
        pytest.skip(f"shared data not found at {DATA}")
    block = sxb_block()
    off = adjust_with_quality(block, AdjustmentOptions(snooping=False, **BASE))
    on = adjust_with_quality(block, AdjustmentOptions(**BASE))
    return block, off, on


def _rms3(r) -> float:
    """DBAT's check-point figure: RMS of the 3-D differences over the check points (m)."""
    return float(np.sqrt(np.mean(np.sum(r.check_delta_m**2, axis=1))))


def test_both_kinds_of_image_points_are_snooped_and_the_rejections_listed(runs):
    block, off, on = runs
    q = on.quality
    G = q.groups["image"]
    marks = block.observations.sigma_mm < 0.75 * PIXEL_MM  # 0.5 px manual marks; SmartPoints have 1 px
    for kind in (marks, ~marks):
        used = kind & (G.status != "not used")
        tested = np.isfinite(G.w[used]).any(axis=1)
        assert tested.mean() > 0.9, tested.mean()  # the rest have a coordinate without redundancy
    # every rejection is listed with the observation, the reason, its w at rejection and its final residual
    rej = [d for d in q.rejected if d["reason"] == "w-test"]
    assert rej and len(q.rejected) == sum(int(np.sum(g.status == "rejected")) for g in q.groups.values())
    for d in rej:
        assert abs(d["w_at_rejection"]) > q.critical_w and np.isfinite(d["v_final"]) and d["unit"] in ("um", "m")
    s = on.summary()["quality"]
    assert s["n_rejected"] == len(q.rejected)
    print("SXB rejected: " + "; ".join(f"{d['observation']} {d['component']} w={d['w_at_rejection']:.1f} "
                                        f"v={d['v_at_rejection']:.1f} {d['unit']}" for d in q.rejected))
    # the image sigma estimated by VCE (DBAT's sigma0 1.18 x 0.5 px for the marks suggests ~1 px overall)
    vc = {v["group"]: v for v in q.variance_components}
    assert vc["image"]["estimated"] and 0.8 < vc["image"]["sigma_estimated"] / (PIXEL_MM * 1e3) < 1.3
    assert abs(on.sigma0 - 1) < 0.02


def test_check_points_no_worse_than_without_snooping(runs):
    block, off, on = runs
    print(f"SXB check RMS 3-D {_rms3(on):.3f} m with snooping, {_rms3(off):.3f} m without "
          f"(DBAT 0.421 m); xy {on.summary()['check_rmse_xy_m']:.3f} / {off.summary()['check_rmse_xy_m']:.3f}, "
          f"z {on.summary()['check_rmse_z_m']:.3f} / {off.summary()['check_rmse_z_m']:.3f}")
    assert _rms3(on) <= _rms3(off)
    assert on.summary()["check_rmse_z_m"] <= off.summary()["check_rmse_z_m"]
