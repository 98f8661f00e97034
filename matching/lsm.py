"""Least-squares matching (Gruen 1985) of small windows at full scan resolution, vectorised over points.

Model, for the reference patch ``f(u)`` sampled on the integer offsets ``u = (du_col, du_row)``,
``|du| <= h`` around the reference point, and the search image ``g``:

    f(u) + v = r0 + r1 * g(t + A u)

with the search position ``t`` (scan px, col and row) of the reference point, the affine ``A`` (2 x 2) and
the linear radiometry ``r0, r1``: 8 parameters per point, Gauss-Newton on the linearised model with the
analytic gradients of Keys' bicubic interpolation (a = -0.5).

Both scans are smoothed with a Gaussian of ``prefilter_sigma_px`` before matching: detail near the Nyquist
frequency (film grain, texture aliased by the scan) differs between two scans of one ground patch and pulls
LSM off in a way its residuals do not show. On the sample block (80 um scans) 0.7 px halves the worst
errors against the truth (max 0.48 -> 0.21 px, rms 0.096 -> 0.055 px) and leaves them close to normal.

Precision: the usual LSM sigma ``sigma0 * sqrt(diag(N^-1))`` assumes white residuals; blur and the prefilter
correlate them, so it is optimistic. With the residual covariance sigma0^2 rho(d) the shift's covariance is
``sigma0^2 (N^-1_tt + sum_d rho(d) B(d))``, B(d) the lag-d sums of the pixels' influences on the shift (up to
``correlation_lag_px``). One patch's own residual autocorrelation is too noisy (and, since J^T v = 0 at the
solution, a truncated sum of its cross products is pulled towards zero), so rho is the median autocorrelation
of the points matched together, after their final checks; each point keeps its own geometry and sigma0, so
the sigmas keep their point-to-point differences (these follow the true errors). What it does not see
(appearance differences that bias every pixel alike) leaves the sigma optimistic by a factor the
adjustment's variance components estimate.

Effective resolution: window and prefilter are designed for a scan resolved to its Nyquist frequency. A scan
blurred well beyond one pixel, or a JPEG whose blocks' edges bury the detail (DBAT's SXB frames, ~0.07 bit/px),
carries scene signal only up to a lower frequency; effective_resolution measures it from the power spectrum
(where the whitened spectrum f^2 P meets its high-frequency floor) and Resolution.options scales window and
prefilter (and the residual-correlation lag of the sigma) by the effective pixel, so that they span the same
number of resolved elements. On SXB (effective pixel 2.7 px: half window 10 -> 27 px, prefilter 0.7 -> 1.89 px,
lag 3 -> 8 px) the tie points' a-posteriori sigma drops from 0.74 px (the hand-set 16 px window) to 0.67 px with
fewer blunders (35 -> 17 of ~1.3k rays); on the rendered film block of tests/test_matching_rendered.py (1.84 px
with the estimate's first version, whose floor was flat only) the errors against the truth dropped by a third
(rms 0.027 -> 0.018 px); on the sample block (1.8-2.1 px) the tie points' sigma after the adjustment drops
from 0.028 to 0.019 scan px.

Window reading goes through ``read_window(row0, col0, height, width) -> ndarray`` (zero outside the scan).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from adjustment.imaging import ReadWindow
from adjustment.threads import blas_threads

from . import MatchingError

_A = -0.5  # Keys' cubic convolution parameter

# failure codes of LsmResult.status
OK, OUTSIDE, DIVERGED, SHIFTED, LOW_CORRELATION, SINGULAR, NO_TEXTURE = range(7)
STATUS_NAMES = ("ok", "window outside the search image", "did not converge", "moved beyond max_shift_px",
                "correlation below min_correlation", "singular normal equations", "no texture")


class LsmError(MatchingError):
    """Least-squares matching inputs are inconsistent."""


@dataclass(frozen=True, kw_only=True)
class LsmOptions:
    """Options of least-squares matching; sizes in full-resolution scan pixels."""

    half_window_px: int = 10  # the patch is (2 h + 1)^2 pixels
    max_iterations: int = 30
    tolerance_px: float = 1e-3  # converged when the update of t is below this
    max_shift_px: float = 4.0  # reject a point that moves further than this from its start position
    min_correlation: float = 0.85  # reject a point whose final correlation is lower (below, errors of ~1 px)
    min_std_dn: float = 1.0  # reject a reference patch flatter than this (grey-value std)
    prefilter_sigma_px: float = 0.7  # Gaussian smoothing of both scans before matching; 0: none (see module)
    correlation_lag_px: int = 3  # residual autocorrelation in the sigma up to this lag; 0: white noise (module)
    batch: int = 256  # points solved together (memory ~ batch * (2h+1)^2 * 16 * 12 bytes)
    blas_threads: int | None = 1  # OpenBLAS threads while solving (small batched systems); None: unchanged

    def __post_init__(self):
        if self.half_window_px < 3:
            raise LsmError(f"half_window_px must be >= 3 (8 parameters need enough pixels), got "
                           f"{self.half_window_px}")
        floats = dict(tolerance_px=self.tolerance_px, max_shift_px=self.max_shift_px,
                      min_correlation=self.min_correlation, min_std_dn=self.min_std_dn,
                      prefilter_sigma_px=self.prefilter_sigma_px)
        bad = [k for k, v in floats.items() if not np.isfinite(v)]
        if bad:
            raise LsmError(f"{', '.join(bad)} must be finite numbers")
        if self.max_iterations < 1 or self.tolerance_px <= 0 or self.max_shift_px <= 0:
            raise LsmError("max_iterations, tolerance_px and max_shift_px must be positive")
        if self.prefilter_sigma_px < 0 or not 0 <= self.correlation_lag_px <= self.half_window_px:
            raise LsmError(f"prefilter_sigma_px must be >= 0 and correlation_lag_px within 0..half_window_px, got "
                           f"{self.prefilter_sigma_px} and {self.correlation_lag_px}")


@dataclass(kw_only=True)
class LsmResult:
    """Per point: refined position, affine, radiometry, a-posteriori precision and status (see STATUS_NAMES)."""

    colrow_px: np.ndarray  # (k, 2) search position of the reference point, scan px (col, row)
    affine: np.ndarray  # (k, 2, 2) search offsets per reference offset
    radiometry: np.ndarray  # (k, 2) r0 (DN), r1
    sigma_px: np.ndarray  # (k,) sqrt of the mean of the col and row variances of t, scan px
    sigma_colrow_px: np.ndarray  # (k, 2)
    sigma0_dn: np.ndarray  # (k,) a-posteriori sigma of unit weight, grey values
    correlation: np.ndarray  # (k,) correlation coefficient of f and the resampled g
    iterations: np.ndarray  # (k,) int
    status: np.ndarray  # (k,) int, OK = 0
    sigma_factor: np.ndarray | None = None  # (k,) correlated / white-noise sigma per point; None: ones
    residual_acf: np.ndarray | None = None  # (k, m) residual autocorrelation at the lags of _lags (None: lag 0)
    shift_lag_px2: np.ndarray | None = None  # (k, m, 2, 2) sum over pixels of a(x) a(x + d)^T + transpose

    def __post_init__(self):
        if self.sigma_factor is None:
            self.sigma_factor = np.ones(len(self.status))

    @property
    def ok(self) -> np.ndarray:
        """Mask (k,) of points that converged and passed every check."""
        return self.status == OK


def _keys(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keys weights (..., 4) for offsets -1, 0, 1, 2 at fractional position f, and their derivatives."""
    a = _A
    # for f in [0, 1) the outer offsets (distances 1 + f, 2 - f) are on the kernel's far piece, the inner ones
    # (f, 1 - f) on its near piece (both pieces are 0 at distance 1, where they meet)
    far_d = np.stack([1.0 + f, 2.0 - f], axis=-1)
    near_d = np.stack([f, 1.0 - f], axis=-1)
    far = ((a * far_d - 5 * a) * far_d + 8 * a) * far_d - 4 * a
    near = ((a + 2) * near_d - (a + 3)) * near_d * near_d + 1
    dfar = (3 * a * far_d - 10 * a) * far_d + 8 * a
    dnear = (3 * (a + 2) * near_d - 2 * (a + 3)) * near_d
    w = np.stack([far[..., 0], near[..., 0], near[..., 1], far[..., 1]], axis=-1)
    # d(distance)/df is +1 for the first two offsets, -1 for the last two
    dw = np.stack([dfar[..., 0], dnear[..., 0], -dnear[..., 1], -dfar[..., 1]], axis=-1)
    return w, dw


