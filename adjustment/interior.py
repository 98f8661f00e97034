"""Inner orientation of a scanned frame: the transformation from scan pixels to the film frame (mm),
fitted by least squares to the measured fiducial marks, with Baarda data snooping (seed section 3, WuCAPS
feature 6: "detection of blunders in the fiducial mark observations by data snooping during inner orientation").

Frames (docs/formats.md): scan pixels ``colrow_px = (col, row)``, col to the right, row down, the centre
of the top-left pixel at (0, 0); film frame ``xy_film_mm = (x, y)``, x right, y up, origin at the fiducial
centre. Residuals are film-frame coordinates ``v = film_from_pixel(colrow_px) - xy_film_mm`` in um.

Models (``x, y`` film mm; ``c, r`` scan col and row px):

* ``similarity`` (4): ``x = a c - b h r + tx``, ``y = b c + a h r + ty``; ``h = -1`` for a scan with rows
  down and film y up (the usual case), ``h = +1`` for a mirrored scan; ``h`` is chosen by the fit.
* ``affine`` (6, the default): ``x = a0 + a1 c + a2 r``, ``y = b0 + b1 c + b2 r``.
* ``projective`` (8): ``x = (h11 c + h12 r + h13) / (h31 c + h32 r + 1)``, ``y`` with ``h21, h22, h23``.
* ``bilinear`` (8): ``x = a0 + a1 c + a2 r + a3 c r``, ``y = b0 + b1 c + b2 r + b3 c r``; it needs the
  full 8-mark layout (with 4 marks it is exactly determined and checks nothing).

Observations are the film coordinates with equal weights (the calibrated fiducial coordinates are the fixed
"truth", the pixel measurements carry the error; the scale makes the two equivalent to first order).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from .errors import AdjustmentError


class InteriorOrientationError(AdjustmentError):
    """The inner orientation of an image cannot be computed from the fiducials given."""


class TooFewFiducialsError(InteriorOrientationError):
    """Fewer measured fiducials than the transformation model needs."""


class TransformModel(StrEnum):
    """Pixel-to-film transformation models of the inner orientation."""

    SIMILARITY = "similarity"
    AFFINE = "affine"
    PROJECTIVE = "projective"
    BILINEAR = "bilinear"


N_PARAMS = {TransformModel.SIMILARITY: 4, TransformModel.AFFINE: 6, TransformModel.PROJECTIVE: 8,
            TransformModel.BILINEAR: 8}
MIN_FIDUCIALS = {TransformModel.SIMILARITY: 2, TransformModel.AFFINE: 3, TransformModel.PROJECTIVE: 4,
                 TransformModel.BILINEAR: 8}
# data snooping may reject a fiducial only if the re-fit keeps the model's minimum and a redundancy >= 2
MIN_REDUNDANCY_AFTER_REJECTION = 2


def min_fiducials_for_snooping(model: TransformModel | str) -> int:
    """Smallest number of fiducials with which data snooping may reject one and re-fit the model."""
    m = TransformModel(model)
    n = MIN_FIDUCIALS[m] + 1
    while 2 * (n - 1) - N_PARAMS[m] < MIN_REDUNDANCY_AFTER_REJECTION:
        n += 1
    return n


# ---------------------------------------------------------------------------------------------------------
# the models: film coordinates and their Jacobians with respect to parameters and pixel coordinates


def _film(model: TransformModel, p: np.ndarray, h: int, colrow_px: np.ndarray) -> np.ndarray:
    """Film coordinates (n, 2) in mm of pixel positions (n, 2) under a model and its parameters."""
    c, r = colrow_px[..., 0], colrow_px[..., 1]
    if model is TransformModel.SIMILARITY:
        a, b, tx, ty = p
        x = a * c - b * h * r + tx
        y = b * c + a * h * r + ty
    elif model is TransformModel.AFFINE:
        x = p[0] + p[1] * c + p[2] * r
        y = p[3] + p[4] * c + p[5] * r
    elif model is TransformModel.BILINEAR:
        x = p[0] + p[1] * c + p[2] * r + p[3] * c * r
        y = p[4] + p[5] * c + p[6] * r + p[7] * c * r
    else:
        w = p[6] * c + p[7] * r + 1.0
        x = (p[0] * c + p[1] * r + p[2]) / w
        y = (p[3] * c + p[4] * r + p[5]) / w
    return np.stack([x, y], axis=-1)


def _design(model: TransformModel, p: np.ndarray, h: int, colrow_px: np.ndarray) -> np.ndarray:
    """Jacobian (2n, n_params) of the film coordinates (rows x1, y1, x2, ...) with respect to the parameters."""
    c, r = colrow_px[:, 0], colrow_px[:, 1]
    n = c.shape[0]
    one, zero = np.ones(n), np.zeros(n)
    if model is TransformModel.SIMILARITY:
        jx = np.stack([c, -h * r, one, zero], axis=1)
        jy = np.stack([h * r, c, zero, one], axis=1)
    elif model is TransformModel.AFFINE:
        jx = np.stack([one, c, r, zero, zero, zero], axis=1)
        jy = np.stack([zero, zero, zero, one, c, r], axis=1)
    elif model is TransformModel.BILINEAR:
        jx = np.stack([one, c, r, c * r, zero, zero, zero, zero], axis=1)
        jy = np.stack([zero, zero, zero, zero, one, c, r, c * r], axis=1)
    else:
        w = p[6] * c + p[7] * r + 1.0
        x = (p[0] * c + p[1] * r + p[2]) / w
        y = (p[3] * c + p[4] * r + p[5]) / w
        jx = np.stack([c / w, r / w, one / w, zero, zero, zero, -x * c / w, -x * r / w], axis=1)
        jy = np.stack([zero, zero, zero, c / w, r / w, one / w, -y * c / w, -y * r / w], axis=1)
    a = np.empty((2 * n, jx.shape[1]))
    a[0::2], a[1::2] = jx, jy
    return a


def _jacobian_px(model: TransformModel, p: np.ndarray, h: int, colrow_px: np.ndarray) -> np.ndarray:
    """Jacobians (n, 2, 2) d(x, y)_film_mm / d(col, row)_px at pixel positions (n, 2)."""
    c, r = colrow_px[..., 0], colrow_px[..., 1]
    j = np.empty(c.shape + (2, 2))
    if model is TransformModel.SIMILARITY:
        a, b = p[0], p[1]
        j[..., 0, 0], j[..., 0, 1], j[..., 1, 0], j[..., 1, 1] = a, -b * h, b, a * h
    elif model is TransformModel.AFFINE:
        j[..., 0, 0], j[..., 0, 1], j[..., 1, 0], j[..., 1, 1] = p[1], p[2], p[4], p[5]
    elif model is TransformModel.BILINEAR:
        j[..., 0, 0] = p[1] + p[3] * r
        j[..., 0, 1] = p[2] + p[3] * c
        j[..., 1, 0] = p[5] + p[7] * r
        j[..., 1, 1] = p[6] + p[7] * c
    else:
        w = p[6] * c + p[7] * r + 1.0
        xy = _film(model, p, h, colrow_px)
        j[..., 0, 0] = (p[0] - xy[..., 0] * p[6]) / w
        j[..., 0, 1] = (p[1] - xy[..., 0] * p[7]) / w
        j[..., 1, 0] = (p[3] - xy[..., 1] * p[6]) / w
        j[..., 1, 1] = (p[4] - xy[..., 1] * p[7]) / w
    return j


def _lstsq_equilibrated(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least-squares solution of a x = b with the columns of a scaled to unit norm (pixel units differ by 1e8)."""
    s = np.linalg.norm(a, axis=0)
    s[s == 0] = 1.0
    x, *_ = np.linalg.lstsq(a / s, b, rcond=None)
    return x / s


