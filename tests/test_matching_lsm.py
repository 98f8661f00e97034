"""Least-squares matching recovers a known sub-pixel shift and affine on a textured patch."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from matching.lsm import OUTSIDE, LsmError, LsmOptions, bicubic, reference_patches, refine_points
from conftest import array_reader as _reader

N_FREQ = 50


def _texture(seed=3, max_freq=0.16):
    """A band-limited texture T(col, row): a sum of random cosines (exact at any sub-pixel position)."""
    rng = np.random.default_rng(seed)
    freq = rng.uniform(-max_freq, max_freq, (N_FREQ, 2))
    phase = rng.uniform(0, 2 * np.pi, N_FREQ)
    amp = rng.uniform(4, 10, N_FREQ)

    def T(c, r):
        arg = 2 * np.pi * (c[..., None] * freq[:, 0] + r[..., None] * freq[:, 1]) + phase
        return 120.0 + np.sum(amp * np.cos(arg), axis=-1)

    return T




def _pair(noise_dn=0.0, noise_blur_px=0.0, seed=5):
    """Reference scan I1(x) = T(x) and search scan I2(y) = 20 + 0.8 T(B y + d): known affine and shift; with
    independent noise of noise_dn in each scan, white or blurred (correlated) by noise_blur_px."""
    T = _texture()
    size = 360
    cc, rr = np.meshgrid(np.arange(size, dtype=float), np.arange(size, dtype=float))
    B = np.array([[0.96, 0.11], [-0.08, 1.05]])
    d = np.array([11.3721, -6.6183])
    rng = np.random.default_rng(seed)

    def noise():
        n = rng.normal(0, 1, cc.shape).astype(np.float32)
        if noise_blur_px:
            n = cv2.GaussianBlur(n, (0, 0), noise_blur_px)
            n /= n.std()
        return noise_dn * n

    I1 = T(cc, rr) + noise()
    I2 = 20.0 + 0.8 * T(B[0, 0] * cc + B[0, 1] * rr + d[0], B[1, 0] * cc + B[1, 1] * rr + d[1]) + noise()
    return I1.astype(np.float32), I2.astype(np.float32), B, d


def test_bicubic_gradients_match_finite_differences():
    rng = np.random.default_rng(0)
    img = rng.normal(0, 1, (1, 20, 20)).astype(np.float32)
    c = rng.uniform(3, 15, (1, 50))
    r = rng.uniform(3, 15, (1, 50))
    v, gx, gy, inside = bicubic(img, c, r)
    e = 1e-5
    np.testing.assert_allclose(gx, (bicubic(img, c + e, r)[0] - bicubic(img, c - e, r)[0]) / (2 * e), atol=1e-4)
    np.testing.assert_allclose(gy, (bicubic(img, c, r + e)[0] - bicubic(img, c, r - e)[0]) / (2 * e), atol=1e-4)
    # interpolation reproduces the samples at integer positions
    v0, *_ = bicubic(img, np.array([[5.0]]), np.array([[7.0]]))
    assert v0[0, 0] == pytest.approx(img[0, 7, 5], abs=1e-6)
    assert inside.all()


@pytest.mark.parametrize("prefilter_sigma_px", [0.0, LsmOptions().prefilter_sigma_px])
def test_lsm_recovers_shift_and_affine_without_noise(prefilter_sigma_px):
    I1, I2, B, d = _pair(noise_dn=0.0)
    rng = np.random.default_rng(1)
    p = rng.uniform(80, 280, (150, 2))
    q = (p - d) @ np.linalg.inv(B).T  # the search position of each reference point
    opt = LsmOptions(half_window_px=10, prefilter_sigma_px=prefilter_sigma_px)
    ref = reference_patches(_reader(I1), p, opt)
    start = q + rng.uniform(-1.5, 1.5, q.shape)  # ~ the SIFT positions at pyramid level 1
    res = refine_points(_reader(I2), ref, start, None, opt)
    assert res.ok.mean() >= 0.95
    err = np.linalg.norm(res.colrow_px[res.ok] - q[res.ok], axis=1)
    assert err.max() < 0.05
    np.testing.assert_allclose(res.affine[res.ok], np.broadcast_to(np.linalg.inv(B), (res.ok.sum(), 2, 2)),
                               atol=5e-3)
    if prefilter_sigma_px == 0:  # smoothing each scan in its own pixels changes the contrast by the scale ratio
        np.testing.assert_allclose(res.radiometry[res.ok, 1], 1 / 0.8, rtol=5e-3)


def test_lsm_with_noise_sigma_is_honest():
    """With 2 DN of noise on both images, errors stay < 0.05 px and scale with the reported sigma."""
    I1, I2, B, d = _pair(noise_dn=2.0)
    rng = np.random.default_rng(2)
    p = rng.uniform(80, 280, (150, 2))
    q = (p - d) @ np.linalg.inv(B).T
    opt = LsmOptions(half_window_px=12)
    ref = reference_patches(_reader(I1), p, opt)
    res = refine_points(_reader(I2), ref, q + rng.uniform(-1.0, 1.0, q.shape), None, opt)
    ok = res.ok
    assert ok.mean() >= 0.95
    err = res.colrow_px[ok] - q[ok]
    assert np.abs(err).max() < 0.05
    # the a-posteriori sigma describes the error: the normalised errors have an rms of about 1 (noise
    # in the reference patch is not in the model, hence up to sqrt(2) more)
    z = err / res.sigma_colrow_px[ok]
    assert 0.7 < np.sqrt(np.mean(z**2)) < 2.0


def test_lsm_flags_windows_outside_and_bad_options():
    I1, I2, B, d = _pair()
    opt = LsmOptions(half_window_px=8)
    ref = reference_patches(_reader(I1), np.array([[150.0, 150.0]]), opt)
    res = refine_points(_reader(I2), ref, np.array([[-40.0, 100.0]]), None, opt, shape_px=I2.shape)
    assert res.status[0] == OUTSIDE and not res.ok[0]
    with pytest.raises(LsmError, match="half_window_px"):
        LsmOptions(half_window_px=2)


def _match(I1, I2, B, d, opt, seed=2):
    """Errors (k, 2) against the known search positions, the LsmResult and the ok mask."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(80, 280, (150, 2))
    q = (p - d) @ np.linalg.inv(B).T
    res = refine_points(_reader(I2), reference_patches(_reader(I1), p, opt), q + rng.uniform(-1.0, 1.0, q.shape),
                        None, opt)
    return res.colrow_px - q, res


