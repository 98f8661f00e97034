"""Benchmark of the POS-supported bundle adjustment (adjustment.bundle.adjust).

Prints: the time to converge and to compute all covariances for the seed's Test 1 block (189 images,
~2,600 points); the seed's Table 2 for every control plan and POS variant on the Test 1 and Test 2 layouts;
the scaling to ~2,000 images and ~100,000 points; and pycolmap's bundle adjustment (Ceres) on the same image
observations (reprojection only), side by side, as a ratio. Targets: under 1 s for Test 1, no slower than
pycolmap. BLAS runs single-threaded (the machine is shared; Ceres runs with one thread too).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from adjustment.block import Block, GroundPoints, ImageObservations, PosObservations
from adjustment.bundle import AdjustmentOptions, adjust
from adjustment.camera import ideal_from_film, project
from adjustment.posmodel import PosCalibration, apply_pos_calibration, eo_from_pos
from adjustment.quality import adjust_with_quality
from adjustment.rotation import rotation_from_angles
from adjustment.threads import blas_threads
from benchmarks.figures import record
from sample_data.block import (TEST1, TEST2, BlockParams, Terrain, flight_layout, imu_angles, make_camera, multi_ray,
                               simulate_block)

DEG = np.pi / 180.0
LARGE = BlockParams(seed=3, n_strips=40, images_per_strip=50, points_per_footprint=14, n_check=100)


# ------------------------------------------------------------------------------------------------ helpers
def best_of(fn, repeat: int = 3):
    """(best wall time s, best CPU time s, last result) over `repeat` runs."""
    wall, cpu, out = np.inf, np.inf, None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    return wall, cpu, out


def truth_calibration(sim) -> PosCalibration:
    """The simulation's true POS errors as a per-strip calibration."""
    t = sim.truth
    return PosCalibration(lever_arm_m=tuple(t.lever_arm_m), boresight_rad=tuple(t.boresight_rad), grouping="strip",
                          gnss_shift_m=t.gnss_shift_m, gnss_drift_m_s=t.gnss_drift_m_s,
                          imu_shift_rad=t.imu_shift_rad, imu_drift_rad_s=t.imu_drift_rad_s)


# ------------------------------------------------------------------------------------------ large blocks
@dataclass
class LargeSim:
    """A large simulated block and its true lever arm."""

    block: Block
    lever_arm_m: np.ndarray