def bicubic(images: np.ndarray, col: np.ndarray, row: np.ndarray, gradients: bool = True):
    """Values (k, p) and gradients d/dcol, d/drow of images (k, H, W) at (col, row) (k, p); Keys bicubic.

    Returns (value, gx, gy, inside) with inside (k,) False where any sample needs pixels beyond the image.
    """
    k, H, W = images.shape
    c0 = np.floor(col).astype(np.int64)
    r0 = np.floor(row).astype(np.int64)
    inside = np.all((c0 >= 1) & (c0 <= W - 3) & (r0 >= 1) & (r0 <= H - 3), axis=1)
    c0c = np.clip(c0, 1, W - 3)
    r0c = np.clip(r0, 1, H - 3)
    wx, dwx = _keys(col - c0)
    wy, dwy = _keys(row - r0)
    base = (np.arange(k)[:, None] * H + (r0c - 1)) * W + (c0c - 1)
    offs = (np.arange(4)[:, None] * W + np.arange(4)[None, :]).ravel()
    patch = images.reshape(-1)[base[..., None] + offs].reshape(k, col.shape[1], 4, 4).astype(np.float64)
    # (elementwise products and sums: numpy's einsum does not reach BLAS for these small contractions)
    tmp = np.sum(patch * wx[..., None, :], axis=-1)
    val = np.sum(tmp * wy, axis=-1)
    if not gradients:
        return val, None, None, inside
    gy = np.sum(tmp * dwy, axis=-1)
    gx = np.sum(np.sum(patch * dwx[..., None, :], axis=-1) * wy, axis=-1)
    return val, gx, gy, inside


