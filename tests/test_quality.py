"""Quality control of the adjustment (adjustment/quality.py) on simulated blocks with known truth: redundancy
numbers against the dense formula, blunders in every observation group, variance components from wrong
weights, AP significance, and the Test 1 run time.

Tolerances come from the statistics: a blunder counts as detectable when its expected |w| (from the
blunder-free adjustment's Q_vv) reaches Baarda's delta0 = 4.13 (alpha 0.001, power 0.80), and a variance
component is compared with its simulated sigma inside 10 % and inside 3 of the estimate's own standard
deviation sqrt(1 / (2 r_g)).
"""

from __future__ import annotations

import json
import time
from dataclasses import replace

import numpy as np
import pytest

from adjustment.bundle import AdjustmentOptions, Reweighting, adjust, adjust_internal
from adjustment.errors import AdjustmentInputError
from adjustment.quality import adjust_with_quality, compute_influence
from sample_data.block import TEST1, BlockParams, simulate_block

DEG = np.pi / 180
SMALL = BlockParams(seed=7, n_strips=3, images_per_strip=6, photo_scale=8000.0, forward_overlap=0.6,
                    side_overlap=0.3, n_check=12, points_per_footprint=6)


@pytest.fixture(scope="module")
def sim_test1():
    return simulate_block(TEST1)


def _dense_design(I):
    """Dense design matrix (columns: EO, free globals, points) and weights of every observation row."""
    ne, lin, P = I.normals, I.lin, I.problem
    n_img, n_pt, n_g = ne.n_img, ne.n_pt, ne.n_g
    ncol = 6 * n_img + n_g + 3 * n_pt
    rows, w = [], []
    ib = lin["image_blocks"]
    for t in range(ib.image.size):
        for c in range(2):
            a = np.zeros(ncol)
            a[6 * ib.image[t]:6 * ib.image[t] + 6] = ib.j_eo[t, c]
            a[6 * n_img + ib.glob_cols] = ib.j_glob[t, c]
            if ib.point[t] >= 0:
                a[6 * n_img + n_g + 3 * ib.point[t]:][:3] = ib.j_point[t, c]
            rows.append(a)
            w.append(ib.weight[t])
    for name in ("gnss", "imu"):
        rb = lin[f"{name}_blocks"]
        for t in range(rb.image.size):
            for c in range(3):
                a = np.zeros(ncol)
                a[6 * rb.image[t]:6 * rb.image[t] + 6] = rb.j_eo[t, c]
                a[6 * n_img:6 * n_img + n_g] = rb.j_glob[t, c]
                rows.append(a)
                w.append(rb.weight[t, c])
    for t, j in enumerate(P.gcp_unknown):
        for c in range(3):
            a = np.zeros(ncol)
            a[6 * n_img + n_g + 3 * j + c] = 1.0
            rows.append(a)
            w.append(P.gcp_w[t, c])
    for col, pw in zip(lin["prior_cols"], lin["prior_w"]):
        a = np.zeros(ncol)
        a[6 * n_img + col] = 1.0
        rows.append(a)
        w.append(pw)
    # minimal constraints and weak-direction priors of the estimability analysis
    for c, cw in zip(lin["constraint_coef"], lin["constraint_w"]):
        a = np.zeros(ncol)
        a[6 * n_img:6 * n_img + n_g] = c
        rows.append(a)
        w.append(cw)
    return np.array(rows), np.array(w), 6 * n_img + n_g


@pytest.mark.parametrize("opts", [dict(control_plan="all", additional_parameters=("ebner", "interior")),
                                  dict(control_plan="corners4", gcp_mode="fixed")], ids=["aps", "fixed-gcps"])
