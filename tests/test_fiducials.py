"""Fiducial detection on synthetic and real-mark scans (matching/fiducials/).

The synthetic scans are drawn here, independently of the detector: a film canvas (scanner border, film base,
textured image area, a data strip) warped onto the scan by a known affine (scanner scale, orientation, small
rotation, film deformation), fiducial marks drawn by 6 x 6 supersampling of their exact shapes at their true
film positions, dust, a blot, Gaussian noise.
"""

from __future__ import annotations

import glob
import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
import pytest

from adjustment.camera import Camera
from matching.fiducials import (ALL_ORIENTATIONS, DetectionOptions, DrawnMark, FiducialDetectionError,
                                MarkDescriptionError, MarkTemplate, Orientation, detect_fiducials, find_frame,
                                inner_orientation, learn_template, overview_from_reader, render_mark)
from sample_data.render import dot_ring_patches

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

RC30_IDS = ("1", "2", "3", "4", "5", "6", "7", "8")
RC30_MM = np.array([[-112, 112], [112, 112], [112, -112], [-112, -112],
                    [0, 113.5], [113.5, 0], [0, -113.5], [-113.5, 0]], float)
STRIP_MM = (-121.0, -116.0, -60.0, 90.0)  # data strip left of the image area, off-centre in y
RC30 = Camera(name="RC30 test", focal_mm=153.84, format_mm=(230.0, 230.0), fiducial_ids=RC30_IDS,
              fiducials_mm=RC30_MM)
DOT_RING = DrawnMark(shape="dot_ring", diameter_mm=1.6, line_mm=0.15, polarity="bright", dot_mm=0.5)
NOISE_DN = 3.0
MARK_DN, BACKING_DN = 230.0, 20.0  # bright mark on a dark disc of radius 2.5 mm


