"""Registration of an adjusted block to the GCP frame by least-squares collocation (Moritz 1980).

A block adjusted free or with its POS only is registered afterwards to n surveyed ground control points (GCPs)
by a similarity plus a smooth correction field predicted from the GCPs' residuals. Moritz's model of
least-squares collocation with parameters, at the GCPs (3n observations, point i's X, Y, Z at rows 3i..3i+2):

    l = A x + s + n,    l = X_gcp - S(X_block; x0)   (misclosure of the similarity at its approximation x0)

with x the similarity's corrections (7 parameters, or 5 for the horizontal + height-shift variant), s the
signal (the block's smooth deformation at the GCPs, covariance C_ss) and n the noise (GCP survey plus the
block's random error at the GCPs, covariance C_nn = diag(gcp_sigma^2 + block_sigma^2)). With C = C_ss + C_nn:

    x^ = (A^T C^-1 A)^-1 A^T C^-1 l                                  (the similarity, generalised least squares)
    s^(P) = C_Ps C^-1 (l - A x^)                                     (the signal predicted at any point P)
    s^ = C_ss C^-1 (l - A x^),  n^ = C_nn C^-1 (l - A x^)             (filtering at the GCPs)
    E_PP = C_PP - C_Ps C^-1 C_sP + G (A^T C^-1 A)^-1 G^T,  G = A_P - C_Ps C^-1 A
                                                                     (error variance of the registered point)

and the registered point X'(P) = S(X_block(P); x^) + s^(P). The signal's components are uncorrelated with
each other; each has an isotropic covariance function of the horizontal distance d (m) between points:

    markov2: C(d) = C0 (1 + d/a) exp(-d/a)        gauss: C(d) = C0 exp(-(d/a)^2)

fitted to the residuals v of the similarity alone (noise weights P = C_nn^-1), planimetry and height separately
(or per component):

* significance: T_g = sum_g P v^2 against chi^2(r_g, 1 - alpha), r_g the group's share of the redundancy
  (sum of its redundancy numbers); a group whose residuals the noise explains gets C0 = 0;
* C0 by moments, with the part of the signal that the similarity absorbs accounted for: E[v v^T] = R C R^T with
  R = I - A (A^T P A)^-1 A^T P, so  sum_h C0_h tr(P_g R K_h R^T) = v^T P_g v - tr(P_g R C_nn R^T)  for the
  groups g (K_h the group's correlation matrix); a C0 <= 0 is set to 0 (no collocation of that group);
* the correlation length a by leave-one-out cross-validation over a grid of lengths (the one minimising the sum
  of squared leave-one-out errors, exact for the linearised model: e_i = Q_ii^-1 (Q l)_i,
  Q = C^-1 - C^-1 A (A^T C^-1 A)^-1 A^T C^-1, Dubrule 1983) when there are at least `min_points_cv` GCPs;
  with fewer the length cannot be estimated and is tied to the GCP spacing (the median distance from a GCP to
  its nearest neighbour), reported as the method "gcp_spacing". The grid runs from a quarter of the spacing to
  GRID_UPPER times the GCPs' largest distance (17 lengths, coordinate descent over the groups);
* a group whose cross-validated collocation does not predict the left-out GCPs better than the similarity alone
  is dropped (C0 = 0).

The computation inverts (3n, 3n) matrices (n <= MAX_GCP). With every C0 = 0 there is no collocation: the
result is the similarity alone (status says why).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import AdjustmentInputError, ConvergenceError, RankDefectError

ARCSEC = np.pi / (180.0 * 3600.0)
MODELS = ("similarity_3d", "horizontal_height_shift")
KINDS = ("markov2", "gauss")
GROUPINGS = {"planimetric_height": (("planimetric", (0, 1)), ("height", (2,))),
             "per_component": (("x", (0,)), ("y", (1,)), ("z", (2,)))}
LENGTH_METHODS = ("given", "cross_validation", "gcp_spacing", "none")
GRID_UPPER = 2.0  # the longest correlation length tried: this many times the GCPs' largest distance
MAX_GCP = 1000  # the collocation inverts (3n, 3n) matrices


# ------------------------------------------------------------------------------------------------ rotations
def rotation_xyz(angles_rad) -> np.ndarray:
    """R = Rz(gamma) Ry(beta) Rx(alpha) from (alpha, beta, gamma) rad, right-handed; ~ I + [angles]x when small."""
    a, b, g = np.asarray(angles_rad, float)
    ca, sa, cb, sb, cg, sg = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(g), np.sin(g)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cg, -sg, 0], [sg, cg, 0], [0, 0, 1]])
    return rz @ ry @ rx


def angles_xyz(R: np.ndarray) -> np.ndarray:
    """(alpha, beta, gamma) rad of R = Rz(gamma) Ry(beta) Rx(alpha): alpha = atan2(r21, r22), beta = -asin(r20),
    gamma = atan2(r10, r00)."""
    return np.array([np.arctan2(R[2, 1], R[2, 2]), -np.arcsin(np.clip(R[2, 0], -1.0, 1.0)),
                     np.arctan2(R[1, 0], R[0, 0])])


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """exp([w]x): the rotation by |w| rad about w."""
    th = float(np.linalg.norm(w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(th) / th * K + (1.0 - np.cos(th)) / th**2 * (K @ K)


# ------------------------------------------------------------------------------------------------ similarity
@dataclass(frozen=True)
class SimilarityTransform:
    """X' = c + t + D R (X - c): block frame -> GCP frame about the GCPs' block centroid c, D = (1 + m) I
    ("similarity_3d", 7 parameters) or diag(1 + m, 1 + m, 1) with R = Rz ("horizontal_height_shift", 5)."""

    model: str
    centre_block_m: np.ndarray  # (3,) c, the GCPs' centroid in the block frame
    shift_m: np.ndarray  # (3,) t, the displacement of c
    rotation: np.ndarray  # (3, 3) R
    scale_ppm: float  # m * 1e6
    sigma_shift_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    sigma_rotation_arcsec: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    sigma_scale_ppm: float = float("nan")

    @classmethod
    def from_parameters(cls, centre_block_m, shift_m, rotation_xyz_arcsec, scale_ppm: float,
                        model: str = "similarity_3d") -> "SimilarityTransform":
        """A transform from its parameters: R = Rz Ry Rx of the angles (arcsec), scale m = scale_ppm * 1e-6."""
        if model not in MODELS:
            raise AdjustmentInputError(f"model {model!r} is unknown; use one of {MODELS}")
        ang = np.asarray(rotation_xyz_arcsec, float) * ARCSEC
        if model == "horizontal_height_shift" and np.any(ang[:2]):
            raise AdjustmentInputError("the horizontal_height_shift model rotates about Z only: give (0, 0, angle)")
        return cls(model, np.asarray(centre_block_m, float).copy(), np.asarray(shift_m, float).copy(),
                   rotation_xyz(ang), float(scale_ppm))

    def _d(self) -> np.ndarray:
        s = 1.0 + self.scale_ppm * 1e-6
        return np.array([s, s, s if self.model == "similarity_3d" else 1.0])

    def apply(self, xyz_m) -> np.ndarray:
        """X' = c + t + D R (X - c) for block-frame points (k, 3) m."""
        X = np.asarray(xyz_m, float)
        return self.centre_block_m + self.shift_m + ((X - self.centre_block_m) @ self.rotation.T) * self._d()

    def inverse_apply(self, xyz_m) -> np.ndarray:
        """X = c + R^T D^-1 (X' - c - t) for GCP-frame points (k, 3) m."""
        Y = np.asarray(xyz_m, float) - self.centre_block_m - self.shift_m
        return self.centre_block_m + (Y / self._d()) @ self.rotation

    @property
    def rotation_xyz_arcsec(self) -> np.ndarray:
        """The angles (about X, Y, Z) of R = Rz Ry Rx, arcsec."""
        return angles_xyz(self.rotation) / ARCSEC

    @property
    def translation_at_origin_m(self) -> np.ndarray:
        """Where the block frame's origin goes: X' = T + D R X with T this vector."""
        return self.apply(np.zeros((1, 3)))[0]

    def summary(self) -> dict:
        """The parameters with their units (sigmas a priori, from the weights of the fit)."""
        out = {"model": self.model, "scale_ppm": self.scale_ppm, "sigma_scale_ppm": self.sigma_scale_ppm}
        for k, c in enumerate("xyz"):
            out[f"rotation_{c}_arcsec"] = float(self.rotation_xyz_arcsec[k])
            out[f"sigma_rotation_{c}_arcsec"] = float(self.sigma_rotation_arcsec[k])
        for k, c in enumerate("xyz"):
            out[f"shift_{c}_m"] = float(self.shift_m[k])
            out[f"sigma_shift_{c}_m"] = float(self.sigma_shift_m[k])
        for k, c in enumerate("xyz"):
            out[f"centre_block_{c}_m"] = float(self.centre_block_m[k])
        for k, c in enumerate("xyz"):
            out[f"translation_at_origin_{c}_m"] = float(self.translation_at_origin_m[k])
        return out