def patch_offsets(half_window_px: int) -> np.ndarray:
    """Integer offsets (p, 2) (d_col, d_row) of a (2h+1)^2 patch, row-major."""
    r = np.arange(-half_window_px, half_window_px + 1, dtype=float)
    dc, dr = np.meshgrid(r, r)
    return np.column_stack([dc.ravel(), dr.ravel()])


def lsm_windows(ref_patches: np.ndarray, windows: np.ndarray, start_colrow: np.ndarray,
                affine_init: np.ndarray | None = None, options: LsmOptions = LsmOptions(), pool: bool = True
                ) -> LsmResult:
    """LSM of reference patches (k, n, n) in search windows (k, H, W); positions in window px (col, row).

    With ``pool`` the correlated-residual sigmas are computed over these points (correlated_sigma); without,
    the sigmas are white-noise ones and the caller pools over a larger set."""
    ref = np.asarray(ref_patches, np.float64)
    win = np.asarray(windows, np.float32)
    k, n = ref.shape[0], ref.shape[1]
    h = options.half_window_px
    if ref.shape[1:] != (2 * h + 1, 2 * h + 1) or win.ndim != 3 or win.shape[0] != k:
        raise LsmError(f"reference patches {ref.shape} must be (k, {2 * h + 1}, {2 * h + 1}) for half_window_px "
                       f"{h}, windows {win.shape} (k, H, W)")
    u = patch_offsets(h)
    p = u.shape[0]
    f = ref.reshape(k, p)
    t = np.asarray(start_colrow, float).reshape(k, 2).copy()
    t_start = t.copy()
    A = np.tile(np.eye(2), (k, 1, 1)) if affine_init is None else np.asarray(affine_init, float).reshape(k, 2, 2).copy()
    status = np.full(k, OK, int)
    status[f.std(axis=1) < options.min_std_dn] = NO_TEXTURE

    def sample(t, A, rows=slice(None)):
        pos = t[:, None, :] + u @ A.transpose(0, 2, 1)
        return bicubic(win[rows], pos[..., 0], pos[..., 1])

    g, gx, gy, inside = sample(t, A)
    status[~inside & (status == OK)] = OUTSIDE
    gs = g.std(axis=1)
    r1 = f.std(axis=1) / np.where(gs > 1e-9, gs, 1.0)
    r0 = f.mean(axis=1) - r1 * g.mean(axis=1)
    active = status == OK
    iterations = np.zeros(k, int)
    converged = np.zeros(k, bool)
    N = np.zeros((k, 8, 8))
    v = np.zeros((k, p))
    for it in range(options.max_iterations):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        ga, gxa, gya = g[idx], gx[idx], gy[idx]
        r1a = r1[idx, None]
        J = np.empty((idx.size, p, 8))
        J[..., 0] = r1a * gxa
        J[..., 1] = r1a * gya
        J[..., 2] = J[..., 0] * u[:, 0]
        J[..., 3] = J[..., 0] * u[:, 1]
        J[..., 4] = J[..., 1] * u[:, 0]
        J[..., 5] = J[..., 1] * u[:, 1]
        J[..., 6] = 1.0
        J[..., 7] = ga
        res = f[idx] - (r0[idx, None] + r1a * ga)
        Jt = J.transpose(0, 2, 1)
        Na = Jt @ J  # batched BLAS, not einsum: the normal equations of every point at once
        b = (Jt @ res[..., None])[..., 0]
        # equilibrate: the affine columns are h times the shift columns
        s = np.sqrt(np.maximum(np.einsum("kii->ki", Na), 1e-30))
        Ns = Na / (s[:, :, None] * s[:, None, :])
        cond_ok = np.linalg.cond(Ns) < 1e10
        bad = idx[~cond_ok]
        status[bad] = SINGULAR
        active[bad] = False
        idx, Ns, b, s = idx[cond_ok], Ns[cond_ok], b[cond_ok], s[cond_ok]
        dx = np.linalg.solve(Ns, (b / s)[..., None])[..., 0] / s
        step = np.linalg.norm(dx[:, :2], axis=1)
        dx *= np.minimum(1.0, 1.0 / np.maximum(step, 1e-12))[:, None]  # at most 1 px per iteration
        t[idx] += dx[:, :2]
        A[idx, 0, 0] += dx[:, 2]
        A[idx, 0, 1] += dx[:, 3]
        A[idx, 1, 0] += dx[:, 4]
        A[idx, 1, 1] += dx[:, 5]
        r0[idx] += dx[:, 6]
        r1[idx] += dx[:, 7]
        iterations[idx] = it + 1
        det = np.linalg.det(A[idx])
        wild = (np.linalg.norm(t[idx] - t_start[idx], axis=1) > options.max_shift_px) | (det < 0.1) | (det > 10)
        status[idx[wild]] = SHIFTED
        active[idx[wild]] = False
        idx = idx[~wild]
        dx = dx[~wild]
        gn, gxn, gyn, ins = sample(t[idx], A[idx], idx)
        g[idx], gx[idx], gy[idx] = gn, gxn, gyn
        status[idx[~ins]] = OUTSIDE
        active[idx[~ins]] = False
        done = ins & (np.abs(dx[:, :2]).max(axis=1) < options.tolerance_px)
        converged[idx[done]] = True
        active[idx[done]] = False
    status[(status == OK) & ~converged] = DIVERGED

    # precision and quality at the solution (for every point that was sampled inside)
    J = np.empty((k, p, 8))
    J[..., 0] = r1[:, None] * gx
    J[..., 1] = r1[:, None] * gy
    J[..., 2] = J[..., 0] * u[:, 0]
    J[..., 3] = J[..., 0] * u[:, 1]
    J[..., 4] = J[..., 1] * u[:, 0]
    J[..., 5] = J[..., 1] * u[:, 1]
    J[..., 6] = 1.0
    J[..., 7] = g
    v = f - (r0[:, None] + r1[:, None] * g)
    sigma0 = np.sqrt(np.sum(v * v, axis=1) / (p - 8))
    N = J.transpose(0, 2, 1) @ J
    s = np.sqrt(np.maximum(np.einsum("kii->ki", N), 1e-30))
    Ns = N / (s[:, :, None] * s[:, None, :])
    Qs = np.linalg.pinv(Ns)
    q = np.einsum("kii->ki", Qs)[:, :2] / s[:, :2] ** 2
    sig = sigma0[:, None] * np.sqrt(np.maximum(q, 0.0))  # white-noise sigma
    acf = lagged = None
    if options.correlation_lag_px > 0 and k:
        Qt = Qs[:, :2, :] / (s[:, :2, None] * s[:, None, :])  # rows of N^-1 for the shift
        acf, lagged = _lag_sums(Qt, J, v, n, options.correlation_lag_px)
    fc = f - f.mean(axis=1, keepdims=True)
    gc = g - g.mean(axis=1, keepdims=True)
    corr = np.sum(fc * gc, axis=1) / np.maximum(np.sqrt(np.sum(fc * fc, axis=1) * np.sum(gc * gc, axis=1)), 1e-12)
    status[(status == OK) & (corr < options.min_correlation)] = LOW_CORRELATION
    res = LsmResult(colrow_px=t, affine=A, radiometry=np.column_stack([r0, r1]),
                    sigma_px=np.sqrt(np.mean(sig**2, axis=1)), sigma_colrow_px=sig, sigma0_dn=sigma0,
                    correlation=corr, iterations=iterations, status=status, residual_acf=acf, shift_lag_px2=lagged)
    return correlated_sigma(res) if pool else res