def scan_from_film(pixel_um, rot_deg=0, mirrored=False, angle_deg=0.0, deform=(0.0, 0.0, 0.0)):
    """Truth 2x2 matrix: scan px per film mm (colrow = c + M xy), film deformation (ex, ey, shear) included."""
    rs = np.linalg.matrix_power(np.array([[0.0, 1.0], [-1.0, 0.0]]), rot_deg // 90)  # ccw on screen
    mx = np.diag([-1.0, 1.0]) if mirrored else np.eye(2)
    a = math.radians(angle_deg)
    small = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
    ex, ey, sh = deform
    return (1000.0 / pixel_um) * small @ rs @ np.diag([1.0, -1.0]) @ mx @ np.array([[1 + ex, sh], [0, 1 + ey]])


@lru_cache(maxsize=4)
def film_canvas(seed: int, res_mm: float = 0.1):
    """Grey values of the film (and what lies around it) on a grid of res_mm over +-126 mm, row 0 at y = +126."""
    rng = np.random.default_rng(seed)
    n = int(round(252 / res_mm))

    def idx(v_mm):  # first grid index at or beyond film coordinate v (x; for y use -v)
        return int(np.clip(np.ceil((v_mm + 126) / res_mm - 0.5), 0, n))

    img = np.full((n, n), 6.0, np.float32)  # scanner border
    img[idx(-122):idx(122), idx(-122):idx(122)] = 30.0  # film base
    field = cv2.GaussianBlur(cv2.resize(rng.random((64, 64)).astype(np.float32), (256, 256),
                                        interpolation=cv2.INTER_LINEAR), (0, 0), 1.2)
    field = cv2.resize(field, (n, n), interpolation=cv2.INTER_CUBIC)
    field = (field - field.min()) / (field.max() - field.min())
    a = slice(idx(-115), idx(115))
    img[a, a] = 60.0 + 150.0 * field[a, a]
    x0, x1, y0, y1 = STRIP_MM  # data strip: 30 x 4 blocks of "text"
    rows, cols = slice(idx(-y1), idx(-y0)), slice(idx(x0), idx(x1))
    pattern = (rng.random((30, 4)) > 0.5).astype(np.float32) * 160.0 + 40.0
    h, w = img[rows, cols].shape
    img[rows, cols] = cv2.resize(pattern, (w, h), interpolation=cv2.INTER_NEAREST)
    return img, res_mm


def draw_dot_rings(img, m, c, xy_mm, ss=6):
    """Draw dot_ring marks (exact area coverage by ss x ss supersampling) at film positions xy_mm."""
    rows, cols = img.shape
    for r0, c0, disc, mark in dot_ring_patches(m, c, xy_mm, ss):
        n = disc.shape[0]
        rs0, cs0, rs1, cs1 = max(0, r0), max(0, c0), min(rows, r0 + n), min(cols, c0 + n)
        if rs1 <= rs0 or cs1 <= cs0:
            continue
        loc = (slice(rs0 - r0, rs1 - r0), slice(cs0 - c0, cs1 - c0))
        sl = (slice(rs0, rs1), slice(cs0, cs1))
        bg = img[sl] * (1 - disc[loc]) + BACKING_DN * disc[loc]
        img[sl] = bg * (1 - mark[loc]) + MARK_DN * mark[loc]


def embed_crops(img, crops, crop_um, xy_mm, m, c, ss=4):
    """Paste crops (standard orientation, centred on their mark, crop_um px) at film positions by a
    supersampled warp; the true mark position is the crop centre mapped into the scan."""
    rows, cols = img.shape
    for crop, (fx, fy) in zip(crops, xy_mm):
        h, w = crop.shape
        a = m @ np.diag([crop_um / 1000.0, -crop_um / 1000.0])  # scan px per crop px
        centre = c + m @ np.array([fx, fy])
        corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]]) - [(w - 1) / 2, (h - 1) / 2]
        sc = corners @ a.T + centre
        c0, r0 = np.floor(sc.min(0)).astype(int) - 2
        pw, ph = np.ceil(sc.max(0)).astype(int) + 3 - [c0, r0]
        ai = np.linalg.inv(a)  # supersampled patch px -> crop px
        lin = ai / ss
        off = ai @ (np.array([c0, r0]) + 0.5 / ss - 0.5 - centre) + [(w - 1) / 2, (h - 1) / 2]
        big = cv2.warpAffine(crop.astype(np.float32), np.hstack([lin, off[:, None]]), (pw * ss, ph * ss),
                             flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=-1.0)
        valid = big >= 0
        val = np.where(valid, big, 0).reshape(ph, ss, pw, ss).sum(axis=(1, 3))
        full = valid.reshape(ph, ss, pw, ss).all(axis=(1, 3))
        rs0, cs0, rs1, cs1 = max(0, r0), max(0, c0), min(rows, r0 + ph), min(cols, c0 + pw)
        loc = (slice(rs0 - r0, rs1 - r0), slice(cs0 - c0, cs1 - c0))
        patch = img[rs0:rs1, cs0:cs1]
        patch[full[loc]] = (val / ss ** 2)[loc][full[loc]]


@dataclass
class Scene:
    image: np.ndarray
    true_px: np.ndarray  # (n, 2) where the marks were drawn
    true_xy_mm: np.ndarray  # (n, 2) where on the film (calibrated + placement noise)
    m: np.ndarray
    c: np.ndarray
    pixel_um: float


