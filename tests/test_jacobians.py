"""Every analytic Jacobian block of the observation equations against central numerical differences."""

from __future__ import annotations

import numpy as np
import pytest

from adjustment.additional import ap_set
from adjustment.camera import Camera
from adjustment.jacobians import gnss_model, image_model, imu_model, wrap_angle
from adjustment.rotation import AngleConvention, rotation_derivatives, rotation_from_angles

CONVS = [AngleConvention.PHI_OMEGA_KAPPA, AngleConvention.OMEGA_PHI_KAPPA]


def _setup(conv, n=40, seed=3):
    rng = np.random.default_rng(seed)
    ang = np.column_stack([rng.normal(0, 0.05, n), rng.normal(0, 0.05, n), rng.uniform(-np.pi, np.pi, n)])
    C = np.column_stack([rng.uniform(-500, 500, (n, 2)), rng.uniform(900, 1100, n)])
    cam = Camera(focal_mm=153.84, pp_mm=(0.008, -0.011), radial_k=(-2e-9, 1e-13, 3e-18),
                 decentering_p=(1e-7, -2e-7))
    R = rotation_from_angles(*ang.T, conv=conv)
    # points in front of each camera, inside the format
    xy = rng.uniform(-100, 100, (n, 2))
    depth = rng.uniform(900, 1100, n)
    v = np.column_stack([xy, np.full(n, -cam.focal_mm)]) * (depth / cam.focal_mm)[:, None]
    X = C + np.einsum("nij,nj->ni", R, v)
    return rng, ang, C, cam, X


def _numdiff(fun, x0, h):
    x0 = np.asarray(x0, float)
    cols = []
    for k in range(x0.size):
        e = np.zeros_like(x0)
        e.flat[k] = h
        cols.append((fun(x0 + e) - fun(x0 - e)) / (2 * h))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("conv", CONVS)