def _lags(lag: int) -> list[tuple[int, int]]:
    """The lags (d_row, d_col) up to `lag` px, one of each pair (d, -d)."""
    return [(dr, dc) for dr in range(lag + 1) for dc in range(-lag, lag + 1) if dr > 0 or dc > 0]


def _lag_sums(Qt: np.ndarray, J: np.ndarray, v: np.ndarray, n: int, lag: int) -> tuple[np.ndarray, np.ndarray]:
    """Per point, the residuals' normalised autocorrelation r(d) (k, m) and the lag sums B(d) (k, m, 2, 2) of the
    shift's pixel influences a = N^-1_t J^T (sum over x of a(x) a(x + d)^T + its transpose), for the lags of _lags.

    With the residual covariance sigma0^2 rho(d), the shift's covariance is sigma0^2 (N^-1_tt + sum_d rho(d) B(d)).
    Qt (k, 2, 8) are the shift rows of N^-1, J (k, p, 8) the Jacobian and v (k, p) the residuals on the n x n patch.
    """
    k = len(v)
    a = (J @ Qt.transpose(0, 2, 1)).reshape(k, n, n, 2)
    vv = v.reshape(k, n, n)
    v2 = np.maximum(np.sum(vv * vv, axis=(1, 2)), 1e-300)
    lags = _lags(lag)
    acf = np.empty((k, len(lags)))
    B = np.empty((k, len(lags), 2, 2))
    for i, (dr, dc) in enumerate(lags):
        c0, c1 = slice(max(0, -dc), n - max(0, dc)), slice(max(0, dc), n - max(0, -dc))
        acf[:, i] = np.sum(vv[:, :n - dr, c0] * vv[:, dr:, c1], axis=(1, 2)) / v2
        a0, a1 = a[:, :n - dr, c0].reshape(k, -1, 2), a[:, dr:, c1].reshape(k, -1, 2)
        c = a0.transpose(0, 2, 1) @ a1
        B[:, i] = c + c.transpose(0, 2, 1)
    return acf, B