def _cofactor(a: np.ndarray) -> np.ndarray:
    """(A^T A)^-1 of a design matrix, computed with equilibrated columns."""
    s = np.linalg.norm(a, axis=0)
    s[s == 0] = 1.0
    an = a / s
    return np.linalg.pinv(an.T @ an) / np.outer(s, s)


def _solve(model: TransformModel, colrow_px: np.ndarray, xy_film_mm: np.ndarray) -> tuple[np.ndarray, int]:
    """Least-squares parameters and handedness of a model from pixel positions and film coordinates (n, 2)."""
    l = xy_film_mm.reshape(-1)
    if model is TransformModel.SIMILARITY:
        best = None
        for h in (-1, 1):  # ties (2 fiducials fit both exactly) keep the usual h = -1
            a = _design(model, np.zeros(4), h, colrow_px)
            p = _lstsq_equilibrated(a, l)
            ssr = float(np.sum((a @ p - l) ** 2))
            if best is None or ssr < best[0] * (1 - 1e-9) - 1e-18:
                best = (ssr, p, h)
        return best[1], best[2]
    if model in (TransformModel.AFFINE, TransformModel.BILINEAR):
        a = _design(model, np.zeros(N_PARAMS[model]), -1, colrow_px)
        return _lstsq_equilibrated(a, l), -1
    # projective: Gauss-Newton from the affine solution (fiducial layouts are always near-affine)
    pa, _ = _solve(TransformModel.AFFINE, colrow_px, xy_film_mm)
    p = np.array([pa[1], pa[2], pa[0], pa[4], pa[5], pa[3], 0.0, 0.0])
    for _ in range(50):
        v = _film(model, p, -1, colrow_px).reshape(-1) - l
        dp = _lstsq_equilibrated(_design(model, p, -1, colrow_px), -v)
        p = p + dp
        if np.all(np.abs(dp) <= 1e-13 * np.maximum(np.abs(p), 1e-300)) or not np.any(dp):
            break
    return p, -1