def simulate_large_block(p: BlockParams) -> LargeSim:
    """The simulator's block model (sample_data.block) with visibility computed in chunks of images, so that
    ~2,000 images x ~100,000 points fit in memory (the sample simulator projects every point into every
    image at once)."""
    rng = np.random.default_rng(p.seed)
    camera = make_camera(p)
    lay = flight_layout(p)
    footprint, base, spacing, height = lay.footprint_m, lay.base_m, lay.spacing_m, lay.height_m
    length, width = lay.length_m, lay.width_m
    extent = lay.extent_m()
    terrain = Terrain.random(rng, extent, p.terrain_mean_m, p.terrain_relief_m)
    C, A, T, S = [], [], [], []
    t = 0.0
    for s in range(p.n_strips):
        forward = s % 2 == 0
        xs = base * np.arange(p.images_per_strip)
        for x in (xs if forward else xs[::-1]):
            C.append([x, spacing * s, p.terrain_mean_m + height])
            A.append([0.0, 0.0, 0.0 if forward else np.pi])
            T.append(t)
            S.append(s)
            t += base / p.ground_speed_m_s
        t += p.turn_time_s
    n_img = len(C)
    C = np.asarray(C) + rng.normal(0, 1, (n_img, 3)) * np.asarray(p.position_sigma_m)
    A = np.asarray(A) + rng.normal(0, p.attitude_sigma_deg * DEG, (n_img, 3))
    T, S = np.asarray(T), np.asarray(S)
    R = rotation_from_angles(*A.T)
    step = footprint / p.points_per_footprint
    gx, gy = np.meshgrid(np.arange(extent[0] + 0.5 * step, extent[2], step),
                         np.arange(extent[1] + 0.5 * step, extent[3], step))
    xy = np.column_stack([gx.ravel(), gy.ravel()]) + rng.uniform(-0.3, 0.3, (gx.size, 2)) * step
    inset = 0.15 * footprint
    gcp_xy = np.array([[inset, width - inset], [length - inset, width - inset], [inset, inset],
                       [length - inset, inset], [0.5 * length, 0.5 * width]])
    chk_xy = np.column_stack([rng.uniform(0, length, p.n_check), rng.uniform(0, width, p.n_check)])
    all_xy = np.vstack([xy, gcp_xy, chk_xy])
    names = [f"T{i:06d}" for i in range(len(xy))] + [f"GCP_{i}" for i in range(5)] + \
        [f"CHK{i:03d}" for i in range(p.n_check)]
    pts = np.column_stack([all_xy, terrain.height(all_xy[:, 0], all_xy[:, 1])])
    half = 0.5 * p.format_mm - p.frame_margin_mm
    ii_l, pp_l, xy_l = [], [], []
    radius = 0.75 * footprint
    for i0 in range(0, n_img, 64):
        i1 = min(n_img, i0 + 64)
        for i in range(i0, i1):
            near = np.flatnonzero((np.abs(pts[:, 0] - C[i, 0]) < radius) & (np.abs(pts[:, 1] - C[i, 1]) < radius))
            f = project(pts[near], C[i], R[i], camera)
            ok = np.all(np.abs(f) < half, axis=1)
            ii_l.append(np.full(ok.sum(), i))
            pp_l.append(near[ok])
            xy_l.append(f[ok])
    ii, pp, xy_ideal = np.concatenate(ii_l), np.concatenate(pp_l), np.vstack(xy_l)
    ii, pp, xy_ideal, keep = multi_ray(ii, pp, xy_ideal, len(pts))
    pts = pts[keep]
    names = [n for n, k in zip(names, keep) if k]
    sig = p.image_sigma_um * 1e-3
    xy_obs = xy_ideal + rng.normal(0, sig, xy_ideal.shape)
    surveyed = np.array([i for i, n in enumerate(names) if n.startswith(("GCP_", "CHK"))])
    is_check = np.array([names[i].startswith("CHK") for i in surveyed])
    sg = np.tile([p.gcp_sigma_xy_m, p.gcp_sigma_xy_m, p.gcp_sigma_z_m], (len(surveyed), 1))
    lever = np.asarray(p.lever_arm_m)
    bore = np.asarray(p.boresight_deg) * DEG
    ns = p.n_strips
    t0 = np.array([T[S == s].min() for s in range(ns)])
    dt = (T - t0[S])[:, None]
    gnss = C + R @ lever + rng.normal(0, p.gnss_shift_sigma_m, (ns, 3))[S] + \
        dt * rng.normal(0, p.gnss_drift_sigma_m_s, (ns, 3))[S] + rng.normal(0, p.gnss_sigma_m, (n_img, 3))
    imu = imu_angles(R, bore) + rng.normal(0, p.imu_shift_sigma_deg * DEG, (ns, 3))[S] + \
        dt * rng.normal(0, p.imu_drift_sigma_deg_s * DEG, (ns, 3))[S] + rng.normal(0, p.imu_sigma_deg * DEG,
                                                                                 (n_img, 3))
    pos = PosObservations(image_index=np.arange(n_img), time_s=T, strip=S, antenna_xyz_m=gnss, angles_rad=imu,
                          sigma_xyz_m=np.full((n_img, 3), p.gnss_sigma_m),
                          sigma_angles_rad=np.full((n_img, 3), p.imu_sigma_deg * DEG))
    block = Block(camera=camera, image_ids=[f"i{i:05d}" for i in range(n_img)], point_ids=names,
                  observations=ImageObservations(image_index=ii, point_index=pp, xy_film_mm=xy_obs,
                                                 sigma_mm=np.full(len(ii), sig)),
                  ground=GroundPoints(point_index=surveyed, xyz_m=pts[surveyed] + rng.normal(0, 1, sg.shape) * sg,
                                      sigma_xyz_m=sg, is_check=is_check), pos=pos)
    return LargeSim(block, lever)