def correlated_sigma(res: LsmResult) -> LsmResult:
    """The shift sigmas with correlated residuals: the residual autocorrelation rho(d), pooled (median) over the
    points that passed every check, in sigma0^2 (N^-1_tt + sum_d rho(d) B(d)) for every point (module docstring).

    One patch's own autocorrelation is too noisy to use alone; pooled over the points matched together it
    describes the scans' blur and the prefilter, and each point keeps its own geometry (B) and sigma0."""
    if res.residual_acf is None or not len(res.status):
        return res
    use = res.ok & np.all(np.isfinite(res.residual_acf), axis=1)
    if not use.any():
        use = np.all(np.isfinite(res.residual_acf), axis=1)
    if not use.any():
        return res
    rho = np.median(res.residual_acf[use], axis=0)
    white = res.sigma_colrow_px**2
    with np.errstate(invalid="ignore", divide="ignore"):
        q0 = white / res.sigma0_dn[:, None] ** 2  # diag N^-1_tt
        extra = np.einsum("m,kmii->ki", rho, res.shift_lag_px2)
        var = res.sigma0_dn[:, None] ** 2 * np.maximum(q0 + extra, q0)  # never below the white-noise sigma
        var = np.where(np.isfinite(var), var, white)
        factor = np.sqrt(np.sum(var, axis=1) / np.where(np.sum(white, axis=1) > 0, np.sum(white, axis=1), np.nan))
    res.sigma_colrow_px = np.sqrt(var)
    res.sigma_px = np.sqrt(np.mean(var, axis=1))
    res.sigma_factor = np.where(np.isfinite(factor), factor, 1.0)
    return res


