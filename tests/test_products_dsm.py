"""The pure helpers of the orthophoto stage's DSM (orthophoto/dense.py, epipolar.py, grid.py). The DSM of the
rendered sample itself is tested in test_sample_end_to_end.py, which shares one run of the sample."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from adjustment.rotation import rotation_from_angles
from adjustment.stereo import make_model
from orthophoto.dense import ModelHeights, fuse_dsms, fuse_windows, refine_disparity
from orthophoto.epipolar import EpipolarGeometry, disparity_of_height, triangulate_disparity
from orthophoto.grid import Grid, fill_from_reference

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------------- pure helpers


def test_disparity_of_height_inverts_triangulation():
    """The disparity disparity_of_height gives for the point below the base's middle triangulates back to
    that point (a grid whose pixel (10, 10) sits on the point's left image)."""
    R = rotation_from_angles(np.zeros(2), np.radians([0.5, -0.3]), np.radians([1.0, 2.0]))
    c = np.array([[0.0, 0.0, 1000.0], [400.0, 30.0, 1004.0]])
    m = make_model(0, 1, c, R, ["a", "b"])
    f, pix = 150.0, 0.02
    for z in (0.0, 37.5, -80.0):
        p = np.array([*(0.5 * (c[0, :2] + c[1, :2])), z])
        v = (p - m.center_left_m) @ m.R_normal
        xl, yn = -f * v[0] / v[2], -f * v[1] / v[2]
        g = EpipolarGeometry(m, f, pix, xl - 10 * pix, xl - 10 * pix - 61.0, yn + 10 * pix, 50, 50)
        disp = np.full((20, 20), np.nan)
        disp[10, 10] = disparity_of_height(g, z)
        assert abs(disp[10, 10]) > 1.0  # a real parallax, not the reference's zero
        np.testing.assert_allclose(triangulate_disparity(g, disp)[0], p, atol=1e-6)


def test_fuse_windows_equals_full_raster_fusion_and_fills_from_the_reference():
    rng = np.random.default_rng(4)
    grid = Grid(0.0, 600.0, 1.0, 700, 600)
    full, models = [], []
    for k, (r0, c0, h, w) in enumerate([(0, 0, 400, 500), (100, 150, 500, 550), (50, 300, 300, 400)]):
        a = (10 + k + rng.normal(0, 0.1, (h, w))).astype(np.float32)
        a[rng.random((h, w)) < 0.2] = np.nan
        models.append(ModelHeights(f"m{k}", r0, c0, a, int(np.isfinite(a).sum()), h * w, 0.02, 32))
        f = np.full((grid.height, grid.width), np.nan, np.float32)
        f[r0:r0 + h, c0:c0 + w] = a
        full.append(f)
    ref = np.full((grid.height, grid.width), 5.0, np.float32)
    fw = fuse_windows(models, grid, reference=ref, tile=128)
    fd = fuse_dsms(full, grid)
    np.testing.assert_array_equal(fw.count, fd.count)
    np.testing.assert_allclose(fw.median_m, fd.median_m, equal_nan=True)
    assert fw.count.max() == 3 and np.all(np.isfinite(fw.surface.heights_m))
    seen = fw.count > 0
    np.testing.assert_array_equal(fw.surface.heights_m[seen], fw.median_m[seen])
    # far from any measured cell the fill is the reference plus the surroundings' offset (about 5.5 m)
    corner = fw.surface.heights_m[-1, 0]
    assert 9.0 < corner < 13.0


def test_fill_from_reference_follows_the_reference_shape_in_large_holes():
    y, x = np.mgrid[0:200, 0:200].astype(np.float32)
    ref = 0.05 * x  # a plane the "tie-point surface" knows
    h = ref + 2.0  # the DSM: the plane 2 m higher, with a big hole
    h[50:150, 50:150] = np.nan
    f = fill_from_reference(h, ref)
    np.testing.assert_allclose(f, ref + 2.0, atol=1e-4)
    with pytest.raises(ValueError, match="shape"):
        fill_from_reference(h, ref[:10])


def test_refine_disparity_removes_whole_pixel_locking():
    import cv2

    rng = np.random.default_rng(1)
    left = cv2.GaussianBlur(rng.uniform(0, 255, (160, 240)).astype(np.float32), (0, 0), 1.5)
    left = cv2.normalize(left, None, 0, 255, cv2.NORM_MINMAX)
    rows, cols = np.indices(left.shape, dtype=np.float32)
    true = 0.3 + 0.002 * cols  # a sloped surface: sub-pixel disparities
    right = cv2.remap(left, cols + true, rows, cv2.INTER_CUBIC)  # right(c - d) = left(c)
    valid = np.ones(left.shape, bool)
    locked = np.round(true).astype(np.float32)  # what a locked matcher gives
    d, sig = refine_disparity(left.astype(np.uint8), right.astype(np.uint8), locked, valid, valid,
                              return_sigma=True)
    inner = (slice(15, -15), slice(15, -15))
    err = (d - true)[inner]
    assert np.isfinite(err).mean() > 0.9
    assert np.sqrt(np.nanmean(err ** 2)) < 0.05 < np.sqrt(np.mean(((locked - true)[inner]) ** 2))
    assert np.nanmedian(sig[inner]) < 0.1
    # no texture: nothing to refine, everything dropped
    flat = np.full(left.shape, 120, np.uint8)
    assert np.isnan(refine_disparity(flat, flat, locked, valid, valid)).all()


def test_orthophoto_conf_checks_its_options():
    from pipeline.config import parse_config
    from pipeline.errors import ConfigError
    from pipeline.stages.products import OrthophotoConf

    parse_config(OrthophotoConf, dict(surface="dense"))
    for bad, says in ((dict(surface="sgm"), "'dem'"), (dict(dense_fill="zero"), "'interpolate'"),
                      (dict(dense_block_size=4), "odd"), (dict(dense_max_sigma_px=0.0), "positive"),
                      (dict(surface="dem"), "dem = ")):
        with pytest.raises(ConfigError, match=says):
            parse_config(OrthophotoConf, bad, table_name="orthophoto")


def test_lattice_maps_equal_the_exact_collinearity_maps(small_sim):
    """epipolar_maps interpolates the collinearity maps between lattice nodes: a few thousandths of a pixel
    from the exact maps (distortion of the simulated film camera included), the same validity."""
    from adjustment.stereo import model_pairs, strips_from_pos
    from orthophoto.epipolar import epipolar_geometry, epipolar_maps
    from orthophoto.rectify import OrientedImage

    b, t = small_sim.block, small_sim.truth
    R = rotation_from_angles(*t.angles_rad.T)
    pix = 0.05  # mm: a 4600 px scan of the 230 mm format
    n = int(b.camera.format_mm[0] / pix)
    affine = np.array([[pix, 0.0, -0.5 * (n - 1) * pix], [0.0, -pix, 0.5 * (n - 1) * pix]])
    ims = [OrientedImage(name=i, read_window=lambda *a: None, size_px=(n, n), pixel_film=affine, camera=b.camera,
                         center_m=t.centers_m[k], R=R[k], film_bounds_mm=(-110.0, -110.0, 110.0, 110.0))
           for k, i in enumerate(b.image_ids)]
    left, right = model_pairs(strips_from_pos(b))[0]
    g = epipolar_geometry(make_model(left, right, t.centers_m, R, b.image_ids), ims[left], ims[right],
                          float(np.mean(t.points_m[:, 2])), max_pixels=2_000_000)
    for side, im in (("left", ims[left]), ("right", ims[right])):
        for r0, h in ((0, 100), (g.height - 77, 77)):
            c1, r1, v1 = epipolar_maps(g, im, side, r0, h, lattice_px=1)
            c2, r2, v2 = epipolar_maps(g, im, side, r0, h)
            assert v1.any() and (v1 != v2).mean() < 1e-3
            both = v1 & v2
            assert np.abs(c1 - c2)[both].max() < 0.01 and np.abs(r1 - r2)[both].max() < 0.01


def _shifted_pair(rng, grey_range: tuple[int, int], shift_px: float) -> tuple[np.ndarray, np.ndarray]:
    """A blurred random texture (200 x 260, float32, stretched to grey_range) and its copy shifted by shift_px
    along the rows (the right image of a normalised pair with a constant disparity)."""
    import cv2

    base = cv2.GaussianBlur(rng.uniform(0, 255, (200, 260)).astype(np.float32), (0, 0), 1.5)
    base = cv2.normalize(base, None, grey_range[0], grey_range[1], cv2.NORM_MINMAX)
    rows, cols = np.indices(base.shape, dtype=np.float32)
    return base, cv2.remap(base, cols + shift_px, rows, cv2.INTER_CUBIC)


def test_refinement_passes_do_not_pile_up_noise_and_sigma_describes_the_error():
    """A noisy pair with a constant sub-pixel disparity: more refinement passes do not make the disparities
    worse (each pass keeps the window's constant-disparity model), and the reported precision describes the
    real error (RMS ratio within 1.3: ~10^4 pixels but strongly correlated over the 9 px window)."""
    rng = np.random.default_rng(3)
    true = 3.3
    base, right = _shifted_pair(rng, (20, 235), true)

    def noisy(a):
        return np.clip(a + rng.normal(0, 3.0, a.shape), 0, 255).astype(np.uint8)

    left8, right8 = noisy(base), noisy(right)
    valid = np.ones(base.shape, bool)
    start = np.full(base.shape, 3.0, np.float32)
    inner = (slice(20, -20), slice(20, -20))
    rms = {}
    for passes in (3, 6, 10):
        d, sig = refine_disparity(left8, right8, start, valid, valid, iterations=passes, max_sigma_px=1.0,
                                  return_sigma=True)
        e = (d - true)[inner]
        rms[passes] = float(np.sqrt(np.nanmean(e ** 2)))
        ratio = rms[passes] / float(np.sqrt(np.nanmean(sig[inner] ** 2)))
        assert np.isfinite(e).mean() > 0.95
        assert 1 / 1.3 < ratio < 1.3, (passes, rms[passes], ratio)
    assert rms[10] <= 1.1 * rms[6] <= 1.1 * 1.1 * rms[3], rms


def test_refinement_holds_under_a_contrast_difference_and_16_bit_scans():
    """The right image 1.2 x the contrast of the left (film and scanner differ from frame to frame): the gain
    term keeps the error at the equal-contrast level; a 16-bit pair with one hot pixel in the right scan is
    mapped to grey with one mapping for both and still refines."""
    true = 2.4
    base, right = _shifted_pair(np.random.default_rng(4), (40, 200), true)
    valid = np.ones(base.shape, bool)
    start = np.full(base.shape, 2.0, np.float32)
    inner = (slice(20, -20), slice(20, -20))

    def rms(left, right):
        d = refine_disparity(left, right, start, valid, valid, max_sigma_px=1.0)
        e = (d - true)[inner]
        assert np.isfinite(e).mean() > 0.95
        return float(np.sqrt(np.nanmean(e ** 2)))

    equal = rms(base.astype(np.uint8), right.astype(np.uint8))
    brighter = rms(base.astype(np.uint8), np.clip(1.2 * (right - 120) + 120, 0, 255).astype(np.uint8))
    assert brighter < 1.5 * equal + 0.01, (equal, brighter)
    l16, r16 = (a.astype(np.uint16) * 64 for a in (base, right))
    r16[100, 100] = 65535
    assert rms(l16, r16) < 1.5 * equal + 0.01