# ----------------------------------------------------------------------------------------------- pycolmap
def pycolmap_bundle(block: Block, centers_m, angles_rad, points_m, pixel_mm: float = 0.01):
    """pycolmap (Ceres) bundle adjustment of the block's image observations (reprojection only).

    A SIMPLE_PINHOLE camera in pixels equivalent to the film frame (pixel_mm per pixel, distortion removed
    from the observations beforehand), poses cam_from_world = diag(1, -1, -1) R^T, gauge fixed by two
    cameras. Returns (Ceres time s, CPU time s, iterations, final cost, reprojection rms px).
    """
    import pycolmap

    cam = block.camera
    o = block.observations
    w = int(round(cam.format_mm[0] / pixel_mm))
    h = int(round(cam.format_mm[1] / pixel_mm))
    ideal = ideal_from_film(o.xy_film_mm, cam)
    uv = np.column_stack([0.5 * w + ideal[:, 0] / pixel_mm, 0.5 * h - ideal[:, 1] / pixel_mm])
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", cam.focal_mm / pixel_mm, w, h)
    camera.params = [cam.focal_mm / pixel_mm, 0.5 * w, 0.5 * h]
    rec.add_camera_with_trivial_rig(camera)
    R = rotation_from_angles(*np.asarray(angles_rad).T, conv=block.convention)
    D = np.diag([1.0, -1.0, -1.0])
    origin = np.nanmean(centers_m, axis=0)
    local = np.empty(len(o), int)
    for i in range(len(block.image_ids)):
        sel = np.flatnonzero(o.image_index == i)
        local[sel] = np.arange(sel.size)
        Rcw = D @ R[i].T
        img = pycolmap.Image(name=block.image_ids[i], points2D=[pycolmap.Point2D(xy=uv[k]) for k in sel],
                             camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pycolmap.Rotation3d(Rcw),
                                                               -Rcw @ (centers_m[i] - origin)))
    order = np.argsort(o.point_index, kind="stable")
    bounds = np.searchsorted(o.point_index[order], np.arange(len(block.point_ids) + 1))
    for p in range(len(block.point_ids)):
        if not np.all(np.isfinite(points_m[p])) or bounds[p + 1] - bounds[p] < 2:
            continue
        tr = pycolmap.Track()
        for k in order[bounds[p]:bounds[p + 1]]:
            tr.add_element(int(o.image_index[k]) + 1, int(local[k]))
        rec.add_point3D(points_m[p] - origin, tr)
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = False
    opts.refine_principal_point = False
    opts.refine_extra_params = False
    opts.print_summary = False
    opts.ceres.solver_options.num_threads = 1
    # the direct sparse Schur solver for any size (pycolmap's default switches to iterative Schur above
    # 1,000 images, which needs ~100 iterations here)
    opts.ceres.max_num_images_direct_sparse_cpu_solver = max(1000, len(block.image_ids) + 1)
    cfg = pycolmap.BundleAdjustmentConfig()
    for i in range(len(block.image_ids)):
        cfg.add_image(i + 1)
    cfg.set_constant_cam_intrinsics(1)
    cfg.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    t0, c0 = time.perf_counter(), time.process_time()
    summary = pycolmap.create_default_bundle_adjuster(opts, cfg, rec).solve()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    cs = summary.ceres_summary
    iters = cs.num_successful_steps + cs.num_unsuccessful_steps
    rms = float(np.sqrt(2 * cs.final_cost / cs.num_residuals))
    return wall, cpu, iters, float(cs.final_cost), rms


def dg_start(sim_block: Block, lever_arm_m):
    """Approximate values shared by both solvers: DG from the POS, points by space intersection."""
    from adjustment.intersection import intersect_points

    b = sim_block
    o = b.observations
    C0, A0, _ = eo_from_pos(b.pos, len(b.image_ids), lever_arm_m, np.zeros(3), b.convention)
    X0, _ = intersect_points(o.image_index, o.point_index, o.xy_film_mm, o.sigma_mm, len(b.point_ids), C0, A0,
                             b.convention, b.camera)
    return C0, A0, X0


