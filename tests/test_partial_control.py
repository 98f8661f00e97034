"""Partial control: planimetric (XY) and height (Z) control points, weighted or fixed, the height-chain control
plans, and the gcps.csv class column that declares them."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from adjustment.bundle import AdjustmentOptions, adjust, control_components
from pipeline.errors import InputError
from pipeline.readers import read_gcps
from sample_data.block import TEST1, BlockParams, simulate_block


@pytest.fixture(scope="module")
def sim():
    s = simulate_block(TEST1)
    # every surveyed point is a control candidate: the plan chooses, the rest are check points
    g = s.block.ground
    return replace(s, block=replace(s.block, ground=replace(g, is_check=np.zeros(len(g.is_check), bool))))


def _rmse(res, ids, axis):
    d = res.check_delta_m[[res.check_ids.index(i) for i in ids], axis]
    return float(np.sqrt(np.mean(d**2)))


def test_chain_plans_put_height_points_at_both_ends_of_every_strip(sim):
    b = sim.block
    comp = control_components(b, "xy4_chains", sim.truth.centers_m)
    xy_only = comp[:, 0] & comp[:, 1] & ~comp[:, 2]
    z_only = comp[:, 2] & ~comp[:, 0]
    assert xy_only.sum() == 4 and not (comp[:, 0] ^ comp[:, 1]).any()
    n_strips = len(np.unique(b.pos.strip))
    assert z_only.sum() == 2 * n_strips  # no two strip ends share their nearest point in this block
    # every height point lies near one end of a strip: within a base length of its first or last exposure
    xyz = np.asarray(b.ground.xyz_m)
    C = sim.truth.centers_m
    ends = []
    for s in np.unique(b.pos.strip):
        rows = np.flatnonzero(b.pos.strip == s)
        t = b.pos.time_s[rows]
        ends += [C[b.pos.image_index[rows[np.argmin(t)]], :2], C[b.pos.image_index[rows[np.argmax(t)]], :2]]
    ends = np.array(ends)
    strip_length = np.median([np.linalg.norm(ends[2 * k] - ends[2 * k + 1]) for k in range(n_strips)])
    d = np.linalg.norm(xyz[z_only, None, :2] - ends[None], axis=2).min(axis=1)
    assert d.max() < 0.25 * strip_length, d  # the simulated survey is sparse: the nearest candidate
    full = control_components(b, "corners4_chains", sim.truth.centers_m)
    assert full.all(axis=1).sum() == 4 and (full[:, 2] & ~full[:, 0]).sum() == 2 * n_strips


@pytest.mark.parametrize("gcp_mode", ["weighted", "fixed"])
def test_four_xy_points_and_height_chains_reach_four_full_points(sim, gcp_mode):
    """4 planimetric corner points + height chains control the block as well as 4 full corner points: the same
    planimetric accuracy (on the same check points), a height at least as good; sigma0 unchanged."""
    lever = tuple(sim.truth.lever_arm_m)
    full = adjust(sim.block, AdjustmentOptions(control_plan="corners4", gcp_mode=gcp_mode, lever_arm_m=lever))
    part = adjust(sim.block, AdjustmentOptions(control_plan="xy4_chains", gcp_mode=gcp_mode, lever_arm_m=lever))
    common = sorted(set(full.check_ids) & set(part.check_ids))
    assert len(common) >= 40
    for axis in (0, 1):
        assert _rmse(part, common, axis) <= 1.15 * _rmse(full, common, axis), axis
    assert _rmse(part, common, 2) <= 1.0 * _rmse(full, common, 2)
    sp, sf = part.summary(), full.summary()
    assert abs(sp["sigma0_um"] / sf["sigma0_um"] - 1) < 0.01
    for k in ("x", "y", "z"):
        assert 0.5 <= sp[f"check_rmse_{k}_m"] / sp[f"check_expected_{k}_m"] <= 1.6, k
    # the control actually used: the corner points have no height residual, the chain points no planimetric one
    ids = list(part.control_ids)
    assert len(ids) == 4 + 2 * len(np.unique(sim.block.pos.strip))
    gi = np.asarray(sim.block.ground.point_index)
    rows = [int(np.flatnonzero(gi == sim.block.point_ids.index(i))[0]) for i in ids]
    v = part.v_gcp_m[rows]
    n_z = int(np.sum(np.isfinite(v[:, 2]) & ~np.isfinite(v[:, 0])))
    n_xy = int(np.sum(np.isfinite(v[:, 0]) & ~np.isfinite(v[:, 2])))
    if gcp_mode == "weighted":
        assert (n_xy, n_z) == (4, 2 * len(np.unique(sim.block.pos.strip)))
    else:  # fixed partial coordinates are held at a 0.1 mm sigma: their residuals vanish
        assert np.nanmax(np.abs(v)) < 1e-3


def test_height_points_without_planimetric_survey_in_the_block():
    """Ground points with NaN planimetry (height points as PAT-B or BINGO give them) control the height only,
    and the plan places them by the images that see them."""
    sim = simulate_block(BlockParams(seed=3, n_strips=3, images_per_strip=8, n_check=20))
    b = sim.block
    g = b.ground
    xyz = np.array(g.xyz_m, float)
    sig = np.array(g.sigma_xyz_m, float)
    cand = ~np.asarray(g.is_check)
    # the control candidates but one become height points only
    h = np.flatnonzero(cand)[1:]
    xyz[h, :2] = np.nan
    sig[h, :2] = np.inf
    blk = replace(b, ground=replace(g, xyz_m=xyz, sigma_xyz_m=sig))
    res = adjust(blk, AdjustmentOptions(control_plan="all", lever_arm_m=tuple(sim.truth.lever_arm_m)))
    s = res.summary()
    assert res.converged and abs(s["sigma0_um"] / sim.params.image_sigma_um - 1) < 0.06
    assert np.all(np.isnan(res.v_gcp_m[h, :2])) and np.all(np.isfinite(res.v_gcp_m[h, 2]))
    assert s["n_control"] == cand.sum()
    for k in ("x", "y", "z"):
        assert 0.4 <= s[f"check_rmse_{k}_m"] / s[f"check_expected_{k}_m"] <= 2.0, k


def test_gcps_csv_class_column(tmp_path):
    p = tmp_path / "g.csv"
    p.write_text("id,x_m,y_m,z_m,role,class\nA,1,2,3,control,\nB,4,5,,control,xy\nC,7,8,9,control,z\n"
                 "D,1,1,5,check,full\n")
    g = read_gcps(p)
    assert g.surveyed.tolist() == [[True] * 3, [True, True, False], [False, False, True], [True] * 3]
    assert np.all(np.isfinite(g.xyz))  # an approximate height places the xy point (median of the others)
    assert g.xyz[1, 2] == 5.0
    bad = tmp_path / "b.csv"
    bad.write_text("id,x_m,y_m,z_m,role,class\nA,1,2,,control,full\n")
    with pytest.raises(InputError, match=r"b\.csv:2: z_m is empty.*class = xy"):
        read_gcps(bad)
    bad.write_text("id,x_m,y_m,z_m,role,class\nA,,,3,control,z\n")
    with pytest.raises(InputError, match=r"b\.csv:2: .*approximate ones for a height point"):
        read_gcps(bad)
    bad.write_text("id,x_m,y_m,z_m,role,class\nA,1,2,3,control,height\n")
    with pytest.raises(InputError, match="class must be full, xy or z"):
        read_gcps(bad)
