"""The ODM Toledo drone block through the command line from its EXIF GPS alone (issue 18): a project written from
the data set's documented facts (benchmarks/toledo.py: a digital camera.toml with a [sensor] table and the
nominal 3.61 mm focal length, the JPEG folder as scans, no pos file, no ground control), run end to end by
`pipeline run`. The adjustment's options are the defaults but for the lens's radial distortion.

Checked: the EXIF positions (against cameras_32617.txt, the data set's own UTM conversion of them, through
pyproj); one connected block of all 16 frames; the approximate attitudes from the tie points; convergence; the
adjusted block against COLMAP's incremental mapper on the same matches (an independent reconstruction, put on
ours by a 3-D similarity: camera centres and attitudes); an orthomosaic that covers the block."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_data

from adjustment.rotation import rotation_from_angles
from benchmarks.toledo import PIXEL_UM, SENSOR_PX, write_toledo_project

ROOT = Path(__file__).resolve().parents[1]


def _cameras_32617(folder: Path) -> dict[str, tuple[float, float]]:
    rows = {}
    for line in (folder / "cameras_32617.txt").read_text().splitlines()[1:]:
        parts = line.split()
        if len(parts) == 3:
            rows[Path(parts[2]).stem] = (float(parts[0]), float(parts[1]))
    return rows


@pytest.mark.shared_data
def test_exif_gps_positions_agree_with_the_data_sets_utm_conversion():
    from pyproj import Transformer

    from pipeline.scans import exif_gps

    folder = shared_data("odm-toledo-dji")
    utm = _cameras_32617(folder)
    to_utm = Transformer.from_crs("EPSG:4326", "EPSG:32617", always_xy=True)
    d = []
    for f in sorted((folder / "images").glob("DJI_*.JPG")):
        g = exif_gps(f)
        assert "missing" not in g, g
        assert 117.0 < g["h_m"] < 122.0 and g["time"].startswith("2015:10:16")
        e, n = to_utm.transform(g["lon_deg"], g["lat_deg"])
        d.append(np.subtract((e, n), utm[f.stem]))
    # cameras_32617.txt was converted from rounded coordinates (1e-6 deg ~ 0.1 m): agreement to decimetres, where a
    # minutes/seconds or sign mistake would be metres to kilometres off
    assert len(d) == 16 and np.abs(d).max() < 0.2, np.abs(d).max()


def test_an_image_without_exif_gps_reports_why(tmp_path):
    import rasterio

    from pipeline.scans import exif_gps

    p = tmp_path / "plain.jpg"
    with rasterio.open(p, "w", driver="JPEG", width=16, height=16, count=1, dtype="uint8") as ds:
        ds.write(np.zeros((1, 16, 16), np.uint8))
    assert exif_gps(p) == {"missing": "no EXIF GPS position"}
    (tmp_path / "junk.jpg").write_bytes(b"not a jpeg")
    assert exif_gps(tmp_path / "junk.jpg")["missing"].startswith("EXIF unreadable")


def _similarity(src: np.ndarray, dst: np.ndarray):
    """scale, R, t of the least-squares 3-D similarity dst ~ s R src + t (Umeyama 1991)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(b.T @ a / len(a))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / np.mean(np.sum(a**2, axis=1))
    return s, R, md - s * R @ ms