# ----------------------------------------------------------------------------------------------- sections
def _row(name, s):
    f = lambda v: "   -  " if v is None else f"{v:6.3f}"  # noqa: E731
    return (f"  {name:34s} {s['sigma0_um']:5.2f} {s['n_check']:4d}  "
            + " ".join(f(s[f"check_max_{k}_m"]) for k in ("x", "y", "xy", "z")) + " | "
            + " ".join(f(s[f"check_rmse_{k}_m"]) for k in ("x", "y", "xy", "z")) + " | "
            + " ".join(f(s[f"theoretical_{k}_m"]) for k in ("x", "y", "xy", "z")))


RECORDED_VARIANTS = ("uncalibrated + self-cal", "uncalibrated, weighted POS APs")  # the figures kept in JSON


def table2(sim, name: str, variants: dict) -> dict:
    """The seed's Table 2 for every control plan and POS variant, with the defaults (data snooping and
    variance components on, weak combinations held by priors); returns the summaries. Each row is followed by
    practical / theoretical per axis (honest between 0.5 and 2), the ratio to the same variant's 4-GCP RMSE
    and, without GCPs, the RMSE with the undetermined datum removed."""
    print(f"\n{name}: seed Table 2, QC defaults (sigma0 um, check points, maximal residuals X Y XY Z | practical "
          f"X Y XY Z | theoretical X Y XY Z, m)")
    out = {}
    for plan in ("corners4", "diagonal2", "centre1", "none"):
        print(f" GCPs: {plan}")
        for vname, (blk, kw) in variants.items():
            t0 = time.perf_counter()
            try:
                s = adjust_with_quality(blk, AdjustmentOptions(control_plan=plan, **kw)).summary()
            except ValueError as e:  # a diagnosed rank defect with on_rank_defect="raise", or no datum
                print(f"  {vname:34s} {str(e)[:90]}")
                continue
            out[(plan, vname)] = s
            print(_row(vname, s) + f"  ({time.perf_counter() - t0:.1f} s)")
            if vname in RECORDED_VARIANTS:
                record(f"{name.split(' (')[0].lower().replace(' ', '')}_{plan}_check_rmse_xyz_m",
                       " / ".join(f"{s[f'check_rmse_{k}_m']:.3f}" for k in "xyz"), "m",
                       f"{name.split(' (')[0]} {vname}, GCPs {plan}: check RMSE X / Y / Z (QC defaults)")
            ratio = " ".join(f"{s[f'check_rmse_{k}_m'] / s[f'check_expected_{k}_m']:.2f}" for k in "xyz")
            line = f"  {'':34s} practical / theoretical X Y Z {ratio}"
            c4 = out.get(("corners4", vname))
            if c4 is not None and plan != "corners4":
                line += "; / 4-GCP RMSE X Y Z " + " ".join(
                    f"{s[f'check_rmse_{k}_m'] / c4[f'check_rmse_{k}_m']:.2f}" for k in "xyz")
            dr = s.get("check_datum_removed")
            if dr:
                line += "; datum removed RMSE X Y Z " + " ".join(f"{dr[f'check_rmse_{k}_m']:.3f}" for k in "xyz")
            print(line)
    return out


