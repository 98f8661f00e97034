"""Sub-blocks adjusted independently and merged rigorously (adjustment/subblocks.py) on the simulated Test 1
block (9 strips x 21 images, 4 corner GCPs, POS with per-strip shifts and drifts).

The merge of 3 sub-blocks by strips must equal the whole-block adjustment of the same observations (the
sub-blocks' rejections left out of both): every orientation element within 0.1 sigma, sigma0 within 1 %. Two
gross errors are injected (30 um in an image coordinate, 1 m in a GNSS position); the sub-block of each must
reject it.
"""

from __future__ import annotations

import time
from pathlib import Path
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from adjustment.bundle import AdjustmentOptions, adjust_internal
from adjustment.errors import AdjustmentInputError
from adjustment.jacobians import wrap_angle
from adjustment.subblocks import adjust_subblocks, check_partition, merge_subblocks, partition_images
from adjustment.threads import blas_threads
from sample_data.block import TEST1, simulate_block

IMAGE_ERROR_MM = 0.030
GNSS_ERROR_M = 1.0


@pytest.fixture(scope="module")
def case():
    """TEST1 with two gross errors, 3 sub-blocks by strips adjusted with the quality control, merged, and the
    whole-block adjustment of the same observations."""
    sim = simulate_block(TEST1)
    b = sim.block
    options = AdjustmentOptions(control_plan="corners4", lever_arm_m=tuple(sim.truth.lever_arm_m))
    parts = partition_images(b, "strips", 3)
    oi, op = np.asarray(b.observations.image_index, int), np.asarray(b.observations.point_index, int)
    part_of = np.empty(len(b.image_ids), int)
    for k, p in enumerate(parts):
        part_of[p] = k
    # a tie point with 5+ rays all in sub-block 1: 30 um in x of its first ray
    rays = np.bincount(op, minlength=len(b.point_ids))
    in_other = np.zeros(len(b.point_ids), bool)
    in_other[op[part_of[oi] != 1]] = True
    cand = np.flatnonzero((part_of[oi] == 1) & (rays[op] >= 5) & ~in_other[op])
    img_row = int(cand[0])
    b.observations.xy_film_mm[img_row, 0] += IMAGE_ERROR_MM
    # 1 m in the X of the GNSS antenna of an image in the middle of sub-block 2
    gnss_img = int(parts[2][parts[2].size // 2])
    gnss_row = int(np.flatnonzero(np.asarray(b.pos.image_index) == gnss_img)[0])
    b.pos.antenna_xyz_m[gnss_row, 0] += GNSS_ERROR_M
    t = time.perf_counter()
    subs = adjust_subblocks(b, parts, options)
    t_subs = time.perf_counter() - t
    t = time.perf_counter()
    merged = merge_subblocks(b, parts, subs, options)
    t_merge = time.perf_counter() - t
    t = time.perf_counter()
    with blas_threads(1):
        whole, _ = adjust_internal(b, options, merged.reweighting)
    t_whole = time.perf_counter() - t
    return dict(sim=sim, block=b, options=options, parts=parts, subs=subs, merged=merged, whole=whole,
                img_row=img_row, gnss_row=gnss_row, part_of=part_of,
                timing={"subblocks": t_subs, "merge": t_merge, "whole": t_whole})


def test_merged_equals_whole_block(case):
    """Merged vs whole-block adjustment with the same rejections: orientations within 0.1 sigma, sigma0 1 %."""
    m, w = case["merged"], case["whole"]
    r = m.result
    assert m.converged and w.converged
    assert r.n_observations == w.n_observations and r.n_unknowns == w.n_unknowns
    z_c = (r.centers_m - w.centers_m) / w.sigma_centers_m
    z_a = wrap_angle(r.angles_rad - w.angles_rad) / w.sigma_angles_rad
    assert np.all(np.isfinite(z_c)) and np.all(np.isfinite(z_a))
    assert max(np.abs(z_c).max(), np.abs(z_a).max()) < 0.1, (np.abs(z_c).max(), np.abs(z_a).max())
    assert abs(r.sigma0 / w.sigma0 - 1) < 0.01
    # the merged system's own orientation sigmas (Helmert blocking) are the whole block's
    np.testing.assert_allclose(r.sigma_centers_m, w.sigma_centers_m, rtol=0.01)
    np.testing.assert_allclose(r.sigma_angles_rad, w.sigma_angles_rad, rtol=0.01)
    # the globals (boresight, POS shifts and drifts) and the points agree too
    est = np.array([s == "estimated" for s in w.global_status])
    assert r.global_names == w.global_names and list(r.global_status) == list(w.global_status)
    z_g = (r.global_values - w.global_values)[est] / w.global_sigmas[est]
    assert np.abs(z_g).max() < 0.1
    np.testing.assert_allclose(r.global_sigmas[est], w.global_sigmas[est], rtol=0.01)
    tie = w.point_status == "tie"
    assert np.array_equal(r.point_status, w.point_status)
    assert np.abs(r.points_m[tie] - w.points_m[tie]).max() < 0.1 * np.nanmin(w.sigma_points_m[tie])
    # the seams: points seen from two sub-blocks, their sub-block solutions compared with the merged one
    assert m.seam_point_index.size > 100 and m.n_interface == est.sum() + 3 * m.seam_point_index.size
    assert np.all(m.seam_parts.sum(axis=1) >= 2)
    s = m.summary()
    assert s["seam_rms_d_datum_m"] < 0.1 and s["seam_rms_z"] < 2.0
    assert s["parts_datum_removed"] == [1]  # the middle sub-block holds no GCP: its datum is its GNSS's
    assert np.allclose(m.part_sigma0, 1.0, atol=0.05) and m.part_converged.all()
    print(f"\nmerge: max |d|/sigma orientations {max(np.abs(z_c).max(), np.abs(z_a).max()):.2e}, sigma0 ratio "
          f"{r.sigma0 / w.sigma0:.8f}, iterations {m.iterations} (whole {w.iterations}), seam points "
          f"{m.seam_point_index.size}, interface {m.n_interface}; time sub-blocks {case['timing']['subblocks']:.2f} s, "
          f"merge {case['timing']['merge']:.2f} s, whole {case['timing']['whole']:.2f} s")


def test_partition_invariants(case):
    """Every image in exactly one sub-block; by strips: contiguous strips, balanced; polygons and image lists."""
    sim, b, parts = case["sim"], case["block"], case["parts"]
    assert sorted(np.concatenate(parts).tolist()) == list(range(len(b.image_ids)))
    strips = [sorted(s) for s in sim.strips]  # south to north
    got = [[j for j, s in enumerate(strips) if set(s) <= set(p.tolist())] for p in parts]
    assert got == [[0, 1, 2], [3, 4, 5], [6, 7, 8]]
    assert [len(p) for p in parts] == [63, 63, 63]
    # the strips given explicitly, in a scrambled order, are sorted across the flight direction
    again = partition_images(b, "strips", 3, strips=[sim.strips[i] for i in (4, 0, 8, 2, 6, 1, 3, 7, 5)])
    assert all(np.array_equal(a, p) for a, p in zip(again, parts))
    # n = 4 of 9 strips: contiguous runs of whole strips
    four = partition_images(b, "strips", 4)
    runs = [[j for j, s in enumerate(strips) if set(s) <= set(p.tolist())] for p in four]
    assert [r_ for run in runs for r_ in run] == list(range(9)) and all(np.all(np.diff(r_) == 1) for r_ in runs)
    # a polygon: the western half of the block by the projection centres, the rest a second part
    x = np.asarray(b.pos.antenna_xyz_m)[:, 0]
    mid = 0.5 * (x.min() + x.max())
    poly = [[x.min() - 100, -1e4], [mid, -1e4], [mid, 1e4], [x.min() - 100, 1e4]]
    halves = partition_images(b, "polygon", polygon_m=poly)
    assert len(halves) == 2 and np.array_equal(halves[0], np.flatnonzero(x < mid))
    # image lists, by id and index
    lists = partition_images(b, "images", images=[[b.image_ids[i] for i in parts[0]], parts[1], parts[2]])
    assert all(np.array_equal(a, p) for a, p in zip(lists, parts))
    for bad in ([parts[0], parts[1]], [np.r_[parts[0], parts[1][:1]], parts[1], parts[2]]):
        with pytest.raises(AdjustmentInputError):
            check_partition(b, bad)
    with pytest.raises(AdjustmentInputError):
        partition_images(b, "strips", 10)
    with pytest.raises(AdjustmentInputError):
        partition_images(b, "polygon", polygon_m=[[1e6, 1e6], [1e6 + 1, 1e6], [1e6, 1e6 + 1]])
    with pytest.raises(AdjustmentInputError):
        partition_images(b, "grid")
    with pytest.raises(AdjustmentInputError):  # results in another order than the parts
        merge_subblocks(b, parts[::-1], case["subs"], case["options"])


def test_gross_errors_found_in_their_subblock(case):
    """The 30 um image error is rejected by sub-block 1, the 1 m GNSS error by sub-block 2; both stay out of the
    merge."""
    subs, m = case["subs"], case["merged"]
    img_row, gnss_row = case["img_row"], case["gnss_row"]
    where_img = [k for k, r in enumerate(subs) if img_row in r.rejected["image"]]
    where_gnss = [k for k, r in enumerate(subs) if gnss_row in r.rejected["gnss"]]
    assert where_img == [1] and where_gnss == [2]
    # the rejected rows belong to their sub-block's images
    part_of, b = case["part_of"], case["block"]
    for k, r in enumerate(subs):
        assert np.all(part_of[np.asarray(b.observations.image_index)[r.rejected["image"]]] == k)
        assert np.all(part_of[np.asarray(b.pos.image_index)[r.rejected["gnss"]]] == k)
    assert m.reweighting.image[img_row] == 0 and np.all(m.reweighting.gnss[gnss_row] == 0)
    assert np.isnan(m.result.v_gnss_m[gnss_row]).sum() == 0 and abs(m.result.v_gnss_m[gnss_row, 0]) > 0.8
    assert abs(m.result.v_image_mm[img_row, 0]) > 0.02


def test_process_pool_map_fn(case):
    """map_fn=ProcessPoolExecutor(max_workers=2).map gives the same sub-block results as the builtin map."""
    b, parts, options, subs = case["block"], case["parts"], case["options"], case["subs"]
    with ProcessPoolExecutor(max_workers=2) as ex:
        pooled = adjust_subblocks(b, parts, options, map_fn=ex.map)
    assert [r.part for r in pooled] == [0, 1, 2]
    for a, p in zip(subs, pooled):
        assert p.converged and not p.error
        assert p.sigma0 == pytest.approx(a.sigma0, rel=1e-9)
        for g in a.rejected:
            assert np.array_equal(a.rejected[g], p.rejected[g]), g
        np.testing.assert_allclose(p.result.centers_m, a.result.centers_m, rtol=0, atol=1e-8)


def test_the_adjustment_stage_merges_subblocks(tmp_path, small_sim):
    """[adjustment] subblocks = 3: the stage adjusts 3 sub-blocks of contiguous strips on the executor, merges
    them rigorously and writes subblocks.csv; its orientations agree with the one-block stage run (which
    re-estimates the variance components of the whole block: a fraction of a sigma apart, not nothing)."""
    import csv as csv_mod
    import json
    import subprocess
    import sys

    from conftest import write_project

    runs = {}
    for name, extra in (("one", ""), ("sub", "[adjustment]\nsubblocks = 3\n")):
        project = write_project(tmp_path / name, small_sim, extra=extra)
        p = subprocess.run([sys.executable, "-m", "pipeline", "--json", "run", str(project), "--until", "adjustment"],
                           cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stderr[-2000:]
        runs[name] = Path(json.loads(p.stdout)["work_dir"]) / "adjustment"
    summary = json.loads((runs["sub"] / "summary.json").read_text())
    assert summary["subblocks"]["n_parts"] == 3 and summary["subblocks"]["converged"]
    with open(runs["sub"] / "subblocks.csv") as f:
        assert len([r for r in csv_mod.DictReader(x for x in f if not x.startswith("#"))]) == 3

    def read(folder):
        with open(folder / "orientations.csv") as f:
            return {r["image"]: r for r in csv_mod.DictReader(x for x in f if not x.startswith("#"))}

    a, b = read(runs["one"]), read(runs["sub"])
    ratios = [abs(float(a[i][k]) - float(b[i][k])) / float(a[i][f"sigma_{k}"]) for i in a
              for k in ("x_m", "y_m", "z_m", "phi_deg", "omega_deg", "kappa_deg")]
    assert np.median(ratios) < 0.3 and max(ratios) < 1.0, (np.median(ratios), max(ratios))