# ---------------------------------------------------------------------------------------------------------
# the result


@dataclass(frozen=True, kw_only=True)
class Rejection:
    """A fiducial that data snooping flagged: rejected and re-fitted without, or only flagged."""

    fiducial_id: str
    statistic: float  # the larger |w| of the fiducial's two coordinates
    critical: float  # the critical value of the test
    residual_um: float  # length of the fiducial's residual vector in the fit that flagged it, um
    rejected: bool  # False: flagged, but too few fiducials to re-fit without it
    reason: str


@dataclass(frozen=True, kw_only=True)
class InteriorOrientation:
    """A fitted pixel-to-film transformation of one image with its residuals and data-snooping outcome."""

    image: str
    model: TransformModel
    params: np.ndarray  # model parameters (see the module docstring), mm and px
    params_sigma: np.ndarray  # their a-posteriori standard deviations (sigma0 * sqrt(Qxx)); nan if r == 0
    handedness: int  # h of the similarity model: -1 usual scan, +1 mirrored (for all models, see `mirrored`)
    fiducial_ids: tuple[str, ...]
    colrow_px: np.ndarray  # (n, 2) measured positions, nan where not measured
    xy_film_mm: np.ndarray  # (n, 2) calibrated film coordinates
    used: np.ndarray  # (n,) bool: entered the final fit
    residuals_um: np.ndarray  # (n, 2) film-frame residuals against the final fit, um (also for rejected ones)
    redundancy_numbers: np.ndarray  # (n, 2) r_i of each coordinate in the final fit (0 where unused)
    w: np.ndarray  # (n, 2) w (or studentised w) of each coordinate in the final fit (nan where unused)
    redundancy: int  # 2 n_used - n_params
    rms_um: float  # RMS of the used residual coordinates, um
    sigma0_um: float  # a-posteriori sigma of unit weight sqrt(v^T v / r), um (nan if r == 0)
    sigma_apriori_um: float | None  # a-priori sigma of a fiducial coordinate (None: studentised test)
    test: str  # "w" (Baarda, a-priori sigma), "t" (studentised, sigma of the fit without the fiducial), "none"
    critical: float  # critical value of the test in the final fit (nan if no test)
    rejections: tuple[Rejection, ...] = ()
    notes: tuple[str, ...] = field(default=())

    def film_from_pixel(self, colrow_px: np.ndarray) -> np.ndarray:
        """Film coordinates (..., 2) in mm of scan positions colrow_px (..., 2) = (col, row) px."""
        return _film(self.model, self.params, self.handedness, np.asarray(colrow_px, float))

    def pixel_from_film(self, xy_film_mm: np.ndarray, tol_px: float = 1e-11, max_iter: int = 50) -> np.ndarray:
        """Scan positions (..., 2) = (col, row) px of film coordinates (..., 2) in mm: the exact inverse."""
        xy = np.asarray(xy_film_mm, float)
        p, h = self.params, self.handedness
        if self.model is TransformModel.PROJECTIVE:
            hm = np.array([[p[0], p[1], p[2]], [p[3], p[4], p[5]], [p[6], p[7], 1.0]])
            hi = np.linalg.inv(hm)
            q = xy @ hi[:, :2].T + hi[:, 2]
            return q[..., :2] / q[..., 2:3]
        if self.model is TransformModel.SIMILARITY:
            lin = np.array([[p[0], -p[1] * h], [p[1], p[0] * h]])
            t = p[2:4]
        else:
            lin = np.array([[p[1], p[2]], [p[5], p[6]]]) if self.model is TransformModel.BILINEAR \
                else np.array([[p[1], p[2]], [p[4], p[5]]])
            t = np.array([p[0], p[4]]) if self.model is TransformModel.BILINEAR else np.array([p[0], p[3]])
        cr = (xy - t) @ np.linalg.inv(lin).T
        if self.model is not TransformModel.BILINEAR:
            return cr
        for _ in range(max_iter):  # Newton on the bilinear terms, from the linear part's inverse
            f = _film(self.model, p, h, cr) - xy
            step = np.linalg.solve(_jacobian_px(self.model, p, h, cr), f[..., None])[..., 0]
            cr = cr - step
            if np.all(np.abs(step) <= tol_px):
                return cr
        raise InteriorOrientationError(
            f"image {self.image}: the bilinear inverse did not converge within {max_iter} iterations; "
            f"the fitted bilinear terms are degenerate: use the affine model for this image")

    def jacobian_px(self, colrow_px: np.ndarray) -> np.ndarray:
        """Jacobians (..., 2, 2) of film mm with respect to (col, row) px at scan positions (..., 2)."""
        return _jacobian_px(self.model, self.params, self.handedness, np.asarray(colrow_px, float))

    def _film_axes_px(self) -> np.ndarray:
        """Columns: scan displacement (col, row) px per mm of film x and of film y, at the film origin."""
        c0 = self.pixel_from_film(np.zeros(2))
        return np.linalg.inv(self.jacobian_px(c0))

    @property
    def mirrored(self) -> bool:
        """True if the scan shows the film mirrored (pixel frame and film frame of equal handedness)."""
        return bool(np.linalg.det(self._film_axes_px()) > 0)

    @property
    def scale_um_per_px(self) -> tuple[float, float]:
        """Calibrated film um per scan pixel along film x and film y, at the film origin."""
        b = self._film_axes_px()
        return float(1000.0 / np.linalg.norm(b[:, 0])), float(1000.0 / np.linalg.norm(b[:, 1]))

    @property
    def shear_rad(self) -> float:
        """Non-orthogonality: 90 deg minus the angle between the film x and y axes on the scan, rad."""
        b = self._film_axes_px()
        cosang = b[:, 0] @ b[:, 1] / (np.linalg.norm(b[:, 0]) * np.linalg.norm(b[:, 1]))
        return float(np.pi / 2 - np.arccos(np.clip(cosang, -1.0, 1.0)))

    @property
    def rotation_rad(self) -> float:
        """Counterclockwise angle on screen of the film x axis (-x if mirrored) from the scan's col axis, rad."""
        b = self._film_axes_px()
        dc, dr = b[:, 0] * (-1.0 if self.mirrored else 1.0)
        return float(np.arctan2(-dr, dc))

    @property
    def rejected_ids(self) -> tuple[str, ...]:
        """Ids of the fiducials that data snooping rejected."""
        return tuple(r.fiducial_id for r in self.rejections if r.rejected)

    def summary(self) -> dict:
        """Plain-type summary for a stage report (units in the keys)."""
        sx, sy = self.scale_um_per_px
        return {
            "image": self.image, "model": str(self.model), "redundancy": self.redundancy,
            "rms_um": self.rms_um, "sigma0_um": self.sigma0_um, "scale_x_um_per_px": sx,
            "scale_y_um_per_px": sy, "shear_deg": float(np.degrees(self.shear_rad)),
            "rotation_deg": float(np.degrees(self.rotation_rad)), "mirrored": self.mirrored,
            "used": [f for f, u in zip(self.fiducial_ids, self.used) if u],
            "residuals_um": {f: [float(v) for v in r] for f, r, u in
                             zip(self.fiducial_ids, self.residuals_um, self.used) if u},
            "rejections": [{"fiducial": r.fiducial_id, "statistic": r.statistic, "critical": r.critical,
                            "residual_um": r.residual_um, "rejected": r.rejected, "reason": r.reason}
                           for r in self.rejections],
            "notes": list(self.notes),
        }


