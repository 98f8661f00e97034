"""The sample block end to end through the CLI, as `make run` runs it: every registered stage writes a
manifest, a second run reuses every stage, and the results agree with the simulator's truth."""

from __future__ import annotations

import csv
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import pipeline_cli

ROOT = Path(__file__).resolve().parents[1]


def _rows(path):
    with open(path, newline="") as f:
        return [r for r in csv.reader(f) if r and not r[0].startswith("#")]


def _tie_point_figures(work: Path, pixel_mm: float, label: str) -> tuple[float, float, float]:
    """Share of the tie-point and of all image observations rejected by the adjustment, and the a-posteriori
    sigma of a tie-point coordinate (scan px) over the used ones: sqrt(sum v^2 / sum r)."""
    tie_obs = {(r[0], r[1]) for r in _rows(work / "matching" / "tie_points.csv")[1:]}
    rel = [r for r in _rows(work / "adjustment" / "reliability.csv")[1:] if r[0] == "image"]
    image_obs = {(r[2], r[3]) for r in rel}
    rejected_image = {(r[2], r[3]) for r in _rows(work / "adjustment" / "rejected.csv")[1:] if r[0] == "image"}
    share_tie = len(rejected_image & tie_obs) / len(tie_obs)
    share_image = len(rejected_image) / len(image_obs)
    used = [r for r in rel if (r[2], r[3]) in tie_obs and r[5] == "used"]
    vr = np.array([[float(r[6]), float(r[8])] for r in used])
    vr = vr[np.all(np.isfinite(vr), axis=1)]
    sigma0_tie_px = float(np.sqrt(np.sum(vr[:, 0] ** 2) / np.sum(vr[:, 1]))) / (pixel_mm * 1e3)
    rays = np.bincount(np.unique([int(p[1:]) for p, _ in tie_obs], return_inverse=True)[1])
    print(f"\n{label}: {len(rays)} tie points, {np.mean(rays >= 3):.1%} with >= 3 rays; rejected {share_tie:.2%} of "
          f"{len(tie_obs)} tie-point and {share_image:.2%} of {len(image_obs)} image observations; tie-point "
          f"sigma0 {sigma0_tie_px:.3f} scan px")
    return share_tie, share_image, sigma0_tie_px