def test_redundancy_numbers_match_the_dense_formula_and_sum_to_the_redundancy(opts):
    sim = simulate_block(SMALL)
    res, I = adjust_internal(sim.block, AdjustmentOptions(lever_arm_m=tuple(sim.truth.lever_arm_m), **opts),
                             Reweighting())
    infl = compute_influence(I)
    A, W, n_r = _dense_design(I)
    Q = np.linalg.inv(A.T @ (A * W[:, None]))
    H = A @ Q @ A.T
    h = np.diag(H)
    ours = np.concatenate([infl.image_h.ravel(), infl.gnss_h.ravel(), infl.imu_h.ravel(), infl.gcp_h.ravel(),
                           infl.prior_h, infl.constraint_h])
    np.testing.assert_allclose(W * ours, W * h, rtol=0, atol=1e-9)  # redundancy numbers r = 1 - p h
    assert abs(np.sum(1 - W * ours) - res.redundancy) < 1e-6
    # the cross terms between rays of one point (for the separability of their w-tests)
    n2 = 2 * I.lin["image_blocks"].image.size
    exp = np.stack([np.stack([H[:n2][2 * infl.pair_a + i, 2 * infl.pair_b + j] for j in range(2)], -1)
                    for i in range(2)], 1)
    np.testing.assert_allclose(infl.pair_h, exp, rtol=0, atol=1e-9 * np.abs(exp).max())
    # external reliability: the effect of a unit weighted residual on the observed point
    has = I.lin["image_blocks"].point >= 0
    pt = I.lin["image_blocks"].point[has]
    rows = np.flatnonzero(has)
    for c in range(2):
        eff = np.array([np.linalg.norm(Q[n_r + 3 * j:n_r + 3 * j + 3] @ A[2 * t + c]) for t, j in zip(rows, pt)])
        np.testing.assert_allclose(infl.image_effect[has, c], eff, rtol=1e-7, atol=1e-12)
    # ... and of a POS observation on the points of its image (the largest)
    ib = I.lin["image_blocks"]
    row = 2 * ib.image.size
    for name, effect in (("gnss", infl.gnss_effect), ("imu", infl.imu_effect)):
        rb = I.lin[f"{name}_blocks"]
        for t in range(rb.image.size):
            pts = np.unique(ib.point[(ib.image == rb.image[t]) & (ib.point >= 0)])
            for c in range(3):
                col = Q @ A[row + 3 * t + c]
                exp_e = max(np.linalg.norm(col[n_r + 3 * j:n_r + 3 * j + 3]) for j in pts)
                assert abs(effect[t, c] / exp_e - 1) < 1e-7, (name, t, c)
        row += 3 * rb.image.size
    # and the quality report sums them over every weighted observation
    q = adjust_with_quality(sim.block, AdjustmentOptions(lever_arm_m=tuple(sim.truth.lever_arm_m), snooping=False,
                                                         vce=False, **opts)).quality
    assert abs(q.redundancy_sum - res.redundancy) < 1e-6


def _blunder_block(params: BlockParams):
    """A simulated block with 20 of its check points turned into GCPs (25 GCPs, 41 check points)."""
    sim = simulate_block(params)
    g = sim.block.ground
    is_check = g.is_check.copy()
    chk = np.flatnonzero(is_check)
    is_check[chk[::3][:20]] = False
    return sim, replace(sim.block, ground=replace(g, is_check=is_check))