# ---------------------------------------------------------------------------------------------------------
# fitting and data snooping


@dataclass(frozen=True)
class _Fit:
    params: np.ndarray
    h: int
    residuals_um: np.ndarray  # (n_all, 2)
    r_numbers: np.ndarray  # (n_used, 2)
    qvv: np.ndarray  # (2 n_used, 2 n_used) cofactor matrix of the residuals
    qxx: np.ndarray
    redundancy: int
    sigma0_um: float


def _fit(model: TransformModel, colrow: np.ndarray, xy: np.ndarray, used: np.ndarray) -> _Fit:
    p, h = _solve(model, colrow[used], xy[used])
    a = _design(model, p, h, colrow[used])
    qxx = _cofactor(a)
    # Q_vv = I - A Qxx A^T (equal weights); the redundancy numbers are its diagonal
    qvv = np.eye(a.shape[0]) - a @ qxx @ a.T
    r_numbers = np.clip(np.diag(qvv), 0.0, 1.0).reshape(-1, 2)
    res = np.full(colrow.shape, np.nan)
    ok = np.all(np.isfinite(colrow), axis=1)
    res[ok] = (_film(model, p, h, colrow[ok]) - xy[ok]) * 1000.0
    red = 2 * int(used.sum()) - N_PARAMS[model]
    sigma0 = float(np.sqrt(np.sum(res[used] ** 2) / red)) if red > 0 else float("nan")
    return _Fit(p, h, res, r_numbers, qvv, qxx, red, sigma0)