@pytest.mark.slow
def test_sample_runs_then_reuses_everything(sample_project):
    first = json.loads(pipeline_cli("--json", "run", str(sample_project)).stdout)
    names = [s["stage"] for s in first["stages"]]
    assert names[0] == "import" and names[-1] == "report" and "adjustment" in names
    work = Path(first["work_dir"])
    for n in names:
        assert (work / n / "manifest.json").is_file(), n
    second = json.loads(pipeline_cli("--json", "run", str(sample_project)).stdout)
    assert [s["ran"] for s in second["stages"]] == [False] * len(names)
    status = pipeline_cli("status", str(sample_project)).stdout
    assert all(line.split()[1] == "fresh" for line in status.strip().splitlines()), status

    # inner orientation recovers the simulated scan geometry: fiducial RMS below half a pixel on every scan
    io = first["stages"][names.index("inner_orientation")]["summary"]
    assert io["n_failed"] == 0, io["failed"]
    truth = {r[0]: r for r in _rows(sample_project.parent / "truth" / "truth_scans.csv")[1:]}
    header = _rows(sample_project.parent / "truth" / "truth_scans.csv")[0]
    transforms = json.loads((work / "inner_orientation" / "transforms.json").read_text())
    from pipeline.artifacts.inner import io_from_json
    worst = 0.0
    for image, t in transforms.items():
        row = dict(zip(header, truth[image]))
        a = {k: float(row[k]) for k in ("x0_mm", "x_col_mm", "x_row_mm", "y0_mm", "y_col_mm", "y_row_mm")}
        io = io_from_json(t)
        cr = np.array([[500.0, 400.0], [2500.0, 2600.0], [1500.0, 1500.0]])
        xy_true = np.column_stack([a["x0_mm"] + a["x_col_mm"] * cr[:, 0] + a["x_row_mm"] * cr[:, 1],
                                   a["y0_mm"] + a["y_col_mm"] * cr[:, 0] + a["y_row_mm"] * cr[:, 1]])
        worst = max(worst, float(np.abs(io.film_from_pixel(cr) - xy_true).max()))
    pixel_mm = float(json.loads((sample_project.parent / "truth" / "truth.json").read_text())
                     ["scan_params"]["pixel_um"]) * 1e-3
    assert worst < 0.2 * pixel_mm, worst

    # the adjustment uses the matched tie points and the GCP / check-point measurements of the scans
    adj = first["stages"][names.index("adjustment")]["summary"]
    assert adj["n_check"] == 12 and adj["n_control"] == 5
    assert adj["observations"]["scan_pixel_measurements"] > 0 and adj["observations"]["matched_tie_points"] > 1000
    # tie-point residuals after the adjustment (blunders rejected) are a fraction of a scan pixel (issue 6)
    rejected = {(r[2], r[3]) for r in _rows(work / "adjustment" / "rejected.csv")[1:]}
    res = [r for r in _rows(work / "adjustment" / "residuals.csv")[1:]
           if r[0].startswith("M") and (r[0], r[1]) not in rejected]
    v = np.array([[float(r[2]), float(r[3])] for r in res])
    v = v[np.all(np.isfinite(v), axis=1)]
    assert np.sqrt(np.mean(v ** 2)) < 0.3 * pixel_mm * 1e3
    # issue 6: the adjustment rejects at most 0.5% of the matched tie-point observations (and of all image
    # observations, the manual GCP measurements included) as blunders, and the a-posteriori sigma of a tie-point
    # coordinate, sqrt(sum v^2 / sum r) over the used ones, is at most 0.3 scan px
    share_tie, share_image, sigma0_tie_px = _tie_point_figures(work, pixel_mm, "sample")
    assert share_tie <= 0.005, f"{share_tie:.2%} of the tie-point observations rejected"
    assert share_image <= 0.005, f"{share_image:.2%} of the image observations rejected"
    assert sigma0_tie_px <= 0.3, sigma0_tie_px
    # check points as accurate as the adjustment says they should be (survey noise included)
    assert adj["check_rmse_xy_m"] < 1.3 * adj["check_expected_xy_m"]
    assert adj["check_rmse_z_m"] < 1.3 * adj["check_expected_z_m"]