def _blunder_run(params: BlockParams) -> dict:
    """1 % of the tie-point observations off by 5-20 sigma in a random direction, one GCP off by 1 m, one GNSS
    position off by 1 m, one IMU attitude off by 0.05 deg (10 sigma), drawn from the block's seed; asserts what
    every run must show and returns the counts."""
    seed = params.seed
    sim, block = _blunder_block(params)
    opts = AdjustmentOptions(control_plan="all", lever_arm_m=tuple(sim.truth.lever_arm_m))
    clean = adjust(block, opts)
    rng = np.random.default_rng(seed)
    obs = block.observations
    tie = np.flatnonzero(np.isin(obs.point_index, np.flatnonzero(clean.point_status == "tie")))
    bl = rng.choice(tie, int(round(0.01 * tie.size)), replace=False)
    size = rng.uniform(5.0, 20.0, bl.size) * obs.sigma_mm[bl]
    ang = rng.uniform(0.0, 2 * np.pi, bl.size)
    b_mm = np.column_stack([size * np.cos(ang), size * np.sin(ang)])
    xy = obs.xy_film_mm.copy()
    xy[bl] += b_mm
    g, pos = block.ground, block.pos
    k_gcp = int(rng.choice(np.flatnonzero(~g.is_check)))
    gxyz = g.xyz_m.copy()
    gxyz[k_gcp] += 1.0 * _unit(rng)
    k_gnss = int(rng.integers(len(pos.image_index)))
    ant = pos.antenna_xyz_m.copy()
    ant[k_gnss] += 1.0 * _unit(rng)
    k_imu, c_imu = int(rng.integers(len(pos.image_index))), int(rng.integers(3))
    att = pos.angles_rad.copy()
    att[k_imu, c_imu] += 0.05 * DEG * rng.choice([-1.0, 1.0])
    bad = replace(block, observations=replace(obs, xy_film_mm=xy), ground=replace(g, xyz_m=gxyz),
                  pos=replace(pos, antenna_xyz_m=ant, angles_rad=att))
    t0 = time.perf_counter()
    res = adjust_with_quality(bad, opts)
    elapsed = time.perf_counter() - t0
    q = res.quality

    # which blunders a w-test can detect at all: expected |w| of the blunder alone >= delta0
    _, I0 = adjust_internal(block, opts, Reweighting())
    infl0 = compute_influence(I0)
    Hb = np.full((len(obs), 2, 2), np.nan)
    Hb[I0.problem.obs_rows] = infl0.blocks["image"]
    p = 1.0 / obs.sigma_mm[bl] ** 2
    S = np.eye(2)[None] - p[:, None, None] * Hb[bl]
    Ew = np.einsum("nij,nj->ni", S, np.sqrt(p)[:, None] * b_mm) / np.sqrt(np.maximum(np.einsum("nii->ni", S), 1e-12))
    Ew[np.einsum("nii->ni", S) < 1e-3] = 0.0  # a coordinate without redundancy tells nothing
    detectable = np.abs(Ew).max(axis=1) >= q.delta0

    G = q.groups["image"]
    flagged = np.isin(G.status, ["rejected", "dropped"])  # dropped: its point lost its other rays with it
    injected = np.zeros(len(obs), bool)
    injected[bl] = True
    good = ~injected & (G.status != "check ray") & (G.status != "not used")
    n_good = good.sum() + sum(int(np.sum(q.groups[n].status != "not used")) for n in ("gnss", "imu")) + \
        int(np.sum(np.isin(q.groups["gcp"].status, ["used", "rejected"]))) - 3
    good_flagged = int(flagged[good].sum()) + sum(
        int(np.sum(q.groups[n].status == "rejected")) for n in ("gnss", "imu", "gcp")) - 3
    rays = np.bincount(obs.point_index, minlength=len(block.point_ids))[obs.point_index[tie]]
    chk0, chk1 = clean.summary(), res.summary()
    out = dict(n=bl.size, flagged=int(flagged[bl].sum()), n_det=int(detectable.sum()),
               flagged_det=int(flagged[bl][detectable].sum()), good=int(n_good), good_flagged=good_flagged)
    report = (f"seed {seed}, {params.forward_overlap:.0%}/{params.side_overlap:.0%} overlap, tie points in >= "
              f"{params.min_tie_rays} images (mean {rays.mean():.1f} rays): {bl.size} image blunders, flagged "
              f"{out['flagged']} ({out['flagged'] / bl.size:.1%}); detectable {out['n_det']}, flagged "
              f"{out['flagged_det']} ({out['flagged_det'] / max(out['n_det'], 1):.1%}); good observations flagged "
              f"{good_flagged} of {n_good} ({good_flagged / n_good:.2%}); check RMSE x/y/z "
              + "/".join(f"{chk1[f'check_rmse_{k}_m']:.4f}" for k in "xyz") + " m vs blunder-free "
              + "/".join(f"{chk0[f'check_rmse_{k}_m']:.4f}" for k in "xyz") + f" m; {elapsed:.1f} s, "
              f"{q.settings['rounds']} re-adjustments")
    print(report)
    out["report"] = report
    assert q.groups["gcp"].status[k_gcp] == "rejected", report
    assert q.groups["gnss"].status[k_gnss] == "rejected", report
    assert q.groups["imu"].status[k_imu] == "rejected", report
    assert q.settings["danish_run"]["ran"] and q.settings["danish_run"]["n_rejected"] > 0  # many blunders
    assert good_flagged <= 0.01 * n_good, report
    for k in "xyz":
        assert chk1[f"check_rmse_{k}_m"] <= 1.10 * chk0[f"check_rmse_{k}_m"], report
    # nothing is silently deleted: every rejection with its residual, w-values and reason
    rej = [d for d in q.rejected if d["group"] == "image" and d["reason"] != "point lost its rays"]
    assert len(rej) == int(np.sum(G.status == "rejected"))
    for d in q.rejected:
        assert d["reason"] and d["observation"]
        if d["reason"] != "point lost its rays":
            assert np.isfinite(d["w_at_rejection"]) and np.isfinite(d["v_at_rejection"]), d
        if d["reason"] == "w-test":  # (the reweighting decides on w_D; a partner fails with its twin)
            assert abs(d["w_at_rejection"]) > q.critical_w, d
    rows = np.flatnonzero(G.status == "rejected")
    assert np.all(np.isfinite(G.v[rows]))  # a ray whose point left with it: against its intersection
    kept = rows[np.isin(obs.point_index[rows], np.flatnonzero(np.isfinite(res.points_m[:, 0])))]
    assert np.all(np.isfinite(res.v_image_mm[kept])) and np.all(np.isfinite(G.w[kept]))
    gnss = next(d for d in q.rejected if d["group"] == "gnss" and d["row"] == k_gnss)
    assert abs(gnss["w_final"]) > q.critical_w and 0.5 < np.linalg.norm(res.v_gnss_m[k_gnss]) < 1.5
    s = res.summary()["quality"]
    assert s["groups"]["image"]["n_rejected"] == int(np.sum(G.status == "rejected"))
    assert s["groups"]["gcp"]["n_rejected"] >= 1 and "inner_orientation" in s["fiducials"]
    json.dumps(res.summary(), allow_nan=False)
    return out


