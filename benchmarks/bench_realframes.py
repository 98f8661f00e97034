"""Matching on real frames, side by side with pycolmap in one run (issue 18): the five DBAT SXB JPEGs (8858 x 12996
px, ../shared/data/dbat-sxb) and the 16 ODM Toledo drone frames (2400 x 1800 px, ../shared/data/odm-toledo-dji);
a block whose data is absent is skipped.

Ours: the matching stage of the project written from the data set's documented files (benchmarks/sxb.py,
benchmarks/toledo.py), run through the CLI (`run --until matching`, the default process executor on this
machine's cores); its time is the stage's own (manifest). pycolmap: its default SIFT extraction (images capped at
3200 px) and exhaustive matching with geometric verification on the same files, with as many threads. Precision
after the adjustment: the same block adjusted once with our tie points and once with pycolmap's verified matches
as multi-image tracks (1 px prior, as DBAT's SmartPoints), both with the stage's quality control; compared are
the tie points' a-posteriori sigma per coordinate and, on SXB (DBAT's set-up: 14 control, check points 351 and
410 whose rays are tie observations, no POS), the check-point RMS (DBAT: 0.421 m with its own tie points; only
two points, a coarse figure). Toledo has no ground truth: its tie sigma and whether the adjustment converges.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.bench_matching import pycolmap_tie_points, run_pycolmap
from benchmarks.figures import record
from benchmarks.sxb import DBAT_CHECK_RMS_M, PIXEL_MM, SENSOR_PX, SXB, write_sxb_project

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args: str) -> dict:
    p = subprocess.run([sys.executable, "-m", "pipeline", "--json", *args], cwd=ROOT, capture_output=True, text=True,
                       timeout=3600)
    if p.returncode != 0:
        raise RuntimeError(p.stderr[-2000:])
    return json.loads(p.stdout)


def _adjust(block, is_tie: np.ndarray, options=None, pixel_mm: float = PIXEL_MM) -> dict:
    """The block adjusted with the stage's quality control (default: the SXB project's options, DBAT's set-up,
    no VCE); the tie points' a-posteriori sigma in px, the check RMS, the rays rejected."""
    from adjustment.options import AdjustmentOptions
    from adjustment.quality import adjust_with_quality

    options = options or AdjustmentOptions(angle_convention="omega_phi_kappa", check_rays="tie", vce=False)
    try:
        res = adjust_with_quality(block, options)
    except Exception as e:  # pycolmap's tracks carry gross errors: say so instead of stopping the benchmark
        return {"error": str(e).splitlines()[0][:160], "n_tie_rays": int(is_tie.sum())}
    used = is_tie & (res.quality.groups["image"].status == "used")
    v_px = res.v_image_mm[used] / pixel_mm
    _adjust.last = res
    sigma_tie = float(np.sqrt(np.sum(v_px**2) / np.sum(res.quality.groups["image"].redundancy[used])))
    rms = float(np.sqrt(np.mean(np.sum(np.asarray(res.check_delta_m) ** 2, axis=1)))) if len(res.check_delta_m) \
        else float("nan")
    return {"check_rms_m": rms, "tie_sigma0_px": sigma_tie, "n_tie_rays": int(is_tie.sum()),
            "n_rejected": int((is_tie & ~used).sum())}


def _with_tie_points(block, image, track, xy_mm, sigma_mm: float):
    """The block with its tie points (ids M...) replaced by these tracks (ids C...)."""
    from adjustment.block import ImageObservations

    o = block.observations
    keep = np.array([not block.point_ids[p].startswith("M") for p in o.point_index])
    base_ids = [p for p in block.point_ids if not p.startswith("M")]
    old = {p: k for k, p in enumerate(base_ids)}
    point_ids = base_ids + [f"C{int(t):06d}" for t in range(int(track.max()) + 1)]
    pi = np.concatenate([[old[block.point_ids[p]] for p in o.point_index[keep]], len(base_ids) + track])
    obs = ImageObservations(image_index=np.concatenate([o.image_index[keep], image]).astype(int),
                            point_index=pi.astype(int),
                            xy_film_mm=np.vstack([o.xy_film_mm[keep], xy_mm]),
                            sigma_mm=np.concatenate([o.sigma_mm[keep], np.full(len(image), sigma_mm)]))
    ground = replace(block.ground, point_index=np.array([old[block.point_ids[p]] for p in block.ground.point_index]))
    out = replace(block, point_ids=point_ids, observations=obs, ground=ground, approx_points_m=None)
    return out, np.concatenate([np.zeros(int(keep.sum()), bool), np.ones(len(image), bool)])