def _n_params(model: str) -> int:
    return 7 if model == "similarity_3d" else 5


def _design(sim: SimilarityTransform, xyz_m: np.ndarray) -> np.ndarray:
    """dX'/dx (3k, u) for x = (t, w, m) with R <- exp([w]x) R (w = (0, 0, w_z) in the horizontal model)."""
    X = np.asarray(xyz_m, float)
    k = X.shape[0]
    y = (X - sim.centre_block_m) @ sim.rotation.T  # R (X - c)
    d = sim._d()
    A = np.zeros((k, 3, _n_params(sim.model)))
    A[:, :, :3] = np.eye(3)
    if sim.model == "similarity_3d":
        # D (w x y) = -D [y]x w
        A[:, 0, 4], A[:, 0, 5] = d[0] * y[:, 2], -d[0] * y[:, 1]
        A[:, 1, 3], A[:, 1, 5] = -d[1] * y[:, 2], d[1] * y[:, 0]
        A[:, 2, 3], A[:, 2, 4] = d[2] * y[:, 1], -d[2] * y[:, 0]
        A[:, :, 6] = y
    else:
        A[:, 0, 3], A[:, 1, 3] = -d[0] * y[:, 1], d[1] * y[:, 0]
        A[:, 0, 4], A[:, 1, 4] = y[:, 0], y[:, 1]
    return A.reshape(3 * k, -1)