# An automatic aerial triangulation delivers tie points in three or more images (its thinning keeps the points
# seen in the most images, see matching/thinning.py); flown with 60 % side overlap (the layout recommended for
# a POS calibration), every ground point is in two strips.
MULTI_RAY = replace(TEST1, side_overlap=0.6, min_tie_rays=3)


@pytest.mark.slow
def test_blunders_in_every_group_are_found_on_a_multi_ray_block():
    """The issue's criterion on a block whose geometry lets a w-test see the blunders: pooled over three seeds,
    >= 95 % of the injected image blunders are flagged (and in every run <= 1 % of the good observations, the
    GCP, GNSS and IMU blunders, the check RMSE within 10 % of the blunder-free adjustment)."""
    runs = [_blunder_run(replace(MULTI_RAY, seed=seed)) for seed in (1, 2, 3)]
    n, flagged = sum(r["n"] for r in runs), sum(r["flagged"] for r in runs)
    n_det, flagged_det = sum(r["n_det"] for r in runs), sum(r["flagged_det"] for r in runs)
    report = "\n".join(r["report"] for r in runs) + (
        f"\npooled: {flagged} of {n} blunders flagged ({flagged / n:.1%}), {flagged_det} of {n_det} detectable "
        f"({flagged_det / n_det:.1%})")
    print(report)
    assert flagged >= 0.95 * n, report
    assert flagged_det >= 0.95 * n_det, report


@pytest.mark.slow
def test_blunders_on_the_test1_layout_are_found_where_the_geometry_shows_them():
    """The seed's Test 1 layout (61/32 % overlap, tie points on a grid, half of them in two images only): a
    coordinate of a two-ray point along its base has no redundancy, so only the detectable blunders (expected
    |w| >= delta0) must be found; the rest is reported."""
    r = _blunder_run(replace(TEST1, seed=1))
    assert r["flagged_det"] >= 0.95 * r["n_det"], r["report"]
    assert r["flagged"] >= 0.80 * r["n"], r["report"]  # the rest cannot be seen: no redundancy along the blunder


def _unit(rng) -> np.ndarray:
    d = rng.normal(size=3)
    return d / np.linalg.norm(d)


