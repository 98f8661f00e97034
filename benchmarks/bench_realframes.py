"""Matching on real frames, side by side with pycolmap (issue 18): the five DBAT SXB JPEGs (8858 x 12996 px,
../shared/data/dbat-sxb), skipped when the data is absent.

Ours: the matching stage of the SXB project written from the data set's documented files (benchmarks/sxb.py),
run through the CLI (`run --until matching`, the default process executor on this machine's cores); its time
is the stage's own (manifest). pycolmap: its default SIFT extraction (images capped at 3200 px) and exhaustive
matching with geometric verification on the same five files, with as many threads. Precision after the
adjustment: the same block (DBAT's set-up: 14 control, check points 351 and 410 whose rays are tie observations,
no POS; the stage's quality control) adjusted once with our tie points and once with pycolmap's verified matches
as multi-image tracks (1 px prior, as DBAT's SmartPoints); compared are the check-point RMS (DBAT: 0.421 m with
its own tie points; only two points, a coarse figure) and the tie points' a-posteriori sigma per coordinate.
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


def _adjust(block, is_tie: np.ndarray) -> dict:
    """The SXB block adjusted with the stage's options of the project (DBAT's set-up, QC, no VCE)."""
    from adjustment.options import AdjustmentOptions
    from adjustment.quality import adjust_with_quality

    res = adjust_with_quality(block, AdjustmentOptions(angle_convention="omega_phi_kappa", check_rays="tie",
                                                       vce=False))
    used = is_tie & (res.quality.groups["image"].status == "used")
    v_px = res.v_image_mm[used] / PIXEL_MM
    sigma_tie = float(np.sqrt(np.sum(v_px**2) / np.sum(res.quality.groups["image"].redundancy[used])))
    rms = float(np.sqrt(np.mean(np.sum(np.asarray(res.check_delta_m) ** 2, axis=1))))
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


def main() -> None:
    if not SXB.exists():
        print(f"{SXB} is absent: the real-frame matching benchmark is skipped")
        return
    from pipeline.artifacts.adjusted import read_block

    tmp = Path(tempfile.mkdtemp(prefix="bench_realframes_"))
    try:
        project = write_sxb_project(tmp / "sxb")
        t0 = time.perf_counter()
        out = _cli("run", str(project), "--until", "matching")
        wall = time.perf_counter() - t0
        work = Path(out["work_dir"])
        ours_s = json.loads((work / "matching" / "manifest.json").read_text())["seconds"]
        m = next(s["summary"] for s in out["stages"] if s["stage"] == "matching")
        _cli("run", str(project), "--until", "adjustment")
        block = read_block(work / "adjustment").block
        is_tie = np.array([block.point_ids[p].startswith("M") for p in block.observations.point_index])
        ours = _adjust(block, is_tie)

        images = tmp / "images"
        images.mkdir()
        for f in sorted((project.parent / "scans").glob("*.jpg")):
            os.symlink(f.resolve(), images / f.name)
        threads = os.cpu_count() or 2
        col = run_pycolmap(images, tmp / "colmap.db", threads)
        col_s = col["seconds"]["features"] + col["seconds"]["matching"]
        w, h = SENSOR_PX
        M = np.array([[PIXEL_MM, 0.0, -0.5 * (w - 1) * PIXEL_MM], [0.0, -PIXEL_MM, 0.5 * (h - 1) * PIXEL_MM]])
        image, track, xy = pycolmap_tie_points(tmp / "colmap.db", list(block.image_ids), [M] * len(block.image_ids))
        theirs = _adjust(*_with_tie_points(block, image, track, xy, PIXEL_MM))

        print(f"SXB, 5 JPEG frames of {w} x {h} px, {threads} cores:")
        print(f"  ours (matching stage, {m['n_pairs']} pairs):      {ours_s:7.1f} s  ({wall:.1f} s for the command), "
              f"{m['n_tie_points']} tie points, {ours['n_tie_rays']} rays")
        print(f"  pycolmap (SIFT + exhaustive matching): {col_s:7.1f} s  (features {col['seconds']['features']:.1f}, "
              f"matching {col['seconds']['matching']:.1f}), {int(track.max()) + 1} tracks, {len(image)} rays")
        print(f"  speed: ours {col_s / ours_s:.2f} x pycolmap")
        for name, r in (("ours", ours), ("pycolmap", theirs)):
            print(f"  after the adjustment with {name:>8} tie points: check RMS {r['check_rms_m']:.3f} m (DBAT "
                  f"{DBAT_CHECK_RMS_M} m), tie sigma0 {r['tie_sigma0_px']:.2f} px, {r['n_rejected']} of "
                  f"{r['n_tie_rays']} rays rejected")
        record("sxb_matching_ours_s", round(ours_s, 1), "s", "SXB matching stage (5 JPEGs, 2 cores)")
        record("sxb_matching_pycolmap_s", round(col_s, 1), "s", "pycolmap SIFT + exhaustive matching, same frames")
        record("sxb_matching_speedup", round(col_s / ours_s, 2), "x", "pycolmap time / ours on SXB")
        record("sxb_check_rms_ours_m", round(ours["check_rms_m"], 3), "m", "SXB check RMS, our tie points")
        record("sxb_check_rms_pycolmap_m", round(theirs["check_rms_m"], 3), "m", "SXB check RMS, pycolmap's")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