def _z_rms(err, res):
    return float(np.sqrt(np.mean((err[res.ok] / res.sigma_colrow_px[res.ok]) ** 2)))


@pytest.mark.slow
def test_sigma_takes_the_residual_correlation_into_account():
    """Noise blurred by 1 px (as scanner optics and the prefilter make it): the white-noise sigma is optimistic by
    almost 3; the sigma with the pooled residual autocorrelation describes the noise part of the errors (the
    errors minus those of the noise-free pair, which are interpolation, not noise) whatever the prefilter.

    Band: ~300 normalised coordinates give their RMS to +-4 % (1 / sqrt(2 n)); 3 of that around 1, widened on the
    upper side by the residual autocorrelation's own bias at convergence (J^T v = 0 shrinks it a little)."""
    I1, I2, B, d = _pair(3.0, 1.0)
    J1, J2, _, _ = _pair(0.0, 0.0)
    err, res = _match(I1, I2, B, d, LsmOptions(half_window_px=10, correlation_lag_px=0))
    assert res.ok.mean() >= 0.95 and np.all(res.sigma_factor == 1.0)
    white = _z_rms(err, res)
    assert white > 2.2, white
    for prefilter in (0.0, 0.7, 1.0):
        opt = LsmOptions(half_window_px=10, prefilter_sigma_px=prefilter)
        err, res = _match(I1, I2, B, d, opt)
        err0, res0 = _match(J1, J2, B, d, opt)
        ok = res.ok & res0.ok
        assert ok.mean() >= 0.95
        z_noise = float(np.sqrt(np.mean(((err - err0)[ok] / res.sigma_colrow_px[ok]) ** 2)))
        se = 1.0 / np.sqrt(2 * 2 * ok.sum())
        assert 1 - 3 * se < z_noise < 1.2, (prefilter, z_noise)
        assert _z_rms(err, res) < 1.3, (prefilter, _z_rms(err, res))
        # every point keeps its own geometry and sigma0: never below its white-noise sigma
        _, w0 = _match(I1, I2, B, d, LsmOptions(half_window_px=10, prefilter_sigma_px=prefilter,
                                                correlation_lag_px=0))
        assert np.all(res.sigma_colrow_px[ok] >= w0.sigma_colrow_px[ok] * (1 - 1e-9))
        f = res.sigma_factor[ok]
        assert 1.5 < np.median(f) < 3.0 and np.ptp(f) > 0, (prefilter, np.median(f))