@pytest.mark.slow
def test_variance_components_recover_the_simulated_sigmas_from_weights_wrong_by_3(sim_test1):
    """Image, GNSS, IMU and GCP weights off by a factor 3 (alternately too large and too small); 200 surveyed
    tie points join the 5 GCPs so that the GCP component has redundancy."""
    sim = sim_test1
    b, t, prm = sim.block, sim.truth, sim.params
    rng = np.random.default_rng(5)
    extra = rng.choice(np.setdiff1d(np.arange(len(b.point_ids)), b.ground.point_index), 200, replace=False)
    s_extra = np.array([0.05, 0.05, 0.08])
    g = b.ground
    sig_true = np.r_[g.sigma_xyz_m, np.tile(s_extra, (200, 1))]
    ground = replace(g, point_index=np.r_[g.point_index, extra], is_check=np.r_[g.is_check, np.zeros(200, bool)],
                     xyz_m=np.r_[g.xyz_m, t.points_m[extra] + rng.normal(size=(200, 3)) * s_extra],
                     sigma_xyz_m=sig_true * np.sqrt(3))  # weights / 3
    f = np.sqrt(3.0)
    wrong = replace(b, ground=ground, observations=replace(b.observations, sigma_mm=b.observations.sigma_mm / f),
                    pos=replace(b.pos, sigma_xyz_m=b.pos.sigma_xyz_m * f, sigma_angles_rad=b.pos.sigma_angles_rad / f))
    res = adjust_with_quality(wrong, AdjustmentOptions(control_plan="all", lever_arm_m=tuple(t.lever_arm_m)))
    q = res.quality
    vc = {v["group"]: v for v in q.variance_components}
    # (the rays of the control points are a component of their own: by hand in a real block, simulated alike)
    assert set(vc) == {"image", "image control", "gnss", "imu", "gcp"} and all(v["estimated"] for v in vc.values())
    truth = {"image": prm.image_sigma_um, "image control": prm.image_sigma_um, "gnss": prm.gnss_sigma_m,
             "imu": prm.imu_sigma_deg}
    for name, s_true in truth.items():
        ratio = vc[name]["sigma_estimated"] / s_true
        assert abs(ratio - 1) < 0.10 and abs(ratio - 1) < 3 * vc[name]["relative_precision"], (name, vc[name])
    # GCPs: every used control point's final sigma against its simulated one (xy and z differ)
    G = q.groups["gcp"]
    used = G.status == "used"
    ratio = G.sigma[used] / sig_true[used]
    assert np.allclose(ratio, ratio[0, 0]) and abs(ratio[0, 0] - 1) < 0.10, (ratio[0, 0], vc["gcp"])
    assert abs(ratio[0, 0] - 1) < 3 * vc["gcp"]["relative_precision"]
    assert q.settings["vce_converged"] and abs(res.sigma0 - 1) < 0.01
    # the final weights are the estimated ones: image residuals in um against the estimated sigma
    assert abs(res.summary()["sigma0_um"] / prm.image_sigma_um - 1) < 0.05


@pytest.mark.slow
def test_noise_only_test1_quality_control_is_fast_and_rejects_few(sim_test1):
    opts = AdjustmentOptions(control_plan="corners4", lever_arm_m=tuple(sim_test1.truth.lever_arm_m))
    t0 = time.process_time()  # CPU time: the machine may be shared
    plain = adjust(sim_test1.block, opts)
    t_plain = time.process_time() - t0
    t0 = time.process_time()
    res = adjust_with_quality(sim_test1.block, opts)
    t_qc = time.process_time() - t0
    q = res.quality
    n_rej = sum(int(np.sum(g.status == "rejected")) for g in q.groups.values())
    n_obs = sum(int(np.sum(g.status != "not used")) for g in q.groups.values())
    print(f"Test 1 QC {t_qc:.2f} s CPU (plain adjustment {t_plain:.2f} s), {q.settings['rounds']} re-adjustments, "
          f"{n_rej} of {n_obs} rejected")
    # a few seconds: a handful of re-adjustments, each about one plain adjustment plus the redundancy numbers
    assert t_qc < 12 * t_plain + 1.0, (t_qc, t_plain)
    # the w-test's false alarms at alpha 0.001 (about 2 per 1000 image points with two coordinates)
    assert n_rej <= 0.005 * n_obs
    assert not q.settings["danish_run"]["ran"]
    assert abs(q.redundancy_sum - res.redundancy) < 1e-6
    # nothing about the geometry changes: same check-point result as the plain adjustment, within a tenth of
    # the theoretical check accuracy
    for k in ("x", "y", "z"):
        d = abs(res.summary()[f"check_rmse_{k}_m"] - plain.summary()[f"check_rmse_{k}_m"])
        assert d < 0.1 * plain.summary()[f"check_theoretical_{k}_m"], k
    s = res.summary()
    assert {"image", "gnss", "imu", "gcp"} <= set(s["quality"]["groups"])
    worst = s["quality"]["worst_external_reliability"]
    assert worst and worst[0]["ext_point_m"] >= worst[-1]["ext_point_m"] > 0
    # reliability per observation: MDB = delta0 sigma / sqrt(r) where testable
    G = q.groups["gnss"]
    np.testing.assert_allclose(G.mdb, q.delta0 * G.sigma / np.sqrt(G.redundancy), rtol=1e-9)