def _update(sim: SimilarityTransform, dx: np.ndarray) -> SimilarityTransform:
    w = dx[3:6] if sim.model == "similarity_3d" else np.array([0.0, 0.0, dx[3]])
    return SimilarityTransform(sim.model, sim.centre_block_m, sim.shift_m + dx[:3], _rodrigues(w) @ sim.rotation,
                               sim.scale_ppm + float(dx[-1]) * 1e6)


def _closed_form(block: np.ndarray, gcp: np.ndarray, w: np.ndarray, model: str) -> SimilarityTransform:
    """Weighted Umeyama (3-D) or complex least squares (horizontal) with point weights w: the start of the fit."""
    c = block.mean(axis=0)
    mx, my = w @ block / w.sum(), w @ gcp / w.sum()
    Xc, Yc = block - mx, gcp - my
    if model == "similarity_3d":
        U, S, Vt = np.linalg.svd((Yc * w[:, None]).T @ Xc / w.sum())
        F = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt))])
        R = U @ F @ Vt
        s = float(np.sum(S * np.diag(F)) / (w @ np.sum(Xc**2, axis=1) / w.sum()))
        d = np.full(3, s)
    else:
        zx, zy = Xc[:, 0] + 1j * Xc[:, 1], Yc[:, 0] + 1j * Yc[:, 1]
        a = np.sum(w * np.conj(zx) * zy) / np.sum(w * np.abs(zx) ** 2)
        s = float(np.abs(a))
        R = rotation_xyz([0.0, 0.0, float(np.angle(a))])
        d = np.array([s, s, 1.0])
    t = my - c - d * (R @ (mx - c))
    return SimilarityTransform(model, c, t, R, (s - 1.0) * 1e6)


def _fit_similarity(block: np.ndarray, gcp: np.ndarray, W: np.ndarray, model: str,
                    start: SimilarityTransform | None = None, max_iter: int = 30):
    """Gauss-Newton for x^ = argmin (l - f(x))^T W (l - f(x)); returns the transform, A (3n, u), N = A^T W A."""
    if start is None:
        sim = _closed_form(block, gcp, 1.0 / np.mean(np.diag(W).reshape(-1, 3) ** -1.0, axis=1), model)
    else:
        sim = start
    radius = float(np.max(np.linalg.norm(block - sim.centre_block_m, axis=1))) + 1.0
    for _ in range(max_iter):
        A = _design(sim, block)
        N = A.T @ W @ A
        dx = np.linalg.solve(N, A.T @ W @ (gcp - sim.apply(block)).ravel())
        sim = _update(sim, dx)
        step_m = float(np.max(np.abs(dx[:3])) + (np.max(np.abs(dx[3:])) * radius))
        if step_m < 1e-9 * radius + 1e-9:
            break
    else:
        raise ConvergenceError(f"the similarity did not converge in {max_iter} Gauss-Newton iterations "
                               f"(last step {step_m:.3g} m): check that block_xyz_m and gcp_xyz_m are the same points")
    A = _design(sim, block)
    N = A.T @ W @ A
    q = np.sqrt(np.diag(np.linalg.inv(N)))
    sig_w = q[3:6] if model == "similarity_3d" else np.array([np.nan, np.nan, q[3]])
    sim = SimilarityTransform(model, sim.centre_block_m, sim.shift_m, sim.rotation, sim.scale_ppm,
                              q[:3].copy(), sig_w / ARCSEC, float(q[-1]) * 1e6)
    return sim, A, N


# ------------------------------------------------------------------------------------------------ covariance
def _correlation(kind: str, d_m: np.ndarray, length_m: float) -> np.ndarray:
    """markov2: (1 + d/a) exp(-d/a); gauss: exp(-(d/a)^2)."""
    r = np.asarray(d_m, float) / length_m
    if kind == "markov2":
        return (1.0 + r) * np.exp(-r)
    return np.exp(-(r**2))


def _distances(xy_a: np.ndarray, xy_b: np.ndarray) -> np.ndarray:
    return np.sqrt(np.sum((xy_a[:, None, :2] - xy_b[None, :, :2]) ** 2, axis=2))