def seed_table2(sim=None) -> None:
    """Section 3: the seed's Table 2 on the Test 1 and Test 2 layouts with the defaults (data snooping, VCE)."""
    sim = simulate_block(TEST1) if sim is None else sim
    lever = tuple(sim.truth.lever_arm_m)
    corrected = replace(sim.block, pos=apply_pos_calibration(sim.block.pos, replace(
        truth_calibration(sim), lever_arm_m=(0, 0, 0), boresight_rad=(0, 0, 0))))
    v1 = {
        "calibrated (truth, no POS APs)": (sim.block, dict(pos_mode="calibrated",
                                                           pos_calibration=truth_calibration(sim))),
        "calibrated (truth) + self-cal": (corrected, dict(lever_arm_m=lever,
                                                          boresight_rad=tuple(sim.truth.boresight_rad))),
        "uncalibrated + self-cal": (sim.block, dict(lever_arm_m=lever)),
        "uncal, lever arm unknown": (sim.block, dict(estimate_lever_arm=True)),
        "uncal, IMU per block": (sim.block, dict(lever_arm_m=lever, imu_shift="block", imu_drift="block")),
        "uncal, IMU block, no drift/boresight": (sim.block, dict(lever_arm_m=lever, imu_shift="block",
                                                                  imu_drift="none", gnss_drift="none",
                                                                  estimate_boresight=False)),
    }
    t1 = table2(sim, "Test 1 (1:2500, flat)", v1)
    cal, unc = t1[("corners4", "calibrated (truth, no POS APs)")], t1[("corners4", "uncalibrated + self-cal")]
    same = t1[("corners4", "calibrated (truth) + self-cal")]
    print(f"  4 corner GCPs, uncalibrated / calibrated with the same model: XY {unc['check_rmse_xy_m'] / same['check_rmse_xy_m']:.2f}, "
          f"Z {unc['check_rmse_z_m'] / same['check_rmse_z_m']:.2f}; uncalibrated / truth-calibrated without POS "
          f"APs: XY {unc['check_rmse_xy_m'] / cal['check_rmse_xy_m']:.2f}, Z {unc['check_rmse_z_m'] / cal['check_rmse_z_m']:.2f}")
    sim2 = simulate_block(TEST2)
    p2 = sim2.params
    pri = dict(gnss_shift_sigma_m=p2.gnss_shift_sigma_m, gnss_drift_sigma_m_s=p2.gnss_drift_sigma_m_s,
               imu_shift_sigma_rad=p2.imu_shift_sigma_deg * DEG, imu_drift_sigma_rad_s=p2.imu_drift_sigma_deg_s * DEG)
    lever2 = tuple(sim2.truth.lever_arm_m)
    v2 = {
        "calibrated (truth, no POS APs)": (sim2.block, dict(pos_mode="calibrated",
                                                            pos_calibration=truth_calibration(sim2))),
        "uncalibrated, weighted POS APs": (sim2.block, dict(lever_arm_m=lever2, **pri)),
        "uncalibrated, free POS APs": (sim2.block, dict(lever_arm_m=lever2)),
    }
    t2 = table2(sim2, "Test 2 (1:32,000, 723 m relief)", v2)
    for plan in ("corners4", "centre1", "none"):
        c, w = t2[(plan, "calibrated (truth, no POS APs)")], t2[(plan, "uncalibrated, weighted POS APs")]
        print(f"  {plan}: height RMSE weighted / calibrated {w['check_rmse_z_m'] / c['check_rmse_z_m']:.2f} "
              f"({w['check_rmse_z_m']:.3f} vs {c['check_rmse_z_m']:.3f} m)")



def main() -> None:
    """Run every benchmark section and print its figures (BLAS single-threaded meanwhile)."""
    with blas_threads(1) as blas:
        print(f"bench_adjustment: BLAS threads set to 1 in {', '.join(blas.libraries) or 'none found'}")
        _main()