PREFILTER_PX = 5.0  # pycolmap's rays further than this from their track's intersection in our adjusted block


def _prefiltered(res, block, is_tie: np.ndarray, pixel_mm: float):
    """pycolmap's tie rays more than PREFILTER_PX from their track's intersection in our adjusted block (res)
    removed, its start our orientations: its tracks chain wrong matches that stop a least-squares adjustment
    (a favour to pycolmap: our solution screens its observations)."""
    from dataclasses import replace

    from adjustment.additional import ap_set
    from adjustment.block import ImageObservations
    from adjustment.intersection import intersect_points
    from adjustment.jacobians import image_model
    from adjustment.rotation import rotation_derivatives, rotation_from_angles

    o = block.observations
    aps = ap_set(res.options.additional_parameters, block.camera.format_mm)
    names = list(res.global_names)
    apv = np.array([res.global_values[names.index(n)] for n in aps.names], float)
    ii, pp = np.asarray(o.image_index, int), np.asarray(o.point_index, int)
    X, _ = intersect_points(ii, pp, o.xy_film_mm, o.sigma_mm, len(block.point_ids), res.centers_m, res.angles_rad,
                            res.convention, block.camera, aps, apv)
    ok = np.all(np.isfinite(X[pp]), axis=1)
    v = np.full(len(ii), np.inf)
    R = rotation_from_angles(*res.angles_rad[ii[ok]].T, conv=res.convention)
    dR = rotation_derivatives(*res.angles_rad[ii[ok]].T, conv=res.convention)
    J = image_model(block.camera, aps, apv, np.zeros(3), res.centers_m[ii[ok]], R, dR, X[pp[ok]])
    v[ok] = np.linalg.norm(J.xy_film_mm - o.xy_film_mm[ok], axis=1) / pixel_mm
    keep = ~is_tie | (v <= PREFILTER_PX)
    rays = np.bincount(pp[keep], minlength=len(block.point_ids))
    keep &= ~is_tie | (rays[pp] >= 2)
    obs = ImageObservations(image_index=ii[keep], point_index=pp[keep], xy_film_mm=o.xy_film_mm[keep],
                            sigma_mm=o.sigma_mm[keep])
    out = replace(block, observations=obs, approx_centers_m=res.centers_m, approx_angles_rad=res.angles_rad,
                  convention=res.convention, meta={})
    return out, is_tie[keep], int((is_tie & ~keep).sum())


def _report(name: str, r: dict) -> str:
    if "error" in r:
        return f"  after the adjustment with {name:>8} tie points: {r['error']}"
    check = f"check RMS {r['check_rms_m']:.3f} m (DBAT {DBAT_CHECK_RMS_M} m), " if np.isfinite(r["check_rms_m"]) else ""
    return (f"  after the adjustment with {name:>8} tie points: {check}tie sigma0 {r['tie_sigma0_px']:.2f} px, "
            f"{r['n_rejected']} of {r['n_tie_rays']} rays rejected")


def _pycolmap(tmp: Path, scans: list[Path], threads: int) -> dict:
    images = tmp / "images"
    images.mkdir()
    for f in scans:
        os.symlink(f.resolve(), images / f.name)
    return run_pycolmap(images, tmp / "colmap.db", threads)


def _side_by_side(tmp: Path, project: Path, threads: int, scans: list[Path], pixel_mm: float, M: np.ndarray,
                  options=None) -> dict:
    """Our matching stage (timed by its manifest) and adjustment against pycolmap's extraction + exhaustive
    matching on the same scans, its tracks adjusted the same way (after _prefiltered)."""
    from pipeline.artifacts.adjusted import read_block

    t0 = time.perf_counter()
    out = _cli("run", str(project), "--until", "matching")
    wall = time.perf_counter() - t0
    work = Path(out["work_dir"])
    ours_s = json.loads((work / "matching" / "manifest.json").read_text())["seconds"]
    m = next(s["summary"] for s in out["stages"] if s["stage"] == "matching")
    _cli("run", str(project), "--until", "adjustment")
    block = read_block(work / "adjustment").block
    is_tie = np.array([block.point_ids[p].startswith("M") for p in block.observations.point_index])
    ours = _adjust(block, is_tie, options, pixel_mm)
    col = _pycolmap(tmp, scans, threads)
    col_s = col["seconds"]["features"] + col["seconds"]["matching"]
    image, track, xy = pycolmap_tie_points(tmp / "colmap.db", list(block.image_ids), [M] * len(block.image_ids))
    b2, tie2 = _with_tie_points(block, image, track, xy, pixel_mm)
    b2, tie2, n_pre = _prefiltered(_adjust.last if "error" not in ours else None, b2, tie2, pixel_mm)
    theirs = _adjust(b2, tie2, options, pixel_mm)
    theirs["n_tie_rays"] += n_pre
    theirs["n_rejected"] = theirs.get("n_rejected", 0) + n_pre
    print(f"  ours (matching stage, {m['n_pairs']} pairs):      {ours_s:7.1f} s  ({wall:.1f} s for the command), "
          f"{m['n_tie_points']} tie points, {ours['n_tie_rays']} rays")
    print(f"  pycolmap (SIFT + exhaustive matching): {col_s:7.1f} s  (features {col['seconds']['features']:.1f}, "
          f"matching {col['seconds']['matching']:.1f}), {int(track.max()) + 1} tracks, {len(image)} rays")
    print(f"  speed: ours {col_s / ours_s:.2f} x pycolmap")
    for name, r in (("ours", ours), ("pycolmap", theirs)):
        print(_report(name, r))
    print(f"  (pycolmap's rays: {n_pre} more than {PREFILTER_PX:g} px from their track's intersection in our "
          f"adjusted block removed before its adjustment, and counted as rejected)")
    return {"ours_s": ours_s, "col_s": col_s, "ours": ours, "theirs": theirs}