def fit_interior(colrow_px: np.ndarray, xy_film_mm: np.ndarray, *, model: TransformModel | str = "affine",
                 fiducial_ids: tuple[str, ...] | list[str] | None = None, image: str = "image",
                 sigma_apriori_um: float | None = None, alpha: float = 0.001, snooping: bool = True,
                 max_rejections: int = 1) -> InteriorOrientation:
    """Fit the pixel->film transformation (px -> mm) to fiducial measurements, with Baarda data snooping.

    ``colrow_px`` (n, 2) scan positions (nan rows: not measured), ``xy_film_mm`` (n, 2) calibrated film
    coordinates. With ``sigma_apriori_um`` (a-priori sigma of a film coordinate) the test is Baarda's w-test,
    otherwise the w-test with the a-posteriori sigma of the fit without the tested fiducial (see ``_test``);
    both use the redundancy numbers of this adjustment and the two-sided level ``alpha``. The worst fiducial
    above the critical value is rejected and the model
    re-fitted (up to ``max_rejections`` times) if at least ``min_fiducials_for_snooping(model)`` remain
    before the rejection; otherwise it is only flagged.
    """
    m = TransformModel(model)
    colrow = np.asarray(colrow_px, float)
    xy = np.asarray(xy_film_mm, float)
    if colrow.ndim != 2 or colrow.shape[1] != 2 or xy.shape != colrow.shape:
        raise InteriorOrientationError(
            f"image {image}: colrow_px {colrow.shape} and xy_film_mm {xy.shape} must both be (n, 2) arrays "
            f"of the same fiducials: pass one row per fiducial")
    n = colrow.shape[0]
    ids = tuple(str(i) for i in (fiducial_ids if fiducial_ids is not None else range(1, n + 1)))
    if len(ids) != n:
        raise InteriorOrientationError(f"image {image}: {len(ids)} fiducial ids for {n} measurements")
    if not np.all(np.isfinite(xy)):
        raise InteriorOrientationError(f"image {image}: the camera's fiducial coordinates contain nan or inf; "
                                       f"fix the [fiducials] table of the camera file")
    if sigma_apriori_um is not None and not sigma_apriori_um > 0:
        raise InteriorOrientationError(f"image {image}: sigma_apriori_um must be positive, "
                                       f"got {sigma_apriori_um}")
    if not 0 < alpha < 1:
        raise InteriorOrientationError(f"image {image}: alpha must be in (0, 1), got {alpha}")
    used = np.all(np.isfinite(colrow), axis=1)
    notes: list[str] = []
    missing = [i for i, u in zip(ids, used) if not u]
    if missing:
        notes.append(f"not measured: {', '.join(missing)}")
    need = MIN_FIDUCIALS[m]
    if used.sum() < need:
        raise TooFewFiducialsError(
            f"image {image}: {int(used.sum())} fiducials measured ({', '.join(missing) or 'none'} missing), "
            f"the {m} model needs at least {need}: measure the missing fiducials by hand "
            f"(fiducials_manual.csv) or choose a model with fewer parameters")
    if m is not TransformModel.SIMILARITY:
        pts = colrow[used] - colrow[used].mean(axis=0)
        if np.linalg.matrix_rank(pts, tol=1e-6 * max(1.0, float(np.abs(pts).max()))) < 2:
            raise InteriorOrientationError(
                f"image {image}: the measured fiducials are collinear; the {m} model is undetermined: "
                f"measure fiducials off that line")

    rejections: list[Rejection] = []
    while True:
        f = _fit(m, colrow, xy, used)
        w_used, crit, test = _test(f, used, sigma_apriori_um, alpha)
        if not snooping or test == "none" or not np.any(np.isfinite(w_used)):
            break
        worst_per_fid = np.nanmax(np.abs(w_used), axis=1)
        k = int(np.nanargmax(worst_per_fid))
        stat = float(worst_per_fid[k])
        if stat <= crit:
            break
        idx = int(np.flatnonzero(used)[k])
        resid = float(np.hypot(*f.residuals_um[idx]))
        sig = (f"a-priori sigma {sigma_apriori_um:.3g} um" if test == "w"
               else f"sigma0 {f.sigma0_um:.3g} um, without it {_sigma_without(f, used, k):.3g} um")
        name = "Baarda w-test" if test == "w" else "studentised w-test"
        can = (int(used.sum()) >= min_fiducials_for_snooping(m)
               and sum(r.rejected for r in rejections) < max_rejections)
        if can:
            reason = (f"{name}: |{test}| = {stat:.1f} > {crit:.2f} (alpha {alpha:g}, {sig}), residual "
                      f"{resid:.1f} um; rejected and re-fitted with the other {int(used.sum()) - 1}")
        else:
            why = (f"at most {max_rejections} rejection(s) allowed" if rejections
                   else f"the {m} model needs {min_fiducials_for_snooping(m)} fiducials to reject one "
                        f"and re-fit, {int(used.sum())} measured")
            reason = (f"{name}: |{test}| = {stat:.1f} > {crit:.2f} (alpha {alpha:g}, {sig}), residual "
                      f"{resid:.1f} um; kept: {why}; check this fiducial by hand")
        rejections.append(Rejection(fiducial_id=ids[idx], statistic=stat, critical=crit, residual_um=resid,
                                    rejected=can, reason=reason))
        if not can:
            break
        used = used.copy()
        used[idx] = False

    w_all = np.full((n, 2), np.nan)
    w_all[used] = w_used
    r_all = np.zeros((n, 2))
    r_all[used] = f.r_numbers
    sigma_p = (f.sigma0_um / 1000.0) * np.sqrt(np.clip(np.diag(f.qxx), 0, None)) if f.redundancy > 0 \
        else np.full(N_PARAMS[m], np.nan)
    res_used = f.residuals_um[used]
    return InteriorOrientation(
        image=image, model=m, params=f.params, params_sigma=sigma_p, handedness=f.h, fiducial_ids=ids,
        colrow_px=colrow.copy(), xy_film_mm=xy.copy(), used=used, residuals_um=f.residuals_um,
        redundancy_numbers=r_all, w=w_all, redundancy=f.redundancy,
        rms_um=float(np.sqrt(np.mean(res_used ** 2))), sigma0_um=f.sigma0_um,
        sigma_apriori_um=sigma_apriori_um, test=test, critical=crit, rejections=tuple(rejections),
        notes=tuple(notes))