@pytest.mark.slow
def test_ap_significance_correlations_and_dropping():
    """A camera whose radial distortion the calibration forgot: the Brown k1 AP is significant and kept, the
    rest are fixed as insignificant or over-correlated (k1-k2-k3), one per re-adjustment."""
    p = BlockParams(seed=11, n_strips=4, images_per_strip=10, n_check=12, radial_k=(-1.0e-8, 0.0, 0.0))
    sim = simulate_block(p)
    b = replace(sim.block, camera=replace(sim.block.camera, radial_k=(0.0, 0.0, 0.0)))
    base = dict(control_plan="all", lever_arm_m=tuple(sim.truth.lever_arm_m), additional_parameters=("brown",),
                ap_sigma_um=20.0)
    keep = adjust_with_quality(b, AdjustmentOptions(vce_groups=("image", "gnss", "imu", "gcp", "ap"), **base)).quality
    ap_vc = next(v for v in keep.variance_components if v["group"] == "ap")
    assert ap_vc["n"] == 7 and (ap_vc["estimated"] or "vce_min_redundancy" in ap_vc["note"])
    t = {a["name"]: a for a in keep.additional_parameters}
    assert all(a["status"] == "estimated" for a in t.values()) and len(t) == 7
    pairs = {frozenset((c["a"], c["b"])) for c in keep.high_correlations}
    assert frozenset(("brown_k2_um", "brown_k3_um")) in pairs
    assert all(abs(c["correlation"]) > 0.9 for c in keep.high_correlations)
    res = adjust_with_quality(b, AdjustmentOptions(drop_aps=True, **base))
    q = res.quality
    st = {a["name"]: a for a in q.additional_parameters}
    assert st["brown_k1_um"]["status"] == "estimated" and st["brown_k1_um"]["t"] > q.t_critical
    # the true effect at the format half-side: k1 s^3 = 15 um (the fitted k3 takes a part of it)
    assert st["brown_k1_um"]["value"] < -5.0
    fixed = [a for a in st.values() if a["status"] != "estimated"]
    assert len(fixed) >= 4 and {a["status"] for a in fixed} <= {"insignificant", "correlated"}
    assert any(a["status"] == "correlated" for a in fixed)
    kept = [a for a in st.values() if a["status"] == "estimated"]
    assert all(a["significant"] for a in kept)
    status = dict(zip(res.global_names, res.global_status))
    assert all(status[a["name"]] == a["status"] for a in fixed)
    assert sum(1 for e in q.log if e["action"].startswith("fixed ")) == len(fixed)
    assert not any(frozenset((c["a"], c["b"])) & {a["name"] for a in fixed} for c in q.high_correlations)


def test_quality_options_are_checked():
    with pytest.raises(AdjustmentInputError, match="snooping_groups.*fiducial"):
        AdjustmentOptions(snooping_groups=("image", "fiducial"))
    with pytest.raises(AdjustmentInputError, match="vce_groups"):
        AdjustmentOptions(vce_groups=("images",))
    with pytest.raises(AdjustmentInputError, match="snooping_alpha"):
        AdjustmentOptions(snooping_alpha=0.7)
    with pytest.raises(AdjustmentInputError, match="snooping_mode"):
        AdjustmentOptions(snooping_mode="all")
    with pytest.raises(AdjustmentInputError, match="danish"):
        AdjustmentOptions(danish="sometimes")
    o = AdjustmentOptions()
    assert o.snooping and o.snooping_alpha == 0.001 and o.vce and o.danish == "auto" and not o.drop_aps