def test_sigma_is_pooled_over_the_whole_call_not_per_batch():
    """The residual autocorrelation is pooled over every point of a refine_points call (after its final checks),
    so the batch size does not change the sigmas."""
    I1, I2, B, d = _pair(3.0, 1.0)
    a = _match(I1, I2, B, d, LsmOptions(half_window_px=10))[1]
    b = _match(I1, I2, B, d, LsmOptions(half_window_px=10, batch=149))[1]
    np.testing.assert_allclose(a.colrow_px, b.colrow_px, atol=1e-9)
    np.testing.assert_allclose(a.sigma_colrow_px, b.sigma_colrow_px, rtol=1e-9)


def test_prefilter_reduces_the_errors_of_grain_that_differs_between_scans():
    """7 DN of independent grain per pixel: smoothing both scans by 0.7 px before matching makes LSM more
    accurate (rms and worst error), and the sigma describes the errors with or without it."""
    I1, I2, B, d = _pair(7.0, 0.0)
    err0, res0 = _match(I1, I2, B, d, LsmOptions(half_window_px=10, prefilter_sigma_px=0.0))
    err1, res1 = _match(I1, I2, B, d, LsmOptions(half_window_px=10, prefilter_sigma_px=0.7))
    ok = res0.ok & res1.ok
    assert ok.mean() >= 0.95
    rms0, rms1 = (float(np.sqrt(np.mean(e[ok] ** 2))) for e in (err0, err1))
    assert rms1 < 0.93 * rms0, (rms0, rms1)
    assert np.abs(err1[ok]).max() < np.abs(err0[ok]).max()
    for err, res in ((err0, res0), (err1, res1)):
        assert 0.8 < _z_rms(err, res) < 1.7


def test_lsm_options_check_the_prefilter_and_lag():
    with pytest.raises(LsmError, match="prefilter_sigma_px"):
        LsmOptions(prefilter_sigma_px=-1.0)
    for bad in (dict(tolerance_px=float("nan")), dict(max_shift_px=float("inf")),
                dict(prefilter_sigma_px=float("nan"))):
        with pytest.raises(LsmError, match="finite"):
            LsmOptions(**bad)
    with pytest.raises(LsmError, match="correlation_lag_px"):
        LsmOptions(half_window_px=5, correlation_lag_px=6)


def _fractal(size, blur_px, rng):
    """A 1/f^2 random field (power; a scene's spectrum), blurred by a Gaussian of blur_px in the Fourier domain."""
    f = np.fft.fftfreq(size)
    fr = np.hypot(*np.meshgrid(f, f))
    amp = np.where(fr > 0, 1.0 / np.maximum(fr, 1e-9), 0.0) * np.exp(-2 * np.pi**2 * blur_px**2 * fr**2)
    z = np.real(np.fft.ifft2(amp * np.exp(2j * np.pi * rng.uniform(size=(size, size)))))
    return z / z.std()