def _test(f: _Fit, used: np.ndarray, sigma_apriori_um: float | None,
          alpha: float) -> tuple[np.ndarray, float, str]:
    """Per-coordinate test statistics (n_used, 2), the critical value and the test's name ("w", "t", "none").

    "w": Baarda's w = v_i / (sigma sqrt(r_i)) with the a-priori sigma, standard normal under H0.
    "t": the same with sigma replaced by the a-posteriori sigma of the fit without the tested fiducial
    (externally studentised), Student t with r - 2 degrees of freedom under H0. Pope's tau on the full fit is
    not used: in an adjustment this small one blunder inflates sigma0 so much that tau (<= sqrt(r)) stays
    below its critical value.
    """
    v = f.residuals_um[used]
    rn = f.r_numbers
    if sigma_apriori_um is not None and f.redundancy >= 1:
        sigma = np.full(v.shape, sigma_apriori_um)
        from scipy import stats  # here, not at the top: it adds 0.6 s to every command's start
        crit, test = float(stats.norm.ppf(1 - alpha / 2)), "w"
    elif sigma_apriori_um is None and f.redundancy >= 3 and f.sigma0_um > 1e-6:
        omega = f.sigma0_um ** 2 * f.redundancy
        sigma = np.full(v.shape, np.nan)
        for i in range(v.shape[0]):
            block = f.qvv[2 * i:2 * i + 2, 2 * i:2 * i + 2]
            if np.linalg.cond(block) > 1e8:
                continue
            # sum of squared residuals of the fit without fiducial i (exact for the linear models)
            omega_i = omega - float(v[i] @ np.linalg.solve(block, v[i]))
            sigma[i] = np.sqrt(max(omega_i, 0.0) / (f.redundancy - 2))
        from scipy import stats  # here, not at the top: it adds 0.6 s to every command's start
        crit, test = float(stats.t.ppf(1 - alpha / 2, f.redundancy - 2)), "t"
    else:
        return np.full(rn.shape, np.nan), float("nan"), "none"
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where((rn > 1e-8) & (sigma > 0), v / (sigma * np.sqrt(rn)), np.nan)
    return w, crit, test


def _sigma_without(f: _Fit, used: np.ndarray, k: int) -> float:
    """A-posteriori sigma (um) of the fit without the k-th used fiducial."""
    v = f.residuals_um[used][k]
    block = f.qvv[2 * k:2 * k + 2, 2 * k:2 * k + 2]
    omega_k = f.sigma0_um ** 2 * f.redundancy - float(v @ np.linalg.solve(block, v))
    return float(np.sqrt(max(omega_k, 0.0) / max(f.redundancy - 2, 1)))
