"""`filmtri import-block` (issue 19): blocks of MicMac, OpenSfM / ODM and COLMAP as film-mm projects that adjust.

The MicMac case is the real 1971 film block of ../shared/data/micmac-argentique-sat, compared with MicMac's own
orientations and residuals; OpenSfM's camera conventions are checked against orthority's conversion of the ODM
frames in ../shared/data/orthority-ngi-odm; the COLMAP reader on models written by pycolmap.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from conftest import pipeline_cli, shared_data

from adjustment.rotation import AngleConvention, angles_from_rotation, rotation_from_angles

MICMAC = ("micmac-argentique-sat",)


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(line for line in f if not line.startswith("#")))


def _orientations(work: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """{image: (centre in the CRS, R, sigma centre m, sigma angles rad)} of an adjustment's orientations.csv."""
    rows = _rows(work / "adjustment" / "orientations.csv")
    summary = json.loads((work / "adjustment" / "summary.json").read_text())
    conv = AngleConvention(summary["angle_convention"])
    out = {}
    for r in rows:
        a = np.radians([float(r[k]) for k in ("phi_deg", "omega_deg", "kappa_deg")])
        out[r["image"]] = (np.array([float(r[k]) for k in ("crs_x", "crs_y", "crs_z")]),
                           rotation_from_angles(*a, conv=conv),
                           np.array([float(r[f"sigma_{k}_m"]) for k in "xyz"]),
                           np.radians([float(r[f"sigma_{k}_deg"]) for k in ("phi", "omega", "kappa")]))
    return out