@dataclass(frozen=True)
class CovarianceFunction:
    """C_k(d) = C0_k rho(d / a_k) for the coordinate components k = X, Y, Z of the signal (no cross-component
    covariance), rho(r) = (1 + r) exp(-r) ("markov2") or exp(-r^2) ("gauss"), d the horizontal distance (m)."""

    kind: str
    grouping: str
    c0_m2: np.ndarray  # (3,) C0 of X, Y, Z (equal within a group)
    length_m: np.ndarray  # (3,) a of X, Y, Z
    length_method: str = "given"  # given, cross_validation, gcp_spacing, none

    def __post_init__(self):
        if self.kind not in KINDS:
            raise AdjustmentInputError(f"covariance kind {self.kind!r} is unknown; use one of {KINDS}")
        if self.grouping not in GROUPINGS:
            raise AdjustmentInputError(f"grouping {self.grouping!r} is unknown; use one of {tuple(GROUPINGS)}")
        c0, a = np.asarray(self.c0_m2, float), np.asarray(self.length_m, float)
        if c0.shape != (3,) or a.shape != (3,) or not np.all(np.isfinite(c0)) or np.any(c0 < 0) \
                or not np.all(a > 0):
            raise AdjustmentInputError("a covariance function needs c0_m2 (3,) >= 0 and length_m (3,) > 0 for "
                                       f"X, Y, Z; got {c0!r}, {a!r}")

    def covariance(self, xy_a_m: np.ndarray, xy_b_m: np.ndarray) -> np.ndarray:
        """C (3 ka, 3 kb): block [3i + k, 3j + k] = C_k(|P_i - P_j|) between two point sets (horizontal, m)."""
        d = _distances(np.asarray(xy_a_m, float), np.asarray(xy_b_m, float))
        out = np.zeros((3 * d.shape[0], 3 * d.shape[1]))
        for k in range(3):
            if self.c0_m2[k] > 0:
                out[k::3, k::3] = self.c0_m2[k] * _correlation(self.kind, d, float(self.length_m[k]))
        return out

    @property
    def active(self) -> bool:
        """Whether any component has a signal (C0 > 0)."""
        return bool(np.any(np.asarray(self.c0_m2) > 0))

    def summary(self) -> dict:
        """The parameters per group with their units."""
        out = {"covariance_kind": self.kind, "covariance_grouping": self.grouping,
               "correlation_length_method": self.length_method}
        for name, comps in GROUPINGS[self.grouping]:
            k = comps[0]
            out[f"c0_{name}_m2"] = float(self.c0_m2[k])
            out[f"sigma_signal_{name}_m"] = float(np.sqrt(self.c0_m2[k]))
            out[f"correlation_length_{name}_m"] = float(self.length_m[k])
        return out


def _group_matrix(kind: str, d: np.ndarray, length_m: float, comps: tuple[int, ...]) -> np.ndarray:
    n = d.shape[0]
    K = np.zeros((3 * n, 3 * n))
    rho = _correlation(kind, d, length_m)
    for k in comps:
        K[k::3, k::3] = rho
    return K


def _moment_terms(P: np.ndarray, R: np.ndarray, Cnn: np.ndarray, masks: list[np.ndarray]):
    """M_g = R_g^T P_g R_g and tr(P_g R C_nn R^T) per group g (R_g the group's rows of R): the parts of the
    moment equations that do not depend on the covariance function."""
    Ms, noise = [], []
    for mg in masks:
        Pg = P[np.ix_(mg, mg)]
        M = R[mg].T @ Pg @ R[mg]
        Ms.append(M)
        noise.append(float(np.sum(M * Cnn)))
    return Ms, np.array(noise)


def _moment_c0(v: np.ndarray, P: np.ndarray, Ms: list[np.ndarray], noise: np.ndarray, Ks: list[np.ndarray],
               masks: list[np.ndarray], active: list[bool]) -> np.ndarray:
    """C0 per group from sum_h C0_h tr(P_g R K_h R^T) = v^T P_g v - tr(P_g R C_nn R^T); C0 <= 0 -> 0."""
    ng = len(Ks)
    lhs = np.array([[float(np.sum(Ms[g] * Ks[h])) for h in range(ng)] for g in range(ng)])
    rhs = np.array([float(v[mg] @ P[np.ix_(mg, mg)] @ v[mg]) for mg in masks]) - noise
    use = np.array(active, bool)
    c0 = np.zeros(ng)
    while np.any(use):
        idx = np.flatnonzero(use)
        sol = np.linalg.lstsq(lhs[np.ix_(idx, idx)], rhs[idx], rcond=None)[0]
        if np.all(sol > 0):
            c0[idx] = sol
            break
        use[idx[sol <= 0]] = False
    return c0


def _loo(Cinv: np.ndarray, A: np.ndarray, l: np.ndarray) -> np.ndarray:
    """Leave-one-point-out errors e_i = Q_ii^-1 (Q l)_i, Q = C^-1 - C^-1 A (A^T C^-1 A)^-1 A^T C^-1 (n, 3);
    NaN for a point without which the similarity is not determined."""
    CA = Cinv @ A
    Q = Cinv - CA @ np.linalg.solve(A.T @ CA, CA.T)
    Ql = (Q @ l).reshape(-1, 3)
    n = Ql.shape[0]
    out = np.full((n, 3), np.nan)
    for i in range(n):
        Qii = Q[3 * i:3 * i + 3, 3 * i:3 * i + 3]
        if np.linalg.cond(Qii) < 1e10:
            out[i] = np.linalg.solve(Qii, Ql[i])
    return out


def _rms(a: np.ndarray) -> float:
    a = np.asarray(a, float)
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a**2))) if a.size else float("nan")


