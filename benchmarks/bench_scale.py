"""Archive-scale blocks (issue 20): the POS-supported adjustment of simulated blocks of 500, 2,000 and 10,000
images (10 x 50, 40 x 50 and 100 x 100 strips x images, 14 tie points along a footprint side: ~500,000 points at
10,000 images; POS with per-strip GNSS and IMU shift + drift, 5 GCPs), each converged with the sigmas of every
orientation and point (the banded selected inverse of the reduced system; no dense covariance), in a process of
its own so that its peak memory is its own. Prints time, peak memory and the growth exponent fitted to the three
sizes (time ~ n_images^k). Targets on 2 cores: 10,000 images under 5 minutes and 12 GB, k <= 1.3.

Also the matching side of 1,000 simulated images: pair selection from the POS footprints and track building from
the pairs' matches (observations only), timed at 250 / 500 / 1,000 images for their growth (best of three).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np

from benchmarks.figures import record

SIZES = ((10, 50), (40, 50), (100, 100))  # (strips, images per strip)


def one(n_strips: int, per_strip: int) -> dict:
    """Simulate and adjust one block in this process; its figures."""
    from adjustment.bundle import AdjustmentOptions, adjust
    from adjustment.threads import blas_threads
    from benchmarks.bench_adjustment import simulate_large_block
    from benchmarks.memory import peak_rss_mb
    from sample_data.block import BlockParams

    p = BlockParams(seed=3, n_strips=n_strips, images_per_strip=per_strip, points_per_footprint=14, n_check=100)
    t0 = time.perf_counter()
    big = simulate_large_block(p)
    t_sim = time.perf_counter() - t0
    b = big.block
    opts = AdjustmentOptions(control_plan="corners4", lever_arm_m=tuple(big.lever_arm_m))
    with blas_threads(1):
        t0, c0 = time.perf_counter(), time.process_time()
        r = adjust(b, opts)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    s = r.summary()
    sig_eo = np.asarray(r.sigma_centers_m, float)
    sig_pt = np.asarray(r.sigma_points_m, float)[r.point_status == "tie"]
    return {"n_images": len(b.image_ids), "n_points": len(b.point_ids), "n_observations": len(b.observations),
            "n_unknowns": s["n_unknowns"], "simulate_s": t_sim, "adjust_wall_s": wall, "adjust_cpu_s": cpu,
            "iterations": s["iterations"], "converged": s["converged"], "sigma0_um": s["sigma0_um"],
            "orientation_sigmas": bool(np.all(np.isfinite(sig_eo)) and np.all(sig_eo > 0)),
            "point_sigmas": bool(np.all(np.isfinite(sig_pt)) and np.all(sig_pt > 0)),
            "median_sigma_xy_m": float(np.median(np.hypot(sig_pt[:, 0], sig_pt[:, 1]))),
            "phases_s": {k: float(v) for k, v in r.timing_s.items()}, "peak_rss_mb": peak_rss_mb()}


def fit_exponent(n, t) -> float:
    """k of t = c n^k, least squares in log-log."""
    return float(np.polyfit(np.log(np.asarray(n, float)), np.log(np.asarray(t, float)), 1)[0])


def matching_growth(sizes=(250, 500, 1000)) -> list[dict]:
    """Pair selection (POS footprints) and track building of simulated blocks of 50-image strips (1:10,000 on
    230 mm film, 60 % / 32 % overlap): each image's features are the ground points of a 100 m grid inside its
    footprint, each pair matches the points both see; (images, pairs, tracks, seconds) per size."""
    from types import SimpleNamespace

    from matching.pairs import overlapping_pairs
    from matching.tracks import build_tracks

    out = []
    base, spacing, side, cell = 920.0, 1564.0, 2300.0, 100.0
    for n in sizes:
        per = 50
        strips = n // per
        cx = np.tile(np.arange(per) * base, strips)
        cy = np.repeat(np.arange(strips) * spacing, per)
        half = 0.5 * side
        quads = np.stack([np.column_stack([cx - half, cy - half]), np.column_stack([cx + half, cy - half]),
                          np.column_stack([cx + half, cy + half]), np.column_stack([cx - half, cy + half])], axis=1)
        t_pairs = np.inf  # the best of three: sub-second figures, other work on the machine adds noise
        for _ in range(3):
            t0 = time.perf_counter()
            pairs, _, _ = overlapping_pairs(quads, min_overlap=0.1)
            t_pairs = min(t_pairs, time.perf_counter() - t0)
        gx = np.arange(cx.min() - half, cx.max() + half, cell)
        gy = np.arange(cy.min() - half, cy.max() + half, cell)
        seen = []  # per image: the grid point ids inside its footprint, sorted (= its feature order)
        for i in range(n):
            ix = np.flatnonzero(np.abs(gx - cx[i]) < half)
            iy = np.flatnonzero(np.abs(gy - cy[i]) < half)
            seen.append((iy[:, None] * gx.size + ix[None, :]).ravel())
        matches = []
        for i, j in pairs:
            common, ia, ib = np.intersect1d(seen[i], seen[j], return_indices=True)
            matches.append(SimpleNamespace(image_a=int(i), image_b=int(j), idx_a=ia, idx_b=ib, score=1.0))
        t_tracks = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            tracks = build_tracks([len(f) for f in seen], matches)
            t_tracks = min(t_tracks, time.perf_counter() - t0)
        n_tracks = tracks.n_tracks
        out.append({"n_images": n, "n_pairs": len(pairs), "n_tracks": n_tracks, "pairs_s": t_pairs,
                    "tracks_s": t_tracks})
    return out


def main() -> None:
    rows = []
    for strips, per in SIZES:
        p = subprocess.run([sys.executable, "-m", "benchmarks.bench_scale", "--one", str(strips), str(per)],
                           capture_output=True, text=True, env={"OPENBLAS_NUM_THREADS": "1", **__import__("os").environ})
        if p.returncode != 0:
            print(p.stderr[-3000:])
            raise SystemExit(f"the {strips} x {per} block failed")
        r = json.loads(p.stdout.strip().splitlines()[-1])
        rows.append(r)
        print(f"{r['n_images']:>6} images {r['n_points']:>8} points {r['n_observations']:>9} observations: adjusted "
              f"with sigmas in {r['adjust_wall_s']:.1f} s wall ({r['adjust_cpu_s']:.1f} s CPU, {r['iterations']} "
              f"iterations, converged {r['converged']}, sigma0 {r['sigma0_um']:.2f} um), simulated in "
              f"{r['simulate_s']:.1f} s, peak memory {r['peak_rss_mb'] / 1024:.2f} GB; sigmas of every orientation "
              f"{r['orientation_sigmas']} and point {r['point_sigmas']}; phases (s): "
              + ", ".join(f"{k} {v:.1f}" for k, v in r["phases_s"].items()), flush=True)
        record(f"scale_{r['n_images']}_wall_s", r["adjust_wall_s"], "s",
               f"{r['n_images']} images, {r['n_points']} points: converged with every sigma (wall)")
        record(f"scale_{r['n_images']}_peak_gb", r["peak_rss_mb"] / 1024, "GB",
               f"{r['n_images']} images: peak memory of the process")
    k = fit_exponent([r["n_images"] for r in rows], [r["adjust_wall_s"] for r in rows])
    print(f"growth: time ~ n_images^{k:.2f} (500 / 2,000 / 10,000 images); target <= 1.3")
    record("scale_exponent", k, "", "adjustment time ~ n_images^k over 500 / 2,000 / 10,000 images")
    big = rows[-1]
    print(f"10,000-image target (< 300 s, < 12 GB): {big['adjust_wall_s']:.0f} s, "
          f"{big['peak_rss_mb'] / 1024:.1f} GB: {'met' if big['adjust_wall_s'] < 300 and big['peak_rss_mb'] < 12 * 1024 else 'NOT met'}")
    try:
        m = matching_growth()
    except ImportError as e:  # the matching modules' API names (see the docstring)
        print(f"matching growth not measured: {e}")
        return
    for r in m:
        print(f"matching {r['n_images']:>5} images: {r['n_pairs']} pairs in {r['pairs_s']:.2f} s, {r['n_tracks']} "
              f"tracks in {r['tracks_s']:.2f} s")
    kp = fit_exponent([r["n_images"] for r in m], [max(r["pairs_s"], 1e-4) for r in m])
    kt = fit_exponent([r["n_images"] for r in m], [max(r["tracks_s"], 1e-4) for r in m])
    print(f"growth: pair selection ~ n^{kp:.2f}, track building ~ n^{kt:.2f}")
    record("matching_pairs_exponent", kp, "", "pair selection time ~ n_images^k (250 / 500 / 1,000 images)")
    record("matching_tracks_exponent", kt, "", "track building time ~ n_images^k (250 / 500 / 1,000 images)")


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--one":
        print(json.dumps(one(int(sys.argv[2]), int(sys.argv[3]))))
    else:
        main()
