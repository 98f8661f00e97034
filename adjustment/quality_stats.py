"""Observation groups of the quality control and their statistics: redundancy, w-test, MDB, reliability
(seed section 3), the Danish weight function and the joint tests."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MIN_TESTABLE = 1e-3  # an observation whose redundancy (or s_i) is below this cannot be tested
UNCONTROLLED = 0.1  # redundancy numbers below this are reported as (nearly) uncontrolled
AP_KINDS = ("ap", "interior")
DANISH_STABLE = 0.05  # the reweighting has settled when at most a fraction DANISH_SETTLED of the weight
DANISH_SETTLED = 0.001  # factors changes by more than DANISH_STABLE in an iteration
DANISH_REJECT = 0.01  # the reweighting rejects what ends below this weight factor (|w_D| > 2.36 danish_c)
# far-reaching groups: one rejection per round
GLOBAL_KEY = {"gnss": "gnss", "imu": "imu", "gcp": "control", "geodetic": "geodetic"}
DEG = 180.0 / np.pi



# ------------------------------------------------------------------------------------------ groups
@dataclass
class GroupQuality:
    """Quality figures of one observation group: one row per block-table row, one column per coordinate.
    Values in the report unit ``unit`` (um for image points, m, deg for the IMU, the parameter's unit)."""

    name: str  # image, gnss, imu, gcp, geodetic, prior
    unit: str
    components: tuple[str, ...]
    labels: list[str]  # "point @ image", image id, point id or parameter name
    point: list[str]  # point id ("" when none)
    image: list[str]  # image id ("" when none)
    status: np.ndarray  # (n,) used / rejected / dropped (its point lost its rays) / not used / check ray /
    #   check point / fixed control
    sigma: np.ndarray  # (n, c) sigma of the observation with the final weights (NaN when not in the adjustment)
    v: np.ndarray  # (n, c) residual adjusted - observed
    redundancy: np.ndarray  # (n, c) r_i (NaN unless used)
    w: np.ndarray  # (n, c) normalized residual; for a rejected observation the standardised predicted residual
    mdb: np.ndarray  # (n, c) minimal detectable blunder nabla0 (internal reliability)
    ext_point_m: np.ndarray  # (n, c) effect of a blunder of the MDB on the object point(s), m
    ext_factor: np.ndarray  # (n, c) delta0_bar = delta0 sqrt((1 - r) / r)
    weight_factor: np.ndarray  # (n,) final weight / a-priori weight (VCE; 0 for rejected)
    vce_group: list[str]  # (n,) the variance component of the row ("" when none)

    def __len__(self) -> int:
        return len(self.labels)


@dataclass
class _Rows:
    """Fixed description of a group's block rows and the driver's state over them (adjustment units)."""

    name: str
    comps: tuple[str, ...]
    unit: str
    scale: float  # adjustment unit -> report unit
    labels: list[str]
    point: np.ndarray  # (n,) block point index or -1
    image: np.ndarray  # (n,) block image index or -1
    base: np.ndarray  # (n, c) a-priori weight (adjustment units), 0 where the row never entered
    vce: np.ndarray  # (n,) variance-component index (-1: none)
    accepted: np.ndarray  # (n,) bool
    danish: np.ndarray  # (n,) weight factor of the reweighting

    @property
    def n(self) -> int:
        """Number of rows."""
        return len(self.labels)


@dataclass
class _Stats:
    """Statistics of one group from one adjustment (adjustment units)."""

    in_problem: np.ndarray  # (n,) bool
    v: np.ndarray  # (n, c)
    p: np.ndarray  # (n, c) weight used
    p0: np.ndarray  # (n, c) weight when accepted
    h: np.ndarray
    r: np.ndarray  # NaN unless used with weight > 0
    w: np.ndarray
    mdb: np.ndarray
    ext: np.ndarray
    dbar: np.ndarray
    rank: np.ndarray | None = None  # (n,) -log p of the observation's joint test (identification order)

    def obs_w(self) -> np.ndarray:
        """Largest |w| over the coordinates (NaN when untestable)."""
        a = np.abs(self.w)
        out = np.full(a.shape[0], np.nan)
        ok = np.any(np.isfinite(a), axis=1)
        out[ok] = np.nanmax(a[ok], axis=1)
        return out


def danish_weight(w_abs: np.ndarray, c: float) -> np.ndarray:
    """Danish-method weight factor: 1 for |w| <= c, exp(1 - (|w| / c)^2) above (continuous), floored at 1e-6."""
    w_abs = np.nan_to_num(np.asarray(w_abs, float), nan=0.0)
    return np.maximum(np.where(w_abs <= c, 1.0, np.exp(1.0 - (w_abs / c) ** 2)), 1e-6)


def readmission_w(v: np.ndarray, p0: np.ndarray, H: np.ndarray) -> np.ndarray:
    """w-values a left-out observation would have if re-admitted, from its predicted residual v (n, c), its
    weight p0 and H = a^T Q_xx a of the adjustment without it (n, c, c): with z = P^1/2 v and
    B = I + P^1/2 H P^1/2 (the cofactor of z), w = (B^-1 z)_c / sqrt((B^-1)_cc)."""
    sp_ = np.sqrt(p0)
    B = np.eye(v.shape[1])[None] + sp_[:, :, None] * H * sp_[:, None, :]
    Bi = np.linalg.inv(B)
    z = np.einsum("nij,nj->ni", Bi, sp_ * v)
    return z / np.sqrt(np.einsum("nii->ni", Bi))


def joint_test(v: np.ndarray, p: np.ndarray, H: np.ndarray) -> np.ndarray:
    """-log p-value of the joint test of all coordinates of each observation, T = v^T Q_vv^+ v ~ chi2(rank).

    Q_vv = P^-1 - H (its block for the observation); directions with a redundancy below MIN_TESTABLE are left
    out of T and of its degrees of freedom. Used to order the failing observations: for a blunder oblique to
    the axes it identifies the observation better than the largest per-coordinate |w| (NaN when p = 0).
    """
    out = np.full(v.shape[0], np.nan)
    ok = np.all(p > 0, axis=1)
    if not ok.any():
        return out
    sp_ = np.sqrt(p[ok])
    S = np.eye(v.shape[1])[None] - sp_[:, :, None] * H[ok] * sp_[:, None, :]
    lam, U = np.linalg.eigh(0.5 * (S + S.transpose(0, 2, 1)))
    z = np.einsum("nij,ni->nj", U, v[ok] * sp_)
    keep = lam > MIN_TESTABLE
    T = np.sum(np.where(keep, z**2 / np.where(keep, lam, 1.0), 0.0), axis=1)
    dof = keep.sum(axis=1)
    res = np.full(T.size, np.nan)
    has = dof > 0
    from scipy import stats  # here, not at the top: it adds 0.6 s to every command's start
    res[has] = -stats.chi2.logsf(T[has], dof[has])
    out[ok] = res
    return out


def observation_statistics(v, p, p0, f, h, effect, delta0: float) -> tuple:
    """Redundancy r = 1 - p h, w (module docstring), MDB nabla0 = delta0 / sqrt(p0 r), external effect and
    delta0_bar, for arrays of residuals v, weights used p, weights when accepted p0, factors f = p / p0."""
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(p > 0, 1.0 - p * h, np.nan)
        q = p0 * h
        s = 1.0 + q * (1.0 - 2.0 * f) - f * (1.0 - f) * q**2
        w = np.where((p0 > 0) & (s > MIN_TESTABLE), v * np.sqrt(p0) / np.sqrt(np.maximum(s, MIN_TESTABLE)), np.nan)
        ok = (p > 0) & (r > MIN_TESTABLE) & (f >= 1.0)
        mdb = np.where(ok, delta0 / np.sqrt(p0 * np.maximum(r, MIN_TESTABLE)), np.nan)
        ext = np.where(ok, effect * p * mdb, np.nan)
        dbar = np.where(ok, delta0 * np.sqrt(np.maximum(1.0 - r, 0.0) / np.maximum(r, MIN_TESTABLE)), np.nan)
    return r, w, mdb, ext, dbar



@dataclass
class _Failing:
    """Failing observations per group (masks over the rows), their number and the |w| they were judged by."""

    masks: dict
    total: int
    w: dict = field(default_factory=dict)


def _scatter(n: int, c: int, rows: np.ndarray, a: np.ndarray, fill=np.nan) -> np.ndarray:
    out = np.full((n, c), fill, float)
    if np.size(rows):
        out[rows] = np.asarray(a, float).reshape(len(rows), c)
    return out