# ------------------------------------------------------------------------------------------------ result
@dataclass
class CollocationResult:
    """Registered points and the GCP analysis of `register_by_collocation` (GCP frame, m; NaN where undefined)."""

    corrected_xyz_m: np.ndarray  # (m, 3) S(P; x^) + s^(P): the registered points
    signal_xyz_m: np.ndarray  # (m, 3) s^(P), the collocated correction
    sigma_xyz_m: np.ndarray  # (m, 3) sqrt(E_PP) of the registered points (registration error only)
    signal_sigma_xyz_m: np.ndarray  # (m, 3) sqrt(C_PP - C_Ps C^-1 C_sP): the signal's prediction error alone
    similarity_only_xyz_m: np.ndarray  # (m, 3) the points registered by the similarity alone (noise weights)
    similarity_only_sigma_xyz_m: np.ndarray  # (m, 3) its error from the parameters' covariance
    similarity: SimilarityTransform  # the similarity of the collocation (weights C^-1)
    similarity_only: SimilarityTransform  # the similarity alone (weights C_nn^-1)
    covariance: CovarianceFunction
    collocated: bool
    status: str
    gcp_residual_similarity_xyz_m: np.ndarray  # (n, 3) X_gcp - S(X_block) of the similarity alone
    gcp_signal_xyz_m: np.ndarray  # (n, 3) s^ filtered at the GCPs
    gcp_noise_xyz_m: np.ndarray  # (n, 3) n^ = X_gcp - S(X_block; x^) - s^: what is left as noise
    gcp_loo_similarity_xyz_m: np.ndarray  # (n, 3) leave-one-out errors (surveyed - predicted), similarity alone
    gcp_loo_collocation_xyz_m: np.ndarray  # (n, 3) leave-one-out errors, similarity + collocation
    check_index: np.ndarray  # (k,) rows of points_xyz_m with surveyed coordinates
    check_discrepancy_similarity_xyz_m: np.ndarray  # (k, 3) registered by the similarity alone - surveyed
    check_discrepancy_collocation_xyz_m: np.ndarray  # (k, 3) registered with collocation - surveyed
    check_correction_xyz_m: np.ndarray  # (k, 3) corrected - similarity alone at the check points
    report: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------------------------ main
def _as_xyz(name: str, a, n: int | None = None, allow_nan: bool = False) -> np.ndarray:
    try:
        arr = np.asarray(a, float)
    except (TypeError, ValueError) as exc:
        raise AdjustmentInputError(f"{name} must be a numeric (n, 3) array: {exc}") from None
    if arr.ndim != 2 or arr.shape[1] != 3 or (n is not None and arr.shape[0] != n):
        want = f"({n}, 3)" if n is not None else "(n, 3)"
        raise AdjustmentInputError(f"{name} must have the shape {want}; got {arr.shape}")
    bad = ~np.isfinite(arr)
    if allow_nan:
        bad = np.isinf(arr) | (np.isnan(arr).any(axis=1, keepdims=True) & ~np.isnan(arr).all(axis=1, keepdims=True))
    if np.any(bad):
        rows = np.flatnonzero(bad.any(axis=1))[:5].tolist()
        raise AdjustmentInputError(f"{name} has non-finite values in rows {rows}"
                                   + (" (a row is either all NaN or finite)" if allow_nan else ""))
    return arr


def _spacing_m(xy: np.ndarray) -> float:
    """The GCP spacing: the median distance from a GCP to its nearest neighbour (coincident GCPs ignored)."""
    d = _distances(xy, xy)
    d[d <= 1e-6] = np.inf
    near = d.min(axis=1)
    near = near[np.isfinite(near)]
    return float(np.median(near)) if near.size else float("nan")