@pytest.mark.parametrize("blur_px", [0.0, 2.0])
def test_effective_resolution_finds_where_the_scene_signal_meets_the_floor(blur_px):
    """Scene: a 1/f^2 field blurred by blur_px; floor: an independent sharp 1/f^2 field 20 dB weaker (what the
    blocks of a JPEG look like). The scene's whitened power exp(-4 pi^2 s^2 f^2) meets the floor 0.01 at
    f = sqrt(ln 100) / (2 pi s): 0.171 cycles/px for s = 2 px (effective pixel 2.9 px); a sharp scan: 1."""
    from matching.lsm import Resolution, effective_resolution

    rng = np.random.default_rng(7)
    img = 100.0 + 20.0 * (_fractal(2048, blur_px, rng) + 0.1 * _fractal(2048, 0.0, rng))
    res = effective_resolution(_reader(img.astype(np.float32)), img.shape, tiles=16, size=512, margin_px=100)
    expected = 1.0 if blur_px == 0 else 0.5 / (np.sqrt(np.log(100.0)) / (2 * np.pi * blur_px))
    assert res.factor == pytest.approx(expected, rel=0.15), res
    opt = res.options(LsmOptions(half_window_px=10, prefilter_sigma_px=0.7))
    assert opt.half_window_px == round(10 * res.factor) and opt.prefilter_sigma_px == pytest.approx(0.7 * res.factor,
                                                                                                    abs=0.01)
    assert opt.correlation_lag_px == round(3 * res.factor)
    assert Resolution(crossover_cycles_px=0.5, floor=0.0, factor=1.0).options(LsmOptions()) == LsmOptions()


@pytest.mark.parametrize("floor", ["jpeg-like", "white"])
def test_effective_resolution_crossover_is_where_scene_and_floor_powers_meet(floor):
    """Scene: a 1/f^2 field blurred by 1.5 px; floor: a sharp 1/f^2 field (JPEG-like, flat when whitened) or
    white noise (grain; rising as f^2 when whitened). The expected crossover is where the two components'
    own spectra (measured alone on the same tiles) are equal; the estimate, from their sum, lies within 10 %."""
    from matching.lsm import effective_resolution, whitened_spectrum

    rng = np.random.default_rng(11)
    scene = 20.0 * _fractal(2048, 1.5, rng)
    noise = 20.0 * (0.1 * _fractal(2048, 0.0, rng) if floor == "jpeg-like" else 0.15 * rng.standard_normal((2048, 2048)))
    kw = dict(tiles=16, size=512, margin_px=100)
    f, ws = whitened_spectrum(_reader(scene.astype(np.float32)), scene.shape, **kw)
    _, wn = whitened_spectrum(_reader(noise.astype(np.float32)), scene.shape, **kw)
    d = np.log(ws[1:]) - np.log(wn[1:])
    j = int(np.flatnonzero(d <= 0)[0])  # first ring where the floor is as strong as the scene
    f_true = f[j] + (f[j + 1] - f[j]) * d[j - 1] / (d[j - 1] - d[j])
    res = effective_resolution(_reader((100.0 + scene + noise).astype(np.float32)), scene.shape, **kw)
    assert res.factor == pytest.approx(0.5 / f_true, rel=0.10), (res, 0.5 / f_true)


def test_effective_resolution_edge_cases():
    from matching.lsm import MAX_EFFECTIVE_PIXEL, effective_resolution

    flat = np.full((300, 300), 80.0, np.float32)
    assert effective_resolution(_reader(flat), flat.shape).factor == 1.0  # constant: nothing to measure
    rng = np.random.default_rng(3)
    soft = (100.0 + 20.0 * _fractal(1024, 12.0, rng) + 0.2 * rng.standard_normal((1024, 1024))).astype(np.float32)
    assert effective_resolution(_reader(soft), soft.shape, tiles=8).factor == MAX_EFFECTIVE_PIXEL  # capped
    with pytest.raises(LsmError, match="margin_px"):
        effective_resolution(_reader(soft), soft.shape, margin_px=-1)
