"""Issue 7: what the computation frame costs on a 50 km block. TEST2 (9 x 20 images, 1:32,000, 723 m relief)
placed on the earth at 42 N, 1.2-1.8 deg east of UTM zone 32's central meridian (sample_data/geodetic.py) and
adjusted three ways with the POS-supported bundle adjustment (POS uncalibrated: lever arm known, boresight and
per-strip GNSS/IMU shifts and drifts self-calibrated; no image APs unless the table's title says so):

* flat: the simulated block in its own flat frame, no export;
* topocentric: exported (lat/lon/h, roll/pitch/heading; UTM GCPs with orthometric heights, N = 47.3 m) and
  imported with local_frame = "topocentric" and the geoid declared;
* naive projected: exported in UTM with grid angles, imported with local_frame = "projected", heights as is.

Check-point RMSE (m) against the truth, in the simulator's frame (x east, y north, z up), and against the
surveyed coordinates in the run's own frame (as the adjustment reports it, survey noise included).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from adjustment.options import AdjustmentOptions
from benchmarks.figures import record
from sample_data.block import TEST2, simulate_block
from sample_data.geodetic import EarthPlacement, compare_frames

EARTH_RADIUS_M = 6371e3


def main() -> None:
    """Print the three check-point RMSEs (flat, topocentric, naive projected) for TEST2."""
    sim = simulate_block(TEST2)
    placement = EarthPlacement()
    x0, y0, x1, y1 = sim.extent_m
    short = min(x1 - x0, y1 - y0)
    print(f"TEST2 on the earth: {len(sim.block.image_ids)} images, {(x1 - x0) / 1e3:.1f} x {(y1 - y0) / 1e3:.1f} km,"
          f" origin {placement.lat0_deg} N {placement.lon0_deg} E, {placement.crs}, N = "
          f"{placement.geoid_undulation_m} m; curvature sagitta over the short side "
          f"{short**2 / (8 * EARTH_RADIUS_M):.1f} m")
    lever = tuple(float(v) for v in sim.truth.lever_arm_m)
    configs = (
        ("4 corner GCPs (weighted)", AdjustmentOptions(control_plan="corners4", lever_arm_m=lever)),
        ("all 5 GCPs (weighted)", AdjustmentOptions(control_plan="all", lever_arm_m=lever)),
        # Brown's radial k1 is the earth-curvature term r^3 H / (2 R f^2): it absorbs most of the naive error
        ("4 corner GCPs (fixed) + Brown APs", AdjustmentOptions(control_plan="corners4", gcp_mode="fixed",
                                                               additional_parameters=("brown",), lever_arm_m=lever)),
    )
    for label_c, options in configs:
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as d:
            runs = compare_frames(sim, Path(d), options, placement)
        seconds = time.perf_counter() - t0
        print(f"\n{label_c}, {len(runs['flat'].check_ids)} check points, {seconds:.1f} s for the three runs")
        print(f"{'frame':<18}{'vs truth: x':>12}{'y':>8}{'z':>8}{'xy':>8}{'reported: x':>14}{'y':>8}{'z':>8}"
              f"{'sigma0 um':>11}")
        for name, label in (("flat", "flat"), ("topocentric", "topocentric"), ("projected", "naive projected")):
            r = runs[name]
            s = r.summary
            print(f"{label:<18}{r.rmse_m[0]:12.3f}{r.rmse_m[1]:8.3f}{r.rmse_m[2]:8.3f}{r.rmse_xy_m:8.3f}"
                  f"{s['check_rmse_x_m']:14.3f}{s['check_rmse_y_m']:8.3f}{s['check_rmse_z_m']:8.3f}"
                  f"{s['sigma0_um']:11.2f}")
        ratio = runs["projected"].rmse_m[2] / runs["flat"].rmse_m[2]
        record(f"naive_over_flat_height_{label_c.split(' ')[0]}_{'brown' if 'Brown' in label_c else 'plain'}", ratio,
               "x", f"TEST2 on the earth, {label_c}: height RMSE naive map plane / flat truth")
        print(f"naive / flat height RMSE: {ratio:.1f}; topocentric / flat: "
              f"{runs['topocentric'].rmse_m[2] / runs['flat'].rmse_m[2]:.4f}")


if __name__ == "__main__":
    main()