@pytest.mark.slow
@pytest.mark.shared_data
def test_toledo_from_exif_gps_alone_through_the_cli(tmp_path):
    shared_data("odm-toledo-dji")
    project = write_toledo_project(tmp_path / "toledo")
    p = subprocess.run([sys.executable, "-m", "pipeline", "--json", "run", str(project)], cwd=ROOT,
                       capture_output=True, text=True, timeout=1500)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout)
    stages = {s["stage"]: s["summary"] for s in out["stages"]}
    work = Path(out["work_dir"])
    imp = stages["import"]
    assert imp["pos"]["source"] == "exif" and imp["pos"]["exif_images"] == 16 and not imp["pos"]["attitudes"]
    assert imp["pos"]["images_without_pos"] == []

    # one connected block: every frame has tie points, and the frames sharing them form one component
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m = stages["matching"]
    assert m["pair_method"] == "spatial" and m["n_tie_points"] > 300, m
    rows = [r.split(",") for r in (work / "matching" / "tie_points.csv").read_text().splitlines()[1:]]
    names = sorted({r[1] for r in rows})
    assert len(names) == 16
    by_point: dict[str, list[int]] = {}
    for r in rows:
        by_point.setdefault(r[0], []).append(names.index(r[1]))
    e = np.array([(a, b) for v in by_point.values() for a in v for b in v if a < b])
    n_comp, _ = connected_components(coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(16, 16)),
                                     directed=False)
    assert n_comp == 1

    a = stages["adjustment"]
    s = json.loads((work / "adjustment" / "summary.json").read_text())
    assert s["converged"] and s["n_images"] == 16
    assert s["approximations"]["sources"] == {"pos + tie-point kappa": 16}
    assert s["approximations"]["kappa"]["components"] == 1
    kinds = {d["kind"] for d in s["diagnosis"]}
    assert "pos_model" in kinds  # it says what it chose: no IMU, no drifts, one shift for the block
    sigma0_px = a["sigma0_um"] / (PIXEL_UM * SENSOR_PX[0] / 2400)
    assert sigma0_px < 1.0, sigma0_px
    gnss = s["quality"]["variance_components"]
    sg = {g["group"]: g["sigma_estimated"] for g in gnss}
    assert sg["gnss"] < 3.0, sg  # consumer GNSS: metres, not tens of metres

    # against COLMAP's incremental mapper on the matching stage's own matches (a copy of its database, the
    # cameras turned into RADIAL ones: focal length fixed at the nominal, k1 and k2 refined per image)
    import shutil

    import pycolmap

    db_path = tmp_path / "radial.db"
    shutil.copy(work / "matching" / "matches.db", db_path)
    db = pycolmap.Database.open(str(db_path))
    for cam in db.read_all_cameras():
        radial = pycolmap.Camera(model="RADIAL", width=cam.width, height=cam.height,
                                 params=[*cam.params[:3], 0.0, 0.0])
        radial.camera_id = cam.camera_id
        db.update_camera(radial)
    db.close()
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = 1
    opts.extract_colors = False
    opts.multiple_models = False
    opts.ba_refine_focal_length = False
    opts.ba_refine_extra_params = True
    models = pycolmap.incremental_mapping(str(db_path), str(tmp_path / "toledo" / "scans"),
                                          str(tmp_path / "sfm"), options=opts)
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    assert rec.num_reg_images() == 16
    ori = [r.split(",") for r in (work / "adjustment" / "orientations.csv").read_text().splitlines()
           if not r.startswith("#")]
    head, ori = ori[0], {r[0]: r for r in ori[1:]}
    col = {k: head.index(k) for k in ("x_m", "y_m", "z_m", "phi_deg", "omega_deg", "kappa_deg", "sigma_phi_deg",
                                      "sigma_omega_deg", "sigma_kappa_deg")}
    reg = [im for im in rec.images.values()]
    ours_c = np.array([[float(ori[Path(im.name).stem][col[k]]) for k in ("x_m", "y_m", "z_m")] for im in reg])
    theirs_c = np.array([im.projection_center() for im in reg])
    scale, R, t = _similarity(theirs_c, ours_c)
    dc = ours_c - (scale * theirs_c @ R.T + t)
    rms_c = float(np.sqrt(np.mean(np.sum(dc**2, axis=1))))
    # attitudes: ours camera -> object; COLMAP's world -> camera with y down, z forward
    flip = np.diag([1.0, -1.0, -1.0])
    dang, sig = [], []
    for im, c in zip(reg, ours_c):
        sig.append(np.sqrt(sum(float(ori[Path(im.name).stem][col[k]]) ** 2
                               for k in ("sigma_phi_deg", "sigma_omega_deg", "sigma_kappa_deg"))))
        a_ = [np.radians(float(ori[Path(im.name).stem][col[k]])) for k in ("phi_deg", "omega_deg", "kappa_deg")]
        R_ours = rotation_from_angles(*a_, "phi_omega_kappa")
        R_theirs = R @ im.cam_from_world().rotation.matrix().T @ flip
        dR = R_ours.T @ R_theirs
        dang.append(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
    print(f"\nToledo from EXIF GPS: {m['n_tie_points']} tie points, sigma0 {sigma0_px:.2f} px, GNSS sigma "
          f"{sg['gnss']:.2f} m; COLMAP (free network, RADIAL): mean reprojection error "
          f"{rec.compute_mean_reprojection_error():.2f} px; after a similarity: centres RMS {rms_c:.3f} m, "
          f"attitudes max {max(dang):.3f} deg ({max(np.array(dang) / np.array(sig)):.2f} of our sigma)")
    # ours is held by the EXIF GNSS (its sigma estimated here), COLMAP's is a free network: the centres agree
    # within the GNSS noise; the attitudes within three of our own sigmas (0.65 deg in phi, 1.2 deg in omega
    # here: the nadir-only block's bending that a lens's radial distortion takes up is held by the GNSS heights
    # alone, with no ground control, oblique or cross flight)
    assert rms_c < sg["gnss"], rms_c
    assert np.all(np.array(dang) < 3.0 * np.array(sig)), np.round(np.array(dang) / np.array(sig), 2)

    # every adjustment option at its default (no lens model): converged too, the distortion in its residuals
    text = project.read_text()
    project.write_text(text.replace('additional_parameters = ["radial"]\n', ""))
    p2 = subprocess.run([sys.executable, "-m", "pipeline", "--json", "run", str(project), "--until", "adjustment"],
                        cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p2.returncode == 0, p2.stderr[-3000:]
    ran = {s["stage"]: s for s in json.loads(p2.stdout)["stages"]}
    assert not ran["matching"]["ran"] and ran["adjustment"]["ran"], ran
    bare = json.loads((work / "adjustment" / "summary.json").read_text())
    assert bare["converged"] and bare["sigma0_um"] > a["sigma0_um"], (bare["sigma0_um"], a["sigma0_um"])
    project.write_text(text)

    # the orthomosaic covers the block
    import rasterio

    o = stages["orthophoto"]
    with rasterio.open(work / "orthophoto" / o["files"]["mosaic"]) as ds:
        band = ds.read(1, out_shape=(ds.height // 4, ds.width // 4))
        assert ds.crs.to_epsg() == 32617
    assert np.mean(band > 0) > 0.7


@pytest.mark.shared_data
def test_a_frame_without_exif_gps_is_an_image_without_pos(tmp_path):
    import rasterio

    from pipeline.stages.import_stage import ImportConf, _pos_from_exif

    folder = shared_data("odm-toledo-dji")
    plain = tmp_path / "plain.jpg"
    with rasterio.open(plain, "w", driver="JPEG", width=16, height=16, count=1, dtype="uint8") as ds:
        ds.write(np.zeros((1, 16, 16), np.uint8))
    scans = {"DJI_0077": folder / "images" / "DJI_0077.JPG", "DJI_0076": folder / "images" / "DJI_0076.JPG",
             "plain": plain}
    table, report = _pos_from_exif(scans, ImportConf())
    assert table.image_ids == ["DJI_0076", "DJI_0077"]  # in capture-time order
    assert table.angle_kind == "none" and np.all(np.isnan(table.time_s))
    assert np.allclose(table.sigma_xyz_m, [5.0, 5.0, 10.0])
    assert report["exif_images"] == 2 and report["exif_missing"] == {"plain": "no EXIF GPS position"}