def test_image_jacobians_match_numerical(conv):
    rng, ang, C, cam, X = _setup(conv)
    aps = ap_set(("bauer", "ebner", "brown"), cam.format_mm)
    ap = rng.normal(0, 3.0, len(aps))
    interior = np.array([12.0, -5.0, 7.0])

    def model(C_, ang_, X_, ap_, int_):
        R = rotation_from_angles(*ang_.T, conv=conv)
        dR = rotation_derivatives(*ang_.T, conv=conv)
        return image_model(cam, aps, ap_, int_, C_, R, dR, X_)

    J = model(C, ang, X, ap, interior)
    n = len(C)
    # per-observation blocks: differentiate each row's own parameters (each observation is independent)
    num_c = np.stack([_numdiff(lambda c: model(c.reshape(1, 3), ang[i:i + 1], X[i:i + 1], ap, interior)
                               .xy_film_mm[0], C[i], 1e-3) for i in range(n)])
    num_a = np.stack([_numdiff(lambda a: model(C[i:i + 1], a.reshape(1, 3), X[i:i + 1], ap, interior)
                               .xy_film_mm[0], ang[i], 1e-7) for i in range(n)])
    num_x = np.stack([_numdiff(lambda x: model(C[i:i + 1], ang[i:i + 1], x.reshape(1, 3), ap, interior)
                               .xy_film_mm[0], X[i], 1e-3) for i in range(n)])
    num_ap = _numdiff(lambda a: model(C, ang, X, a, interior).xy_film_mm, ap, 1.0)
    num_int = _numdiff(lambda t: model(C, ang, X, ap, t).xy_film_mm, interior, 1.0)
    # tolerances: truncation error of the central difference, far below the 1e-6 relative level
    np.testing.assert_allclose(J.eo[:, :, :3], num_c, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(J.eo[:, :, 3:], num_a, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(J.point, num_x, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(J.ap, num_ap, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(J.interior, num_int, rtol=1e-6, atol=1e-12)
    # a derivative block that is zero would pass trivially: check each block carries signal
    for blk in (J.eo, J.point, J.ap, J.interior):
        assert np.abs(blk).max() > 1e-6


@pytest.mark.parametrize("conv", CONVS)
@pytest.mark.parametrize("pos_conv", CONVS)
def test_pos_jacobians_match_numerical(conv, pos_conv):
    rng, ang, C, cam, X = _setup(conv, n=25, seed=5)
    lever = np.array([0.303, -0.110, 2.029])
    bore = np.array([0.002, -0.0014, 0.0044])
    shift = rng.normal(0, 0.1, (len(C), 3))
    drift = rng.normal(0, 1e-3, (len(C), 3))
    ishift = rng.normal(0, 1e-4, (len(C), 3))
    idrift = rng.normal(0, 1e-6, (len(C), 3))
    dt = rng.uniform(0, 80, len(C))

    def rot(a):
        return rotation_from_angles(*a.T, conv=conv), rotation_derivatives(*a.T, conv=conv)

    def g(i, C_=None, a_=None, L_=None, s_=None, d_=None):
        """GNSS prediction of exposure i with one argument replaced."""
        R, dR = rot(ang[i:i + 1] if a_ is None else a_[None])
        return gnss_model(C[i:i + 1] if C_ is None else C_[None], R, dR, lever if L_ is None else L_,
                          shift[i:i + 1] if s_ is None else s_[None], drift[i:i + 1] if d_ is None else d_[None],
                          dt[i:i + 1]).pred[0]

    def m(i, a_=None, b_=None, s_=None, d_=None):
        """IMU prediction of exposure i with one argument replaced."""
        R, dR = rot(ang[i:i + 1] if a_ is None else a_[None])
        return imu_model(R, dR, bore if b_ is None else b_, pos_conv, ishift[i:i + 1] if s_ is None else s_[None],
                         idrift[i:i + 1] if d_ is None else d_[None], dt[i:i + 1]).pred[0]

    def wrapped(fun, x0, h):
        base = fun(x0)
        return _numdiff(lambda x: base + wrap_angle(fun(x) - base), x0, h)

    R, dR = rot(ang)
    G = gnss_model(C, R, dR, lever, shift, drift, dt)
    M = imu_model(R, dR, bore, pos_conv, ishift, idrift, dt)
    for i in range(len(C)):
        close = np.testing.assert_allclose
        close(G.eo[i, :, :3], _numdiff(lambda c: g(i, C_=c), C[i], 1e-3), rtol=1e-8, atol=1e-10)
        close(G.eo[i, :, 3:], _numdiff(lambda a: g(i, a_=a), ang[i], 1e-4), rtol=1e-6, atol=1e-8)
        close(G.system[i], _numdiff(lambda L: g(i, L_=L), lever, 1e-3), rtol=1e-8, atol=1e-10)
        close(G.shift[i], _numdiff(lambda s: g(i, s_=s), shift[i], 1e-3), rtol=1e-8, atol=1e-10)
        close(G.drift[i], _numdiff(lambda d: g(i, d_=d), drift[i], 1e-4), rtol=1e-7, atol=1e-8)
        close(M.eo[i, :, 3:], wrapped(lambda a: m(i, a_=a), ang[i], 1e-6), rtol=1e-6, atol=1e-8)
        close(M.system[i], wrapped(lambda b: m(i, b_=b), bore, 1e-6), rtol=1e-6, atol=1e-8)
        close(M.shift[i], wrapped(lambda s: m(i, s_=s), ishift[i], 1e-6), rtol=1e-7, atol=1e-9)
        close(M.drift[i], wrapped(lambda d: m(i, d_=d), idrift[i], 1e-7), rtol=1e-6, atol=1e-7)
        assert abs(G.drift[i, 0, 0] - dt[i]) < 1e-12 and dt[i] > 0
    assert np.all(M.eo[:, :, :3] == 0.0)


@pytest.mark.parametrize("conv", CONVS)
def test_models_reproduce_camera_projection_and_simulator(conv):
    """With zero APs and corrections the model is `camera.project`; the IMU model is the simulator's eq. 4-5."""
    from adjustment.camera import project
    from sample_data.block import imu_angles

    rng, ang, C, cam, X = _setup(conv, n=30, seed=7)
    aps = ap_set(("ebner",), cam.format_mm)
    R = rotation_from_angles(*ang.T, conv=conv)
    dR = rotation_derivatives(*ang.T, conv=conv)
    J = image_model(cam, aps, np.zeros(len(aps)), np.zeros(3), C, R, dR, X)
    np.testing.assert_allclose(J.xy_film_mm, project(X, C, R, cam), atol=1e-12)
    bore = np.array([0.002, -0.0014, 0.0044])
    M = imu_model(R, dR, bore, conv, np.zeros((30, 3)), np.zeros((30, 3)), np.zeros(30))
    expect = imu_angles(R, bore, conv)
    np.testing.assert_allclose(wrap_angle(M.pred - expect), 0.0, atol=1e-12)
    # a non-zero AP moves the prediction by its basis: 1 um of ebner b1 moves x by u = x/b um
    ap = np.zeros(len(aps))
    ap[0] = 1.0
    J1 = image_model(cam, aps, ap, np.zeros(3), C, R, dR, X)
    ideal = J.xy_film_mm - np.asarray(cam.pp_mm)
    assert np.abs(J1.xy_film_mm - J.xy_film_mm).max() > 1e-4
    np.testing.assert_allclose((J1.xy_film_mm - J.xy_film_mm)[:, 0], 1e-3 * ideal[:, 0] / 92.0, rtol=1e-3)