def make_scene(*, pixel_um=100.0, rot_deg=0, mirrored=False, angle_deg=0.4, deform=(3e-4, -2e-4, 1e-4),
               offset_px=(37.3, -21.6), mark_sigma_px=0.0, seed=0, dust=150, blot=None, displace=None,
               xy_mm=RC30_MM, crops=None, crop_um=20.0, crop_gain=(1.0, 0.0)) -> Scene:
    """A synthetic scan of the test film canvas with marks (dot_rings, or real crops) at xy_mm."""
    rng = np.random.default_rng(seed)
    s = 1000.0 / pixel_um
    n = int(round(255 * s))
    rows, cols = n, n + 40
    m = scan_from_film(pixel_um, rot_deg, mirrored, angle_deg, deform)
    c = np.array([(cols - 1) / 2 + offset_px[0], (rows - 1) / 2 + offset_px[1]])
    canvas, res = film_canvas(seed % 2)
    x0 = -126 + res / 2
    a = np.hstack([m @ np.diag([res, -res]), (c + m @ np.array([x0, -x0]))[:, None]])
    img = cv2.warpAffine(canvas, a, (cols, rows), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=6.0)
    true_xy = xy_mm + rng.normal(0, mark_sigma_px * pixel_um / 1000.0, xy_mm.shape)
    if displace is not None:
        i, d_px = displace
        true_xy[i] += np.linalg.solve(m, np.asarray(d_px, float))
    if crops is None:
        draw_dot_rings(img, m, c, true_xy)
    else:
        gain, offset = crop_gain
        embed_crops(img, [gain * k + offset for k in crops], crop_um, true_xy, m, c)
    true_px = c + true_xy @ m.T
    if blot is not None:
        cv2.circle(img, tuple(int(v) for v in true_px[blot]), int(2.0 * s), 90.0, -1)
    for _ in range(dust):
        p = (int(rng.integers(0, cols)), int(rng.integers(0, rows)))
        cv2.circle(img, p, int(rng.integers(1, 3)), float(rng.choice([0.0, 255.0])), -1)
    noise = np.empty(img.shape, np.float32)
    cv2.setRNGSeed(seed)
    cv2.randn(noise, 0.0, NOISE_DN)  # Gaussian, much faster than numpy's for 10-30 Mpx
    img += noise
    np.maximum(img, 0.0, out=img)
    return Scene(cv2.convertScaleAbs(img), true_px, true_xy, m, c, pixel_um)  # rounded, saturated to uint8


def reader(img):
    """A window reader over an in-memory array, as the pipeline's rasterio reader behaves."""
    def read_window(row0, col0, height, width):
        return img[row0:row0 + height, col0:col0 + width]
    return read_window


def localisation_sigma_px(template: np.ndarray, contrast_dn: float, noise_dn: float) -> float:
    """Cramer-Rao bound (px) of a translation estimate: noise / sqrt(sum of the squared template gradient)."""
    g = np.gradient(template.astype(float) * contrast_dn)
    return noise_dn / math.sqrt(min(float(np.sum(g[0] ** 2)), float(np.sum(g[1] ** 2))))


# the localisation tolerance: 5 x the noise's Cramer-Rao bound, plus 0.05 px for the interpolation bias of
# the least-squares matching on a template resampled by cubic convolution
TOL_100UM = 5 * localisation_sigma_px(render_mark(DOT_RING, 100.0).image, MARK_DN - BACKING_DN, NOISE_DN) + 0.05


# ---------------------------------------------------------------------------------------------------------
# building blocks


def test_orientation_apply_agrees_with_scan_from_film():
    """A template pixel at a film offset lands where Orientation.scan_from_film puts that offset."""
    t = np.zeros((7, 9), np.float32)
    t[1, 6] = 1.0  # col +2, row -2 from the centre (4, 3): film offset (+2, +2) px in the standard orientation
    for o in ALL_ORIENTATIONS:
        a = o.apply(t)
        r, cc = np.argwhere(a == 1.0)[0]
        centre = np.array([(a.shape[1] - 1) / 2, (a.shape[0] - 1) / 2])
        expect = o.scan_from_film() @ np.array([2.0, 2.0])
        np.testing.assert_allclose([cc, r] - centre, expect, atol=1e-12, err_msg=str(o))


