"""The simulator's truth, the renderer's geometry and the sample project generator, against known truth.

Rotations (seed eqs. 2, 5), the simulated block's internal consistency (eqs. 1, 3-5, 7-8), an independent
projection through OpenCV, the rendered scans (fiducials where the truth says, the same ground texture at
the same ground point in two scans) and the files the generator writes (docs/formats.md).
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import tomllib
import warnings
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.stats import chi2

from adjustment.camera import Camera, project
from adjustment.rotation import (AngleConvention, angles_from_rotation, rotation_derivatives,
                                 rotation_from_angles)
from sample_data import generate
from sample_data.block import DEG, BlockParams, simulate_block
from sample_data.render import (RenderError, ScanParams, film_geometry, ground_from_film, scan_geometry,
                                texel_maps)
from sample_data.texture import GroundTexture, TextureParams, make_texture

REPO = Path(__file__).resolve().parents[1]
SAMPLE_TOML = REPO / "sample_data" / "sample.toml"


def chi2_band(dof: int, p: float = 1e-4) -> tuple[float, float]:
    """Two-sided acceptance band of a chi-square variable with dof degrees of freedom."""
    return float(chi2.ppf(p / 2, dof)), float(chi2.ppf(1 - p / 2, dof))


def read_table(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    """A CSV of docs/formats.md: '#' comment lines, one header row."""
    with open(path, newline="") as f:
        lines = [ln for ln in f if not ln.startswith("#")]
    rows = list(csv.reader(lines))
    header = rows[0]
    return header, [dict(zip(header, r)) for r in rows[1:]]


# --- seed eq. 2 and eq. 5 ------------------------------------------------------------------------

def random_angles(rng, n, tilt=1.2):
    return (rng.uniform(-tilt, tilt, n), rng.uniform(-tilt, tilt, n), rng.uniform(-np.pi, np.pi, n))


@pytest.mark.parametrize("conv", list(AngleConvention))
def test_rotation_is_orthonormal_with_det_one(conv):
    phi, omega, kappa = random_angles(np.random.default_rng(1), 500)
    R = rotation_from_angles(phi, omega, kappa, conv)
    assert np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max() < 1e-14
    assert np.abs(np.linalg.det(R) - 1.0).max() < 1e-14


def test_phi_omega_kappa_elements_are_those_of_seed_eq_2():
    # the seed's printed eq. (2) has two OCR slips (b3 and c2); these are the elements of R_phi R_omega R_kappa
    phi, omega, kappa = random_angles(np.random.default_rng(2), 200)
    R = rotation_from_angles(phi, omega, kappa)
    cp, sp, co, so, ck, sk = np.cos(phi), np.sin(phi), np.cos(omega), np.sin(omega), np.cos(kappa), np.sin(kappa)
    expect = {
        (0, 0): cp * ck - sp * so * sk, (0, 1): -cp * sk - sp * so * ck, (0, 2): -sp * co,
        (1, 0): co * sk, (1, 1): co * ck, (1, 2): -so,
        (2, 0): sp * ck + cp * so * sk, (2, 1): -sp * sk + cp * so * ck, (2, 2): cp * co,
    }
    for (i, j), v in expect.items():
        assert np.abs(R[:, i, j] - v).max() < 1e-15, (i, j)


@pytest.mark.parametrize("conv", list(AngleConvention))
@pytest.mark.parametrize("quadrant", [0, 1, 2, 3])
def test_angles_are_recovered_in_every_kappa_quadrant(conv, quadrant):
    rng = np.random.default_rng(10 + quadrant)
    n = 300
    phi, omega = rng.uniform(-1.4, 1.4, n), rng.uniform(-1.4, 1.4, n)
    kappa = -np.pi + quadrant * np.pi / 2 + rng.uniform(1e-6, np.pi / 2 - 1e-6, n)
    got = angles_from_rotation(rotation_from_angles(phi, omega, kappa, conv), conv)
    for a, b in zip(got, (phi, omega, kappa)):
        assert np.abs(np.angle(np.exp(1j * (a - b)))).max() < 1e-12


@pytest.mark.parametrize("conv", list(AngleConvention))
def test_rotation_derivatives_match_numerical_differentiation(conv):
    phi, omega, kappa = random_angles(np.random.default_rng(3), 50)
    h = 1e-6
    analytic = rotation_derivatives(phi, omega, kappa, conv)
    for k in range(3):
        ang_p = [phi, omega, kappa]
        ang_m = [phi, omega, kappa]
        ang_p[k] = ang_p[k] + h
        ang_m[k] = ang_m[k] - h
        numeric = (rotation_from_angles(*ang_p, conv) - rotation_from_angles(*ang_m, conv)) / (2 * h)
        assert np.abs(analytic[k] - numeric).max() < 1e-9


# --- the simulated block's truth --------------------------------------------------------------------

@pytest.fixture(scope="module")
def sample_sim():
    """The block of sample_data/sample.toml."""
    return simulate_block(generate.load_config(SAMPLE_TOML).block)


def test_true_points_project_to_the_noise_free_measurements(sample_sim):
    bk, tr = sample_sim.block, sample_sim.truth
    o = bk.observations
    R = rotation_from_angles(*tr.angles_rad.T)
    xy = project(tr.points_m[o.point_index], tr.centers_m[o.image_index], R[o.image_index], bk.camera)
    assert np.abs(xy - tr.ideal_xy_film_mm).max() < 1e-6
    assert np.all(np.abs(xy) < 0.5 * bk.camera.format_mm[0])


def test_image_noise_has_the_simulated_sigma(sample_sim):
    o, tr = sample_sim.block.observations, sample_sim.truth
    z = (o.xy_film_mm - tr.ideal_xy_film_mm) / o.sigma_mm[:, None]
    lo, hi = chi2_band(z.size)
    assert lo < float(np.sum(z**2)) < hi
    assert np.allclose(o.sigma_mm, sample_sim.params.image_sigma_um * 1e-3)


def test_pos_truth_follows_seed_eqs_3_to_5_and_errors_eqs_7_8(sample_sim):
    p, bk, tr = sample_sim.params, sample_sim.block, sample_sim.truth
    R = rotation_from_angles(*tr.angles_rad.T)
    # eq. (3): antenna = centre + R lever
    assert np.abs(tr.true_antenna_m - (tr.centers_m + np.einsum("nij,j->ni", R, tr.lever_arm_m))).max() < 1e-9
    # eqs. (4)-(5): R_IMU = R R_B^T, so R_IMU(angles) R_B gives R back
    RB = rotation_from_angles(*tr.boresight_rad)
    assert np.abs(rotation_from_angles(*tr.true_imu_angles_rad.T) @ RB - R).max() < 1e-12
    # eqs. (7)-(8): observation = truth + shift + (t - t0) drift + white noise of the simulated sigma
    pos = bk.pos
    dt = (pos.time_s - tr.strip_t0_s[pos.strip])[:, None]
    e_gnss = pos.antenna_xyz_m - tr.true_antenna_m - tr.gnss_shift_m[pos.strip] - dt * tr.gnss_drift_m_s[pos.strip]
    e_imu = pos.angles_rad - tr.true_imu_angles_rad - tr.imu_shift_rad[pos.strip] - dt * tr.imu_drift_rad_s[pos.strip]
    e_imu = np.angle(np.exp(1j * e_imu))
    for e, s in ((e_gnss, p.gnss_sigma_m), (e_imu, p.imu_sigma_deg * DEG)):
        lo, hi = chi2_band(e.size)
        assert lo < float(np.sum((e / s) ** 2)) < hi
    assert np.allclose(pos.sigma_xyz_m, p.gnss_sigma_m) and np.allclose(pos.sigma_angles_rad, p.imu_sigma_deg * DEG)
    # the drift really acts: per-strip reference times are the first exposure of each strip
    assert np.allclose(tr.strip_t0_s, [pos.time_s[s[0]] for s in sample_sim.strips])


def test_surveyed_points_have_the_simulated_sigma(sample_sim):
    g, tr = sample_sim.block.ground, sample_sim.truth
    z = (g.xyz_m - tr.points_m[g.point_index]) / g.sigma_xyz_m
    lo, hi = chi2_band(z.size)
    assert lo < float(np.sum(z**2)) < hi
    names = [sample_sim.block.point_ids[k] for k in g.point_index]
    assert all(n.startswith("CHK") == c for n, c in zip(names, g.is_check))


# --- independent projection: OpenCV ------------------------------------------------------------------

def test_projection_agrees_with_opencv_project_points():
    rng = np.random.default_rng(4)
    f = 153.84
    cam = Camera(focal_mm=f, pp_mm=(0.012, -0.021), radial_k=(-4.0e-9, 2.0e-13, -3.0e-18),
                 decentering_p=(1.5e-6, -2.5e-6))
    for _ in range(5):
        center = np.array([rng.uniform(-100, 100), rng.uniform(-100, 100), 1500.0])
        ang = rng.normal(0.0, 0.05, 3) + np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
        R = rotation_from_angles(*ang)
        pts = np.column_stack([center[:2] + rng.uniform(-700, 700, (300, 2)), rng.uniform(-20, 80, 300)])
        ours = project(pts, center, R, cam)
        # OpenCV camera: x right, y down, z forward = diag(1, -1, -1) times ours
        r_cv = np.diag([1.0, -1.0, -1.0]) @ R.T
        t_cv = -r_cv @ center
        k1, k2, k3 = cam.radial_k
        p1, p2 = cam.decentering_p
        dist = np.array([k1 * f**2, k2 * f**4, -p2 * f, p1 * f, k3 * f**6])
        K = np.array([[f, 0.0, 0.0], [0.0, f, 0.0], [0.0, 0.0, 1.0]])
        uv, _ = cv2.projectPoints(pts, cv2.Rodrigues(r_cv)[0], t_cv, K, dist)
        uv = uv.reshape(-1, 2)
        theirs = np.column_stack([cam.pp_mm[0] + uv[:, 0], cam.pp_mm[1] - uv[:, 1]])
        assert np.abs(ours - theirs).max() < 1e-6
        # the distortion is not negligible here, so the agreement tests the distortion terms
        assert np.abs(ours - project(pts, center, R, replace(cam, radial_k=(0, 0, 0),
                                                             decentering_p=(0, 0)))).max() > 5e-3


def test_ground_from_film_inverts_the_projection(sample_sim):
    bk, tr = sample_sim.block, sample_sim.truth
    rng = np.random.default_rng(6)
    xy = rng.uniform(-114, 114, (500, 2))
    for i in (0, 10):
        R = rotation_from_angles(*tr.angles_rad[i])
        ground = ground_from_film(xy, tr.centers_m[i], R, bk.camera, sample_sim.terrain)
        assert np.abs(ground[:, 2] - sample_sim.terrain.height(ground[:, 0], ground[:, 1])).max() < 1e-4
        assert np.abs(project(ground, tr.centers_m[i], R, bk.camera) - xy).max() < 1e-6


def test_coarse_grid_texel_maps_match_the_exact_ray_terrain_intersection(sample_sim):
    """The renderer interpolates ground coordinates from a 16-pixel grid; at the sample's 80 um scans the
    interpolation error must stay far below a texel (= a pixel at nadir)."""
    cfg = generate.load_config(SAMPLE_TOML)
    bk, tr = sample_sim.block, sample_sim.truth
    texel_m = cfg.scan.pixel_um * 1e-6 * cfg.block.photo_scale * cfg.generate.texel_per_gsd
    frame = GroundTexture(image=np.zeros((1, 1), np.uint8), x0_m=-1000.0, y0_m=5000.0, texel_m=texel_m)
    rng = np.random.default_rng(7)
    for i, rot in ((0, 0), (11, 90)):
        geo = scan_geometry(bk.image_ids[i], rng, cfg.scan, rotation_deg=rot, mirrored=(i == 11))
        map_c, map_r = texel_maps(sample_sim, i, frame, geo, cfg.scan.coarse_step_px)
        rows, cols = geo.shape_px
        assert map_c.shape == map_r.shape == (rows, cols)
        cr = np.column_stack([rng.integers(0, cols, 3000), rng.integers(0, rows, 3000)])
        xy = geo.film_from_pixel_xy(cr)
        xy = xy[np.all(np.abs(xy) < 115.0, axis=1)]  # inside the picture
        cr = np.round(geo.pixel_from_film_xy(xy)).astype(int)
        ground = ground_from_film(geo.film_from_pixel_xy(cr), tr.centers_m[i],
                                  rotation_from_angles(*tr.angles_rad[i]), bk.camera, sample_sim.terrain)
        exact_c, exact_r = frame.texel_from_ground(ground[:, 0], ground[:, 1])
        err = np.hypot(map_c[cr[:, 1], cr[:, 0]] - exact_c, map_r[cr[:, 1], cr[:, 0]] - exact_r)
        assert err.max() < 0.02, err.max()  # float32 maps: ~1e-3 texel resolution at 1e4 texels


def test_texture_is_deterministic_multiscale_and_finite():
    extent = (0.0, 0.0, 700.0, 500.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow or invalid values anywhere
        a = make_texture(extent, 0.5, TextureParams(seed=4))
        b = make_texture(extent, 0.5, TextureParams(seed=4))
        c = make_texture(extent, 0.5, TextureParams(seed=5))
    assert np.array_equal(a.image, b.image) and not np.array_equal(a.image, c.image)
    img = a.image.astype(np.float32)
    # structure at every scale: band-pass energy (differences of Gaussians) at 1, 6 and 36 texels
    blur = [img] + [cv2.GaussianBlur(img, (0, 0), s) for s in (1.0, 6.0, 36.0)]
    bands = [float(np.std(blur[k] - blur[k + 1])) for k in range(3)]
    assert min(bands) > 3.0, bands
    # ground coordinates map onto the raster as documented: texel (0, 0) is the north-west corner
    col, row = a.texel_from_ground(a.x0_m, a.y0_m)
    assert abs(col) < 1e-12 and abs(row) < 1e-12
    assert a.image.shape[1] * a.texel_m >= 700.0 and a.image.shape[0] * a.texel_m >= 500.0


def test_texture_rejects_bad_input():
    with pytest.raises(ValueError, match="texel_m"):
        make_texture((0, 0, 10, 10), 0.0)
    with pytest.raises(ValueError, match="empty"):
        make_texture((0, 0, -10, 10), 1.0)
    with pytest.raises(ValueError, match="unknown texture parameter"):
        TextureParams.from_dict({"parcels_m": 3})


# --- scan geometry conventions -----------------------------------------------------------------------

@pytest.mark.parametrize("rotation, mirrored, side", [(0, False, "left"), (0, True, "right"), (90, False, "bottom"),
                                                      (180, False, "right"), (270, False, "top"),
                                                      (90, True, "top"), (180, True, "left")])
def test_scan_rotation_code_and_mirror_put_the_data_strip_where_documented(rotation, mirrored, side):
    # upright: data strip (film -x) on the left, film +y up; turned counter-clockwise, mirrored left-right first
    params = ScanParams(pixel_um=500.0)
    g = scan_geometry("x", np.random.default_rng(1), params, rotation_deg=rotation, mirrored=mirrored)
    rows, cols = g.shape_px
    strip = g.pixel_from_film_xy([[-123.5, 0.0]])[0]
    where = {"left": strip[0] < 0.1 * cols, "right": strip[0] > 0.9 * cols,
             "top": strip[1] < 0.1 * rows, "bottom": strip[1] > 0.9 * rows}
    assert where[side], (strip, rows, cols)
    # film +y ("up" on the upright film): after a turn of 90 deg counter-clockwise it points left
    up = g.pixel_from_film_xy([[0.0, 50.0]])[0] - g.pixel_from_film_xy([[0.0, 0.0]])[0]
    expect_up = {0: (0, -1), 90: (-1, 0), 180: (0, 1), 270: (1, 0)}[rotation]
    assert np.allclose(up / np.linalg.norm(up), expect_up, atol=0.01)
    # a mirror changes the handedness of the pixel -> film affine; a turn does not
    assert (np.linalg.det(g.film_from_pixel[:, :2]) > 0) == mirrored
    # the deformation and the small rotation are within the documented ranges
    assert abs(g.small_rotation_deg) <= params.max_rotation_deg
    assert all(params.scale_diff[0] <= abs(s - 1) <= params.scale_diff[1] for s in g.film_scale)
    # round trip pixel -> film -> pixel
    cr = np.random.default_rng(2).uniform(0, 400, (50, 2))
    assert np.abs(g.pixel_from_film_xy(g.film_from_pixel_xy(cr)) - cr).max() < 1e-9


def test_bad_rotation_code_is_rejected():
    with pytest.raises(RenderError, match="rotation_deg"):
        scan_geometry("x", np.random.default_rng(1), ScanParams(), rotation_deg=45)


def test_plain_film_geometry_is_the_upright_pixel_grid():
    g = film_geometry("x", ScanParams(pixel_um=100.0))
    m = g.film_from_pixel
    assert np.allclose(m[:, :2], [[0.1, 0.0], [0.0, -0.1]], atol=1e-15)


# --- a tiny rendered sample project -------------------------------------------------------------------

TINY_TOML = """
[block]
seed = 3
n_strips = 2
images_per_strip = 3
forward_overlap = 0.6
side_overlap = 0.3
photo_scale = 4000.0
n_check = 4
[scan]
pixel_um = {pixel_um}
[generate]
seed = 9
turned_deg = {{ 0 = 90, 1 = 180, 4 = 270 }}
mirrored = [0]
"""


def tiny_config(tmp: Path, pixel_um: float) -> Path:
    path = tmp / f"tiny_{int(pixel_um)}.toml"
    path.write_text(TINY_TOML.format(pixel_um=pixel_um))
    return path


@pytest.fixture(scope="module")
def tiny_project(tmp_path_factory):
    """A project of 2 strips x 3 images with 150 um scans (1700 x 1650 px), written by the generator."""
    tmp = tmp_path_factory.mktemp("tiny")
    cfg_path = tiny_config(tmp, 150.0)
    out = generate.write_project(tmp / "proj", generate.load_config(cfg_path), work_dir=tmp / "work")
    cfg = generate.load_config(cfg_path)
    return out, cfg, simulate_block(cfg.block)


def open_scan(path: Path):
    """rasterio dataset of a scan (scans carry no georeferencing, on purpose)."""
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        return rasterio.open(path)


def read_scan(path: Path) -> np.ndarray:
    with open_scan(path) as ds:
        return ds.read(1)


def scans_truth(project: Path) -> dict[str, dict]:
    _, rows = read_table(project / "truth" / "truth_scans.csv")
    return {r["image"]: r for r in rows}


def affine(row: dict) -> np.ndarray:
    return np.array([[float(row["x_col_mm"]), float(row["x_row_mm"]), float(row["x0_mm"])],
                     [float(row["y_col_mm"]), float(row["y_row_mm"]), float(row["y0_mm"])]])


def pixel_from_film(m: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return (np.asarray(xy, float) - m[:, 2]) @ np.linalg.inv(m[:, :2]).T


def test_fiducial_marks_are_at_their_true_pixel_positions(tiny_project):
    out, cfg, sim = tiny_project
    truth = scans_truth(out)
    cam = tomllib.loads((out / "camera.toml").read_text())
    fid_mm = np.array(cam["fiducials"]["xy_mm"])
    _, fid_rows = read_table(out / "truth" / "truth_fiducials.csv")
    errors = []
    for image, row in truth.items():
        img = read_scan(out / row["file"]).astype(float)
        m = affine(row)
        true_px = pixel_from_film(m, fid_mm)
        recorded = np.array([[float(r["col_px"]), float(r["row_px"])] for r in fid_rows if r["image"] == image])
        assert np.abs(recorded - true_px).max() < 1e-5
        half = int(np.ceil(1.25 / (cfg.scan.pixel_um * 1e-3)))  # inside the 2.4 mm dark notch
        for c, r in true_px:
            c0, r0 = int(round(c)), int(round(r))
            win = img[r0 - half:r0 + half + 1, c0 - half:c0 + half + 1]
            bg = np.median(win)
            w = np.clip(win - bg - 3 * cfg.scan.noise_dn, 0, None)
            rr, cc = np.mgrid[r0 - half:r0 + half + 1, c0 - half:c0 + half + 1]
            found = np.array([np.sum(w * cc) / w.sum(), np.sum(w * rr) / w.sum()])
            errors.append(found - (c, r))
        # the data strip beside the frame (film x < -115 mm) is where the affine says, the surround is dark
        strip = np.round(pixel_from_film(m, [[-123.5, y] for y in np.linspace(-60, 60, 40)])).astype(int)
        surround = np.round(pixel_from_film(m, [[-123.5, y] for y in np.linspace(85, 110, 20)])).astype(int)
        vals = img[strip[:, 1], strip[:, 0]]
        dark = img[surround[:, 1], surround[:, 0]]
        assert vals.mean() > dark.mean() + 30 and dark.mean() < cfg.film.surround_dn + 3 * cfg.scan.noise_dn
    errors = np.array(errors)
    assert len(errors) == 8 * len(truth)
    assert np.abs(errors).max() < 0.3, np.abs(errors).max()


def ground_patch(sim, xy_m: np.ndarray, half: int, spacing_m: float) -> np.ndarray:
    g = np.arange(-half, half + 1) * spacing_m
    gx, gy = np.meshgrid(xy_m[0] + g, xy_m[1] + g)
    return np.column_stack([gx.ravel(), gy.ravel(), sim.terrain.height(gx.ravel(), gy.ravel())])


def sample_scan(img: np.ndarray, cr: np.ndarray, shape) -> np.ndarray:
    m = cr.astype(np.float32).reshape(1, -1, 2)
    return cv2.remap(img, m[..., 0], m[..., 1], cv2.INTER_LINEAR).reshape(shape).astype(float)


def ncc(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float(np.sum(a * b) / np.sqrt(np.sum(a * a) * np.sum(b * b)))


def test_a_ground_point_shows_the_same_texture_in_overlapping_scans(tiny_project):
    """Project ground patches through the truth (EO, camera, scan affine) into two scans and correlate."""
    out, cfg, sim = tiny_project
    truth = scans_truth(out)
    _, eo_rows = read_table(out / "truth" / "truth_eo.csv")
    off = np.array(json.loads((out / "truth" / "truth.json").read_text())["origin_offset_m"])
    eo = {r["image"]: (np.array([float(r[k]) for k in ("x_m", "y_m", "z_m")]) - off,
                       rotation_from_angles(*(float(r[k]) * DEG for k in ("phi_deg", "omega_deg", "kappa_deg"))))
          for r in eo_rows}
    cam = sim.block.camera
    ids = sim.block.image_ids
    gsd = cfg.scan.pixel_um * 1e-3 * sim.params.photo_scale * 1e-3
    o = sim.block.observations
    # image 0 is turned 90 and mirrored, image 1 turned 180, image 4 turned 270: pairs across all of them
    pairs = [(0, 1), (1, 2), (4, 1)]
    good, bad = [], []
    for a, b in pairs:
        imgs = [read_scan(out / truth[ids[k]]["file"]) for k in (a, b)]
        in_a = set(o.point_index[o.image_index == a])
        common = sorted(in_a & set(o.point_index[o.image_index == b]))
        assert len(common) >= 5
        for k in common[:12]:
            xy = sim.truth.points_m[k, :2]
            patches = []
            for img_i, img in zip((a, b), imgs):
                pts = ground_patch(sim, xy, 10, 1.5 * gsd)
                film = project(pts, *eo[ids[img_i]], cam)
                patches.append(sample_scan(img, pixel_from_film(affine(truth[ids[img_i]]), film), (21, 21)))
            good.append(ncc(*patches))
            # the same comparison, 35 m away in the second scan
            pts = ground_patch(sim, xy + [31.0, 17.0], 10, 1.5 * gsd)
            film = project(pts, *eo[ids[b]], cam)
            wrong = sample_scan(imgs[1], pixel_from_film(affine(truth[ids[b]]), film), (21, 21))
            bad.append(ncc(patches[0], wrong))
    good, bad = np.array(good), np.array(bad)
    assert good.min() > 0.8, good
    assert np.median(np.abs(bad)) < 0.3 and np.all(good - bad > 0.2), bad


# --- the generator's files -------------------------------------------------------------------------

DOC_COLUMNS = {
    "pos.csv": ["image", "time_s", "x_m", "y_m", "z_m", "phi_deg", "omega_deg", "kappa_deg", "strip",
                "sigma_xyz_m", "sigma_angle_deg"],
    "gcps.csv": ["id", "x_m", "y_m", "z_m", "sigma_x_m", "sigma_y_m", "sigma_z_m", "role"],
    "gcp_image_px.csv": ["point", "image", "col_px", "row_px", "sigma_px"],
    "observations_film.csv": ["point", "image", "x_mm", "y_mm", "sigma_um"],
}


def test_generator_writes_every_file_with_the_documented_columns(tiny_project):
    out, cfg, sim = tiny_project
    bk = sim.block
    ids = bk.image_ids
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    expected = (["camera.toml", "gcp_image_px.csv", "gcps.csv", "observations_film.csv", "pos.csv",
                 "pos_calibration.toml", "project.toml"]
                + [f"scans/{i}.tif" for i in ids]
                + [f"truth/{n}" for n in ("truth.json", "truth_eo.csv", "truth_fiducials.csv",
                                          "truth_observations_film.csv", "truth_points.csv", "truth_scans.csv")])
    assert files == sorted(expected)
    truth = json.loads((out / "truth" / "truth.json").read_text())
    assert sorted(truth["files"]) == files
    assert not [p for p in out.parent.iterdir() if ".partial-" in p.name or ".old-" in p.name]

    proj = tomllib.loads((out / "project.toml").read_text())
    assert proj["project"]["name"] == "sample" and proj["project"]["crs"] == "EPSG:32632"
    assert (out / proj["project"]["work_dir"]).resolve() == (out.parent / "work").resolve()
    for key, rel in proj["inputs"].items():
        assert (out / rel).exists(), key
    cam = tomllib.loads((out / "camera.toml").read_text())
    assert cam["camera"]["kind"] == "film" and cam["camera"]["focal_length_mm"] == bk.camera.focal_mm
    assert len(cam["fiducials"]["ids"]) == 8 and np.allclose(cam["fiducials"]["xy_mm"], bk.camera.fiducials_mm)
    assert cam["fiducials"]["mark"]["shape"] == "dot_ring" and cam["fiducials"]["mark"]["polarity"] == "bright"
    assert tuple(cam["distortion"]["radial_k"]) == bk.camera.radial_k

    tables = {}
    for name, cols in DOC_COLUMNS.items():
        header, rows = read_table(out / name)
        assert header == cols, name
        tables[name] = rows
    off = np.array(truth["origin_offset_m"])
    assert np.allclose(off[:2], cfg.generate.origin_offset_m) and off[2] == 0.0
    pos = tables["pos.csv"]
    assert [r["image"] for r in pos] == ids
    xyz = np.array([[float(r[k]) for k in ("x_m", "y_m", "z_m")] for r in pos]) - off
    assert np.abs(xyz - bk.pos.antenna_xyz_m).max() < 1e-4
    angles = np.array([[float(r[k]) for k in ("phi_deg", "omega_deg", "kappa_deg")] for r in pos]) * DEG
    assert np.abs(np.angle(np.exp(1j * (angles - bk.pos.angles_rad)))).max() < 1e-8
    assert [int(r["strip"]) for r in pos] == list(bk.pos.strip + 1)
    gcps = tables["gcps.csv"]
    assert {r["role"] for r in gcps} == {"control", "check"}
    assert all((r["role"] == "check") == r["id"].startswith("CHK") for r in gcps)
    obs = tables["observations_film.csv"]
    # with scans, the surveyed points are measured in the scans (gcp_image_px.csv), not in the film file
    surveyed = set(int(k) for k in bk.ground.point_index)
    tie = np.array([int(k) not in surveyed for k in bk.observations.point_index])
    assert len(obs) == int(tie.sum()) and not any(r["point"].startswith(("GCP_", "CHK")) for r in obs)
    xy = np.array([[float(r["x_mm"]), float(r["y_mm"])] for r in obs])
    assert np.abs(xy - bk.observations.xy_film_mm[tie]).max() < 1e-6
    assert {float(r["sigma_um"]) for r in obs} == {sim.params.image_sigma_um}

    # manual measurements in scan pixels: the truth plus noise of the documented sigma
    st = scans_truth(out)
    _, tobs = read_table(out / "truth" / "truth_observations_film.csv")
    true_film = {(r["point"], r["image"]): (float(r["x_mm"]), float(r["y_mm"])) for r in tobs}
    manual = tables["gcp_image_px.csv"]
    assert manual and all(r["point"].startswith(("GCP_", "CHK")) for r in manual)
    n_surveyed_obs = sum(1 for k in bk.observations.point_index if bk.point_ids[k].startswith(("GCP_", "CHK")))
    assert len(manual) == n_surveyed_obs
    res = np.array([np.array([float(r["col_px"]), float(r["row_px"])])
                    - pixel_from_film(affine(st[r["image"]]), [true_film[(r["point"], r["image"])]])[0]
                    for r in manual])
    sigma = cfg.generate.manual_sigma_px
    assert {float(r["sigma_px"]) for r in manual} == {sigma}
    lo, hi = chi2_band(res.size)
    assert lo < float(np.sum((res / sigma) ** 2)) < hi

    # scans: 8-bit single band, tiled 256, deflate, no CRS, of the recorded size
    for image, row in st.items():
        with open_scan(out / row["file"]) as ds:
            assert ds.count == 1 and ds.dtypes[0] == "uint8" and ds.crs is None
            assert ds.block_shapes[0] == (256, 256)
            assert ds.compression is not None and ds.compression.value.lower() == "deflate"
            assert (ds.height, ds.width) == (int(row["rows_px"]), int(row["cols_px"]))
    assert {int(r["rotation_deg"]) for r in st.values()} == {0, 90, 180, 270}
    assert [image for image, r in st.items() if r["mirrored"] == "1"] == [ids[0]]
    _, tpts = read_table(out / "truth" / "truth_points.csv")
    assert len(tpts) == len(bk.point_ids)
    assert np.abs(np.array([[float(r[k]) for k in ("x_m", "y_m", "z_m")] for r in tpts]) - off
                  - sim.truth.points_m).max() < 1e-5
    assert len(truth["strips"]) == sim.params.n_strips
    assert np.allclose(truth["lever_arm_m"], sim.truth.lever_arm_m)


def test_a_failed_run_leaves_the_previous_project_untouched(tmp_path, monkeypatch):
    cfg = generate.load_config(tiny_config(tmp_path, 500.0))
    out = generate.write_project(tmp_path / "proj", cfg, work_dir=tmp_path / "work")
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    calls = []

    def failing_render(*args, **kwargs):
        calls.append(1)
        if len(calls) > 2:
            raise KeyboardInterrupt("killed")  # as a Ctrl-C during the third scan
        return real_render(*args, **kwargs)

    real_render = generate.render_scan
    monkeypatch.setattr(generate, "render_scan", failing_render)
    with pytest.raises(KeyboardInterrupt):
        generate.write_project(out, replace(cfg, generate=replace(cfg.generate, seed=123)),
                               work_dir=tmp_path / "work")
    after = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["proj", "tiny_500.toml"]
    # a successful second run replaces the project as a whole
    monkeypatch.setattr(generate, "render_scan", real_render)
    generate.write_project(out, replace(cfg, generate=replace(cfg.generate, seed=123)), work_dir=tmp_path / "work")
    assert (out / "pos.csv").read_bytes() == before[out / "pos.csv"]  # same block ...
    assert (out / "gcp_image_px.csv").read_bytes() != before[out / "gcp_image_px.csv"]  # ... other scan noise
    assert sorted(p.name for p in tmp_path.iterdir()) == ["proj", "tiny_500.toml"]


def test_a_killed_run_leaves_no_project_and_the_next_run_cleans_up(tmp_path):
    import os
    import signal
    import time

    cfg = tiny_config(tmp_path, 150.0)
    out = tmp_path / "proj"
    proc = subprocess.Popen([sys.executable, "-m", "sample_data.generate", "--config", str(cfg), "--out", str(out),
                             "--work-dir", str(tmp_path / "w")], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    partial = tmp_path / f".proj.partial-{proc.pid}"
    deadline = time.monotonic() + 60
    while not (partial / "scans").is_dir() or not any((partial / "scans").iterdir()):
        assert proc.poll() is None and time.monotonic() < deadline, "the generator ended before it could be killed"
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert not out.exists() and partial.is_dir()  # no half-written project, only its temporary folder
    generate.write_project(out, generate.load_config(tiny_config(tmp_path, 500.0)), work_dir=tmp_path / "w")
    assert (out / "truth" / "truth.json").is_file() and not partial.exists()


def test_generator_refuses_to_overwrite_a_folder_that_is_not_a_sample(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(generate.GenerateError, match="not a generated sample project"):
        generate.write_project(tmp_path / "mine", generate.load_config(tiny_config(tmp_path, 500.0)))
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def test_cli_writes_observations_only_and_reports_bad_config(tmp_path):
    cfg = tiny_config(tmp_path, 500.0)
    run = subprocess.run([sys.executable, "-m", "sample_data.generate", "--config", str(cfg), "--out",
                          str(tmp_path / "obs"), "--no-scans", "--work-dir", str(tmp_path / "w")],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "wrote" in run.stderr
    out = tmp_path / "obs"
    assert not (out / "scans").exists() and not (out / "gcp_image_px.csv").exists()
    proj = tomllib.loads((out / "project.toml").read_text())
    assert "scans" not in proj["inputs"] and proj["inputs"]["film_points"] == "observations_film.csv"
    bad = tmp_path / "bad.toml"
    bad.write_text("[block]\nn_strip = 3\n")
    run = subprocess.run([sys.executable, "-m", "sample_data.generate", "--config", str(bad), "--out",
                          str(tmp_path / "x")], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and "n_strip" in run.stderr and "n_strips" in run.stderr
    assert not (tmp_path / "x").exists()


def test_sample_config_sizes_the_sample_as_planned():
    cfg = generate.load_config(SAMPLE_TOML)
    sim = simulate_block(cfg.block)
    assert (cfg.block.n_strips, cfg.block.images_per_strip) == (3, 7)
    assert (cfg.block.forward_overlap, cfg.block.side_overlap) == (0.6, 0.3)
    g = scan_geometry("x", np.random.default_rng(0), cfg.scan, rotation_deg=0)
    assert all(2500 <= n <= 3500 for n in g.shape_px)
    rot, mir = generate.scan_layout(cfg.generate, len(sim.block.image_ids))
    assert {90, 180} <= set(rot) and sum(mir) == 1


def test_min_tie_rays_keeps_only_multi_ray_tie_points_and_every_surveyed_point():
    """min_tie_rays = 3 drops the tie points seen in two images only; control and check points stay."""
    base = BlockParams(seed=3, n_strips=2, images_per_strip=5, points_per_footprint=6, n_check=6)
    two, three = simulate_block(base), simulate_block(replace(base, min_tie_rays=3))
    for sim, k in ((two, 2), (three, 3)):
        b = sim.block
        rays = np.bincount(b.observations.point_index, minlength=len(b.point_ids))
        tie = np.array([n.startswith("T") for n in b.point_ids])
        assert rays[tie].min() == k
        assert rays[~tie].min() >= 2
    assert sum(n.startswith(("GCP", "CHK")) for n in three.block.point_ids) == \
        sum(n.startswith(("GCP", "CHK")) for n in two.block.point_ids)
    assert 0 < sum(n.startswith("T") for n in three.block.point_ids) < sum(n.startswith("T") for n in two.block.point_ids)