@pytest.mark.slow
def test_variance_components_per_strip(sim_test1):
    res = adjust_with_quality(sim_test1.block, AdjustmentOptions(control_plan="corners4", vce_per_strip=True,
                                                             lever_arm_m=tuple(sim_test1.truth.lever_arm_m)))
    vc = {v["group"]: v for v in res.quality.variance_components}
    for g in ("image", "gnss", "imu"):
        names = {f"{g} strip {s}" for s in range(9)}
        assert names <= set(vc), sorted(vc)
        for n in names:
            v = vc[n]
            assert v["estimated"], v  # ~50 redundancy per strip for the POS, ~800 for the image points
            assert abs(v["factor"] - 1) < 3 * v["relative_precision"], v  # one simulated sigma for every strip
    assert not vc["gcp"]["estimated"] and "vce_min_redundancy" in vc["gcp"]["note"]
    G = res.quality.groups["gnss"]
    assert {G.vce_group[i] for i in range(len(G))} == {f"gnss strip {s}" for s in range(9)}
    # the hand-measured rays of the control points stay one component (not split per strip)
    I = res.quality.groups["image"]
    b = sim_test1.block
    control = b.ground.point_index[~b.ground.is_check]
    manual = np.isin(b.observations.point_index, control) & (I.status == "used")
    assert {I.vce_group[i] for i in np.flatnonzero(manual & (I.status == "used"))} == {"image control"}
    assert not any("control" in I.vce_group[i] for i in np.flatnonzero(~manual))


def test_strict_snooping_rejects_one_observation_per_readjustment():
    sim = simulate_block(SMALL)
    b = sim.block
    obs = b.observations
    counts = np.bincount(obs.point_index)
    rows = [k for k in range(len(obs)) if counts[obs.point_index[k]] >= 4 and b.point_ids[obs.point_index[k]][0] == "T"]
    k1, k2 = rows[10], rows[-10]
    xy = obs.xy_film_mm.copy()
    xy[k1] += (0.06, 0.0)
    xy[k2] += (0.0, -0.07)
    bad = replace(b, observations=replace(obs, xy_film_mm=xy))
    opts = dict(lever_arm_m=tuple(sim.truth.lever_arm_m), control_plan="all")
    strict = adjust_with_quality(bad, AdjustmentOptions(snooping_mode="worst", **opts)).quality
    local = adjust_with_quality(bad, AdjustmentOptions(**opts)).quality
    assert not strict.settings["danish_run"]["ran"]  # two blunders are not "many"
    for q in (strict, local):
        assert {k1, k2} <= set(np.flatnonzero(q.groups["image"].status == "rejected"))
    assert all(e["n"] == 1 for e in strict.log if e["action"] == "w-test rejections")
    assert sum(1 for e in strict.log if e["action"] == "w-test rejections") >= 2
    # local snooping takes both in its first round (one re-adjustment); a borderline good observation may follow
    first = next(e for e in local.log if e["action"] == "w-test rejections")
    assert first["round"] == 1 and first["n"] >= 2


def test_a_failure_inside_the_quality_control_says_which_round(monkeypatch, small_sim):
    """Issue 18: an adjustment that fails after the first one (a re-adjustment after rejections or VCE) names
    its quality-control round and what came before, and keeps its error class."""
    import adjustment.quality as q
    from adjustment.errors import ConvergenceError

    calls = {"n": 0}
    real = q.adjust_internal

    def failing_second(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise ConvergenceError("no convergence in 30 iterations")
        return real(*a, **k)

    monkeypatch.setattr(q, "adjust_internal", failing_second)
    with pytest.raises(ConvergenceError, match=r"in quality-control round \d+ \(after: .*\): no convergence"):
        q.adjust_with_quality(small_sim.block)