def _main() -> None:

    # 1. Test 1 block: converge and all covariances
    sim = simulate_block(TEST1)
    lever = tuple(sim.truth.lever_arm_m)
    opts = AdjustmentOptions(control_plan="corners4", lever_arm_m=lever)
    adjust(sim.block, opts)  # warm-up
    wall, cpu, res = best_of(lambda: adjust(sim.block, opts), 5)
    s = res.summary()
    print(f"\nTest 1 block: {len(sim.block.image_ids)} images, {s['n_points']} points, "
          f"{len(sim.block.observations)} image observations, {s['n_unknowns']} unknowns "
          f"({len(res.global_free_names)} global), redundancy {s['redundancy']}")
    print(f"  converge + all covariances: {wall:.3f} s wall, {cpu:.3f} s CPU (target < 1 s); "
          f"{s['iterations']} iterations, sigma0 {s['sigma0_um']:.2f} um")
    print("  phases (s): " + ", ".join(f"{k} {v:.3f}" for k, v in res.timing_s.items()))
    record("test1_converge_wall_s", wall, "s", "Test 1 block: converge + all covariances (wall, target < 1 s)")
    for e in res.log:
        print(f"    iteration {e['iteration']}: sigma0 {e['sigma0']:.4f}, max correction "
              f"{e['max_correction_sigma']:.2e} sigma ({e['max_d_center_m']:.3g} m, {e['max_d_angle_rad']:.2e} "
              f"rad, points {e['max_d_point_m']:.3g} m)")

    # 2. pycolmap side by side on the same image observations (reprojection only), same start
    C0, A0, X0 = dg_start(sim.block, sim.truth.lever_arm_m)
    blk0 = replace(sim.block, approx_centers_m=C0, approx_angles_rad=A0, approx_points_m=X0)
    ro = AdjustmentOptions(pos_mode="none", gcp_mode="fixed", covariance=False)
    adjust(blk0, ro)
    w_ro, c_ro, r_ro = best_of(lambda: adjust(blk0, ro), 5)
    w_nc, c_nc, _ = best_of(lambda: adjust(sim.block, replace(opts, covariance=False)), 5)
    cm = [pycolmap_bundle(sim.block, C0, A0, X0) for _ in range(3)]
    cw, cc = min(c[0] for c in cm), min(c[1] for c in cm)
    print("\nTest 1, same image observations and start, reprojection only (ours: 5 GCPs fixed as datum; "
          "pycolmap: gauge by two cameras):")
    print(f"  ours     {w_ro:.3f} s wall {c_ro:.3f} s CPU, {r_ro.iterations} iterations, image rms "
          f"{r_ro.sigma0 * r_ro.sigma_ref_um * 1e-3 / 0.01 * np.sqrt(r_ro.redundancy / (2 * len(sim.block.observations))):.3f} px")
    print(f"  pycolmap {cw:.3f} s wall {cc:.3f} s CPU, {cm[0][2]} iterations, image rms {cm[0][4]:.3f} px")
    print(f"  ratio ours / pycolmap: {w_ro / cw:.2f} (wall), {c_ro / cc:.2f} (CPU); full POS-supported model "
          f"without covariances {w_nc:.3f} s = {w_nc / cw:.2f} x pycolmap")
    record("test1_reprojection_vs_pycolmap", w_ro / cw, "x",
           "Test 1 reprojection-only bundle: our wall time / pycolmap's")

    # 3. seed Table 2 on the Test 1 and Test 2 layouts
    seed_table2(sim)

    # 4. scaling to ~2,000 images and ~100,000 points
    t0 = time.perf_counter()
    big = simulate_large_block(LARGE)
    t_sim = time.perf_counter() - t0
    b = big.block
    print(f"\nlarge block: {len(b.image_ids)} images, {len(b.point_ids)} points, {len(b.observations)} image "
          f"observations (simulated in {t_sim:.1f} s)")
    bo = AdjustmentOptions(control_plan="corners4", lever_arm_m=tuple(big.lever_arm_m))
    t0, c0 = time.perf_counter(), time.process_time()
    rb = adjust(b, bo)
    wb, cb_ = time.perf_counter() - t0, time.process_time() - c0
    sb = rb.summary()
    print(f"  converge + all covariances: {wb:.1f} s wall, {cb_:.1f} s CPU; {sb['iterations']} iterations, "
          f"{sb['n_unknowns']} unknowns, sigma0 {sb['sigma0_um']:.2f} um; phases (s): "
          + ", ".join(f"{k} {v:.1f}" for k, v in rb.timing_s.items()))
    print(f"  check RMSE XY {sb['check_rmse_xy_m']:.3f} m, Z {sb['check_rmse_z_m']:.3f} m (expected "
          f"{sb['check_expected_xy_m']:.3f}, {sb['check_expected_z_m']:.3f})")
    record("large_block_wall_s", wb, "s", f"large block ({len(b.image_ids)} images, {len(b.point_ids)} points): "
           "converge + all covariances (wall)")
    C0, A0, X0 = dg_start(b, big.lever_arm_m)
    bb0 = replace(b, approx_centers_m=C0, approx_angles_rad=A0, approx_points_m=X0)
    t0, c0 = time.perf_counter(), time.process_time()
    rr = adjust(bb0, ro)
    wr, cr = time.perf_counter() - t0, time.process_time() - c0
    pw, pc, pit, _, prms = pycolmap_bundle(b, C0, A0, X0)
    print(f"  reprojection only: ours {wr:.1f} s wall {cr:.1f} s CPU ({rr.iterations} iterations); pycolmap "
          f"{pw:.1f} s wall {pc:.1f} s CPU ({pit} iterations, rms {prms:.3f} px); ratio {wr / pw:.2f}")


if __name__ == "__main__":
    main()