@pytest.mark.slow
def test_sample_matching_at_the_measured_resolution(sample_project, tmp_path):
    """[matching] lsm_resolution = "measured" on the sample's first strip (7 scans, copies): each scan's effective
    pixel is measured (the renders are blurred to ~1.9 px), the LSM sizes are scaled by the block's median, and
    the tie points come out more precise after the adjustment than with the nominal film sizes on the same scans
    (measured here: tie-point sigma0 0.024 -> 0.015 scan px, 0 -> 0.35 % rejected; on the whole sample 0.028 ->
    0.019 and matching 26 -> 40 s: the default stays nominal). One strip, not the 21 scans: two matchings of 7
    scans cost half of one more matching of 21."""
    from test_inner_orientation_stage import _copy_sample

    pixel_mm = float(json.loads((sample_project.parent / "truth" / "truth.json").read_text())
                     ["scan_params"]["pixel_um"]) * 1e-3
    figures = {}
    for mode in ("nominal", "measured"):
        project = _copy_sample(sample_project, tmp_path / mode)
        project.write_text(project.read_text() + f'\n[matching]\nlsm_resolution = "{mode}"\n')
        pipeline_cli("-q", "run", "--until", "adjustment", str(project))
        work = project.parent / "work"
        figures[mode] = _tie_point_figures(work, pixel_mm, f"sample strip 1, lsm_resolution {mode}")
    lsm = json.loads((work / "matching" / "summary.json").read_text())["lsm"]
    factors = np.array(list(lsm["effective_pixel_px"].values()))
    assert lsm["resolution"] == "measured" and len(factors) == 7
    assert np.all((factors > 1.5) & (factors < 2.5)), factors
    median = lsm["median_effective_pixel_px"]
    assert median == pytest.approx(float(np.sort(factors)[len(factors) // 2]), abs=1e-3)
    assert lsm["half_window_px"] == round(10 * median) and lsm["prefilter_sigma_px"] == round(0.7 * median, 2)
    share_m, _, sigma_m = figures["measured"]
    sigma_n = figures["nominal"][2]
    assert sigma_m < 0.8 * sigma_n, (sigma_m, sigma_n)
    assert share_m <= 0.01
    adj = json.loads((work / "adjustment" / "summary.json").read_text())
    assert adj["check_rmse_xy_m"] < 1.3 * adj["check_expected_xy_m"]
    assert adj["check_rmse_z_m"] < 1.3 * adj["check_expected_z_m"]


@pytest.mark.slow
def test_sample_products(sample_project):
    """DG stereo models show the POS errors as y-parallax, the adjusted ones are at noise level; the mosaic
    is a Cloud-Optimized GeoTIFF in the project CRS."""
    import rasterio

    first = json.loads(pipeline_cli("--json", "run", str(sample_project)).stdout)
    work = Path(first["work_dir"])
    dg_summary = json.loads((work / "dg" / "summary.json").read_text())
    dg = dg_summary["comparison"]["orientations"]
    # the dg stage's models use the block the adjustment adjusted: every image observation it kept, the
    # matched tie points included (counted here from the matching's and the adjustment's own tables)
    tie_obs = {(r[0], r[1]) for r in _rows(work / "matching" / "tie_points.csv")[1:]}
    all_obs = {(r[0], r[1]) for r in _rows(work / "adjustment" / "residuals.csv")[1:]}
    rejected = {(r[2], r[3]) for r in _rows(work / "adjustment" / "rejected.csv")[1:] if r[0] == "image"}
    assert tie_obs <= all_obs
    kept = all_obs - rejected
    gcp_ids = {r[0] for r in _rows(work / "import" / "gcps.csv")[1:]}
    assert dg_summary["block"]["n_observations"] == len(kept)
    assert dg_summary["block"]["n_tie_points"] == len({p for p, _ in kept if p not in gcp_ids})
    assert dg_summary["block"]["n_tie_points"] > 500
    # the adjusted y-parallax comes from those tie points: thousands of point-in-model measurements, and a
    # small fraction of the 80 um scan pixel; DG models without calibration show the POS errors as ten
    # times more
    assert dg["adjusted"]["n_y_parallax"] > 1000
    assert dg["adjusted"]["y_parallax_rms_um"] < 0.1 * 80.0
    assert dg["dg_uncalibrated"]["y_parallax_rms_um"] > 10 * dg["adjusted"]["y_parallax_rms_um"]
    assert dg["dg_calibrated"]["y_parallax_rms_um"] < dg["dg_uncalibrated"]["y_parallax_rms_um"]
    assert dg["adjusted"]["check_points"]["rmse_xy_m"] < dg["dg_uncalibrated"]["check_points"]["rmse_xy_m"]
    pairs = sorted((work / "dg" / "epipolar").glob("*.json"))
    assert len(pairs) == json.loads((work / "dg" / "summary.json").read_text())["n_models"]
    with rasterio.open(work / "orthophoto" / "mosaic.tif") as ds:
        assert ds.crs.to_epsg() == 32632 and ds.overviews(1) and ds.profile["tiled"] and ds.nodata == 0
        a = ds.read(1, out_shape=(ds.height // 8, ds.width // 8))
        assert (a > 0).mean() > 0.8  # the block is covered
    # the report shows the mosaic and the DSM, and lists the product files by name only
    report = (work / "report" / "report.html").read_text()
    assert "Mosaic (mosaic.tif), decimated" in report and "Surface (dsm.tif), decimated" in report
    assert re.search(r"[0-9.]+ % of the cells matched, the other [0-9.]+ % filled", report)  # surface = "dense"
    listed = re.search(r"cells of [0-9.]+ m \(([^)]*)\)", report).group(1)
    assert all(part.strip().endswith(".tif") or "per-image" in part for part in listed.split(",")), listed


# ------------------------------------------------------------------------------------------ relocation
# (here, beside the other sample tests: the same test worker reuses the rendered sample and its run)


def test_a_project_moved_with_its_work_folder_stays_fresh_and_reads_its_own_scans(sample_project, tmp_path):
    """No absolute path in the import's tables: the sample (scans, project, work folder) moved elsewhere is
    fresh, and its stages read the moved scans (the originals deleted)."""
    import json
    import shutil

    out = json.loads(pipeline_cli("--json", "run", str(sample_project)).stdout)
    work = Path(out["work_dir"])
    root = sample_project.parent.parent  # holds sample/ and work/
    assert work == root / "work"
    dest = tmp_path / "moved"
    shutil.copytree(root, dest, symlinks=True)
    for p in (dest / "work").rglob("*.csv"):
        assert str(root) not in p.read_text(), p
    moved = dest / sample_project.relative_to(root)
    from pipeline.project import load_project
    from pipeline.runner import Runner
    from pipeline.stages import registered, stage_configs

    runner = Runner(load_project(moved, stage_configs()), registered(), quiet=True)
    states = runner.status()
    assert all(s.state == "fresh" for s in states), {s.name: s.reasons for s in states}
    from pipeline.artifacts.imported import load_normalized

    norm = load_normalized(runner.project.stage_dir("import"), runner.project.path.parent)
    scans = [r["scan"] for r in norm.images if r["scan"]]
    assert scans and all(s.startswith(str(dest)) and Path(s).is_file() for s in scans)
    # a stage rerun in the moved project reads the moved scans
    assert runner.run(only="inner_orientation", force=True)[0]["ran"]


def test_a_new_gcp_measurement_reruns_the_import_and_the_adjustment_not_the_matching(sample_project, tmp_path):
    """Cache keys per input (issue 18): the matching and the inner orientation read the scans, the camera and
    the POS of the import, not its image measurements, so a GCP measurement added to a finished project reruns
    the import and the adjustment onwards only."""
    import json
    import shutil

    from pipeline.project import load_project
    from pipeline.runner import Runner
    from pipeline.stages import registered, stage_configs

    json.loads(pipeline_cli("--json", "run", str(sample_project)).stdout)
    root = sample_project.parent.parent
    dest = tmp_path / "added"
    shutil.copytree(root, dest, symlinks=True)
    project = dest / sample_project.relative_to(root)
    table = project.parent / "gcp_image_px.csv"
    lines = table.read_text().splitlines(keepends=True)
    first = next(i for i, ln in enumerate(lines) if not ln.startswith("#")) + 1
    measurement = lines.pop(first)  # the project as if this measurement had never been made
    table.write_text("".join(lines))
    runner = Runner(load_project(project, stage_configs()), registered(), quiet=True)
    ran = {r["stage"]: r["ran"] for r in runner.run(until="adjustment")}
    assert ran == {"import": True, "inner_orientation": False, "matching": False, "adjustment": True}, ran
    lines.insert(first, measurement)  # now the user adds it
    table.write_text("".join(lines))
    ran = {r["stage"]: r["ran"] for r in runner.run(until="adjustment")}
    assert ran == {"import": True, "inner_orientation": False, "matching": False, "adjustment": True}, ran
    # and the adjustment's outputs are again those the dg, orthophoto and report were made from: all fresh
    states = {s.name: s.state for s in runner.status()}
    assert set(states.values()) == {"fresh"}, states


def test_the_colmap_export_lies_on_the_scans_pixel_grid(sample_project):
    """Issue 18: the COLMAP model goes with the real scans: one camera per scan of the scan's size, keypoints at
    the scan pixels measured (COLMAP's first pixel centre is 0.5), only accepted observations; the reprojection
    errors are the adjustment's plus the scans' shear, which COLMAP has no parameter for (scan_cameras.csv)."""
    import pycolmap

    out = json.loads(pipeline_cli("--json", "run", str(sample_project)).stdout)
    work = Path(out["work_dir"])
    pipeline_cli("-q", "export", str(sample_project), "--format", "colmap")
    folder = work / "exports" / "colmap"
    rec = pycolmap.Reconstruction(str(folder))
    table = _rows(work / "import" / "images.csv")
    w, h = table[0].index("width_px"), table[0].index("height_px")
    sizes = {r[0]: (int(r[w]), int(r[h])) for r in table[1:]}
    scan_cams = {r[0]: float(r[2]) for r in _rows(folder / "scan_cameras.csv")[1:]}
    assert len(scan_cams) >= len(sizes) - 1  # the sample's mirrored scan stays on the film grid
    rejected = {(r[2], r[3]) for r in _rows(work / "adjustment" / "rejected.csv")[1:] if r[0] == "image"}
    ours: dict[str, list[float]] = {}
    for r in _rows(work / "adjustment" / "residuals.csv")[1:]:
        v2 = (float(r[2]) ** 2 + float(r[3]) ** 2) / 80.0**2
        if (r[0], r[1]) not in rejected and np.isfinite(v2):
            ours.setdefault(r[1], []).append(v2)
    measured = {}
    for r in _rows(sample_project.parent / "gcp_image_px.csv")[1:]:
        measured.setdefault(r[1], []).append((float(r[2]), float(r[3])))
    for im in rec.images.values():
        if im.name not in scan_cams:
            continue
        cam = rec.cameras[im.camera_id]
        assert (cam.width, cam.height) == sizes[im.name]
        kp = np.array([p.xy for p in im.points2D])
        for col, row in measured.get(im.name, []):
            assert np.min(np.linalg.norm(kp - (col + 0.5, row + 0.5), axis=1)) < 1e-6
        e = [np.linalg.norm(cam.img_from_cam(im.cam_from_world() * rec.points3D[p.point3D_id].xyz) - p.xy)
             for p in im.points2D if p.has_point3D()]
        v = ours[im.name]
        # COLMAP's reprojection errors are our residuals (scan pixels of 80 um) and the shear's effect; a wrong
        # pixel grid would add pixels (measured: within 0.016 px = 1.3 um of ours plus the shear)
        rms_c, rms_o = np.sqrt(np.mean(np.square(e))), np.sqrt(np.mean(v))
        assert 0.5 * rms_o < rms_c < rms_o + scan_cams[im.name] + 0.02, (im.name, rms_c, rms_o)


def _orientations(path: Path) -> dict[str, dict[str, float]]:
    rows = _rows(path)
    return {r[0]: dict(zip(rows[0][1:], map(float, r[1:]))) for r in rows[1:]}


@pytest.mark.slow
def test_a_colmap_model_of_the_scans_imports_and_adjusts_to_the_same_orientations(sample_project, tmp_path):
    """Issue 19: a COLMAP model written by pycolmap (binary, from the export) imported into the sample project
    (`import-block colmap --project`): its keypoints go through the scans' inner orientation (turned, rotated
    and mirrored scans), and the film-mm project adjusts to the orientations of the project's own adjustment
    within their sigmas. The model has no LSM sigmas: one sigma for every tie point changes the weights, so
    the two solutions differ by a fraction of a sigma, not by nothing."""
    import shutil

    import pycolmap

    out = json.loads(pipeline_cli("--json", "run", str(sample_project), "--until", "adjustment").stdout)
    work = Path(out["work_dir"])
    text = tmp_path / "text"
    pipeline_cli("-q", "export", str(sample_project), "--format", "colmap", "--out", str(text))
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    pycolmap.Reconstruction(str(text)).write_binary(str(model))  # images.bin, cameras.bin, points3D.bin
    shutil.copy(text / "id_map.csv", model)  # our point ids: GCP rays of the model stay GCP rays
    assert (model / "images.bin").is_file()
    summary = json.loads(pipeline_cli("--json", "import-block", "colmap", str(model), "--project", str(sample_project),
                                      "--out", str(tmp_path / "imported"), "--sigma-px", "0.3").stdout)
    assert summary["n_images"] == 21 and summary["n_observations"] > 2000
    project = tmp_path / "imported" / "project.toml"
    assert "scans" not in project.read_text()
    again = json.loads(pipeline_cli("--json", "run", str(project), "--until", "adjustment").stdout)
    ran = {r["stage"]: r for r in again["stages"]}
    assert "matching" not in ran or ran["matching"]["summary"].get("n_tie_points", 0) == 0
    a = _orientations(work / "adjustment" / "orientations.csv")
    b = _orientations(Path(again["work_dir"]) / "adjustment" / "orientations.csv")
    assert set(a) == set(b)
    ratios = []
    for im in a:
        for k in ("x_m", "y_m", "z_m", "phi_deg", "omega_deg", "kappa_deg"):
            ratios.append(abs(a[im][k] - b[im][k]) / a[im][f"sigma_{k}"])
    ratios = np.array(ratios)
    print(f"\nCOLMAP import vs own adjustment: |d| / sigma median {np.median(ratios):.2f}, 90 % "
          f"{np.quantile(ratios, 0.9):.2f}, max {ratios.max():.2f} over {len(ratios)} elements")
    assert np.median(ratios) < 0.5 and np.quantile(ratios, 0.9) < 1.5 and ratios.max() < 3.0
    s0a = json.loads((work / "adjustment" / "summary.json").read_text())["sigma0_um"]
    s0b = json.loads((Path(again["work_dir"]) / "adjustment" / "summary.json").read_text())["sigma0_um"]
    assert abs(s0b / s0a - 1) < 0.25, (s0a, s0b)


@pytest.mark.slow
def test_the_matching_stages_colmap_database_imports_and_adjusts_to_the_same_orientations(sample_project, tmp_path):
    """Issue 19: a COLMAP database (keypoints and verified matches, no poses: the matching stage's own
    matches.db, as COLMAP's feature matcher leaves one) imported into the sample project: tracks from the
    inlier matches, keypoints through the inner orientation, approximations from the project's POS. Raw SIFT
    keypoints, unthinned and not refined by least-squares matching, adjust to the project's own orientations
    within the sigmas of the difference of the two solutions."""
    out = json.loads(pipeline_cli("--json", "run", str(sample_project), "--until", "adjustment").stdout)
    work = Path(out["work_dir"])
    before = (work / "matching" / "matches.db").read_bytes()
    summary = json.loads(pipeline_cli("--json", "import-block", "colmap", str(work / "matching" / "matches.db"),
                                      "--project", str(sample_project), "--out", str(tmp_path / "db"),
                                      "--sigma-px", "0.3", "--min-rays", "5").stdout)
    assert summary["n_images"] == 21 and summary["n_points"] > 500  # (of 23,202 tracks, 874 of 5+ images)
    # the database is read, not rewritten (pycolmap upgrades any database it opens): the matching stays fresh
    assert (work / "matching" / "matches.db").read_bytes() == before
    assert "stale" not in pipeline_cli("status", str(sample_project)).stdout
    again = json.loads(pipeline_cli("--json", "run", str(tmp_path / "db" / "project.toml"), "--until",
                                    "adjustment").stdout)
    a = _orientations(work / "adjustment" / "orientations.csv")
    b = _orientations(Path(again["work_dir"]) / "adjustment" / "orientations.csv")
    # two adjustments of different measurements of the same scans: their difference has both sigmas
    ratios = np.array([abs(a[im][k] - b[im][k]) / np.hypot(a[im][f"sigma_{k}"], b[im][f"sigma_{k}"]) for im in a
                       for k in ("x_m", "y_m", "z_m", "phi_deg", "omega_deg", "kappa_deg")])
    print(f"\nCOLMAP database import vs own adjustment: |d| / sigma median {np.median(ratios):.2f}, max "
          f"{ratios.max():.2f} ({summary['n_points']} tie points)")
    assert np.median(ratios) < 0.7 and ratios.max() < 3.0


# ------------------------------------------------------------------ the sample's DSM (issue 8), on the same run

def _read(path):
    import rasterio

    with rasterio.open(path) as ds:
        return ds.read(1), ds.transform, ds.crs


def _terrain_at_cells(sample_project: Path, transform, shape) -> np.ndarray:
    """The simulated terrain at the DSM's cell centres (the sample's local X, Y = projected - offset)."""
    from sample_data.block import simulate_block
    from sample_data.generate import load_config

    truth = json.loads((sample_project.parent / "truth" / "truth.json").read_text())
    sim = simulate_block(load_config(ROOT / "sample_data" / "sample.toml").block)
    assert list(map(float, sim.extent_m)) == truth["local_extent_m"]  # the same simulated block
    off = truth["origin_offset_m"]
    rows, cols = np.indices(shape)
    x = transform.c + (cols + 0.5) * transform.a - off[0]
    y = transform.f + (rows + 0.5) * transform.e - off[1]
    return sim.terrain.height(x, y)


def _tie_sigma_z(work: Path) -> float:
    """RMS of the adjusted tie points' a-posteriori height sigma (points.csv sigma_z_m)."""
    with open(work / "adjustment" / "points.csv", newline="") as f:
        s = np.array([float(r["sigma_z_m"]) for r in csv.DictReader(f) if r["status"] == "tie"])
    s = s[np.isfinite(s)]
    assert s.size > 100
    return float(np.sqrt(np.mean(s ** 2)))


@pytest.mark.slow
def test_dense_dsm_within_twice_the_tie_point_height_sigma(sample_project):
    """The dense DSM of the sample (its project: surface = "dense") against the simulated terrain.

    The theoretical height accuracy of the tie points is taken from the adjustment's outputs: the RMS of the
    tie points' a-posteriori sigma_z in points.csv (their covariance from the bundle adjustment, so it
    holds the image-measurement sigmas, the ray geometry and sigma0). The DSM's RMSE is computed here, on
    the cells that at least one model measured (count > 0; the filled cells are interpolation, not
    measurement), and must be at most twice that sigma. It fails for an SGBM DSM without the sub-pixel
    refinement (whole-pixel locking: RMSE 0.86 m on the sample's 160 um normalised pixels) or with the
    default speckle filter (mismatched patches on periodic field texture: errors of 10 m and more)."""
    import rasterio

    out = json.loads(pipeline_cli("--json", "run", str(sample_project)).stdout)
    work = Path(out["work_dir"])
    summary = json.loads((work / "orthophoto" / "summary.json").read_text())
    assert summary["surface"] == "dense"
    dsm = summary["dsm"]
    assert f"Surface (dsm.tif): {dsm['width']} x {dsm['height']} cells" in (work / "report" / "report.html").read_text()
    assert dsm["dense"]["n_models"] == 18 and dsm["count_max"] >= 2
    assert summary["files"]["dsm"] == "dsm.tif" and summary["files"]["dsm_count"] == "dsm_count.tif"

    h, t, crs = _read(work / "orthophoto" / "dsm.tif")
    n, t2, crs2 = _read(work / "orthophoto" / "dsm_count.tif")
    assert crs.to_epsg() == 32632 and crs2 == crs and t == t2 and h.shape == n.shape
    assert np.all(np.isfinite(h))  # holes filled
    seen = n > 0
    assert dsm["cells"] == n.size and dsm["cells_measured"] == int(seen.sum())
    assert abs(dsm["filled_share"] - (1 - seen.mean())) < 1e-3
    assert dsm["filled_share"] < 0.5
    assert abs(dsm["count_mean"] - n[seen].mean()) < 1e-2

    z = _terrain_at_cells(sample_project, t, h.shape)
    err = h[seen] - z[seen]
    rmse = float(np.sqrt(np.mean(err ** 2)))
    sigma = _tie_sigma_z(work)
    print(f"dense DSM: RMSE {rmse:.3f} m over {seen.sum()} cells of {dsm['cell_m']:.2f} m "
          f"(filled share {dsm['filled_share']:.3f}, {dsm['count_mean']:.2f} models per cell); "
          f"tie-point sigma_z {sigma:.3f} m")
    assert rmse <= 2 * sigma, (rmse, sigma)

    # the mosaic is rectified onto this DSM and covers the block
    with rasterio.open(work / "orthophoto" / "mosaic.tif") as ds:
        a = ds.read(1, out_shape=(ds.height // 8, ds.width // 8))
        assert (a > 0).mean() > 0.8


def _orthophoto_in_a_copy(sample_project: Path, folder: Path, name: str, surface_lines: str) -> tuple[dict, Path]:
    """Run the orthophoto stage alone with other [orthophoto] surface options, in a copy of the sample's
    work folder (the upstream stages reused); returns its summary and the copy's orthophoto folder."""
    out = json.loads(pipeline_cli("--json", "run", str(sample_project)).stdout)
    work = Path(out["work_dir"])
    copy = folder / "work"
    copy.mkdir(parents=True)
    for item in work.iterdir():
        if item.name in ("orthophoto", "report"):
            continue
        (shutil.copytree if item.is_dir() else shutil.copy2)(item, copy / item.name)
    lines = []
    for line in sample_project.read_text().splitlines():
        if line.startswith("work_dir"):
            line = f'work_dir = "{copy.as_posix()}"'
        elif line.startswith("surface ="):
            line = surface_lines
        lines.append(line)
    assert surface_lines in lines
    proj = sample_project.with_name(f"project_{name}.toml")
    proj.write_text("\n".join(lines) + "\n")
    run = json.loads(pipeline_cli("--json", "run", str(proj), "--only", "orthophoto").stdout)
    assert [s["stage"] for s in run["stages"] if s["ran"]] == ["orthophoto"]
    return run["stages"][-1]["summary"], copy / "orthophoto"


@pytest.mark.slow
def test_tie_point_surface_is_written_as_the_dsm(sample_project, tmp_path):
    """surface = "tie_points" writes dsm.tif too: the surface the orthophotos use, with tie points per cell
    as its count."""
    s, folder = _orthophoto_in_a_copy(sample_project, tmp_path, "tie_points", 'surface = "tie_points"')
    assert s["surface"] == "tie_points" and s["dsm"]["count_meaning"] == "tie points per cell"
    h, t, crs = _read(folder / "dsm.tif")
    n, _, _ = _read(folder / "dsm_count.tif")
    assert crs.to_epsg() == 32632 and np.all(np.isfinite(h))
    with open(folder.parent / "adjustment" / "points.csv", newline="") as f:
        n_pts = sum(1 for r in csv.DictReader(f) if r["crs_x"])
    assert 0.9 * n_pts <= n.sum() <= n_pts  # points on the grid's edge may fall outside
    z = _terrain_at_cells(sample_project, t, h.shape)
    print(f"tie-point surface: RMSE {np.sqrt(np.mean((h - z) ** 2)):.3f} m on {s['dsm']['cell_m']:.1f} m cells")


@pytest.mark.slow
def test_external_dem_is_written_as_the_dsm(sample_project, tmp_path):
    """surface = "dem" with the dense run's dsm.tif as the external DEM: the same heights come back out."""
    out = json.loads(pipeline_cli("--json", "run", str(sample_project)).stdout)
    dem = tmp_path / "dem.tif"
    shutil.copy2(Path(out["work_dir"]) / "orthophoto" / "dsm.tif", dem)
    s, folder = _orthophoto_in_a_copy(sample_project, tmp_path, "dem", f'surface = "dem"\ndem = "{dem.as_posix()}"')
    assert s["surface"] == "dem" and s["dsm"]["filled_share"] == 0.0
    h0, t0, _ = _read(dem)
    h, t, crs = _read(folder / "dsm.tif")
    assert crs.to_epsg() == 32632 and t.a == t0.a
    # the DEM's window over the block, on the DEM's own cells
    c0, r0 = round((t.c - t0.c) / t0.a), round((t.f - t0.f) / t0.e)
    np.testing.assert_array_equal(h, h0[r0:r0 + h.shape[0], c0:c0 + h.shape[1]])


@pytest.mark.slow
def test_browser_measures_a_point_that_the_adjustment_uses(sample_project, tmp_path):
    """Issue 19: the measuring workbench in headless Chromium (tests/test_workbench.py browser_measurement) on a
    clone of this file's sample run: a removed GCP measurement measured again by a click, refined, and used by
    the adjustment run afterwards (the matching of the clone's copied work folder reused)."""
    from test_workbench import browser_measurement

    out = json.loads(pipeline_cli("--json", "run", str(sample_project), "--until", "matching").stdout)
    root = sample_project.parent.parent  # holds sample/ and work/ (work_dir is relative: the copy is fresh)
    assert Path(out["work_dir"]) == root / "work"
    dest = tmp_path / "browser"
    shutil.copytree(root, dest, symlinks=True,  # the stages up to the matching, not the adjustment or products
                    ignore=shutil.ignore_patterns("adjustment", "dg", "orthophoto", "report", "exports", "*.lock"))
    project = dest / sample_project.relative_to(root)
    browser_measurement(project, match_meanwhile=False)