def _read_square(read_window: ReadWindow, colrow_px: np.ndarray, radius: int, smooth_px: float = 0.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Windows (k, 2r+1, 2r+1) float32 centred on the rounded positions, and their origins (k, 2) (col, row);
    smoothed with a Gaussian of smooth_px (read with a margin, so the window is smoothed as the whole scan)."""
    c = np.round(np.asarray(colrow_px, float)).astype(np.int64)
    size = 2 * radius + 1
    m = int(np.ceil(3.0 * smooth_px)) if smooth_px > 0 else 0
    out = np.empty((len(c), size, size), np.float32)
    for i, (cc, rr) in enumerate(c):
        w = np.asarray(read_window(int(rr - radius - m), int(cc - radius - m), size + 2 * m, size + 2 * m))
        if w.shape != (size + 2 * m, size + 2 * m):
            raise LsmError(f"read_window returned shape {w.shape} for a {size + 2 * m} x {size + 2 * m} window; it "
                           "must return band 1 of exactly the requested window (zero-padded outside the scan)")
        if m:
            w = cv2.GaussianBlur(w.astype(np.float32), (2 * m + 1, 2 * m + 1), smooth_px,
                                 borderType=cv2.BORDER_REPLICATE)
            w = w[m:m + size, m:m + size]
        out[i] = w
    return out, (c - radius).astype(float)


def reference_patches(read_window: ReadWindow, colrow_px: np.ndarray, options: LsmOptions = LsmOptions()
                      ) -> np.ndarray:
    """Reference patches (k, 2h+1, 2h+1) float32 sampled (bicubic) exactly around positions (k, 2) scan px."""
    colrow_px = np.asarray(colrow_px, float).reshape(-1, 2)
    h = options.half_window_px
    out = np.empty((len(colrow_px), 2 * h + 1, 2 * h + 1), np.float32)
    u = patch_offsets(h)
    for s in range(0, len(colrow_px), options.batch):
        pts = colrow_px[s:s + options.batch]
        win, origin = _read_square(read_window, pts, h + 3, options.prefilter_sigma_px)
        pos = (pts - origin)[:, None, :] + u
        val, *_ = bicubic(win, pos[..., 0], pos[..., 1], gradients=False)
        out[s:s + len(pts)] = val.reshape(-1, 2 * h + 1, 2 * h + 1)
    return out


def refine_points(read_window: ReadWindow, ref_patches: np.ndarray, colrow_init_px: np.ndarray,
                  affine_init: np.ndarray | None = None, options: LsmOptions = LsmOptions(),
                  shape_px: tuple[int, int] | None = None, pool: bool = True) -> LsmResult:
    """LSM of reference patches in one search scan, starting at colrow_init_px (k, 2); scan px in and out.

    With the scan's shape_px (rows, cols), a point whose patch reaches beyond the scan is flagged OUTSIDE.
    With ``pool`` the correlated-residual sigmas are pooled over these points (correlated_sigma); without, the
    caller pools (merge_results, then correlated_sigma): the points of one scan refined in several parts.
    """
    with blas_threads(options.blas_threads):
        return _refine_points(read_window, ref_patches, colrow_init_px, affine_init, options, shape_px, pool)


def merge_results(parts: list[LsmResult]) -> LsmResult:
    """The LsmResults of several parts of one search scan's points, in order, as one."""
    fields = {f: [getattr(r, f) for r in parts] for f in LsmResult.__dataclass_fields__}
    return LsmResult(**{f: None if any(a is None for a in v) else np.concatenate(v) for f, v in fields.items()})


def _refine_points(read_window, ref_patches, colrow_init_px, affine_init, options, shape_px,
                   pool: bool = True) -> LsmResult:
    init = np.asarray(colrow_init_px, float).reshape(-1, 2)
    k = len(init)
    A0 = np.tile(np.eye(2), (k, 1, 1)) if affine_init is None else np.asarray(affine_init, float).reshape(k, 2, 2)
    h = options.half_window_px
    parts = []
    for s in range(0, k, options.batch):
        sl = slice(s, s + options.batch)
        reach = float(np.abs(A0[sl]).sum(axis=2).max()) * h * 1.5 if k else h
        radius = int(np.ceil(reach + options.max_shift_px + 4))
        win, origin = _read_square(read_window, init[sl], radius, options.prefilter_sigma_px)
        r = lsm_windows(ref_patches[sl], win, init[sl] - origin, A0[sl], options, pool=False)
        r.colrow_px = r.colrow_px + origin
        if shape_px is not None:
            # patch half-extent (col, row) plus the interpolation and the prefilter's reach into the zero padding
            ext = h * np.abs(r.affine).sum(axis=2) + 2.0 + np.ceil(3.0 * options.prefilter_sigma_px)
            beyond = np.any((r.colrow_px - ext < 0) | (r.colrow_px + ext > [shape_px[1] - 1, shape_px[0] - 1]),
                            axis=1)
            r.status[beyond] = OUTSIDE
        parts.append(r)
    if not parts:
        z = np.zeros(0)
        return LsmResult(colrow_px=np.zeros((0, 2)), affine=np.zeros((0, 2, 2)), radiometry=np.zeros((0, 2)),
                         sigma_px=z, sigma_colrow_px=np.zeros((0, 2)), sigma0_dn=z, correlation=z,
                         iterations=np.zeros(0, int), status=np.zeros(0, int), sigma_factor=z)
    res = merge_results(parts)
    return correlated_sigma(res) if pool else res  # pooled over every point of this call, after its final checks


# ------------------------------------------------------------------------------ effective resolution


@dataclass(frozen=True, kw_only=True)
class Resolution:
    """The effective resolution of a scan from its power spectrum (effective_resolution)."""

    crossover_cycles_px: float  # frequency where the scene signal falls to the high-frequency floor
    floor: float  # whitened power f^2 P of the floor, relative to the whitened spectrum's maximum
    factor: float  # 0.5 / crossover, at least 1: the effective pixel in scan px

    def options(self, base: "LsmOptions") -> "LsmOptions":
        """``base`` (designed for a scan resolved to its Nyquist frequency) at this effective resolution:
        window and prefilter scaled by ``factor``, so that they span the same number of resolved elements, and
        the residual-correlation lag of the sigma with them (the residuals are correlated over the blur)."""
        from dataclasses import replace

        h = int(round(base.half_window_px * self.factor))
        return replace(base, half_window_px=h, prefilter_sigma_px=round(base.prefilter_sigma_px * self.factor, 2),
                       correlation_lag_px=min(h, int(round(base.correlation_lag_px * self.factor))))


MAX_EFFECTIVE_PIXEL = 4.0  # effective_resolution caps its factor here (flat scenes: water, snow, defocus)


def whitened_spectrum(read_window: ReadWindow, shape_px: tuple[int, int], tiles: int = 24, size: int = 512,
                      margin_px: int = 1000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(ring centres in cycles/px, f^2 P(f)): the radially averaged power spectrum of ``tiles`` Hann-windowed
    mean-free tiles of size^2 px at random positions (at least min(margin_px, 15 % of the side) inside the scan
    along each axis), whitened by f^2, in 32 rings up to 0.5 cycles/px; the lines of the 8 px lattice (f a
    multiple of 1/8 along either axis: JPEG blocks) are left out."""
    if tiles < 1 or size < 128 or margin_px < 0:
        raise LsmError(f"tiles {tiles} must be >= 1, size {size} >= 128 and margin_px {margin_px} >= 0")
    H, W = int(shape_px[0]), int(shape_px[1])
    if min(H, W) < size:
        raise LsmError(f"scan {shape_px} is smaller than one {size} px tile; give a smaller size")
    rng = np.random.default_rng(seed)
    win = np.outer(np.hanning(size), np.hanning(size))
    P = np.zeros((size, size))
    lo = []
    for n in (H, W):  # per axis: a margin that still leaves room for the tiles to spread
        m = min(margin_px, int(0.15 * n))
        lo.append((m, max(m, n - m - size)) if n - 2 * m >= size else ((n - size) // 2, (n - size) // 2))
    for _ in range(tiles):
        r0 = int(rng.integers(lo[0][0], lo[0][1] + 1))
        c0 = int(rng.integers(lo[1][0], lo[1][1] + 1))
        t = np.asarray(read_window(r0, c0, size, size), np.float64)
        P += np.abs(np.fft.fft2((t - t.mean()) * win)) ** 2
    f = np.fft.fftfreq(size)
    fx, fy = np.meshgrid(f, f)
    fr = np.hypot(fx, fy)
    near = 1.5 / size  # half width of a lattice line, cycles/px
    lattice = (np.abs(fx * 8 - np.round(fx * 8)) < 8 * near) | (np.abs(fy * 8 - np.round(fy * 8)) < 8 * near)
    edges = np.linspace(0.0, 0.5, 33)
    centre = 0.5 * (edges[:-1] + edges[1:])
    ring = np.array([P[(fr >= a) & (fr < b) & ~lattice].mean() if np.any((fr >= a) & (fr < b) & ~lattice)
                     else np.nan for a, b in zip(edges[:-1], edges[1:])])
    return centre, centre**2 * ring


def _floor_fit(f: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """Non-negative a, b of the floor a + b f^2 (whitened power) fitted to (f, w) by least squares: a is a floor
    falling as 1/f^2 in P (JPEG blocks' edges), b f^2 a white one (grain, scanner noise)."""
    A = np.column_stack([np.ones_like(f), f**2])
    (a, b), *_ = np.linalg.lstsq(A, w, rcond=None)
    if a < 0:
        return 0.0, max(float(np.sum(w * f**2) / np.sum(f**4)), 0.0)
    if b < 0:
        return max(float(np.mean(w)), 0.0), 0.0
    return float(a), float(b)


def effective_resolution(read_window: ReadWindow, shape_px: tuple[int, int], tiles: int = 24, size: int = 512,
                         margin_px: int = 1000, floor_band: tuple[float, float] = (0.3, 0.5), seed: int = 0
                         ) -> Resolution:
    """Where a scan's detail ends, from its whitened spectrum f^2 P(f) (whitened_spectrum; a scene's spectrum
    falls about as 1/f^2, so f^2 P is flat for a sharp scan). The floor is a + b f^2 fitted over floor_band
    (cycles/px): a for the edges of JPEG blocks (random steps on the 8 px grid, ~1/f^2 in P), b f^2 for white
    noise and grain. The crossover is the lowest frequency above the spectrum's peak where f^2 P falls to
    twice the floor (scene signal = floor), and the effective pixel 0.5 / crossover (1 .. MAX_EFFECTIVE_PIXEL)
    is the factor by which LSM's window and prefilter, designed for a scan resolved to its Nyquist frequency,
    are scaled (Resolution.options). A crossover inside floor_band is not resolved (factor 1): the estimate
    covers effective pixels above 0.5 / 0.3 = 1.7 px; a scene with no floor at all (noise-free synthetic
    images) also gives 1. Scans smaller than ``size`` are measured on the largest power-of-two tile that fits
    (at least 128 px)."""
    if not 0.0 < floor_band[0] < floor_band[1] <= 0.5:
        raise LsmError(f"floor_band {floor_band} must lie within (0, 0.5]")
    H, W = int(shape_px[0]), int(shape_px[1])
    while size > 128 and min(H, W) < size:
        size //= 2
    centre, white = whitened_spectrum(read_window, shape_px, tiles, size, margin_px, seed)
    top = np.nanmax(white[1:]) if np.isfinite(white[1:]).any() else 0.0
    if not top > 0:  # a constant scan: nothing to measure
        return Resolution(crossover_cycles_px=0.5, floor=0.0, factor=1.0)
    white = white / top
    band = (centre >= floor_band[0]) & (centre <= floor_band[1]) & np.isfinite(white)
    a, b = _floor_fit(centre[band], white[band])
    fl = a + b * centre**2
    floor = float(np.median(fl[band]))
    peak = int(np.nanargmax(white[1:])) + 1  # white[peak] == 1
    below = np.flatnonzero((np.arange(len(centre)) > peak) & (white <= 2.0 * fl))
    cross = 0.5  # no scene signal above twice the floor (flat: sharp), or its crossing lies in the floor band
    if 2.0 * fl[peak] < 1.0 and below.size and centre[below[0]] < floor_band[0]:
        j = int(below[0])  # linear between the last bin above twice the floor (j - 1 >= peak) and the first below
        d0, d1 = white[j - 1] - 2.0 * fl[j - 1], white[j] - 2.0 * fl[j]
        cross = float(centre[j - 1] + (centre[j] - centre[j - 1]) * d0 / (d0 - d1))
    return Resolution(crossover_cycles_px=cross, floor=floor, factor=min(max(1.0, 0.5 / cross), MAX_EFFECTIVE_PIXEL))