def _similarity(a: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Scale, rotation and shift of the 3-D similarity taking points a (n, 3) onto b (Umeyama)."""
    ma, mb = a.mean(0), b.mean(0)
    U, S, Vt = np.linalg.svd((b - mb).T @ (a - ma))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = float((S * np.diag(D)).sum() / np.sum((a - ma) ** 2))
    return s, R, mb - s * R @ ma


def _image_rms_px(work: Path, pixel_um: float) -> tuple[float, int, int]:
    """RMS length of the used image residual vectors (px), the number used and the number rejected."""
    rejected = {(r["point"], r["image"]) for r in _rows(work / "adjustment" / "rejected.csv") if r["group"] == "image"}
    v2 = [float(r["vx_um"]) ** 2 + float(r["vy_um"]) ** 2 for r in _rows(work / "adjustment" / "residuals.csv")
          if (r["point"], r["image"]) not in rejected and r["vx_um"] not in ("", "nan")]
    return float(np.sqrt(np.mean(v2))) / pixel_um, len(v2), len(rejected)


def _micmac_own_rms_px(fb) -> tuple[float, float]:
    """MicMac's own orientations and camera on the film-film tie points: RMS reprojection error (px) of the
    rays within 3 px (its robust weighting keeps about that) and the share kept; points intersected linearly."""
    cam = next(iter(fb.cameras.values()))
    ideal = fb.obs_xy_px.copy()
    for _ in range(20):  # invert the distortion (ideal -> measured) by fixed-point iterations
        ideal -= cam.distortion_px(ideal) - fb.obs_xy_px
    pp = np.asarray(cam.pp_px, float)
    ray_cam = np.column_stack([(ideal - pp) / cam.focal_px * [1.0, -1.0], -np.ones(len(ideal))])  # ours: y up, z back
    R = np.array([im.R_world_from_cam for im in fb.images])
    C = np.array([im.center_m for im in fb.images])
    d = np.einsum("nij,nj->ni", R[fb.obs_image], ray_cam)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    n = int(fb.obs_point.max()) + 1
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A, b = np.zeros((n, 3, 3)), np.zeros((n, 3))
    np.add.at(A, fb.obs_point, P)
    np.add.at(b, fb.obs_point, (P @ C[fb.obs_image][:, :, None])[:, :, 0])
    X = np.linalg.solve(A, b[..., None])[..., 0]
    q = np.einsum("nji,nj->ni", R[fb.obs_image], X[fb.obs_point] - C[fb.obs_image])
    proj = cam.distortion_px(pp + cam.focal_px * np.column_stack([q[:, 0], -q[:, 1]]) / -q[:, 2:3])
    r = np.linalg.norm(proj - fb.obs_xy_px, axis=1)
    keep = r < 3.0
    return float(np.sqrt(np.mean(r[keep] ** 2))), float(keep.mean())


@pytest.mark.shared_data
def test_the_1971_micmac_block_imports_and_readjusts_like_micmac(tmp_path):
    """Issue 19: the six film frames of micmac-argentique-sat from MicMac's Homol tie points, orientations and
    Fraser camera, re-adjusted self-calibrating (interior + Brown) with MicMac's centres as weighted positions
    (1 m): the image residual RMS is no worse than 10 % above MicMac's (its Residus.xml: 1.133 px over all
    eight images, satellites included; and MicMac's own solution evaluated on these film-film rays), with
    about MicMac's share of rejections, and after a 3-D similarity the orientations agree with MicMac's within
    the sigma of a difference of two solutions (sqrt 2 x ours: MicMac's has its own, unpublished)."""
    from pipeline.foreign_micmac import micmac_residual_summary, read_micmac

    root = shared_data(*MICMAC)
    out = tmp_path / "micmac"
    summary = json.loads(pipeline_cli("--json", "import-block", "micmac", str(root), "--crs", "EPSG:2154",
                                      "--out", str(out), "--pixel-um", "20").stdout)
    assert summary["n_images"] == 6 and summary["n_observations"] == 955
    assert any("Crop-IMG_PHR1A" in n for n in summary["notes"])  # the satellite crops are left out, and said so
    run = json.loads(pipeline_cli("--json", "run", str(out / "project.toml"), "--until", "adjustment").stdout)
    work = Path(run["work_dir"])
    adj = json.loads((work / "adjustment" / "summary.json").read_text())
    assert adj["converged"]

    rms, used, rejected = _image_rms_px(work, 20.0)
    micmac = micmac_residual_summary(root / "Ori-Campari_Refined-SuperGlue" / "Residus.xml")
    fb = read_micmac(root)
    own, kept = _micmac_own_rms_px(fb)
    print(f"\nimage residual RMS: ours {rms:.3f} px over {used} observations ({rejected} rejected, "
          f"{rejected / (used + rejected):.1%}); MicMac's Residus.xml {micmac['average_residual_px']:.3f} px (8 "
          f"images, satellites included); MicMac's solution on these film-film rays {own:.3f} px ({kept:.1%} "
          f"within 3 px)")
    assert rms <= 1.1 * micmac["average_residual_px"]
    assert rms <= 1.1 * own
    assert rejected / (used + rejected) <= 1.0 - min(r["perc_ok"] for r in micmac["images"].values()) / 100 + 0.02

    ours = _orientations(work)
    names = sorted(ours)
    mm = {im.name: im for im in fb.images}
    s, Rs, t = _similarity(np.array([ours[n][0] for n in names]), np.array([mm[n].center_m for n in names]))
    ratios = []
    for n in names:
        c, R, sc, sa = ours[n]
        ratios += list(np.abs(s * Rs @ c + t - mm[n].center_m) / (np.sqrt(2) * sc))
        conv = AngleConvention.OMEGA_PHI_KAPPA
        d = np.array(angles_from_rotation(Rs @ R, conv)) - np.array(angles_from_rotation(mm[n].R_world_from_cam, conv))
        ratios += list(np.abs(d) / (np.sqrt(2) * sa))
    ratios = np.array(ratios)
    chi2 = float(np.sum(ratios**2) / (len(ratios) - 7))
    rms_ratio = float(np.sqrt(np.mean(ratios**2)))
    print(f"orientations vs MicMac after a similarity (scale {s:.7f}): |d| / sigma rms {rms_ratio:.2f}, "
          f"max {ratios.max():.2f}, chi2 / dof {chi2:.2f} over {len(ratios)} elements")
    assert abs(s - 1) < 1e-4
    assert chi2 < 2.0 and ratios.max() < 3.0


@pytest.mark.shared_data
def test_opensfm_cameras_and_orientations_of_the_odm_frames(tmp_path):
    """OpenSfM's Brown camera of the ODM Tuniu River frames becomes ours exactly (the same model on film mm), the
    shots' positions match orthority's (io/odm_xyz_opk.csv, the GNSS positions the reconstruction holds), and tie
    points projected by OpenSfM's own formulas into tracks.csv import and adjust back to those orientations."""
    from pipeline.foreign import brown_from_distortion
    from pipeline.foreign_opensfm import read_opensfm_block
    from pipeline.orthorectify import _rotation_from_rotvec

    src = shared_data("orthority-ngi-odm") / "odm" / "opensfm" / "reconstruction.json"
    fb = read_opensfm_block(src, "EPSG:32651")
    cam = next(iter(fb.cameras.values()))
    *_, rms_px, max_px = brown_from_distortion(cam, 10.0)
    assert max_px < 1e-6  # OpenSfM's brown model is ours: the conversion is exact
    ref = {}
    for line in (src.parents[2] / "io" / "odm_xyz_opk.csv").read_text().splitlines()[1:]:
        p = line.replace("'", "").split()
        ref[p[0]] = np.array([float(v) for v in p[1:7]])
    for im in fb.images:
        x, y, z, omega, phi, kappa = ref[im.name]
        assert np.allclose(im.center_m[:2], (x, y), atol=0.02)
        R = rotation_from_angles(*np.radians([phi, omega, kappa]), conv=AngleConvention.OMEGA_PHI_KAPPA)
        # orthority's angles are the drone's own attitudes (EXIF), not the reconstruction's: within a degree,
        # where a wrong axis or sign convention would be tens of degrees off
        assert np.degrees(np.arccos(np.clip((np.trace(R.T @ im.R_world_from_cam) - 1) / 2, -1, 1))) < 1.5

    # tie points: ground points in front of the cameras, projected with OpenSfM's formulas (normalised
    # coordinates of the larger side, brown distortion) into every shot that sees them
    # (the pipeline takes frames tilted by at most 30 deg, a guard against swapped attitude columns: the one
    # oblique frames at 30 deg and more are left out of the copy)
    data = json.loads(src.read_text())
    rec = data[0]
    def tilt_deg(shot):
        return 180 - np.degrees(np.arccos(_rotation_from_rotvec(np.asarray(shot["rotation"], float))[2, 2]))

    rec["shots"] = {k: v for k, v in rec["shots"].items() if tilt_deg(v) < 29.9}
    assert len(rec["shots"]) >= 2
    folder = tmp_path / "opensfm"
    folder.mkdir()
    (folder / "reconstruction.json").write_text(json.dumps(data))
    c = rec["cameras"][next(iter(rec["cameras"]))]
    w, h = c["width"], c["height"]
    size = max(w, h)
    rng = np.random.default_rng(3)
    lines = ["OPENSFM_TRACKS_VERSION_v2"]

    centres = []
    poses = {}
    for name, shot in rec["shots"].items():
        Rcw = _rotation_from_rotvec(np.asarray(shot["rotation"], float))
        t = np.asarray(shot["translation"], float)
        poses[name] = (Rcw, t)
        centres.append(-Rcw.T @ t)
    centre = np.mean(centres, axis=0)
    ground = centre[None, :] + rng.uniform([-60, -60, -150], [60, 60, -110], (400, 3))
    n_tracks = 0
    for k, X in enumerate(ground):
        seen = []
        for name, (Rcw, t) in poses.items():
            q = Rcw @ X + t
            if q[2] <= 0:
                continue
            x, y = q[0] / q[2], q[1] / q[2]
            r2 = x * x + y * y
            rad = 1 + c["k1"] * r2 + c["k2"] * r2**2 + c["k3"] * r2**3
            xd = x * rad + 2 * c["p1"] * x * y + c["p2"] * (r2 + 2 * x * x)
            yd = y * rad + c["p1"] * (r2 + 2 * y * y) + 2 * c["p2"] * x * y
            u, v = c["focal_x"] * xd + c["c_x"], c["focal_y"] * yd + c["c_y"]
            col, row = u * size - 0.5 + w / 2, v * size - 0.5 + h / 2
            if 0 <= col < w - 1 and 0 <= row < h - 1:
                seen.append(f"{name}\t{k}\t{k}\t{float(u)!r}\t{float(v)!r}\t0.001\t0\t0\t0\t-1\t-1")
        if len(seen) >= 2:
            lines += seen
            n_tracks += 1
    (folder / "tracks.csv").write_text("\n".join(lines) + "\n")
    assert n_tracks > 50
    out = tmp_path / "project"
    summary = json.loads(pipeline_cli("--json", "import-block", "opensfm", str(folder), "--crs", "EPSG:32651",
                                      "--out", str(out), "--pixel-um", "2.4", "--sigma-px", "0.5",
                                      "--attitude-sigma-deg", "1", "--self-calibration").stdout)
    assert summary["n_points"] == n_tracks
    # two frames on weighted positions leave the roll about their baseline free: the attitudes are weighted too
    run = json.loads(pipeline_cli("--json", "run", str(out / "project.toml"), "--until", "adjustment").stdout)
    ours = _orientations(Path(run["work_dir"]))
    for im in fb.images:
        if im.name not in ours:
            continue
        c_m, R, sc, sa = ours[im.name]
        # exact observations: the imported poses come back, up to the map plane's difference from OpenSfM's
        # topocentric frame over the 100 m block (measured 1.3e-4 deg)
        assert np.all(np.abs(c_m - im.center_m) < 1e-3)
        assert np.degrees(np.arccos(np.clip((np.trace(R.T @ im.R_world_from_cam) - 1) / 2, -1, 1))) < 1e-3


def test_a_colmap_model_of_a_film_mm_project_imports_as_a_digital_camera(sim_project, small_sim, tmp_path):
    """A COLMAP model without a filmtri project (the film grid of a film-mm block, written by pycolmap): its
    OPENCV camera becomes a digital camera.toml whose Brown terms reproduce COLMAP's distortion exactly, the
    keypoints film mm, the poses weighted positions and approximate attitudes; adjusted without
    self-calibration it returns the exported orientations."""
    out = json.loads(pipeline_cli("--json", "run", str(sim_project), "--until", "adjustment").stdout)
    work = Path(out["work_dir"])
    model = tmp_path / "model"
    pipeline_cli("-q", "export", str(sim_project), "--format", "colmap", "--frame", "crs", "--out", str(model))
    dest = tmp_path / "imported"
    summary = json.loads(pipeline_cli("--json", "import-block", "colmap", str(model), "--out", str(dest),
                                      "--pixel-um", "10", "--position-sigma-m", "0.05", "--self-calibration").stdout)
    assert summary["crs"] == "EPSG:32632"  # from the export's export_frame.json
    assert summary["brown_fit_max_px"] < 1e-6
    camera = (dest / "camera.toml").read_text()
    assert 'kind = "digital"' in camera
    run = json.loads(pipeline_cli("--json", "run", str(dest / "project.toml"), "--until", "adjustment").stdout)
    a, b = _orientations(work), _orientations(Path(run["work_dir"]))
    assert set(a) == set(b)
    ratios = []
    for im in a:
        ratios += list(np.abs(a[im][0] - b[im][0]) / a[im][2])
        conv = AngleConvention.PHI_OMEGA_KAPPA
        d = np.array(angles_from_rotation(a[im][1], conv)) - np.array(angles_from_rotation(b[im][1], conv))
        ratios += list(np.abs(d) / a[im][3])
    ratios = np.array(ratios)
    print(f"\nCOLMAP film-grid import vs the exported block: |d| / sigma median {np.median(ratios):.2f}, max "
          f"{ratios.max():.2f}")
    # the same observations without the GCPs' and the POS's own weights: within the orientations' sigmas
    assert np.median(ratios) < 0.5 and ratios.max() < 2.0


def _fails(*args: str):
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "pipeline", *args], cwd=Path(__file__).resolve().parents[1],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, (p.returncode, p.stderr)
    return p.stderr


def test_import_block_refuses_bad_sources_with_a_clear_message(tmp_path):
    """Bad input: a folder without a model, no MicMac orientation folder, no reconstruction.json, no CRS."""
    err = _fails("import-block", "colmap", str(tmp_path), "--out", str(tmp_path / "o"))
    assert "no COLMAP model here" in err and str(tmp_path) in err
    assert "Ori-" in _fails("import-block", "micmac", str(tmp_path), "--out", str(tmp_path / "o"))
    err = _fails("import-block", "opensfm", str(tmp_path / "reconstruction.json"), "--out", str(tmp_path / "o"),
                 "--crs", "EPSG:32632")
    assert "reconstruction.json" in err
    (tmp_path / "reconstruction.json").write_text('[{"shots": {"a": {}}, "cameras": {}}]')
    assert "--crs" in _fails("import-block", "opensfm", str(tmp_path), "--out", str(tmp_path / "o"))
    assert not (tmp_path / "o" / "project.toml").exists()


def test_every_import_block_option_is_documented():
    """docs/import.md's option table names every option of the command (the docs cannot drift from the CLI)."""
    from pipeline.cli import build_parser

    text = (Path(__file__).resolve().parents[1] / "docs" / "import.md").read_text()
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    parser = sub.choices["import-block"]
    for action in parser._actions:
        if action.dest == "help":
            continue
        name = action.option_strings[0] if action.option_strings else action.dest
        assert f"| `{name}` |" in text, name