def test_render_mark_is_centred_and_validated():
    for shape in ("dot", "ring", "dot_ring", "cross"):
        t = render_mark(DrawnMark(shape=shape, diameter_mm=1.6, line_mm=0.2), 40.0, angle_rad=0.3).image
        assert t.shape[0] % 2 == 1 and t.shape[1] % 2 == 1
        rr, cc = np.indices(t.shape)
        centroid = np.array([(cc * t).sum(), (rr * t).sum()]) / t.sum()
        np.testing.assert_allclose(centroid, [(t.shape[1] - 1) / 2, (t.shape[0] - 1) / 2], atol=1e-3)
    dark = render_mark(DrawnMark(shape="dot", diameter_mm=1.0, polarity="dark"), 50.0).image
    assert dark[dark.shape[0] // 2, dark.shape[1] // 2] == 0.0 and dark[0, 0] == 1.0
    with pytest.raises(MarkDescriptionError, match="shapes are"):
        DrawnMark(shape="star", diameter_mm=1.0)
    with pytest.raises(MarkDescriptionError, match="line_mm < diameter_mm / 2"):
        DrawnMark(shape="ring", diameter_mm=1.0, line_mm=0.6)
    with pytest.raises(MarkDescriptionError, match="constant"):
        MarkTemplate(image=np.ones((9, 9)), pixel_um=20.0)


def test_overview_is_the_block_mean_and_a_given_overview_gives_the_same_detection():
    sc = make_scene(seed=3)
    ov, f = overview_from_reader(reader(sc.image), sc.image.shape, max_px=512, max_strip_px=200_000)
    assert f == math.ceil(max(sc.image.shape) / 512)
    h, w = ov.shape
    ref = sc.image[:h * f, :w * f].astype(np.float64).reshape(h, f, w, f).mean(axis=(1, 3))
    np.testing.assert_allclose(ov, ref, atol=1e-3)
    opts = DetectionOptions(data_strip_mm=STRIP_MM)
    a = detect_fiducials(reader(sc.image), sc.image.shape, RC30, 100.0, DOT_RING, options=opts)
    b = detect_fiducials(reader(sc.image), sc.image.shape, RC30, 100.0, DOT_RING, options=opts, overview=ov)
    np.testing.assert_allclose(a.colrow_px, b.colrow_px, atol=1e-6)


# ---------------------------------------------------------------------------------------------------------
# synthetic RC30-like scans


@pytest.mark.parametrize("orientation", ALL_ORIENTATIONS, ids=str)
def test_every_fiducial_is_found_in_every_orientation(orientation):
    sc = make_scene(rot_deg=orientation.rotation_deg, mirrored=orientation.mirrored,
                    seed=orientation.rotation_deg // 90 + 4 * orientation.mirrored)
    det = detect_fiducials(reader(sc.image), sc.image.shape, RC30, 100.0, DOT_RING, image="syn",
                           options=DetectionOptions(data_strip_mm=STRIP_MM))
    assert det.orientation == orientation and not det.ambiguous
    assert det.found.all() and np.all(det.scores > 0.8)
    err = np.linalg.norm(det.colrow_px - sc.true_px, axis=1)
    assert err.max() < TOL_100UM, (err, TOL_100UM)
    assert np.linalg.norm(det.frame.center_px - sc.c) < 1.0 * 1000 / 100  # frame centre within 1 mm


def test_a_16_bit_negative_with_dark_marks():
    """The scan inverted (a negative: dark marks, dark image area on a bright base) and stored as uint16."""
    sc = make_scene(rot_deg=180, seed=12)
    neg = (65535 - sc.image.astype(np.uint16) * 257).astype(np.uint16)
    dark = DrawnMark(shape="dot_ring", diameter_mm=1.6, line_mm=0.15, polarity="dark", dot_mm=0.5)
    det = detect_fiducials(reader(neg), neg.shape, RC30, 100.0, dark, options=DetectionOptions(data_strip_mm=STRIP_MM))
    assert det.orientation == Orientation(180, False) and det.found.all()
    assert np.linalg.norm(det.colrow_px - sc.true_px, axis=1).max() < TOL_100UM


def test_inner_orientation_recovers_the_affine_film_deformation_at_75um():
    """Marks placed with 0.3 px noise (the simulated measurement noise) on a deformed, turned, mirrored
    film: RMS within 1.5 x that noise, the affine parameters within 3 sigma of the truth."""
    sigma_px, pixel = 0.3, 75.0
    deform = (4e-4, -3e-4, 2e-4)
    sc = make_scene(pixel_um=pixel, rot_deg=270, mirrored=True, angle_deg=-1.2, deform=deform,
                    offset_px=(140.0, -95.0), mark_sigma_px=sigma_px, seed=11)
    res = inner_orientation(reader(sc.image), sc.image.shape, RC30, pixel, DOT_RING, image="s75",
                            options=DetectionOptions(data_strip_mm=STRIP_MM))
    assert res.status == "ok", res.status
    io = res.interior
    assert res.detections.orientation == Orientation(270, True)
    assert io.used.all() and not io.rejections
    sigma_um = sigma_px * pixel
    assert io.rms_um < 1.5 * sigma_um
    mi = np.linalg.inv(sc.m)
    t = -mi @ sc.c
    truth = np.array([t[0], mi[0, 0], mi[0, 1], t[1], mi[1, 0], mi[1, 1]])
    z = (io.params - truth) / io.params_sigma
    assert np.all(np.abs(z) < 3), z
    assert io.mirrored
    assert math.degrees(io.rotation_rad) % 360 == pytest.approx(270 - 1.2, abs=0.05)
    sx, sy = io.scale_um_per_px
    assert sx == pytest.approx(pixel / (1 + deform[0]), abs=3 * sigma_um / (224 * 1000 / pixel) * pixel)
    assert sy == pytest.approx(pixel / math.hypot(deform[2], 1 + deform[1]),
                               abs=3 * sigma_um / (224 * 1000 / pixel) * pixel)


def test_a_blot_over_one_mark_leaves_it_unfound_and_the_rest_fitted():
    sc = make_scene(blot=2, seed=4)
    res = inner_orientation(reader(sc.image), sc.image.shape, RC30, 100.0, DOT_RING, image="blot",
                            options=DetectionOptions(data_strip_mm=STRIP_MM))
    assert res.status == "ok"
    assert list(res.detections.found) == [True, True, False, True, True, True, True, True]
    assert res.interior.used.sum() == 7 and "not measured: 3" in res.interior.notes[0]


def test_a_blot_over_half_a_mark_biases_it_and_data_snooping_rejects_it():
    """A dark blot over half of mark 3 pulls its match by about 0.2 px: far above the 0.03 px of the others."""
    sc = make_scene(seed=4)
    img = sc.image.copy()
    p = sc.true_px[2]
    cv2.circle(img, (int(p[0] + 8), int(p[1])), 9, 20, -1)  # the ring's radius is 8 px
    res = inner_orientation(reader(img), img.shape, RC30, 100.0, DOT_RING, image="half-blot",
                            options=DetectionOptions(data_strip_mm=STRIP_MM))
    assert res.status == "ok" and res.detections.found[2]
    io = res.interior
    assert io.rejected_ids == ("3",) and io.used.sum() == 7
    assert np.hypot(*io.residuals_um[2]) > 5 * io.rms_um


def test_a_mark_displaced_by_10_px_is_rejected_by_data_snooping():
    sc = make_scene(displace=(5, (6.0, 8.0)), seed=5)
    res = inner_orientation(reader(sc.image), sc.image.shape, RC30, 100.0, DOT_RING, image="shifted",
                            options=DetectionOptions(data_strip_mm=STRIP_MM))
    assert res.status == "ok"
    io = res.interior
    assert io.rejected_ids == ("6",)
    assert "w-test" in io.rejections[0].reason and "rejected and re-fitted" in io.rejections[0].reason
    assert np.hypot(*io.residuals_um[5]) == pytest.approx(10 * 100.0, rel=0.05)
    assert io.rms_um < 0.5 * 100.0


def test_blank_truncated_and_unreadable_scans_fail_per_image():
    opts = DetectionOptions(data_strip_mm=STRIP_MM)
    blank = np.full((2550, 2590), 128, np.uint8)
    res = inner_orientation(reader(blank), blank.shape, RC30, 100.0, DOT_RING, image="blank", options=opts)
    assert res.status.startswith("failed: image blank: no fiducial mark found")
    assert res.interior is None and not res.ok
    sc = make_scene(seed=6)
    truncated = sc.image[:1500]  # the file ends early; the header still says 2550 rows
    res = inner_orientation(reader(truncated), sc.image.shape, RC30, 100.0, DOT_RING, image="cut", options=opts)
    assert res.status.startswith("failed: image cut: read_window") and "truncated" in res.status
    with pytest.raises(FiducialDetectionError, match="truncated"):
        inner_orientation(reader(truncated), sc.image.shape, RC30, 100.0, DOT_RING, image="cut", options=opts,
                          raise_errors=True)

    def broken(row0, col0, height, width):
        raise OSError("TIFFReadEncodedTile() failed")
    res = inner_orientation(broken, sc.image.shape, RC30, 100.0, DOT_RING, image="bad", options=opts)
    assert res.status == "failed: image bad: OSError: TIFFReadEncodedTile() failed"
    rgb = np.dstack([sc.image] * 3)  # bands last, as pipeline/rasters.py returns an RGB scan: read as grey
    res = inner_orientation(reader(rgb), sc.image.shape, RC30, 100.0, DOT_RING, image="rgb", options=opts)
    assert res.ok
    five = np.dstack([sc.image] * 5)
    res = inner_orientation(reader(five), sc.image.shape, RC30, 100.0, DOT_RING, image="five", options=opts)
    assert "must return one band" in res.status
    with pytest.raises(MarkDescriptionError):  # a bad mark description is not a bad image: it raises
        inner_orientation(reader(sc.image), sc.image.shape, RC30, 100.0, {"1": None}, image="x")


def test_symmetric_layout_without_a_data_strip_is_reported_ambiguous():
    sc = make_scene(rot_deg=90, seed=7)
    res = inner_orientation(reader(sc.image), sc.image.shape, RC30, 100.0, DOT_RING, image="sym")
    assert res.status.startswith("failed: image sym: the film's orientation is ambiguous")
    assert res.detections.ambiguous
    res = inner_orientation(reader(sc.image), sc.image.shape, RC30, 100.0, DOT_RING, image="sym",
                            options=DetectionOptions(orientations=(Orientation(90, False),)))
    assert res.ok and res.detections.orientation == Orientation(90, False)


def test_residuals_above_the_threshold_are_reported():
    sc = make_scene(seed=8, mark_sigma_px=0.3)
    res = inner_orientation(reader(sc.image), sc.image.shape, RC30, 100.0, DOT_RING, image="tight",
                            options=DetectionOptions(data_strip_mm=STRIP_MM), max_rms_um=1.0)
    assert res.status.startswith("residuals too large: ") and res.status.endswith(" um > 1.0 um")
    assert res.interior is not None


def test_template_learned_from_hand_measurements_finds_the_marks_of_another_frame():
    """Hand measurements (truth + 0.3 px) on one frame; the mean crop finds the marks of a turned,
    mirrored frame; the mean hand error shifts all marks alike, which the affine's translation absorbs."""
    rng = np.random.default_rng(9)
    a = make_scene(seed=9, pixel_um=80.0, rot_deg=180)
    hand = a.true_px + rng.normal(0, 0.3, a.true_px.shape)
    tpl = learn_template(reader(a.image), a.image.shape, hand, 80.0, size_mm=2.6, fiducial_ids=RC30_IDS,
                         orientation=Orientation(180, False))
    assert isinstance(tpl, MarkTemplate) and tpl.image.shape == (33, 33)
    b = make_scene(seed=10, pixel_um=80.0, rot_deg=90, mirrored=True, mark_sigma_px=0.3)
    res = inner_orientation(reader(b.image), b.image.shape, RC30, 80.0, tpl, image="b",
                            options=DetectionOptions(data_strip_mm=STRIP_MM))
    assert res.ok, res.status
    err = res.detections.colrow_px - b.true_px
    err -= err.mean(axis=0)
    assert np.linalg.norm(err, axis=1).max() < 0.15
    assert res.interior.rms_um < 1.5 * 0.3 * 80.0
    per = learn_template(reader(a.image), a.image.shape, hand, 80.0, size_mm=2.6, fiducial_ids=RC30_IDS,
                         per_fiducial=True)
    assert sorted(per) == sorted(RC30_IDS)
    with pytest.raises(FiducialDetectionError, match="no measured fiducial"):
        learn_template(reader(a.image), a.image.shape, np.full((8, 2), np.nan), 80.0, 2.6)


# ---------------------------------------------------------------------------------------------------------
# real marks: the NAGAP / EarthExplorer crops embedded in simulated scans

NAGAP_TYPES = ["nagap/arc", "nagap/block", "nagap/curve", "nagap/notch", "nagap/triangle", "ee/block",
               "ee/notch"]
SIDE_IDS = ("L", "R", "T", "B")
SIDE_MM = np.array([[-112.0, 0.0], [112.0, 0.0], [0.0, 112.0], [0.0, -112.0]])


def _nagap_crops(kind):
    root = DATA / "nagap-94v3" / "fiducial_templates"
    if not root.exists():
        pytest.skip("../shared/data/nagap-94v3 not present")
    return [cv2.imread(glob.glob(str(root / kind / f"{s}.*"))[0], cv2.IMREAD_GRAYSCALE).astype(np.float32)
            for s in SIDE_IDS]


def _central_template(crop, margin=20, max_px=301):
    """The crop's central part (odd size, at most max_px, margin px inside its border), same centre."""
    h, w = crop.shape
    hh, hw = min(h - 2 * margin, max_px) // 2, min(w - 2 * margin, max_px) // 2
    m = np.float32([[1, 0, -((w - 1) / 2 - hw)], [0, 1, -((h - 1) / 2 - hh)]])  # exact, sub-pixel
    return cv2.warpAffine(crop, m, (2 * hw + 1, 2 * hh + 1), flags=cv2.INTER_CUBIC)


@pytest.mark.slow
@pytest.mark.shared_data
@pytest.mark.parametrize("kind", NAGAP_TYPES)
def test_real_mark_crops_are_found_within_0p3_px(kind):
    """The crop centre is the true centre; the crops (20 um, assumed) are pasted into a 50 um scan turned by a
    random orientation plus up to 1.5 deg, offset, at a random contrast, with noise; the detector gets the
    central part of each crop as its template and all 8 orientations to choose from."""
    crops = _nagap_crops(kind)
    rng = np.random.default_rng(NAGAP_TYPES.index(kind) + 100)
    o = ALL_ORIENTATIONS[int(rng.integers(0, 8))]
    gain = rng.uniform(0.55, 0.95)  # no saturation: contrast changes keep 0..255
    sc = make_scene(pixel_um=50.0, rot_deg=o.rotation_deg, mirrored=o.mirrored, angle_deg=rng.uniform(-1.5, 1.5),
                    offset_px=tuple(rng.uniform(-150, 150, 2)), seed=NAGAP_TYPES.index(kind), dust=0,
                    xy_mm=SIDE_MM, crops=crops, crop_um=20.0, crop_gain=(gain, rng.uniform(0, 255 * (1 - gain))))
    cam = Camera(name="nagap", focal_mm=152.3, fiducial_ids=SIDE_IDS, fiducials_mm=SIDE_MM)
    templates = {i: MarkTemplate(image=_central_template(k), pixel_um=20.0) for i, k in zip(SIDE_IDS, crops)}
    det = detect_fiducials(reader(sc.image), sc.image.shape, cam, 50.0, templates, image=kind,
                           options=DetectionOptions(data_strip_mm=STRIP_MM))
    assert det.orientation == o
    err = np.linalg.norm(det.colrow_px - sc.true_px, axis=1)
    assert det.found.all() and err.max() < 0.3, err


# ---------------------------------------------------------------------------------------------------------
# the real USGS browse frame

# Positions measured by hand on example_image.PNG (col, row px; +-0.5 px): the tips of the four mid-side
# sawtooth marks, and the edges of the image area (left 49.5, right 770.5, top 24.5, bottom 745.5). The
# SOURCE files give no reference positions (fid_mark_paper_results*.txt hold one value per image, probably
# flying heights), so these hand measurements are the reference.
TMA_IDS = ("T", "B", "L", "R")
TMA_HAND_PX = np.array([[409.0, 20.0], [411.0, 750.0], [44.5, 386.0], [779.5, 383.0]])
TMA_FRAME_PX = (410.0, 385.0, 721.0)  # centre col, centre row, side
TMA_FORMAT_MM = 228.6  # a 9 x 9 inch frame


def _usgs():
    path = DATA / "usgs-tma-browse" / "example_image.PNG"
    if not path.exists():
        pytest.skip("../shared/data/usgs-tma-browse not present")
    return cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)


@pytest.mark.shared_data
def test_usgs_browse_frame_is_located():
    """SOURCE.md says about 0.3 mm/px: the frame search starts from 762 px and must find the 721 px frame.

    Tolerance 1.5 px: the hand-measured edges are good to +-0.5 px each, and the frame's rounded corners and
    the marks protruding 5 px from its edges must not pull the fitted rectangle.
    """
    img = _usgs()
    fr = find_frame(img.astype(np.float32), img.shape, (TMA_FORMAT_MM, TMA_FORMAT_MM), 300.0)
    assert fr.found
    assert fr.center_px == pytest.approx(TMA_FRAME_PX[:2], abs=1.5)
    assert fr.size_px == pytest.approx((TMA_FRAME_PX[2], TMA_FRAME_PX[2]), abs=3.0)
    assert abs(math.degrees(fr.angle_rad)) < 0.3


@pytest.mark.shared_data
def test_usgs_browse_marks_learned_by_hand_are_found_again_and_on_a_turned_copy():
    """Templates learned from the hand-measured marks find the same positions on the browse (the sub-pixel
    re-centring of learn_template), and the marks of a copy turned by 90 deg + mirror + 0.7 deg, scaled by
    0.95, within 0.5 px (the browse samples the marks at 5-10 px, so its resampling alone moves them by a
    few tenths of a pixel)."""
    img = _usgs()
    pixel = TMA_FORMAT_MM * 1000 / TMA_FRAME_PX[2]
    centre = np.array([410.0, 384.5])  # where the lines T-B and L-R cross
    xy_mm = (TMA_HAND_PX - centre) * np.array([1.0, -1.0]) * pixel / 1000
    cam = Camera(name="TMA", focal_mm=152.0, format_mm=(TMA_FORMAT_MM, TMA_FORMAT_MM), fiducial_ids=TMA_IDS,
                 fiducials_mm=xy_mm)
    tpl = learn_template(reader(img), img.shape, TMA_HAND_PX, pixel, size_mm=7.0, fiducial_ids=TMA_IDS,
                         per_fiducial=True)
    det = detect_fiducials(reader(img), img.shape, cam, pixel, tpl, image="tma")
    assert det.orientation == Orientation() and det.found.all()
    np.testing.assert_allclose(det.colrow_px, TMA_HAND_PX, atol=0.1)
    # the fiducial regions: every mark within the search radius of where the frame predicts it
    pred = det.frame.center_px + xy_mm * np.array([1.0, -1.0]) * 1000 / pixel
    assert np.all(np.linalg.norm(pred - TMA_HAND_PX, axis=1) < DetectionOptions().search_radius_mm * 1000 / pixel)

    o = Orientation(90, True)
    a = math.radians(0.7)
    lin = 0.95 * np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]]) @ o.scan_from_film() \
        @ np.diag([1.0, -1.0])  # scan px of the copy per scan px of the browse
    shape = (900, 880)
    t = np.array([445.3, 452.8]) - lin @ centre
    turned = cv2.warpAffine(img, np.hstack([lin, t[:, None]]), (shape[1], shape[0]), flags=cv2.INTER_CUBIC,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=20)
    det2 = detect_fiducials(reader(turned), turned.shape, cam, pixel / 0.95, tpl, image="tma-turned")
    assert det2.orientation == o and not det2.ambiguous
    err = np.linalg.norm(det2.colrow_px - (TMA_HAND_PX @ lin.T + t), axis=1)
    assert det2.found.all() and err.max() < 0.5, err