def _sxb(tmp: Path, threads: int) -> None:
    project = write_sxb_project(tmp / "sxb")
    w, h = SENSOR_PX
    M = np.array([[PIXEL_MM, 0.0, -0.5 * (w - 1) * PIXEL_MM], [0.0, -PIXEL_MM, 0.5 * (h - 1) * PIXEL_MM]])
    print(f"SXB, 5 JPEG frames of {w} x {h} px, {threads} cores:")
    r = _side_by_side(tmp, project, threads, sorted((project.parent / "scans").glob("*.jpg")), PIXEL_MM, M)
    record("sxb_matching_ours_s", round(r["ours_s"], 1), "s", "SXB matching stage (5 JPEGs, 2 cores)")
    record("sxb_matching_pycolmap_s", round(r["col_s"], 1), "s", "pycolmap SIFT + exhaustive matching, same frames")
    record("sxb_matching_speedup", round(r["col_s"] / r["ours_s"], 2), "x", "pycolmap time / ours on SXB")
    record("sxb_check_rms_ours_m", round(r["ours"]["check_rms_m"], 3), "m", "SXB check RMS, our tie points")
    if "error" not in r["theirs"]:
        record("sxb_check_rms_pycolmap_m", round(r["theirs"]["check_rms_m"], 3), "m", "SXB check RMS, pycolmap's")


def _toledo(tmp: Path, threads: int) -> None:
    from adjustment.options import AdjustmentOptions
    from benchmarks.toledo import PIXEL_UM, SENSOR_PX as TSENSOR, write_toledo_project

    project = write_toledo_project(tmp / "toledo")
    px_mm = PIXEL_UM * TSENSOR[0] / 2400 * 1e-3
    M = np.array([[px_mm, 0.0, -1199.5 * px_mm], [0.0, -px_mm, 899.5 * px_mm]])
    print(f"Toledo, 16 JPEG drone frames of 2400 x 1800 px, EXIF GPS, {threads} cores:")
    r = _side_by_side(tmp, project, threads, sorted((project.parent / "scans").glob("*.JPG")), px_mm, M,
                      AdjustmentOptions(additional_parameters=("radial",)))  # the project's options
    record("toledo_matching_ours_s", round(r["ours_s"], 1), "s", "Toledo matching stage (16 JPEGs, 2 cores)")
    record("toledo_matching_pycolmap_s", round(r["col_s"], 1), "s", "pycolmap SIFT + exhaustive matching, same frames")
    record("toledo_matching_speedup", round(r["col_s"] / r["ours_s"], 2), "x", "pycolmap time / ours on Toledo")
    record("toledo_tie_sigma0_ours_px", round(r["ours"]["tie_sigma0_px"], 3), "px", "Toledo tie sigma0, our tie points")
    if "error" not in r["theirs"]:
        record("toledo_tie_sigma0_pycolmap_px", round(r["theirs"]["tie_sigma0_px"], 3), "px",
               "Toledo tie sigma0, pycolmap's tracks")


def main() -> None:
    from benchmarks.toledo import TOLEDO

    threads = os.cpu_count() or 2
    for name, folder, run in (("SXB", SXB, _sxb), ("Toledo", TOLEDO, _toledo)):
        if not folder.exists():
            print(f"{folder} is absent: the {name} part of the real-frame matching benchmark is skipped")
            continue
        tmp = Path(tempfile.mkdtemp(prefix=f"bench_realframes_{name.lower()}_"))
        try:
            run(tmp, threads)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
