"""Inner orientation: transformation models, least-squares fit, data snooping (adjustment/interior.py)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy import stats

from adjustment.interior import (MIN_FIDUCIALS, InteriorOrientationError, TooFewFiducialsError, TransformModel,
                                 fit_interior, min_fiducials_for_snooping)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

RC30_IDS = ("1", "2", "3", "4", "5", "6", "7", "8")
RC30_MM = np.array([[-112, 112], [112, 112], [112, -112], [-112, -112],
                    [0, 113.5], [113.5, 0], [0, -113.5], [-113.5, 0]], float)
PIXEL_UM = 20.0


def scan_from_film(pixel_um=PIXEL_UM, rot_deg=0, mirrored=False, angle_deg=0.3, deform=(3e-4, -2e-4, 1e-4),
                   centre_px=(5751.2, 5633.9)):
    """Truth affine (matrix M, offset c) with colrow = c + M xy: scanner scale, orientation, film deformation."""
    k = rot_deg // 90
    rs = np.linalg.matrix_power(np.array([[0.0, 1.0], [-1.0, 0.0]]), k)  # ccw on screen, (col, row)
    d0 = np.diag([1.0, -1.0])
    mx = np.diag([-1.0, 1.0]) if mirrored else np.eye(2)
    a = math.radians(angle_deg)
    small = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
    ex, ey, sh = deform
    e = np.array([[1 + ex, sh], [0.0, 1 + ey]])
    return (1000.0 / pixel_um) * small @ rs @ d0 @ mx @ e, np.array(centre_px)


def affine_params_from(m, c):
    """Truth film_from_pixel parameters (a0, a1, a2, b0, b1, b2) of colrow = c + M xy."""
    mi = np.linalg.inv(m)
    t = -mi @ c
    return np.array([t[0], mi[0, 0], mi[0, 1], t[1], mi[1, 0], mi[1, 1]])


def test_min_fiducials_for_snooping_follows_the_redundancy_rule():
    assert min_fiducials_for_snooping("affine") == 5
    assert min_fiducials_for_snooping("similarity") == 4
    assert min_fiducials_for_snooping("projective") == 6
    assert min_fiducials_for_snooping("bilinear") == 9  # never with the 8-mark layout: flagged only


@pytest.mark.parametrize("model", list(TransformModel))
def test_exact_data_recovers_the_model_and_round_trips(model):
    """Exact data from a truth of each model: zero residuals; film <-> pixel round trips to 1e-9 mm."""
    m, c = scan_from_film(rot_deg=90, mirrored=False)
    colrow = c + RC30_MM @ m.T
    xy = RC30_MM
    if model is TransformModel.PROJECTIVE:  # film coordinates through a truth homography (scanner tilt)
        hm = np.linalg.inv(np.vstack([np.column_stack([m, c]), [0, 0, 1]]))
        hm[2, :2] = [2e-7, -1.5e-7]
        q = colrow @ hm[:, :2].T + hm[:, 2]
        xy = q[:, :2] / q[:, 2:]
    if model is TransformModel.BILINEAR:  # film coordinates through a truth bilinear map
        p = affine_params_from(m, c)
        cr = colrow[:, 0] * colrow[:, 1]
        xy = np.column_stack([p[0] + p[1] * colrow[:, 0] + p[2] * colrow[:, 1] + 4e-10 * cr,
                              p[3] + p[4] * colrow[:, 0] + p[5] * colrow[:, 1] - 3e-10 * cr])
    if model is TransformModel.SIMILARITY:
        m, c = scan_from_film(rot_deg=90, deform=(0, 0, 0))
        colrow = c + RC30_MM @ m.T
    io = fit_interior(colrow, xy, model=model, fiducial_ids=RC30_IDS, image="exact")
    assert io.redundancy == 16 - {"similarity": 4, "affine": 6, "projective": 8, "bilinear": 8}[model]
    assert io.rms_um < 1e-6
    assert not io.rejections
    np.testing.assert_allclose(io.film_from_pixel(colrow), xy, atol=1e-9)
    # a grid of film points over the whole format: film -> pixel -> film to 1e-9 mm and back
    g = np.stack(np.meshgrid(np.linspace(-115, 115, 9), np.linspace(-115, 115, 9)), axis=-1).reshape(-1, 2)
    px = io.pixel_from_film(g)
    np.testing.assert_allclose(io.film_from_pixel(px), g, atol=1e-9, rtol=0)
    np.testing.assert_allclose(io.pixel_from_film(io.film_from_pixel(px)), px, atol=1e-9 * 1000 / PIXEL_UM, rtol=0)
    assert io.pixel_from_film(g.reshape(9, 9, 2)).shape == (9, 9, 2)


def test_affine_fit_equals_an_independent_numpy_lstsq_and_cv2_on_exact_data():
    rng = np.random.default_rng(1)
    m, c = scan_from_film(rot_deg=270, mirrored=True)
    colrow = c + RC30_MM @ m.T + rng.normal(0, 0.4, (8, 2))
    io = fit_interior(colrow, RC30_MM, image="lstsq")
    # independent: x = A [1, c, r] solved per film coordinate
    design = np.column_stack([np.ones(8), colrow])
    ax, *_ = np.linalg.lstsq(design, RC30_MM[:, 0], rcond=None)
    ay, *_ = np.linalg.lstsq(design, RC30_MM[:, 1], rcond=None)
    np.testing.assert_allclose(io.params, np.r_[ax, ay], rtol=1e-9, atol=1e-9)
    # exact data on three fiducials: cv2.getAffineTransform
    sel = [0, 1, 2]
    exact = c + RC30_MM[sel] @ m.T
    io3 = fit_interior(exact, RC30_MM[sel], image="three")
    cvm = cv2.getAffineTransform(exact.astype(np.float32), RC30_MM[sel].astype(np.float32))
    ours = np.array([[io3.params[1], io3.params[2], io3.params[0]], [io3.params[4], io3.params[5], io3.params[3]]])
    np.testing.assert_allclose(ours, cvm, rtol=2e-5, atol=2e-4)  # cv2 works in float32 here
    assert io3.redundancy == 0 and np.all(np.isnan(io3.params_sigma))


def test_similarity_fit_equals_an_independent_complex_least_squares():
    rng = np.random.default_rng(2)
    for mirrored in (False, True):
        m, c = scan_from_film(rot_deg=180, mirrored=mirrored, deform=(0, 0, 0))
        colrow = c + RC30_MM @ m.T + rng.normal(0, 0.3, (8, 2))
        io = fit_interior(colrow, RC30_MM, model="similarity", image="sim")
        # z_film = alpha z_pix + beta with z_pix = col + i h row; the mirrored scan keeps row's sign
        h = 1 if mirrored else -1
        z_pix = colrow[:, 0] + 1j * h * colrow[:, 1]
        z_film = RC30_MM[:, 0] + 1j * RC30_MM[:, 1]
        (alpha, beta), *_ = np.linalg.lstsq(np.column_stack([z_pix, np.ones(8)]), z_film, rcond=None)
        assert io.handedness == h
        assert io.mirrored is mirrored
        np.testing.assert_allclose(io.params, [alpha.real, alpha.imag, beta.real, beta.imag], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("rot_deg,mirrored", [(0, False), (90, True), (270, False)])
def test_film_scale_shear_rotation_and_mirror_follow_the_truth(rot_deg, mirrored):
    ex, ey, sh = 4e-4, -3e-4, 2e-4
    m, c = scan_from_film(rot_deg=rot_deg, mirrored=mirrored, angle_deg=0.7, deform=(ex, ey, sh))
    io = fit_interior(c + RC30_MM @ m.T, RC30_MM, image="props")
    sx, sy = io.scale_um_per_px
    assert sx == pytest.approx(PIXEL_UM / (1 + ex), rel=1e-10)
    assert sy == pytest.approx(PIXEL_UM / math.hypot(sh, 1 + ey), rel=1e-10)
    assert io.shear_rad == pytest.approx(math.atan2(sh, 1 + ey), abs=1e-10)
    assert io.mirrored is mirrored
    expect = math.radians(rot_deg + 0.7)
    assert math.remainder(io.rotation_rad - expect, 2 * math.pi) == pytest.approx(0, abs=1e-9)
    summary = io.summary()
    assert summary["mirrored"] is mirrored and summary["model"] == "affine"
    assert json.dumps(summary)  # plain types only


def test_noise_sigma0_and_parameter_sigmas_are_consistent_with_the_simulation():
    """300 seeded simulations of 8 fiducials with 0.3 px noise: sigma0, RMS and the parameter sigmas."""
    rng = np.random.default_rng(3)
    noise_px = 0.3
    noise_um = noise_px * PIXEL_UM
    m, c = scan_from_film(rot_deg=0, mirrored=False)
    truth = affine_params_from(m, c)
    trials, z, s02, rms = 300, [], [], []
    for _ in range(trials):
        colrow = c + RC30_MM @ m.T + rng.normal(0, noise_px, (8, 2))
        io = fit_interior(colrow, RC30_MM, image="noise", snooping=False)
        z.append((io.params - truth) / io.params_sigma)
        s02.append(io.sigma0_um ** 2)
        rms.append(io.rms_um)
    z = np.array(z)
    # sigma0^2 r / sigma^2 ~ chi2(r): its mean is sigma^2 within 4 standard errors
    r = 10
    assert np.mean(s02) == pytest.approx(noise_um ** 2, abs=4 * noise_um ** 2 * math.sqrt(2 / r / trials))
    assert np.max(rms) < 1.5 * noise_um
    # (p - truth) / sigma_p ~ Student t with r dof: coverage of +-1 sigma within 4 binomial standard errors
    p1 = stats.t.cdf(1, r) - stats.t.cdf(-1, r)
    inside = np.mean(np.abs(z) < 1)
    assert inside == pytest.approx(p1, abs=4 * math.sqrt(p1 * (1 - p1) / z.size))
    assert np.mean(np.abs(z) < 3) > 0.97


@pytest.mark.parametrize("sigma_apriori", [None, 6.0])
def test_data_snooping_rejects_a_mark_displaced_by_10_px(sigma_apriori):
    rng = np.random.default_rng(4)
    noise_px = 0.3
    m, c = scan_from_film(rot_deg=90)
    truth = affine_params_from(m, c)
    colrow = c + RC30_MM @ m.T + rng.normal(0, noise_px, (8, 2))
    colrow[5] += [6.0, -8.0]  # 10 px
    io = fit_interior(colrow, RC30_MM, fiducial_ids=RC30_IDS, image="s01_0003", sigma_apriori_um=sigma_apriori)
    assert io.rejected_ids == ("6",)
    rej = io.rejections[0]
    assert rej.statistic > rej.critical and rej.rejected
    assert ("Baarda w-test" if sigma_apriori else "studentised w-test") in rej.reason
    assert rej.residual_um > 100
    assert not io.used[5] and io.used.sum() == 7 and io.redundancy == 8
    assert io.rms_um < 1.5 * noise_px * PIXEL_UM
    assert np.hypot(*io.residuals_um[5]) == pytest.approx(10 * PIXEL_UM, rel=0.1)  # against the re-fit
    assert np.all(np.abs(io.params - truth) < 4 * io.params_sigma)
    # the redundancy numbers of this small adjustment sum to the redundancy
    assert io.redundancy_numbers.sum() == pytest.approx(io.redundancy, abs=1e-9)


@pytest.mark.parametrize("sigma_apriori", [None, 0.3 * PIXEL_UM])
def test_data_snooping_false_alarms_stay_near_alpha(sigma_apriori):
    rng = np.random.default_rng(5)
    m, c = scan_from_film()
    alarms = 0
    for _ in range(300):
        colrow = c + RC30_MM @ m.T + rng.normal(0, 0.3, (8, 2))
        io = fit_interior(colrow, RC30_MM, image="h0", sigma_apriori_um=sigma_apriori)
        alarms += bool(io.rejections)
    # 16 coordinates tested at alpha = 0.001: at most 1.6 % of the images (Bonferroni); allow 3 x that
    assert alarms <= 15


def test_too_few_fiducials_to_reject_flags_but_keeps():
    rng = np.random.default_rng(6)
    m, c = scan_from_film()
    sel = [0, 1, 2, 3]
    colrow = c + RC30_MM[sel] @ m.T + rng.normal(0, 0.2, (4, 2))
    colrow[2] += [0.0, 12.0]
    io = fit_interior(colrow, RC30_MM[sel], fiducial_ids=RC30_IDS[:4], image="four", sigma_apriori_um=4.0)
    assert io.rejections and not io.rejections[0].rejected
    assert "needs 5 fiducials" in io.rejections[0].reason
    assert io.used.all()
    # five fiducials are enough for affine
    sel = [0, 1, 2, 3, 4]
    colrow = c + RC30_MM[sel] @ m.T + rng.normal(0, 0.2, (5, 2))
    colrow[4] += [12.0, 0.0]
    io = fit_interior(colrow, RC30_MM[sel], fiducial_ids=RC30_IDS[:5], image="five", sigma_apriori_um=4.0)
    assert io.rejected_ids == ("5",)


def test_missing_fiducials_are_skipped_and_too_few_raise_clearly():
    m, c = scan_from_film()
    colrow = c + RC30_MM @ m.T
    colrow[[1, 6]] = np.nan
    io = fit_interior(colrow, RC30_MM, fiducial_ids=RC30_IDS, image="s02_0001")
    assert io.used.sum() == 6 and "not measured: 2, 7" in io.notes[0]
    assert np.isnan(io.residuals_um[1]).all()
    colrow[2:] = np.nan
    with pytest.raises(TooFewFiducialsError, match=r"image s02_0001: 1 fiducials measured.*needs at least 3.*"
                                                   r"fiducials_manual.csv"):
        fit_interior(colrow, RC30_MM, fiducial_ids=RC30_IDS, image="s02_0001")
    with pytest.raises(TooFewFiducialsError, match="bilinear model needs at least 8"):
        fit_interior((c + RC30_MM @ m.T)[:7], RC30_MM[:7], model="bilinear", image="b")
    with pytest.raises(InteriorOrientationError, match="collinear"):
        line = np.array([[0, 0], [1, 1], [2, 2], [3, 3.0]])
        fit_interior(c + line @ m.T, line, image="line")
    with pytest.raises(InteriorOrientationError, match="must both be"):
        fit_interior(np.zeros((8, 2)), np.zeros((7, 2)), image="shape")
    with pytest.raises(ValueError):
        fit_interior(c + RC30_MM @ m.T, RC30_MM, model="polynomial", image="x")
    assert MIN_FIDUCIALS[TransformModel.AFFINE] == 3


def _hipp():
    root = DATA / "nagap-94v3"
    det_file = root / "hipp_results" / "detected_fiducials.json"
    if not det_file.exists():
        pytest.skip("../shared/data/nagap-94v3 not present")
    names = ["midside_left", "midside_top", "midside_right", "midside_bottom", "corner_top_left",
             "corner_top_right", "corner_bottom_left", "corner_bottom_right"]
    with open(root / "camera_model_intrinsics.csv") as f:
        row = next(csv.DictReader(f))
    xy = np.array([[float(row[n + "_x_mm"]), float(row[n + "_y_mm"])] for n in names])
    dets = json.loads(det_file.read_text())
    tf = {Path(k).name: np.array(v) for k, v in
          json.loads((root / "hipp_results" / "tf_matrix_2.json").read_text()).items()}
    return names, xy, dets, tf


@pytest.mark.shared_data
def test_real_nagap_fiducials_fit_like_hipp():
    """hipp's detections on 41 NAGAP 94V3 scans (20 um) against the OSL/1785 calibrated fiducials.

    hipp's affine (tf_matrix_2, raw px -> 20 um px centred on its principal point) is a least-squares fit of
    the same detections: our linear part times the 20 um grid must equal it, its offset must be one constant
    per image; the scans are 20 um so the fitted film scale is 20 um/px within the film's shrinkage.
    """
    names, xy, dets, tf = _hipp()
    rms = []
    for key, v in dets.items():
        colrow = np.array([v[n] if v[n] is not None else [np.nan, np.nan] for n in names], float)
        io = fit_interior(colrow, xy, fiducial_ids=names, image=Path(key).name)
        t = tf[Path(key).name]
        lin = np.diag([1.0, -1.0]) @ np.array([[io.params[1], io.params[2]], [io.params[4], io.params[5]]]) / 0.020
        np.testing.assert_allclose(lin, t[:2, :2], atol=1e-6)
        ok = io.used
        restituted = colrow[ok] @ t[:2, :2].T + t[:2, 2]
        film = io.film_from_pixel(colrow[ok])
        offset = restituted - np.column_stack([film[:, 0], -film[:, 1]]) / 0.020
        assert np.all(offset.std(axis=0) < 1e-3)
        assert all(abs(s - 20.0) < 0.01 for s in io.scale_um_per_px)
        assert not io.mirrored and abs(math.degrees(io.rotation_rad)) < 1
        assert not io.rejected_ids, (key, io.rejections)
        rms.append(io.rms_um)
    assert len(rms) == 41
    assert np.median(rms) < 10.0  # about 0.4 px of hipp's detector at 20 um