def register_by_collocation(block_xyz_m, gcp_xyz_m, gcp_sigma_m, points_xyz_m, *, block_sigma_m=None,
                            check_xyz_m=None, model: str = "similarity_3d", kind: str = "markov2",
                            grouping: str = "planimetric_height", correlation_length_m: float | None = None,
                            covariance: CovarianceFunction | None = None, min_points_cv: int = 6,
                            signal_alpha: float = 0.05) -> CollocationResult:
    """Register block points to the GCP frame: X'(P) = S(X(P); x^) + s^(P), with Moritz's collocation l = A x + s
    + n at the GCPs, x^ = (A^T C^-1 A)^-1 A^T C^-1 l, s^(P) = C_Ps C^-1 (l - A x^), C = C_ss + C_nn.

    block_xyz_m (n, 3): the GCPs in the block frame (adjusted); gcp_xyz_m (n, 3) surveyed; gcp_sigma_m (n, 3)
    their survey sigmas; block_sigma_m (n, 3) optional, the adjusted GCPs' sigmas (added to the noise);
    points_xyz_m (m, 3) block-frame points to register; check_xyz_m (m, 3) optional surveyed coordinates of
    those points (NaN rows for points that are not check points). model "similarity_3d" (7 parameters) or
    "horizontal_height_shift" (2-D similarity + height shift, 5: for few or badly spread GCPs); kind "markov2"
    or "gauss"; grouping "planimetric_height" or "per_component"; correlation_length_m fixes a (C0 still
    fitted); covariance fixes the whole function; min_points_cv: fewer GCPs tie a to the GCP spacing;
    signal_alpha: the significance level of the test of the residuals against the noise."""
    if model not in MODELS:
        raise AdjustmentInputError(f"model {model!r} is unknown; use one of {MODELS}")
    if kind not in KINDS:
        raise AdjustmentInputError(f"kind {kind!r} is unknown; use one of {KINDS}")
    if grouping not in GROUPINGS:
        raise AdjustmentInputError(f"grouping {grouping!r} is unknown; use one of {tuple(GROUPINGS)}")
    if covariance is not None and not isinstance(covariance, CovarianceFunction):
        raise AdjustmentInputError("covariance must be a CovarianceFunction (or None to fit one)")
    if covariance is not None:
        grouping, kind = covariance.grouping, covariance.kind
    block = _as_xyz("block_xyz_m", block_xyz_m)
    n = block.shape[0]
    if n > MAX_GCP:
        raise AdjustmentInputError(f"{n} GCPs: the collocation inverts (3n, 3n) matrices and takes at most {MAX_GCP} "
                                   "GCPs; with that many GCPs enter them into the bundle adjustment instead")
    gcp = _as_xyz("gcp_xyz_m", gcp_xyz_m, n)
    sig = _as_xyz("gcp_sigma_m", gcp_sigma_m, n)
    if np.any(sig <= 0):
        raise AdjustmentInputError("gcp_sigma_m must be > 0 (the noise covariance C_nn must be regular)")
    noise_var = sig**2
    if block_sigma_m is not None:
        bs = _as_xyz("block_sigma_m", block_sigma_m, n)
        if np.any(bs < 0):
            raise AdjustmentInputError("block_sigma_m must be >= 0")
        noise_var = noise_var + bs**2
    pts = _as_xyz("points_xyz_m", points_xyz_m)
    m = pts.shape[0]
    chk = None if check_xyz_m is None else _as_xyz("check_xyz_m", check_xyz_m, m, allow_nan=True)
    if correlation_length_m is not None:
        try:
            a_given = float(correlation_length_m)
        except (TypeError, ValueError):
            a_given = float("nan")
        if not (np.isfinite(a_given) and a_given > 0):
            raise AdjustmentInputError(f"correlation_length_m must be a length > 0 m; got {correlation_length_m!r}")
    if not 0.0 < signal_alpha < 1.0:
        raise AdjustmentInputError(f"signal_alpha must be in (0, 1); got {signal_alpha!r}")
    if not isinstance(min_points_cv, (int, np.integer)) or min_points_cv < 3:
        raise AdjustmentInputError(f"min_points_cv must be an integer >= 3; got {min_points_cv!r}")
    # geometry of the similarity
    cen = block - block.mean(axis=0)
    if model == "similarity_3d":
        sv = np.linalg.svd(cen, compute_uv=False) if n >= 2 else np.zeros(1)
        if n < 3 or sv[1] <= 1e-9 * max(sv[0], 1e-300):
            raise RankDefectError(f"a 3-D similarity needs 3 or more GCPs not on a line; got {n}: add GCPs or use "
                                  "model='horizontal_height_shift'")
    elif n < 2 or np.max(np.linalg.norm(cen[:, :2], axis=1)) <= 1e-9:
        raise RankDefectError(f"a horizontal similarity needs 2 or more GCPs at different positions; got {n}")

    # (1) the similarity alone, noise weights P = C_nn^-1
    Cnn = np.diag(noise_var.ravel())
    P = np.diag(1.0 / noise_var.ravel())
    sim0, A0, N0 = _fit_similarity(block, gcp, P, model)
    v0 = (gcp - sim0.apply(block)).ravel()
    R0 = np.eye(3 * n) - A0 @ np.linalg.solve(N0, A0.T @ P)
    u = A0.shape[1]
    loo_sim = _loo(P, A0, v0) if n > (3 if model == "similarity_3d" else 2) else np.full((n, 3), np.nan)
    xy = sim0.apply(block)[:, :2]
    groups = GROUPINGS[grouping]
    masks = [np.isin(np.arange(3 * n) % 3, comps) for _, comps in groups]
    spacing = _spacing_m(xy) if n >= 2 else float("nan")
    extent = float(np.max(_distances(xy, xy))) if n >= 2 else float("nan")

    # (2)-(3) the covariance function of the signal
    tests = []
    redund = np.diag(R0)
    for (name, _), mg in zip(groups, masks):
        T = float(v0[mg] @ P[np.ix_(mg, mg)] @ v0[mg])
        r = float(np.sum(redund[mg]))
        from scipy import stats  # here, not at the top: it adds 0.6 s to every command's start
        crit = float(stats.chi2.ppf(1.0 - signal_alpha, r)) if r > 1e-9 else float("inf")
        tests.append({"group": name, "test_statistic": T, "redundancy": r, "critical_value": crit,
                      "significant": bool(T > crit)})
    cv_table = []
    cv_dropped: list[str] = []
    grid_end = {}
    if covariance is not None:
        cov = covariance
        status = "collocation with the given covariance function" if cov.active else \
            "similarity only: the given covariance function has C0 = 0"
    else:
        active = [t["significant"] for t in tests]
        d = _distances(xy, xy)

        Ms, noise_tr = _moment_terms(P, R0, Cnn, masks)

        def fit_c0(lengths):
            Ks = [_group_matrix(kind, d, a, comps) for a, (_, comps) in zip(lengths, groups)]
            return _moment_c0(v0, P, Ms, noise_tr, Ks, masks, active)

        def to_cov(c0, lengths, method):
            c0_k, a_k = np.zeros(3), np.ones(3)
            for g, (_, comps) in enumerate(groups):
                c0_k[list(comps)] = c0[g]
                a_k[list(comps)] = lengths[g]
            return CovarianceFunction(kind, grouping, c0_k, a_k, method)

        def cv_score(lengths):
            c0 = fit_c0(lengths)
            cov_try = to_cov(c0, lengths, "cross_validation")
            Cbar = cov_try.covariance(xy, xy) + Cnn
            e = _loo(np.linalg.inv(Cbar), A0, v0)
            return float(np.sum(e[np.isfinite(e)] ** 2))

        ng = len(groups)
        n_loo = int(np.sum(np.all(np.isfinite(loo_sim), axis=1)))
        if not any(active) or not np.isfinite(spacing):
            active = [False] * ng
            method, lengths = "none", np.full(ng, spacing if np.isfinite(spacing) else 1.0)
        elif correlation_length_m is not None:
            method, lengths = "given", np.full(ng, a_given)
        elif n >= min_points_cv and n_loo >= min_points_cv:
            method = "cross_validation"
            grid = np.geomspace(0.25 * spacing, GRID_UPPER * max(extent, spacing), 17)
            lengths = np.full(ng, spacing)
            best = cv_score(lengths)
            for _ in range(3):  # coordinate descent over the groups' lengths
                changed = False
                for g in range(ng):
                    if not active[g]:
                        continue
                    for a in grid:
                        trial = lengths.copy()
                        trial[g] = a
                        score = cv_score(trial)
                        cv_table.append({"group": groups[g][0], "correlation_length_m": float(a),
                                         "cv_sum_squares_m2": score})
                        if score < best * (1.0 - 1e-9):
                            best, lengths, changed = score, trial, True
                if not changed:
                    break
            for g in range(ng):
                if active[g] and lengths[g] in (grid[0], grid[-1]):
                    grid_end[groups[g][0]] = "shortest" if lengths[g] == grid[0] else "longest"
        else:
            method, lengths = "gcp_spacing", np.full(ng, spacing)
        c0 = fit_c0(lengths) if any(active) else np.zeros(ng)
        significant = list(active)
        if method == "cross_validation" and np.any(c0 > 0):
            # a group whose collocation does not predict the left-out GCPs better than the similarity is dropped
            e_col = _loo(np.linalg.inv(to_cov(c0, lengths, method).covariance(xy, xy) + Cnn), A0, v0).ravel()
            e_sim = loo_sim.ravel()
            for g, mg in enumerate(masks):
                ok = mg & np.isfinite(e_col) & np.isfinite(e_sim)
                if c0[g] > 0 and np.sum(e_col[ok] ** 2) >= np.sum(e_sim[ok] ** 2):
                    active[g] = False
                    cv_dropped.append(groups[g][0])
            if cv_dropped:
                c0 = fit_c0(lengths) if any(active) else np.zeros(ng)
        cov = to_cov(c0, lengths, method)
        if not cov.active:
            if not any(significant):
                why = "the residuals are explained by the noise (chi-square test)"
            elif cv_dropped:
                why = "the collocation does not predict the left-out GCPs better than the similarity (cross-validation)"
            else:
                why = "the signal variance C0 <= 0 (residual variance not above the noise variance)"
            status = f"similarity only: {why}"
        else:
            names = [name for (name, _), c in zip(groups, c0) if c > 0]
            status = f"collocation of {', '.join(names)} (correlation length by {method.replace('_', ' ')})"
            gnames = [x for x, _ in groups]
            ends = [f"{g}: the {e} length tried" for g, e in grid_end.items() if c0[gnames.index(g)] > 0]
            if ends:
                status += "; at the end of the grid (" + "; ".join(ends) + ")"

    # (4) the collocation: the similarity with C^-1 weights, the signal at the GCPs and at the points
    sim_pts0 = sim0.apply(pts)
    Ap0 = _design(sim0, pts)
    var_sim = np.einsum("ij,jk,ik->i", Ap0, np.linalg.inv(N0), Ap0).reshape(-1, 3)
    if cov.active:
        Css = cov.covariance(xy, xy)
        Cbar = Css + Cnn
        W = np.linalg.inv(Cbar)
        sim, A, N = _fit_similarity(block, gcp, W, model, start=sim0)
        l = (gcp - sim.apply(block)).ravel()
        alpha = W @ l
        s_gcp = (Css @ alpha).reshape(-1, 3)
        n_gcp = (Cnn @ alpha).reshape(-1, 3)
        loo_col = _loo(W, A, l) if n > (3 if model == "similarity_3d" else 2) else np.full((n, 3), np.nan)
        sim_pts = sim.apply(pts)
        Ninv = np.linalg.inv(N)
        WA = W @ A
        sig_p = np.empty((m, 3))
        sig_s = np.empty((m, 3))
        s_pts = np.empty((m, 3))
        c0_diag = np.asarray(cov.c0_m2, float)
        for lo in range(0, m, 4000):  # chunks of points bound the (3n, 3k) cross-covariance
            hi = min(m, lo + 4000)
            Cps = cov.covariance(sim_pts0[lo:hi, :2], xy)  # (3k, 3n), distances in the frame of the GCPs' xy
            s_pts[lo:hi] = (Cps @ alpha).reshape(-1, 3)
            CW = Cps @ W
            e_sig = np.tile(c0_diag, hi - lo) - np.sum(CW * Cps, axis=1)
            G = _design(sim, pts[lo:hi]) - Cps @ WA
            e_tot = e_sig + np.einsum("ij,jk,ik->i", G, Ninv, G)
            sig_s[lo:hi] = np.sqrt(np.maximum(e_sig, 0.0)).reshape(-1, 3)
            sig_p[lo:hi] = np.sqrt(np.maximum(e_tot, 0.0)).reshape(-1, 3)
        corrected = sim_pts + s_pts
    else:
        sim, l = sim0, v0
        s_gcp = np.zeros((n, 3))
        n_gcp = v0.reshape(-1, 3)
        loo_col = loo_sim.copy()
        s_pts = np.zeros((m, 3))
        corrected = sim_pts0.copy()
        sig_p = np.sqrt(var_sim)
        sig_s = np.zeros((m, 3))

    # (5) check points and the report
    if chk is not None:
        idx = np.flatnonzero(np.all(np.isfinite(chk), axis=1))
    else:
        idx = np.zeros(0, int)
    d_sim = sim_pts0[idx] - chk[idx] if idx.size else np.zeros((0, 3))
    d_col = corrected[idx] - chk[idx] if idx.size else np.zeros((0, 3))
    corr = corrected[idx] - sim_pts0[idx]
    report = {"n_gcp": n, "n_points": m, "n_check": int(idx.size), "model": model, "n_parameters": u,
              "redundancy": 3 * n - u, "collocated": cov.active, "status": status,
              "gcp_spacing_m": spacing, "gcp_extent_m": extent,
              "variance_factor_similarity": float(v0 @ P @ v0 / max(3 * n - u, 1)),
              "signal_tests": tests}
    report["similarity"] = sim0.summary()
    report["similarity_in_collocation"] = sim.summary()
    report["covariance"] = cov.summary()
    # the signal's share the similarity leaves at the GCPs: sqrt(mean diag(R C_ss R^T)), what the residuals show
    vis = np.sum((R0 @ cov.covariance(xy, xy)) * R0, axis=1)
    for (name, _), mg in zip(groups, masks):
        report["covariance"][f"sigma_signal_after_similarity_{name}_m"] = float(np.sqrt(max(np.mean(vis[mg]), 0.0)))
    report["covariance"]["correlation_length_at_grid_end"] = grid_end
    report["covariance"]["dropped_by_cross_validation"] = cv_dropped
    for k, c in enumerate("xyz"):
        report[f"gcp_rmse_similarity_{c}_m"] = _rms(v0.reshape(-1, 3)[:, k])
        report[f"gcp_rmse_noise_{c}_m"] = _rms(n_gcp[:, k])
    for k, c in enumerate("xyz"):
        report[f"cv_rmse_similarity_{c}_m"] = _rms(loo_sim[:, k])
        report[f"cv_rmse_collocation_{c}_m"] = _rms(loo_col[:, k])
    for k, c in enumerate("xyz"):
        report[f"check_rmse_similarity_{c}_m"] = _rms(d_sim[:, k])
        report[f"check_rmse_collocation_{c}_m"] = _rms(d_col[:, k])
    for k, c in enumerate("xyz"):
        report[f"check_max_correction_{c}_m"] = float(np.max(np.abs(corr[:, k]))) if idx.size else float("nan")
    report["check_rmse_similarity_3d_m"] = _rms(np.linalg.norm(d_sim, axis=1)) if idx.size else float("nan")
    report["check_rmse_collocation_3d_m"] = _rms(np.linalg.norm(d_col, axis=1)) if idx.size else float("nan")
    report["gcps"] = [{"index": i, "residual_similarity_xyz_m": v0.reshape(-1, 3)[i].tolist(),
                       "signal_xyz_m": s_gcp[i].tolist(), "noise_xyz_m": n_gcp[i].tolist(),
                       "loo_similarity_xyz_m": loo_sim[i].tolist(), "loo_collocation_xyz_m": loo_col[i].tolist()}
                      for i in range(n)]
    report["check_points"] = [{"index": int(j), "correction_xyz_m": corr[r].tolist(),
                               "signal_xyz_m": s_pts[j].tolist(),
                               "discrepancy_similarity_xyz_m": d_sim[r].tolist(),
                               "discrepancy_collocation_xyz_m": d_col[r].tolist(),
                               "sigma_xyz_m": sig_p[j].tolist()} for r, j in enumerate(idx)]
    if cv_table:
        report["cross_validation"] = cv_table
    return CollocationResult(
        corrected_xyz_m=corrected, signal_xyz_m=s_pts, sigma_xyz_m=sig_p, signal_sigma_xyz_m=sig_s,
        similarity_only_xyz_m=sim_pts0, similarity_only_sigma_xyz_m=np.sqrt(var_sim), similarity=sim,
        similarity_only=sim0, covariance=cov, collocated=cov.active, status=status,
        gcp_residual_similarity_xyz_m=v0.reshape(-1, 3), gcp_signal_xyz_m=s_gcp, gcp_noise_xyz_m=n_gcp,
        gcp_loo_similarity_xyz_m=loo_sim, gcp_loo_collocation_xyz_m=loo_col, check_index=idx,
        check_discrepancy_similarity_xyz_m=d_sim, check_discrepancy_collocation_xyz_m=d_col,
        check_correction_xyz_m=corr, report=report)
