"""POS-supported self-calibrating bundle block adjustment (seed section 2): `adjust(block, options)`.

Observations: image coordinates in the film frame (mm) through the collinearity equations (seed eq. 1, with
interior corrections, the camera's distortion and selectable APs, eq. 6), GNSS antenna positions
(eqs. 3, 7), IMU attitudes (eqs. 4-5, 8), control points and virtual observations of the APs and of any
POS parameter given an a-priori sigma. Unknowns: six EO elements per image, the object points (eliminated
by a Schur complement) and the free global parameters. Gauss-Newton with Levenberg-Marquardt damping as
fallback; rank defects are diagnosed (`adjustment.diagnosis`); accuracy per seed eqs. (9)-(11).
Pure maths: arrays and dataclasses in and out, no file I/O.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .accuracy import check_statistics, point_covariances, theoretical_accuracy
from .additional import ap_set
from .block import Block
from .diagnosis import describe, global_schur
from .geodetic import check_geodetic, geodetic_model
from .estimability import REMEDY, Constraints, Context, Estimability, analyse, remove_datum
from .errors import AdjustmentInputError, ConvergenceError, RankDefectError
from .intersection import intersect_points, resect_vertical
from .jacobians import gnss_model, image_model, imu_model, wrap_angle
from .options import AdjustmentOptions, CheckRays, ControlPlan, GcpMode, OnRankDefect, PosMode
from .parameters import GlobalLayout, build_layout
from .posmodel import Grouping, PosGroups, apply_pos_calibration, eo_from_pos, pos_groups
from .rotation import AngleConvention, angles_from_rotation, rotation_derivatives, rotation_from_angles
from .solver import Factor, ImageBlocks, RowBlocks, assemble, back_substitute, reduce
from .threads import blas_threads

# a point of a geodetic observation is linked to its copy among the globals by the pseudo-observation
# X - X_copy = 0 with this sigma (m): far below any survey or photogrammetric sigma (its variance adds 1e-8 m^2
# to the point's), far enough above 0 for the elimination of the point to keep 11 significant digits
LINK_SIGMA_M = 1e-4
LINK_STATUS = "point link"  # layout status of the copies (left out of the parameter tables)
NEAR_DEPTH = 0.05  # a tie point nearer to a camera than this share of the median depth is a mismatch

__all__ = ["AdjustmentOptions", "AdjustmentResult", "Reweighting", "adjust", "adjust_internal", "select_control"]


# ----------------------------------------------------------------------------------------------- results
@dataclass
class AdjustmentResult:
    """Everything the adjustment estimated, with sigmas, residuals and accuracy figures (SI units in names)."""

    options: AdjustmentOptions
    convention: AngleConvention
    image_ids: list[str]
    point_ids: list[str]
    centers_m: np.ndarray  # (n_images, 3) perspective centres
    angles_rad: np.ndarray  # (n_images, 3) (phi, omega, kappa) in `convention`
    sigma_centers_m: np.ndarray  # (n_images, 3)
    sigma_angles_rad: np.ndarray  # (n_images, 3)
    eo_covariance: np.ndarray  # (n_images, 6, 6) (X_S, Y_S, Z_S, phi, omega, kappa)
    points_m: np.ndarray  # (n_points, 3); check points intersected afterwards; NaN when undetermined
    sigma_points_m: np.ndarray  # (n_points, 3); 0 for fixed control, NaN when not computed
    point_status: np.ndarray  # (n_points,) "tie", "control", "fixed", "check", "undetermined"
    global_names: list[str]
    global_values: np.ndarray
    global_sigmas: np.ndarray  # 0 for parameters that are not estimated
    global_status: list[str]  # estimated / known / not estimable (fixed by a minimal constraint) / dropped
    #   (no observation is sensitive to it) / insignificant or correlated (fixed by the AP tests)
    global_correlation: np.ndarray  # (n_free, n_free) among the estimated globals
    global_free_names: list[str]
    v_image_mm: np.ndarray  # (n_obs, 2) adjusted - observed film coordinates; NaN for unused observations
    v_gnss_m: np.ndarray  # (n_pos, 3) adjusted - observed antenna positions (NaN without GNSS)
    v_imu_rad: np.ndarray  # (n_pos, 3)
    v_gcp_m: np.ndarray  # (n_ground, 3) adjusted - surveyed for the control points used (NaN otherwise)
    control_ids: list[str]
    check_ids: list[str]
    check_delta_m: np.ndarray  # (n_check, 3) adjusted - surveyed
    check_sigma_m: np.ndarray  # (n_check, 3) theoretical sigma of the adjusted check points
    check_survey_sigma_m: np.ndarray  # (n_check, 3)
    sigma0: float  # a-posteriori sigma of unit weight (dimensionless)
    sigma_ref_um: float  # a-priori image sigma of unit weight (median of the image sigmas)
    n_observations: int
    n_unknowns: int
    iterations: int
    converged: bool
    log: list[dict] = field(default_factory=list)
    diagnosis: list[dict] = field(default_factory=list)
    timing_s: dict = field(default_factory=dict)
    quality: object | None = None  # adjustment.quality.QualityReport when run through adjust_with_quality
    estimability: Estimability | None = None  # not-estimable and weak combinations of the globals (diagnosis)
    # adjusted - given value of every minimal constraint and weak-direction prior (estimability.constraints),
    # in sigma units: v^T P v = sum of the squares of every group's weighted residuals and these
    v_constraint_sigma: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # geodetic observations (block.geodetic rows): adjusted - observed (m, NaN when not used) and their role:
    # used / check point / undetermined point / fixed control / rejected (by the quality control)
    v_geodetic_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    geodetic_status: list[str] = field(default_factory=list)
    # tie points left out for their geometry (rays meeting below min_ray_angle_deg, or behind a camera)
    degenerate_points: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))

    @property
    def redundancy(self) -> int:
        """Observations minus unknowns (virtual observations and GCPs included)."""
        return self.n_observations - self.n_unknowns

    def parameter(self, name: str) -> tuple[float, float]:
        """(value, sigma) of a global parameter by name."""
        i = self.global_names.index(name)
        return float(self.global_values[i]), float(self.global_sigmas[i])

    def check_datum(self) -> dict | None:
        """Check-point differences with the undetermined datum removed (adjustment.estimability.remove_datum):
        the fitted effect of every not-estimable mode that moves the block, and the statistics without it."""
        if self.estimability is None or not len(self.check_ids):
            return None
        ground = {p: k for k, p in enumerate(self.point_ids)}
        xyz = self.points_m[[ground[c] for c in self.check_ids]]
        out = remove_datum(self.estimability.modes, self.centers_m, xyz, self.check_delta_m)
        if out is None:
            return None
        stats = check_statistics(out.pop("delta_m"))
        out.update({f"check_rmse_{k}_m": stats[f"rmse_{k}_m"] for k in ("x", "y", "xy", "z")})
        out.update({f"check_max_{k}_m": stats[f"max_{k}_m"] for k in ("x", "y", "xy", "z")})
        return out

    def summary(self) -> dict:
        """JSON-serialisable figures: sigma0 (um), sizes, check-point RMSE and maxima (seed eq. 11, Table 2),
        theoretical accuracy (seed eqs. 9-10) and the POS systematic parameters with sigmas."""
        chk = check_statistics(self.check_delta_m)
        th = theoretical_accuracy(self.sigma_points_m[self.point_status == "tie"])
        thc = theoretical_accuracy(self.check_sigma_m)
        exp = theoretical_accuracy(np.sqrt(self.check_sigma_m**2 + self.check_survey_sigma_m**2))
        out = {
            "sigma0": float(self.sigma0),
            "sigma0_um": float(self.sigma0 * self.sigma_ref_um),
            "iterations": int(self.iterations),
            "converged": bool(self.converged),
            "n_images": len(self.image_ids),
            "n_points": int(np.sum(self.point_status == "tie")),
            "n_control": len(self.control_ids),
            "n_observations": int(self.n_observations),
            "n_unknowns": int(self.n_unknowns),
            "redundancy": int(self.redundancy),
            "n_check": int(chk["n"]),
            "n_geodetic": int(sum(s == "used" for s in self.geodetic_status)),
        }
        for k in ("x", "y", "xy", "z"):
            out[f"check_rmse_{k}_m"] = chk[f"rmse_{k}_m"]
        for k in ("x", "y", "xy", "z"):
            out[f"check_max_{k}_m"] = chk[f"max_{k}_m"]
        for k in ("x", "y", "xy", "z"):
            out[f"theoretical_{k}_m"] = th[k]
        for k in ("x", "y", "xy", "z"):
            out[f"check_theoretical_{k}_m"] = thc[k]
        for k in ("x", "y", "xy", "z"):
            out[f"check_expected_{k}_m"] = exp[k]
        pos = {}
        for i, n in enumerate(self.global_names):
            if self.global_status[i] == LINK_STATUS:
                continue  # the coordinates of the points of geodetic observations: in the points
            pos[n] = {"value": float(self.global_values[i]), "sigma": float(self.global_sigmas[i]),
                      "status": self.global_status[i]}
        out["parameters"] = pos
        out["diagnosis"] = [{k: v for k, v in d.items()} for d in self.diagnosis]
        # with an undetermined datum (no GCP: the common GNSS shift) the check points show it: reported apart
        out["check_datum_removed"] = self.check_datum()
        out["log"] = [{k: (float(v) if isinstance(v, (np.floating, float)) else v) for k, v in e.items()}
                      for e in self.log]
        out["timing_s"] = {k: float(v) for k, v in self.timing_s.items()}
        if self.quality is not None:
            out["quality"] = self.quality.summary()
        return out


# ----------------------------------------------------------------------------------------------- control
def select_control(block: Block, plan: ControlPlan | str, centers_m: np.ndarray) -> np.ndarray:
    """Mask over block.ground rows of the points used as control (in any coordinate) under a plan."""
    return control_components(block, plan, centers_m).any(axis=1)


def control_components(block: Block, plan: ControlPlan | str, centers_m: np.ndarray) -> np.ndarray:
    """(n_ground, 3) mask of the surveyed coordinates used as control under a plan (seed Table 2).

    The candidates are the ground points not marked as check; only their surveyed (finite) coordinates can be
    used. "corners4" / "diagonal2" / "centre1" take the candidates with surveyed planimetry nearest the corners
    (SW and NE for the diagonal) / the centre of the bounding box of the projection centres, with every
    coordinate they have; the "_chains" plans add a height point at both ends of every strip (the candidate
    with a surveyed height nearest the strip's first and last projection centres, by POS time), with the
    corner points full ("corners4_chains") or planimetric only ("xy4_chains"). The other ground points
    become check points.
    """
    plan = ControlPlan(plan)
    g = block.ground
    xyz = np.asarray(g.xyz_m, float).reshape(-1, 3)
    surveyed = np.isfinite(xyz)
    cand = ~np.asarray(g.is_check, bool)
    out = np.zeros(xyz.shape, bool)
    if plan == ControlPlan.ALL:
        return surveyed & cand[:, None]
    if plan == ControlPlan.NONE or not cand.any():
        return out
    c = np.asarray(centers_m, float)[:, :2]
    c = c[np.all(np.isfinite(c), axis=1)]
    (x0, y0), (x1, y1) = c.min(axis=0), c.max(axis=0)
    corners = ControlPlan.CORNERS4 if plan in (ControlPlan.CORNERS4_CHAINS, ControlPlan.XY4_CHAINS) else plan
    targets = {ControlPlan.CORNERS4: [(x0, y1), (x1, y1), (x0, y0), (x1, y0)],
               ControlPlan.DIAGONAL2: [(x0, y0), (x1, y1)],
               ControlPlan.CENTRE1: [(0.5 * (x0 + x1), 0.5 * (y0 + y1))]}[corners]
    taken = np.zeros(len(cand), bool)
    # where every point is: its surveyed planimetry, else (height points) the mean of the projection centres
    # of the images that see it
    loc = xyz[:, :2].copy()
    obs = block.observations
    gi = np.asarray(g.point_index, int)
    C2 = np.asarray(centers_m, float)[:, :2]
    n_pts = len(block.point_ids)
    seen = np.bincount(np.asarray(obs.point_index, int), minlength=n_pts).astype(float)
    for a in range(2):
        mean = np.bincount(np.asarray(obs.point_index, int), weights=C2[np.asarray(obs.image_index, int), a],
                           minlength=n_pts) / np.maximum(seen, 1)
        loc[:, a] = np.where(np.isfinite(loc[:, a]), loc[:, a], np.where(seen[gi] > 0, mean[gi], np.nan))
    located = np.all(np.isfinite(loc), axis=1)

    def nearest(t, usable) -> int | None:
        idx = np.flatnonzero(usable & located & ~taken)
        if not idx.size:
            return None
        return int(idx[np.argmin(np.hypot(loc[idx, 0] - t[0], loc[idx, 1] - t[1]))])

    plan_xy = cand & surveyed[:, 0] & surveyed[:, 1]
    for t in targets:
        k = nearest(t, plan_xy)
        if k is not None:
            taken[k] = True
            out[k] = surveyed[k] if plan != ControlPlan.XY4_CHAINS else [True, True, False]
    if plan in (ControlPlan.CORNERS4_CHAINS, ControlPlan.XY4_CHAINS):
        if block.pos is None:
            raise AdjustmentInputError(f"control_plan {plan.value!r} places height chains at the ends of the "
                                       f"strips, which come from the POS; the block has none")
        pos = block.pos
        img = np.asarray(pos.image_index, int)
        t_s = np.asarray(pos.time_s, float)
        C = np.asarray(centers_m, float)
        for strip in np.unique(np.asarray(pos.strip)):
            rows = np.flatnonzero(np.asarray(pos.strip) == strip)
            for end in (rows[np.argmin(t_s[rows])], rows[np.argmax(t_s[rows])]):
                k = nearest(C[img[end], :2], cand & surveyed[:, 2])
                if k is not None:
                    taken[k] = True
                    out[k, 2] = True
    return out


# ----------------------------------------------------------------------------------------------- problem
@dataclass
class _Problem:
    """The fixed structure of one adjustment (indices, weights, observations)."""

    camera: object
    conv: AngleConvention
    pos_conv: AngleConvention
    aps: object
    layout: GlobalLayout
    n_img: int
    # image observations used in the adjustment
    obs_rows: np.ndarray  # rows of block.observations
    obs_img: np.ndarray
    obs_unknown: np.ndarray  # unknown-point index, -1 for fixed control
    obs_fixed_xyz: np.ndarray  # (n, 3) coordinates of fixed points (NaN otherwise)
    obs_xy: np.ndarray
    obs_w: np.ndarray
    unknown_points: np.ndarray  # block point index of every unknown point
    # POS
    gnss_rows: np.ndarray
    imu_rows: np.ndarray
    pos_img: np.ndarray  # image of every POS row
    gnss_obs: np.ndarray
    gnss_w: np.ndarray
    imu_obs: np.ndarray
    imu_w: np.ndarray
    groups: dict  # kind -> PosGroups
    # control
    gcp_unknown: np.ndarray  # unknown-point index of weighted control points
    gcp_xyz: np.ndarray
    gcp_w: np.ndarray
    gcp_rows: np.ndarray  # their rows of block.ground
    prior_factor: np.ndarray  # (n_globals,) multiplier of every prior's weight (0: the prior is left out)
    constraints: Constraints = field(default_factory=Constraints)  # minimal constraints, weak-direction priors
    # geodetic observations used (adjustment.geodetic): their block rows, kinds, end points (link index into
    # link_*, -1 for a fixed point, whose coordinates are in geo_*_xyz), values and weights (m^-2)
    geo_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    geo_kind: np.ndarray = field(default_factory=lambda: np.zeros(0, object))
    geo_a: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    geo_b: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    geo_a_xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    geo_b_xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    geo_obs: np.ndarray = field(default_factory=lambda: np.zeros(0))
    geo_w: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # the unknown points of geodetic observations are linked to copies among the globals (layout indices
    # link_idx, (n_link, 3)), which the geodetic observations see: the points stay eliminated one by one
    link_unknown: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    link_idx: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), int))
    frame: object | None = None


@dataclass
class _State:
    C: np.ndarray
    ang: np.ndarray
    X: np.ndarray  # (n_unknown, 3)
    g: np.ndarray  # all globals


def _group_values(state_g: np.ndarray, idx: np.ndarray, groups: PosGroups | None, rows: np.ndarray):
    if groups is None or groups.n == 0 or idx.size == 0:
        return np.zeros((rows.size, 3))
    return state_g[idx][groups.index[rows]]


def _image_global_jacobian(L, J, fpos: np.ndarray, n_obs: int) -> tuple[np.ndarray, np.ndarray]:
    """Image-observation Jacobian (n, 2, k) on the free interior and AP parameters, and their reduced columns."""
    cols_all, jac = [], []
    if L.interior_idx is not None:
        cols_all.append(L.interior_idx)
        jac.append(J.interior)
    if L.ap_idx.size:
        cols_all.append(L.ap_idx)
        jac.append(J.ap)
    if not cols_all:
        return np.zeros((n_obs, 2, 0)), np.zeros(0, int)
    ca = np.concatenate(cols_all)
    jg = np.concatenate(jac, axis=2)
    keep = fpos[ca] >= 0
    return jg[:, :, keep], fpos[ca][keep]


def _linearize(P: _Problem, s: _State):
    """Residuals (observed - computed) and Jacobian blocks of every observation group at state s."""
    L = P.layout
    fpos = L.free_position()
    n_gf = L.n_free
    R = rotation_from_angles(*s.ang.T, conv=P.conv)
    dR = rotation_derivatives(*s.ang.T, conv=P.conv)
    # image observations
    ii = P.obs_img
    X = np.where(P.obs_unknown[:, None] >= 0, s.X[np.maximum(P.obs_unknown, 0)], P.obs_fixed_xyz)
    ap = s.g[L.ap_idx] if L.ap_idx.size else np.zeros(0)
    interior = s.g[L.interior_idx] if L.interior_idx is not None else np.zeros(3)
    J = image_model(P.camera, P.aps, ap, interior, s.C[ii], R[ii], tuple(d[ii] for d in dR), X)
    l_img = P.obs_xy - J.xy_film_mm
    jg, cols = _image_global_jacobian(L, J, fpos, len(ii))
    image = ImageBlocks(ii, P.obs_unknown, P.obs_w, l_img, J.eo, J.point, jg, cols)
    rows = []
    out = {"image": l_img}
    # GNSS
    if P.gnss_rows.size:
        r = P.gnss_rows
        im = P.pos_img[r]
        gs, gd = P.groups.get("gnss_shift"), P.groups.get("gnss_drift")
        lever = s.g[L.lever_idx]
        G = gnss_model(s.C[im], R[im], tuple(d[im] for d in dR), lever,
                       _group_values(s.g, L.gnss_shift_idx, gs, r), _group_values(s.g, L.gnss_drift_idx, gd, r),
                       gd.dt_s[r] if gd is not None and gd.n else np.zeros(r.size))
        l = P.gnss_obs - G.pred
        jglob = np.zeros((r.size, 3, n_gf))
        _place(jglob, fpos[L.lever_idx][None, :].repeat(r.size, 0), G.system)
        if gs is not None and gs.n:
            _place(jglob, fpos[L.gnss_shift_idx][gs.index[r]], G.shift)
        if gd is not None and gd.n:
            _place(jglob, fpos[L.gnss_drift_idx][gd.index[r]], G.drift)
        rows.append(RowBlocks(im, P.gnss_w, l, G.eo, jglob))
        out["gnss"] = l
        out["gnss_blocks"] = rows[-1]
    if P.imu_rows.size:
        r = P.imu_rows
        im = P.pos_img[r]
        gs, gd = P.groups.get("imu_shift"), P.groups.get("imu_drift")
        M = imu_model(R[im], tuple(d[im] for d in dR), s.g[L.bore_idx], P.pos_conv,
                      _group_values(s.g, L.imu_shift_idx, gs, r), _group_values(s.g, L.imu_drift_idx, gd, r),
                      gd.dt_s[r] if gd is not None and gd.n else np.zeros(r.size))
        l = wrap_angle(P.imu_obs - M.pred)
        jglob = np.zeros((r.size, 3, n_gf))
        _place(jglob, fpos[L.bore_idx][None, :].repeat(r.size, 0), M.system)
        if gs is not None and gs.n:
            _place(jglob, fpos[L.imu_shift_idx][gs.index[r]], M.shift)
        if gd is not None and gd.n:
            _place(jglob, fpos[L.imu_drift_idx][gd.index[r]], M.drift)
        rows.append(RowBlocks(im, P.imu_w, l, M.eo, jglob))
        out["imu"] = l
        out["imu_blocks"] = rows[-1]
    if P.geo_rows.size:
        m = P.geo_rows.size

        def ends(link, xyz):
            X_ = np.where(link[:, None] >= 0, s.g[P.link_idx[np.maximum(link, 0)]], xyz) if P.link_idx.size \
                else xyz
            cols_ = np.where(link[:, None] >= 0, fpos[P.link_idx[np.maximum(link, 0)]], -1) if P.link_idx.size \
                else -np.ones((m, 3), int)
            return X_, cols_

        XA, ca = ends(P.geo_a, P.geo_a_xyz)
        XB, cb = ends(P.geo_b, P.geo_b_xyz)
        pred, ja, jb = geodetic_model(P.geo_kind, XA, XB, P.frame)
        l = (P.geo_obs - pred)[:, None]
        jglob = np.zeros((m, 1, n_gf))
        _place(jglob, ca, ja[:, None, :])
        _place(jglob, cb, jb[:, None, :])
        rows.append(RowBlocks(np.zeros(m, int), P.geo_w[:, None], l, np.zeros((m, 1, 6)), jglob))
        out["geodetic"] = l
        out["geodetic_blocks"] = rows[-1]
    link = None
    if P.link_unknown.size:
        # observation 0 = X - X_copy: l = X_copy - X
        link = (P.link_unknown, fpos[P.link_idx], 1.0 / LINK_SIGMA_M**2, s.g[P.link_idx] - s.X[P.link_unknown])
    # coordinates that do not control (planimetry of height points, ...) are NaN: residual 0 at weight 0
    gcp_l = np.where(np.isfinite(P.gcp_xyz), P.gcp_xyz - s.X[P.gcp_unknown], 0.0) if P.gcp_unknown.size \
        else np.zeros((0, 3))
    out["gcp"] = gcp_l
    prior = np.flatnonzero(L.free & np.isfinite(L.prior_sigma))
    prior_l = L.prior_value[prior] - s.g[prior]
    prior_w = P.prior_factor[prior] / L.prior_sigma[prior] ** 2
    Cc, cv, cs = P.constraints.free_rows(L.free)
    cons_l = cv - Cc @ s.g[L.free]
    cons_w = 1.0 / cs**2
    ne = assemble(P.n_img, len(P.unknown_points), n_gf, image, rows, P.gcp_unknown, P.gcp_w, gcp_l,
                  fpos[prior], prior_w, prior_l, Cc, cons_w, cons_l, link)
    out.update(image_blocks=image, prior_index=prior, prior_cols=fpos[prior], prior_w=prior_w, prior=prior_l,
               constraint_coef=Cc, constraint_w=cons_w, constraint=cons_l)
    return ne, out, J


def _geodetic_setup(block: Block, status: np.ndarray, unk_pos: np.ndarray, ground_xyz: np.ndarray,
                    X0: np.ndarray, layout: GlobalLayout, factors) -> tuple[dict, list[str]]:
    """The geodetic observations that enter (both points in the adjustment, not both fixed) and the global
    copies of their unknown points (appended to ``layout``); the role of every block.geodetic row."""
    geo = block.geodetic
    if geo is None or len(geo) == 0:
        return {}, []
    n = len(geo)
    try:
        check_geodetic(geo, len(block.point_ids))
    except ValueError as e:
        raise AdjustmentInputError(str(e)) from None
    f = _factors(factors, (n,))
    a, b = np.asarray(geo.point_a, int), np.asarray(geo.point_b, int)
    st = np.full(n, "used", dtype=object)
    for end in (a, b):
        st[(st == "used") & (status[end] == "check")] = "check point"
        st[(st == "used") & (status[end] == "undetermined")] = "undetermined point"
    st[(st == "used") & (status[a] == "fixed") & (status[b] == "fixed")] = "fixed control"
    rows = np.flatnonzero(st == "used")
    st[rows[f[rows] == 0]] = "rejected"
    ua, ub = unk_pos[a[rows]], unk_pos[b[rows]]
    linked = np.unique(np.r_[ua[ua >= 0], ub[ub >= 0]])
    link_of = -np.ones(unk_pos.max() + 1 if unk_pos.size else 0, int)
    link_of[linked] = np.arange(linked.size)
    unknown_points = np.flatnonzero(unk_pos >= 0)
    link_idx = np.zeros((linked.size, 3), int)
    for j, u in enumerate(linked):
        p = unknown_points[u]
        pid = block.point_ids[p]
        idx = np.concatenate([layout._add([f"geodetic_point_{c}_m[{pid}]"], "geodetic_point", pid, X0[p, i], None,
                                          True) for i, c in enumerate("xyz")])
        for i in idx:
            layout.status[i] = LINK_STATUS
        link_idx[j] = idx
    fixed_xyz = lambda end, u: np.where((u < 0)[:, None], ground_xyz[end[rows]], np.nan)  # noqa: E731
    sig = np.asarray(geo.sigma_m, float)[rows]
    out = dict(geo_rows=rows, geo_kind=np.asarray(geo.kind, dtype=object)[rows],
               geo_a=np.where(ua >= 0, link_of[np.maximum(ua, 0)], -1) if rows.size else np.zeros(0, int),
               geo_b=np.where(ub >= 0, link_of[np.maximum(ub, 0)], -1) if rows.size else np.zeros(0, int),
               geo_a_xyz=fixed_xyz(a, ua), geo_b_xyz=fixed_xyz(b, ub),
               geo_obs=np.asarray(geo.value_m, float)[rows], geo_w=f[rows] / sig**2,
               link_unknown=linked.astype(int), link_idx=link_idx)
    return out, [str(x) for x in st]


def _place(jglob: np.ndarray, cols: np.ndarray, blocks: np.ndarray) -> None:
    """jglob[r, :, cols[r, c]] = blocks[r, :, c] for the free columns (cols >= 0)."""
    for c in range(cols.shape[1]):
        ok = cols[:, c] >= 0
        if ok.any():
            jglob[np.flatnonzero(ok), :, cols[ok, c]] = blocks[ok, :, c]


def _count_observations(P: _Problem) -> int:
    """Observations with a positive weight (a rejected observation stays in the problem with weight 0)."""
    L = P.layout
    prior = L.free & np.isfinite(L.prior_sigma)
    return int(2 * np.sum(P.obs_w > 0) + np.sum(P.gnss_w > 0) + np.sum(P.imu_w > 0) + np.sum(P.gcp_w > 0)
               + np.sum(P.prior_factor[prior] > 0) + len(P.constraints.free_rows(L.free)[0])
               + np.sum(P.geo_w > 0) + 3 * P.link_unknown.size)


def _apply_step(P: _Problem, s: _State, dr: np.ndarray, dp: np.ndarray) -> _State:
    n = P.n_img
    de = dr[: 6 * n].reshape(n, 6)
    g = s.g.copy()
    g[P.layout.free] += dr[6 * n:]
    return _State(s.C + de[:, :3], s.ang + de[:, 3:], s.X + dp, g)


# ----------------------------------------------------------------------------------------------- adjust
def adjust(block: Block, options: AdjustmentOptions | None = None) -> AdjustmentResult:
    """POS-supported self-calibrating bundle block adjustment of a block (seed section 2, eqs. 1-11).

    One adjustment with the a-priori weights; the quality-control options (snooping, VCE, ...) are applied by
    `adjustment.quality.adjust_with_quality`, which calls this adjustment repeatedly.
    """
    options = options or AdjustmentOptions()
    with blas_threads(options.blas_threads):
        return _adjust(block, options)


@dataclass
class Reweighting:
    """Multipliers of the a-priori weights per block row, a warm start and globals to fix (quality control).

    A factor 0 leaves the observation out of the estimation while its residual is still computed (a rejected
    observation). Rows of ``image`` are block.observations rows, of ``gnss``/``imu`` block.pos rows, of
    ``gcp`` block.ground rows; ``prior`` maps global parameter names to factors of their prior weights.
    """

    image: np.ndarray | None = None  # (n_obs,) one factor per measurement (both coordinates)
    gnss: np.ndarray | None = None  # (m, 3)
    imu: np.ndarray | None = None  # (m, 3)
    gcp: np.ndarray | None = None  # (k, 3)
    geodetic: np.ndarray | None = None  # (n_geodetic,) block.geodetic rows
    prior: dict = field(default_factory=dict)  # global name -> factor
    start: AdjustmentResult | None = None  # approximate values from a previous adjustment of the same block
    fixed: dict = field(default_factory=dict)  # global name -> status ("insignificant", "correlated")
    estimability: Estimability | None = None  # reuse this analysis (and its constraints) instead of a new one


@dataclass
class Internals:
    """What the quality control needs from a converged adjustment: the problem, the final linearisation (normal
    equations, Jacobian blocks, residuals) and, when computed, the reduced system and its factor."""

    problem: _Problem
    normals: object  # solver.Normals at the solution
    lin: dict  # residuals (observed - computed) and Jacobian blocks per group (see _linearize)
    plan: object
    reduced: object | None
    factor: Factor | None
    status: np.ndarray  # role of every block point
    ctrl_mask: np.ndarray  # block.ground rows used as control
    estimability: Estimability | None = None


def _adjust(block: Block, options: AdjustmentOptions) -> AdjustmentResult:
    return adjust_internal(block, options)[0]


def _factors(given, shape) -> np.ndarray:
    if given is None:
        return np.ones(shape)
    f = np.asarray(given, float)
    if f.shape != shape or not np.all(np.isfinite(f)) or np.any(f < 0):
        raise AdjustmentInputError(f"Reweighting factors need shape {shape} with finite values >= 0, got "
                                   f"{f.shape}")
    return f


@dataclass
class _Roles:
    """What every point and observation is in this adjustment (set up once, read by the results)."""

    status: np.ndarray  # (n_points,) object: tie, control, fixed, check, undetermined
    ground_xyz: np.ndarray  # (n_points, 3) surveyed coordinates (NaN where none)
    sig_g: np.ndarray  # (n_ground, 3) survey sigmas used (inf: the coordinate does not control)
    ctrl_mask: np.ndarray  # (n_ground,) bool: the ground point controls
    sigma_mm: np.ndarray  # (n_observations,) image sigma used
    degenerate: np.ndarray | None = None  # (n_points,) tie points left out for their geometry (narrow, behind)


@dataclass
class _Setup:
    """The problem of one adjustment: the linearisation's arrays, the start and the roles."""

    P: _Problem
    state: _State
    roles: _Roles
    gi: np.ndarray  # point index of each ground point
    f_gcp: np.ndarray  # (n_ground, 3) reweighting factors of the control coordinates (0: not control)
    heading: np.ndarray  # (n_images,) flight heading of the camera x axis, rad
    C0: np.ndarray  # (n_images, 3) approximate centres
    geo_status: list  # status of every geodetic observation
    diagnosis: list[dict]


@dataclass
class _Solved:
    """The converged adjustment, before its results are assembled."""

    state: _State
    ne: object
    res: dict
    est: object  # the estimability analysis that holds
    sigma0: float
    s2: float  # the variance factor the covariances are scaled by
    n_obs: int
    n_unk: int
    iterations: int
    converged: bool
    log: list[dict]
    diagnosis: list[dict]
    plan: object


def _setup(block: Block, options: AdjustmentOptions, rw: Reweighting) -> _Setup:
    """Observations, weights, the roles of the points, the parameter layout and the start of one adjustment."""
    conv = AngleConvention(options.angle_convention or block.convention)
    cam = block.camera
    n_img = len(block.image_ids)
    n_pts = len(block.point_ids)
    obs = block.observations
    aps = ap_set(options.additional_parameters, cam.format_mm)
    diagnosis: list[dict] = []

    # POS: observations (corrected in the calibrated mode) and the lever arm / boresight they assume
    use_pos = block.pos is not None and options.pos_mode != PosMode.NONE and (options.use_gnss or
                                                                              options.use_imu)
    pos = block.pos
    if options.pos_mode == PosMode.CALIBRATED and pos is not None:
        cal = options.pos_calibration
        pos = apply_pos_calibration(pos, cal)
        lever0, bore0 = np.asarray(cal.lever_arm_m, float), np.asarray(cal.boresight_rad, float)
    else:
        lever0, bore0 = np.asarray(options.lever_arm_m, float), np.asarray(options.boresight_rad, float)
    pos_conv = AngleConvention(pos.convention) if pos is not None else conv

    # approximate exterior orientation: given, else from the POS (direct georeferencing), else resection
    C0, A0 = _approximate_eo(block, conv, pos, lever0, bore0, cam)
    if rw.start is not None:
        C0, A0 = np.array(rw.start.centers_m, float), np.array(rw.start.angles_rad, float)
    R0 = rotation_from_angles(*A0.T, conv=conv)

    # control plan and the role of every point
    g = block.ground
    gi = np.asarray(g.point_index, int)
    ctrl_comp = control_components(block, options.control_plan, C0) if len(gi) else np.zeros((0, 3), bool)
    ctrl_mask = ctrl_comp.any(axis=1)
    status = np.full(n_pts, "tie", dtype=object)
    sig_g = np.array(g.sigma_xyz_m, float) if len(gi) else np.zeros((0, 3))
    if options.gcp_sigma_xy_m is not None:
        sig_g[:, :2] = options.gcp_sigma_xy_m
    if options.gcp_sigma_z_m is not None:
        sig_g[:, 2] = options.gcp_sigma_z_m
    f_img = _factors(rw.image, (len(obs),))
    m_pos = len(block.pos.image_index) if block.pos is not None else 0
    f_gnss, f_imu = _factors(rw.gnss, (m_pos, 3)), _factors(rw.imu, (m_pos, 3))
    f_gcp = _factors(rw.gcp, (len(gi), 3)) * ctrl_comp  # coordinates not used as control carry no weight
    for k, p in enumerate(gi):
        if ctrl_mask[k]:
            hold = options.gcp_mode == GcpMode.FIXED or np.any(sig_g[k][ctrl_comp[k]] <= 0)
            if hold and ctrl_comp[k].all():
                status[p] = "fixed"
            else:
                # partial control (XY or height points) stays an unknown point; its fixed coordinates are
                # held by a survey sigma far below any real one
                status[p] = "control"
                held = ctrl_comp[k] & ((options.gcp_mode == GcpMode.FIXED) | (sig_g[k] <= 0))
                sig_g[k, held] = PARTIAL_FIXED_SIGMA_M
        else:
            status[p] = "check"
    sig_g = np.where(ctrl_comp | ~ctrl_mask[:, None], sig_g, np.inf)  # unused coordinates of control points
    ground_xyz = np.full((n_pts, 3), np.nan)
    ground_xyz[gi] = np.asarray(g.xyz_m, float)
    ctrl_xyz = ground_xyz.copy()  # the coordinates that control (NaN for those that do not)
    if len(gi):
        ctrl_xyz[gi] = np.where(ctrl_comp, ground_xyz[gi], np.nan)

    # image observations: weights, and which enter the adjustment
    sigma_mm = (np.full(len(obs), options.image_sigma_um * 1e-3) if options.image_sigma_um is not None
                else np.asarray(obs.sigma_mm, float))
    oi, op = np.asarray(obs.image_index, int), np.asarray(obs.point_index, int)
    xy = np.asarray(obs.xy_film_mm, float)
    as_tie = status.copy()
    if options.check_rays == CheckRays.TIE:
        as_tie[as_tie == "check"] = "tie"
    # approximate points: given, else ground coordinates for control, else intersection
    if rw.start is not None:
        # warm start; intersect only the points the previous solution left undetermined
        X0 = np.array(rw.start.points_m, float)
        sel = np.flatnonzero(~np.all(np.isfinite(X0[op]), axis=1))
        if sel.size:
            Xi, _ = intersect_points(oi[sel], op[sel], xy[sel], sigma_mm[sel], n_pts, C0, A0, conv, cam)
            miss = ~np.all(np.isfinite(X0), axis=1)
            X0[miss] = Xi[miss]
    elif block.approx_points_m is not None:
        X0 = np.array(block.approx_points_m, float)
    else:
        X0, _ = intersect_points(oi, op, xy, sigma_mm, n_pts, C0, A0, conv, cam)
    ctrl_pts = (status == "control") | (status == "fixed")
    X0[ctrl_pts] = np.where(np.isfinite(ctrl_xyz[ctrl_pts]), ctrl_xyz[ctrl_pts], X0[ctrl_pts])
    rays = np.bincount(op[f_img > 0], minlength=n_pts)  # rays that carry weight
    undetermined = (as_tie == "tie") & ((rays < 2) | ~np.all(np.isfinite(X0), axis=1))
    wt = f_img > 0
    behind = np.zeros(n_pts, bool)
    left = getattr(rw.start, "degenerate_points", None) if rw.start is not None else None
    if rw.start is None:
        narrow = _narrow_points(op[wt], oi[wt], X0, C0, options.min_ray_angle_deg) & (as_tie == "tie") \
            & ~undetermined
    elif left is not None and len(left) == n_pts:
        # a re-adjustment from an earlier solution leaves out what that one left out for its geometry (the
        # quality control's rounds keep one set of observations)
        narrow = np.asarray(left, bool) & (as_tie == "tie") & ~undetermined
    else:
        narrow = np.zeros(n_pts, bool)
    if rw.start is None:
        # cheirality: a tie point intersected behind a camera that sees it (a mismatch whose rays meet above the
        # cameras) is no point of the ground, nor one so close in front of a camera (skew rays of a mismatch
        # meeting near it: its derivatives swamp the normal equations). Re-adjustments from an earlier solution
        # keep that solution's set (``left`` above): the quality control's rounds keep one set of observations
        qz = np.einsum("nij,ni->nj", R0[oi[wt]], X0[op[wt]] - C0[oi[wt]])[:, 2]
        depth = -qz[np.isfinite(qz)]
        near = NEAR_DEPTH * float(np.median(depth[depth > 0])) if np.any(depth > 0) else 0.0
        np.logical_or.at(behind, op[wt], ~(qz < -near))
        behind &= (as_tie == "tie") & ~undetermined & ~narrow & np.all(np.isfinite(X0), axis=1)
    undetermined |= narrow | behind
    # a control point whose survey is left out (weight 0), or only partly surveyed (XY or height points),
    # needs two weighted rays like a tie point
    gcp_off = np.zeros(n_pts, bool)
    if len(gi):
        gcp_off[gi[np.all(f_gcp == 0, axis=1) | (ctrl_mask & ~ctrl_comp.all(axis=1))]] = True
    undetermined |= (status == "control") & ~np.all(np.isfinite(X0), axis=1)
    undetermined |= (status == "control") & gcp_off & (rays < 2)
    status[undetermined & np.isin(status, ["tie", "control"])] = "undetermined"
    as_tie[undetermined] = "undetermined"
    enters = np.isin(as_tie[op], ["tie", "control", "fixed"])
    unknown = np.flatnonzero(np.isin(as_tie, ["tie", "control"]))
    unk_pos = -np.ones(n_pts, int)
    unk_pos[unknown] = np.arange(unknown.size)
    rows = np.flatnonzero(enters)
    no_obs = np.setdiff1d(np.arange(n_img), oi[rows])
    if use_pos:
        no_obs = np.setdiff1d(no_obs, np.asarray(pos.image_index, int))
    if no_obs.size:
        raise AdjustmentInputError(f"image {block.image_ids[no_obs[0]]!r} ({no_obs.size} image(s)) has neither "
                                   f"image measurements nor POS; remove it or measure tie points in it")
    if undetermined.any():
        diagnosis.append({"parameters": [f"{int(undetermined.sum())} object point(s)"], "kind": "points",
                          "action": "left out", "reason": "fewer than two rays or a degenerate intersection"
                          + (f"; {int(narrow.sum())} whose rays meet at less than min_ray_angle_deg = "
                             f"{options.min_ray_angle_deg:g} deg" if narrow.any() else "")
                          + (f"; {int(behind.sum())} intersected behind or right in front of a camera "
                             f"(mismatches)" if behind.any()
                             else ""),
                          "remedy": "measure them in more images"})

    # POS rows, groups and weights
    groups: dict[str, PosGroups] = {}
    empty = np.zeros(0, int)
    if use_pos:
        m = len(pos.image_index)
        gn = np.arange(m) if options.use_gnss else empty
        # the POS error model the data can carry: IMU terms only with attitudes, drifts only with times
        has_att = np.all(np.isfinite(np.asarray(pos.angles_rad, float)), axis=1)
        timed = bool(np.all(np.isfinite(np.asarray(pos.time_s, float))))
        im_rows = np.flatnonzero(has_att) if options.use_imu else empty
        uncal = options.pos_mode == PosMode.UNCALIBRATED
        if options.use_imu and not has_att.any():
            diagnosis.append({"parameters": ["IMU observations, boresight, IMU shifts and drifts"], "kind": "pos_model",
                              "action": "not used", "reason": "the POS has no attitudes (GNSS positions only)",
                              "remedy": "give attitude columns in the pos file to use an IMU"})
        if uncal and not timed and (options.gnss_drift != Grouping.NONE or options.imu_drift != Grouping.NONE):
            diagnosis.append({"parameters": ["GNSS and IMU drifts"], "kind": "pos_model", "action": "not estimated",
                              "reason": "the POS has no exposure times (a drift is per second)",
                              "remedy": "give a time_s column in the pos file"})
        if uncal and not timed and Grouping.STRIP in (options.gnss_shift, options.imu_shift):
            diagnosis.append({"parameters": ["GNSS and IMU shifts"], "kind": "pos_model", "action": "one per block",
                              "reason": "without exposure times the strips are a guess from the positions' order "
                                        "and course (a drone's or a photo index's), not flight lines",
                              "remedy": "give time_s (and a strip column) in the pos file for per-strip shifts"})
        drift = (lambda g: g if timed else Grouping.NONE)  # noqa: E731
        shift = (lambda g: g if timed or g != Grouping.STRIP else Grouping.BLOCK)  # noqa: E731
        if options.use_gnss:
            groups["gnss_shift"] = pos_groups(pos, shift(options.gnss_shift) if uncal else Grouping.NONE)
            groups["gnss_drift"] = pos_groups(pos, drift(options.gnss_drift) if uncal else Grouping.NONE)
        if im_rows.size:
            groups["imu_shift"] = pos_groups(pos, shift(options.imu_shift) if uncal else Grouping.NONE)
            groups["imu_drift"] = pos_groups(pos, drift(options.imu_drift) if uncal else Grouping.NONE)
        sx = (np.full((m, 3), options.gnss_sigma_m) if options.gnss_sigma_m is not None
              else np.asarray(pos.sigma_xyz_m, float))
        sa = (np.full((m, 3), options.imu_sigma_rad) if options.imu_sigma_rad is not None
              else np.asarray(pos.sigma_angles_rad, float))
        pos_img = np.asarray(pos.image_index, int)
        gnss_obs, imu_obs = np.asarray(pos.antenna_xyz_m, float), np.asarray(pos.angles_rad, float)
    else:
        uncal = False
        gn = im_rows = empty
        sx = sa = np.ones((0, 3))
        pos_img = empty
        gnss_obs = imu_obs = np.zeros((0, 3))
    layout = build_layout(
        aps, "interior" in options.additional_parameters, options.interior_sigma_um, options.ap_sigma_um,
        lever0, options.estimate_lever_arm and uncal, options.lever_arm_sigma_m, bore0,
        options.estimate_boresight and uncal and im_rows.size > 0, options.boresight_sigma_rad,
        (groups["gnss_shift"], groups["gnss_drift"]) if "gnss_shift" in groups else None,
        (groups["imu_shift"], groups["imu_drift"]) if "imu_shift" in groups else None,
        {"gnss_shift": options.gnss_shift_sigma_m, "gnss_drift": options.gnss_drift_sigma_m_s,
         "imu_shift": options.imu_shift_sigma_rad, "imu_drift": options.imu_drift_sigma_rad_s})
    for kind, pi, sig in (("gnss", gn, sx), ("imu", im_rows, sa)):
        if pi.size and not np.all(sig[pi] > 0):
            raise AdjustmentInputError(f"the {kind.upper()} sigmas must be positive; set "
                                       f"AdjustmentOptions.{kind}_sigma_* or fix the POS table")
    geo, geo_status = _geodetic_setup(block, status, unk_pos, ground_xyz, X0, layout, rw.geodetic)
    # headings of the exposures (IMU attitudes where there are some) for the named combinations
    R_head = R0.copy()
    if im_rows.size:
        R_head[pos_img[im_rows]] = rotation_from_angles(*imu_obs[im_rows].T, conv=pos_conv)
    heading = np.arctan2(R_head[:, 1, 0], R_head[:, 0, 0])  # of the camera x axis (flight direction)

    gcp_sel = gi[[status[p] == "control" for p in gi]] if len(gi) else empty
    gk = np.array([np.flatnonzero(gi == p)[0] for p in gcp_sel], int)
    for name, status_ in rw.fixed.items():
        if name not in layout.names:
            raise AdjustmentInputError(f"Reweighting.fixed names an unknown parameter {name!r}")
        i = layout.names.index(name)
        if layout.free[i]:
            layout.fix([i], status_)
            layout.value[i] = layout.prior_value[i]
    if rw.start is not None:
        for name, v in zip(rw.start.global_names, rw.start.global_values):
            if name in layout.names and layout.free[layout.names.index(name)]:
                layout.value[layout.names.index(name)] = v
    unknown_prior = sorted(set(rw.prior) - set(layout.names))
    if unknown_prior:
        raise AdjustmentInputError(f"Reweighting.prior names unknown parameters {unknown_prior}")
    prior_factor = np.array([float(rw.prior.get(n, 1.0)) for n in layout.names])
    P = _Problem(
        camera=cam, conv=conv, pos_conv=pos_conv, aps=aps, layout=layout, n_img=n_img,
        obs_rows=rows, obs_img=oi[rows], obs_unknown=unk_pos[op[rows]],
        obs_fixed_xyz=np.where((status[op[rows]] == "fixed")[:, None], ground_xyz[op[rows]], np.nan),
        obs_xy=xy[rows], obs_w=f_img[rows] / sigma_mm[rows] ** 2, unknown_points=unknown,
        gnss_rows=gn, imu_rows=im_rows, pos_img=pos_img,
        gnss_obs=gnss_obs[gn], gnss_w=f_gnss[gn] / sx[gn] ** 2, imu_obs=imu_obs[im_rows],
        imu_w=f_imu[im_rows] / sa[im_rows] ** 2,
        groups=groups, gcp_unknown=unk_pos[gcp_sel], gcp_xyz=ctrl_xyz[gcp_sel],
        gcp_w=f_gcp[gk] / sig_g[gk] ** 2 if gk.size else np.zeros((0, 3)), gcp_rows=gk,
        prior_factor=prior_factor, frame=block.frame, **geo)
    state = _State(C0.copy(), A0.copy(), X0[unknown].copy(), layout.value.copy())
    return _Setup(P=P, state=state, roles=_Roles(status, ground_xyz, sig_g, ctrl_mask, sigma_mm, narrow | behind),
                  gi=gi,
                  f_gcp=f_gcp, heading=heading, C0=C0, geo_status=geo_status, diagnosis=diagnosis)


def _solve(block: Block, S: _Setup, options: AdjustmentOptions, rw: Reweighting) -> _Solved:
    """Estimability at the start (minimal constraints, weak directions), the iterations, and the estimability
    again at the solution when weak directions may have moved."""
    P, state, layout, status, gi, f_gcp, heading = S.P, S.state, S.P.layout, S.roles.status, S.gi, S.f_gcp, S.heading
    C0, unknown, n_img = S.C0, S.P.unknown_points, S.P.n_img
    diagnosis = list(S.diagnosis)

    # estimability of the globals at the approximate values: minimal constraints, weak directions
    ne, res, _ = _linearize(P, state)
    n_free = layout.n_free
    ctrl_kind = np.isin(status, ["control", "fixed"])
    ctl = ctrl_kind[gi][:, None] & (f_gcp > 0) if len(gi) else np.zeros((0, 3), bool)  # control that counts
    n_xy = int(np.sum(ctl[:, 0] & ctl[:, 1]))
    n_z = int(np.sum(ctl[:, 2]))
    h_axis = 0.5 * float(np.angle(np.mean(np.exp(2j * (0.5 * np.pi - heading)))))  # azimuth of the flight axis
    ctx = Context(n_control_xy=n_xy, n_control_z=n_z, n_geodetic=int(np.sum(P.geo_w > 0)), centers_m=C0,
                  flight_heading_rad=h_axis,
                  weak_mode=str(options.weak_parameters), null_sigma_ratio=options.null_sigma_ratio,
                  weak_sigma_ratio=options.weak_sigma_ratio)
    found, est, red0, fac0 = _diagnose(P, ne, options, ctx, heading, rw.estimability)
    if layout.n_free != n_free or len(est.constraints):
        P.constraints = est.constraints
        ne, res, _ = _linearize(P, state)
        red0 = fac0 = None

    # Gauss-Newton with Levenberg-Marquardt fallback
    n_obs = _count_observations(P)
    n_unk = 6 * n_img + 3 * unknown.size + layout.n_free
    redundancy = n_obs - n_unk
    if redundancy <= 0:
        raise RankDefectError(f"the block has {n_obs} observations for {n_unk} unknowns (redundancy "
                              f"{redundancy}); add tie points, control or POS")
    log: list[dict] = []
    plan = red0.plan if red0 is not None else None
    state, ne, res, it, plan = _iterate(block, P, state, ne, res, red0, fac0, plan, options, redundancy, log)
    if rw.estimability is None and any(m.klass == "weak" for m in est.modes):
        # the weak directions depend on the linearisation: analysed again at the solution, and the adjustment
        # continued with them when they moved (so that the result does not depend on the approximate values)
        P.constraints = Constraints()
        ne_raw, _, _ = _linearize(P, state)
        found2, est2, _, _ = _diagnose(P, ne_raw, options, ctx, heading, None)
        moved = not _same_constraints(est.constraints, est2.constraints)
        est, found = est2, [d for d in found if d.get("dropped")] + found2
        P.constraints = est.constraints
        ne, res, _ = _linearize(P, state)
        n_obs = _count_observations(P)
        redundancy = n_obs - n_unk
        if moved:
            state, ne, res, it2, plan = _iterate(block, P, state, ne, res, None, None, plan, options, redundancy,
                                                 log)
            it += it2
    diagnosis += found
    converged = True
    sigma0 = float(np.sqrt(ne.cost / redundancy))
    return _Solved(state=state, ne=ne, res=res, est=est, sigma0=sigma0,
                   s2=sigma0**2 if options.posterior_scaling else 1.0, n_obs=n_obs, n_unk=n_unk, iterations=it,
                   converged=converged, log=log, diagnosis=diagnosis, plan=plan)


def adjust_internal(block: Block, options: AdjustmentOptions, rw: Reweighting | None = None
                    ) -> tuple[AdjustmentResult, Internals]:
    """One adjustment with reweighted observations and a warm start; returns the result and its internals.

    BLAS threads are not limited here (the caller does); used by `adjust` and by adjustment.quality.
    """
    rw = rw or Reweighting()
    t_start = time.perf_counter()
    _check_block(block)
    S = _setup(block, options, rw)
    t_setup = time.perf_counter()
    sol = _solve(block, S, options, rw)
    t_solve = time.perf_counter()
    result, red, fac = _results(block, S.P, S.roles, sol, options)
    t_end = time.perf_counter()
    result.timing_s = {"setup": t_setup - t_start, "iterations": t_solve - t_setup,
                       "covariance": t_end - t_solve, "total": t_end - t_start}
    result.estimability = sol.est
    if S.geo_status:
        v = np.full(len(S.geo_status), np.nan)
        if "geodetic" in sol.res:
            v[S.P.geo_rows] = -sol.res["geodetic"][:, 0]
        result.v_geodetic_m, result.geodetic_status = v, S.geo_status
    return result, Internals(S.P, sol.ne, sol.res, sol.plan, red, fac, S.roles.status, S.roles.ctrl_mask, sol.est)



def _iterate(block: Block, P: _Problem, state: _State, ne, res, red0, fac0, plan, options: AdjustmentOptions,
             redundancy: int, log: list[dict]):
    """Gauss-Newton with Levenberg-Marquardt damping as fallback until the corrections are below
    tolerance_sigma (in conditional sigmas, or the whole step in the metric of N); appends to ``log``. Once a
    step needed damping, every step gets its geodesic acceleration (_acceleration): curved valleys of the cost
    are followed instead of crawled along.

    The sigmas are the a-posteriori ones where the weights are too optimistic (sigma0 above 1: a camera or
    matcher whose a-priori sigmas are far below its residuals, before the variance components rescale them):
    a correction is measured against the precision the solution actually has."""
    n_img = P.n_img
    lam = 0.0
    accelerate = False  # geodesic acceleration (_acceleration), from the first damped step on
    converged = False
    it = 0
    it0 = len(log)
    for it in range(1, options.max_iterations + 1):
        while True:
            if red0 is not None and fac0 is not None and lam == 0.0:
                red, fac = red0, fac0
            else:
                try:
                    red = reduce(ne, lam, plan)
                except np.linalg.LinAlgError:
                    raise ConvergenceError(f"the adjustment diverged in iteration {it0 + it}: a point's normal "
                                           f"equations became singular (sigma0 {np.sqrt(ne.cost / redundancy):.3g}); "
                                           f"check the approximate values and gross errors in the observations") \
                        from None
                fac = Factor(red.S, n_img=n_img)
            red0 = fac0 = None
            plan = red.plan
            dr = fac.solve(red.rhs)
            dp = back_substitute(ne, red, dr)
            if accelerate:
                # once Gauss-Newton needed damping: follow the curvature of the residuals along the step
                a_r, a_p = _acceleration(P, state, res, dr, dp, lam, plan, fac)
                dg = np.concatenate([ne.diagonal()[0].ravel(), ne.diagonal()[2]])
                wv = np.sqrt(np.sum(dg * dr**2) + np.sum(ne.diagonal()[1].ravel() * dp.ravel()**2))
                wa = np.sqrt(np.sum(dg * a_r**2) + np.sum(ne.diagonal()[1].ravel() * a_p.ravel()**2))
                if wa <= 0.75 * wv:  # accepted when the correction stays smaller than the step
                    dr, dp = dr + 0.5 * a_r, dp + 0.5 * a_p
            trial = _apply_step(P, state, dr, dp)
            ne_t, res_t, _ = _linearize(P, trial)
            de, dpd, dgd = ne.diagonal()
            ratio = max(_max_ratio(dr[: 6 * n_img], de.ravel()), _max_ratio(dp.ravel(), dpd.ravel()),
                        _max_ratio(dr[6 * n_img:], dgd))
            # the step's length in the metric of N: no function of the unknowns moved by more than this many
            # of its (marginal) sigmas (Cauchy-Schwarz), so weak directions wandering inside their sigma pass
            decrement = float(dr @ np.concatenate([ne.be.ravel(), ne.bg]) + dp.ravel() @ ne.bp.ravel())
            moved = float(np.sqrt(max(decrement, 0.0)))
            scale = max(1.0, float(np.sqrt(ne.cost / max(redundancy, 1))))  # a-posteriori sigma0, at least 1
            done = ratio < options.tolerance_sigma * scale or moved < options.tolerance_sigma * scale
            if ne_t.cost <= ne.cost * (1 + 1e-10) or done:
                break
            lam = 1e-4 if lam == 0 else lam * 10.0
            accelerate = True
            if lam > 1e8:
                raise ConvergenceError(f"the adjustment diverged: no step reduces the weighted residuals "
                                       f"(sigma0 {np.sqrt(ne.cost / redundancy):.3g}); check the approximate "
                                       f"values and gross errors in the observations")
        step_e = dr[: 6 * n_img].reshape(n_img, 6)
        log.append({"iteration": it0 + it, "sigma0": float(np.sqrt(ne_t.cost / redundancy)),
                    "max_correction_sigma": float(ratio), "step_sigma": moved,
                    "max_d_center_m": float(np.abs(step_e[:, :3]).max()),
                    "max_d_angle_rad": float(np.abs(step_e[:, 3:]).max()),
                    "max_d_point_m": float(np.abs(dp).max()) if dp.size else 0.0,
                    "damping": float(lam)})
        last = (dr, dp, de, dpd, dgd)
        state, ne, res = trial, ne_t, res_t
        lam = 0.0 if lam <= 1e-3 else lam / 10.0
        if done:
            converged = True
            break
    if not converged:
        raise ConvergenceError(f"no convergence in {options.max_iterations} iterations (last max correction "
                               f"{log[-1]['max_correction_sigma']:.3g} sigma, step {log[-1]['step_sigma']:.3g} "
                               f"sigma, sigma0 {log[-1]['sigma0']:.4g}); moved most in the last iteration: "
                               f"{_moved_most(block, P, *last)}; check those for gross errors (or raise "
                               f"max_iterations)")
    return state, ne, res, it, plan


def _acceleration(P: _Problem, state: _State, res: dict, dr: np.ndarray, dp: np.ndarray, lam: float,
                  plan, fac, h: float = 0.1, eps: float = 1e-3):
    """Geodesic acceleration of a damped step (Transtrum & Sethna 2012): the correction (a_r, a_p) of the step
    (dr, dp) for the curvature of the residuals along it, from the same factor; the step becomes v + a / 2.

    The second directional derivative of every residual group along v is taken by finite differences,
    l'' = 2 / h ((l(x + h v) - l(x)) / h - (l(x + eps v) - l(x)) / eps), and a solves N a = J^T P l''. A block
    whose solution lies along a curved valley (a lens's radial distortion against the bending of a block held
    only by consumer GNSS heights) is followed along the curve instead of crawled along its tangents."""
    _, r_h, _ = _linearize(P, _apply_step(P, state, h * dr, h * dp))
    _, r_e, _ = _linearize(P, _apply_step(P, state, eps * dr, eps * dp))

    def dd(k):
        return (2.0 / h) * ((r_h[k] - res[k]) / h - (r_e[k] - res[k]) / eps)

    from dataclasses import replace as _replace

    image = _replace(res["image_blocks"], l=dd("image"))
    rows = [_replace(res[f"{k}_blocks"], l=dd(k)) for k in ("gnss", "imu", "geodetic") if f"{k}_blocks" in res]
    L = P.layout
    link = None
    if P.link_unknown.size:
        link = (P.link_unknown, L.free_position()[P.link_idx], 1.0 / LINK_SIGMA_M**2,
                np.zeros((P.link_unknown.size, 3)))
    cw = res["constraint_w"]
    ne2 = assemble(P.n_img, len(P.unknown_points), L.n_free, image, rows, P.gcp_unknown, P.gcp_w,
                   np.zeros_like(res["gcp"]), res["prior_cols"], res["prior_w"], np.zeros_like(res["prior"]),
                   res["constraint_coef"], cw, np.zeros_like(res["constraint"]), link)
    red2 = reduce(ne2, lam, plan)
    a_r = fac.solve(red2.rhs)
    return a_r, back_substitute(ne2, red2, a_r)


def _same_constraints(a: Constraints, b: Constraints, tol: float = 1e-3) -> bool:
    """Whether two constraint sets hold the same subspaces (fixed and prior rows compared apart)."""
    if len(a) != len(b) or a.coef.shape != b.coef.shape:
        return False
    scale = np.maximum(np.abs(a.coef).max(axis=0, initial=0.0), np.abs(b.coef).max(axis=0, initial=0.0))
    scale[scale == 0] = 1.0
    for kind in (True, False):
        A, B = a.coef[a.fixed == kind] / scale, b.coef[b.fixed == kind] / scale
        if A.shape != B.shape:
            return False
        if not A.size:
            continue
        qa, _ = np.linalg.qr(A.T)
        qb, _ = np.linalg.qr(B.T)
        if np.linalg.norm(qa @ qa.T - qb @ qb.T) > tol:
            return False
    return True


def _moved_most(block: Block, P: _Problem, dr, dp, de, dpd, dgd, k: int = 4) -> str:
    """The unknowns with the largest corrections (in conditional sigmas) of an iteration, in words."""
    n_img = P.n_img
    items = []
    r_e = np.abs(dr[: 6 * n_img]) * np.sqrt(np.maximum(de.ravel(), 0.0))
    for j in np.argsort(-r_e)[:k]:
        items.append((r_e[j], f"{('X_S', 'Y_S', 'Z_S', 'phi', 'omega', 'kappa')[j % 6]} of image "
                               f"{block.image_ids[j // 6]}"))
    if dp.size:
        r_p = np.abs(dp) * np.sqrt(np.maximum(dpd, 0.0))
        flat = r_p.ravel()
        for j in np.argsort(-flat)[:k]:
            items.append((flat[j], f"{'XYZ'[j % 3]} of point {block.point_ids[P.unknown_points[j // 3]]}"))
    if dgd.size:
        r_g = np.abs(dr[6 * n_img:]) * np.sqrt(np.maximum(dgd, 0.0))
        names = [n for n, f in zip(P.layout.names, P.layout.free) if f]
        for j in np.argsort(-r_g)[:k]:
            items.append((r_g[j], names[j]))
    items.sort(key=lambda t: -t[0])
    return ", ".join(f"{what} ({v:.2g} sigma)" for v, what in items[:k])


def _max_ratio(step: np.ndarray, diag: np.ndarray) -> float:
    """max |step| * sqrt(N_ii): the largest correction in units of its conditional sigma."""
    if step.size == 0:
        return 0.0
    return float(np.max(np.abs(step) * np.sqrt(np.maximum(diag, 0.0))))


def _check_block(block: Block) -> None:
    obs = block.observations
    n = len(obs)
    n_img, n_pts = len(block.image_ids), len(block.point_ids)
    for name, arr, shape in (("image_index", obs.image_index, (n,)), ("point_index", obs.point_index, (n,)),
                             ("xy_film_mm", obs.xy_film_mm, (n, 2)), ("sigma_mm", obs.sigma_mm, (n,))):
        if np.shape(arr) != shape:
            raise AdjustmentInputError(f"Block.observations.{name} has shape {np.shape(arr)}, expected {shape}")
    if n == 0:
        raise AdjustmentInputError("the block has no image observations; measure tie points first")
    if np.min(obs.image_index) < 0 or np.max(obs.image_index) >= n_img:
        raise AdjustmentInputError(f"Block.observations.image_index must lie in 0..{n_img - 1}")
    if np.min(obs.point_index) < 0 or np.max(obs.point_index) >= n_pts:
        raise AdjustmentInputError(f"Block.observations.point_index must lie in 0..{n_pts - 1}")
    if not np.all(np.asarray(obs.sigma_mm) > 0):
        raise AdjustmentInputError("Block.observations.sigma_mm must be positive (mm); set image_sigma_um")
    if not np.all(np.isfinite(obs.xy_film_mm)):
        raise AdjustmentInputError("Block.observations.xy_film_mm has NaN/inf entries; remove those rows")
    g = block.ground
    k = len(g.point_index)
    for name, arr, shape in (("xyz_m", g.xyz_m, (k, 3)), ("sigma_xyz_m", g.sigma_xyz_m, (k, 3)),
                             ("is_check", g.is_check, (k,))):
        if np.shape(arr) != shape:
            raise AdjustmentInputError(f"Block.ground.{name} has shape {np.shape(arr)}, expected {shape}")
    if k and len(np.unique(g.point_index)) != k:
        raise AdjustmentInputError("Block.ground lists a point twice; keep one row per surveyed point")


def _narrow_points(op: np.ndarray, oi: np.ndarray, X: np.ndarray, C: np.ndarray, min_deg: float) -> np.ndarray:
    """Points (bool, n_points) whose rays (camera centre -> point, the weighted ones op/oi) all meet at less than
    min_deg: seen only from nearly the same place, their depth is undetermined and its linearisation unstable."""
    n = X.shape[0]
    out = np.zeros(n, bool)
    if min_deg <= 0 or op.size == 0:
        return out
    d = X[op] - C[oi]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    order = np.argsort(op, kind="stable")
    p, d = op[order], d[order]
    first = np.r_[0, np.flatnonzero(np.diff(p)) + 1]
    ref = np.repeat(d[first], np.diff(np.r_[first, p.size]), axis=0)
    ang = np.degrees(np.arccos(np.clip(np.sum(d * ref, axis=1), -1.0, 1.0)))
    spread = np.zeros(n)
    np.maximum.at(spread, p, np.nan_to_num(ang, nan=180.0))
    # the largest angle to the first ray is at least half the largest angle between any two rays
    cand = np.flatnonzero((spread < 2.0 * min_deg) & np.isin(np.arange(n), p))
    for q in cand:
        r = d[p == q]
        cosines = np.clip(r @ r.T, -1.0, 1.0)
        if np.degrees(np.arccos(cosines.min())) < min_deg:
            out[q] = True
    return out


def _approximate_eo(block: Block, conv: AngleConvention, pos, lever0, bore0, cam):
    n_img = len(block.image_ids)
    if block.approx_centers_m is not None and block.approx_angles_rad is not None:
        C0 = np.array(block.approx_centers_m, float)
        A0 = np.array(block.approx_angles_rad, float)
        if AngleConvention(block.convention) != conv:
            A0 = np.stack(angles_from_rotation(rotation_from_angles(*A0.T, conv=block.convention), conv=conv), -1)
        if C0.shape != (n_img, 3) or A0.shape != (n_img, 3):
            raise AdjustmentInputError(f"Block.approx_centers_m / approx_angles_rad need shape ({n_img}, 3)")
        return C0, A0
    C0 = np.full((n_img, 3), np.nan)
    A0 = np.full((n_img, 3), np.nan)
    positions_only = np.zeros(n_img, bool)
    if pos is not None:
        C0, A0, _ = eo_from_pos(pos, n_img, lever0, bore0, conv)
        # GNSS without attitudes: the antenna stands for the centre (the lever arm needs the attitude)
        idx = np.asarray(pos.image_index, int)
        no_att = ~np.all(np.isfinite(np.asarray(pos.angles_rad, float)), axis=1)
        C0[idx[no_att]] = np.asarray(pos.antenna_xyz_m, float)[no_att]
        positions_only[idx[no_att]] = True
    missing = np.flatnonzero(~np.all(np.isfinite(C0), axis=1))
    obs = block.observations
    resected_on_ground = np.zeros(n_img, bool)
    if missing.size:
        # spatial resection from the surveyed points (control and check) measured in the image
        g = block.ground
        where = {int(p): k for k, p in enumerate(g.point_index)}
        for i in missing:
            sel = np.flatnonzero((np.asarray(obs.image_index) == i) &
                                 np.isin(obs.point_index, list(where)))
            if sel.size >= 3:
                xyz = np.asarray(g.xyz_m, float)[[where[int(p)] for p in obs.point_index[sel]]]
                C0[i], A0[i] = resect_vertical(obs.xy_film_mm[sel], xyz, cam, conv)
                resected_on_ground[i] = True
    complete = np.all(np.isfinite(C0), axis=1) & np.all(np.isfinite(A0), axis=1)
    if not complete.all():
        # attitudes of GNSS-only images and orientations of images without POS from the tie points
        from .approximations import complete_orientations

        ap = complete_orientations(obs.image_index, obs.point_index, obs.xy_film_mm, obs.sigma_mm,
                                   len(block.point_ids), cam, conv, C0, A0,
                                   ["surveyed-point resection" if r else "pos" for r in resected_on_ground])
        C0, A0 = ap.centers_m, ap.angles_rad
        block.meta["approximations"] = {"sources": {s: ap.source.count(s) for s in sorted(set(ap.source))},
                                        **ap.figures}
        lacking = np.flatnonzero(~(np.all(np.isfinite(C0), axis=1) & np.all(np.isfinite(A0), axis=1)))
        if lacking.size:
            i = int(lacking[0])
            has = "a GNSS position but no attitude" if positions_only[i] else "no POS"
            raise AdjustmentInputError(
                f"image {block.image_ids[i]!r} ({lacking.size} image(s) like it) has no approximate orientation: it "
                f"has {has}, fewer than 3 surveyed points for a resection and too few tie points shared with the "
                f"oriented images; give its POS, measure 3+ surveyed points in it, or Block.approx_centers_m / "
                f"approx_angles_rad")
    return C0, A0


NOMINAL_LEVER_ARM_M = 0.1  # error of a measured lever arm (nominal_lever_arm_m = None), m
NOMINAL_UNKNOWN_LEVER_ARM_M = 3.0  # a lever arm that is not given at all: an antenna offset of up to metres
PARTIAL_FIXED_SIGMA_M = 1e-4  # survey sigma that holds a fixed coordinate of an XY or height control point, m
NOMINAL_OPTION = {"gnss_shift": "nominal_gnss_shift_m", "gnss_drift": "nominal_gnss_drift_m_s",
                  "imu_shift": "nominal_imu_shift_rad", "imu_drift": "nominal_imu_drift_rad_s",
                  "boresight": "nominal_boresight_rad", "lever_arm": "nominal_lever_arm_m"}


def nominal_magnitudes(layout: GlobalLayout, idx: np.ndarray, options: AdjustmentOptions) -> np.ndarray:
    """Nominal magnitude of every global in idx: its a-priori sigma when it has one, else nominal_<kind>."""
    out = np.empty(idx.size)
    for k, i in enumerate(idx):
        sig = layout.prior_sigma[i]
        if np.isfinite(sig):
            out[k] = sig
        elif layout.kinds[i] == "geodetic_point":
            out[k] = 1.0  # (eliminated before the analysis)
        elif layout.kinds[i] == "lever_arm" and options.nominal_lever_arm_m is None:
            given = any(v != 0 for v in options.lever_arm_m)
            out[k] = NOMINAL_LEVER_ARM_M if given else NOMINAL_UNKNOWN_LEVER_ARM_M
        else:
            out[k] = float(getattr(options, NOMINAL_OPTION[layout.kinds[i]]))
    return out


def _group_headings(P: _Problem, heading: np.ndarray) -> dict[str, np.ndarray]:
    """Mean heading (rad) of the exposures of every POS group, per POS kind."""
    out = {}
    for kind, groups in P.groups.items():
        if groups.n == 0:
            continue
        h = heading[P.pos_img]
        out[kind] = np.array([np.angle(np.mean(np.exp(1j * h[groups.index == g]))) for g in range(groups.n)])
    return out


def _still_regular(G: np.ndarray, L: GlobalLayout, free_idx: np.ndarray, nominal: np.ndarray,
                   est: Estimability, options: AdjustmentOptions) -> bool:
    """Whether an earlier analysis' constraints still make these normals regular (e.g. after rejections)."""
    C = est.constraints
    coef = C.coef[:, free_idx] * nominal[None, :] if len(C) and C.coef.shape[1] == len(L) else np.zeros((0, 0))
    Gs = G * nominal[:, None] * nominal[None, :]
    if coef.size:
        Gs = Gs + (coef / C.sigma[:, None]).T @ (coef / C.sigma[:, None])
    w = np.linalg.eigvalsh(0.5 * (Gs + Gs.T))
    return bool(w.size == 0 or w[0] >= 1.0 / options.null_sigma_ratio**2)


def _diagnose(P: _Problem, ne, options: AdjustmentOptions, ctx: Context, heading: np.ndarray,
              given: Estimability | None):
    """Estimability analysis of the free globals (adjustment.estimability): parameters no observation is
    sensitive to are fixed; not-estimable combinations get minimal constraints (or raise), weak ones what
    ``weak_parameters`` says. With ``given`` (an earlier analysis of the same block) its constraints are reused.

    Returns the diagnosis entries, the analysis, and the reduced system with its factor when it stays valid
    for the first iteration (nothing fixed or constrained).
    """
    L = P.layout
    red = reduce(ne)
    S = sp.csc_matrix(red.S)
    G, fac = global_schur(S, P.n_img)  # fac: of S_ee (a datum defect of the orientations raises)

    def reusable():
        """The factor of the whole reduced system for the first iteration (only when nothing is fixed)."""
        try:  # the factor of S_ee completed (the same fronts), or a factorisation of S
            full = Factor.of_frontal(fac.frontal.complete()) if fac.frontal is not None else Factor(S, n_img=P.n_img)
        except RankDefectError:
            return None
        return full if full.min_pivot > 1e-10 else None

    if L.n_free == 0:
        return [], Estimability(), red, reusable()
    free_idx = np.flatnonzero(L.free)
    pos = L.free_position()  # columns of red.S's globals (before anything below is fixed)
    diag_before = np.diag(red.S[6 * P.n_img:, 6 * P.n_img:].toarray())
    out = []
    lost = diag_before <= 0.0  # no observation (nor prior) involves it at all
    if lost.any():
        idx = free_idx[lost]
        names = [L.names[i] for i in idx]
        kinds = sorted({L.kinds[i] for i in idx})
        reason = "no observation involves it (e.g. a drift of a strip whose exposures share one time)"
        remedy = "; ".join(f"{k}: {REMEDY[k]}" for k in kinds if k in REMEDY)
        msg = f"not estimable: {describe(names)}: {reason}; remedy: {remedy}"
        if options.on_rank_defect == OnRankDefect.RAISE:
            raise RankDefectError(msg)
        L.fix(idx, "dropped")
        out.append({"kind": "not estimable", "combination": describe(names), "parameters": names,
                    "composition": [], "sigma_ratio": None, "effect": "", "reason": reason,
                    "action": "fixed at its approximate value", "remedy": remedy, "message": msg,
                    "dropped": True})
        keep = ~lost
        G = G[np.ix_(keep, keep)]
        free_idx = free_idx[keep]
    nominal = nominal_magnitudes(L, free_idx, options)
    if given is not None and _still_regular(G, L, free_idx, nominal, given, options):
        out += [m.entry() for m in given.modes]
        return out, given, red, None
    Seg = S[: 6 * P.n_img, 6 * P.n_img:]
    # parameters with an a-priori sigma of their own are held by it (G includes it): they are eliminated, and
    # the analysis runs on the others, so that no second prior is laid over a stated one
    # (so are the copies of the points of geodetic observations: they are points, not parameters)
    own = np.isfinite(L.prior_sigma[free_idx]) | (np.asarray(L.kinds, dtype=object)[free_idx] == "geodetic_point")
    ana = ~own
    if own.any() and ana.any():
        lift = -np.linalg.solve(G[np.ix_(own, own)], G[np.ix_(own, ana)])  # the held ones follow the others
        G_ana = G[np.ix_(ana, ana)] + G[np.ix_(ana, own)] @ lift
    else:
        lift, G_ana = np.zeros((int(own.sum()), int(ana.sum()))), G[np.ix_(ana, ana)]

    def centre_response(dg: np.ndarray) -> np.ndarray:
        """Projection-centre response (n_img, 3) to a change dg of the analysed free globals."""
        full_dg = np.zeros(Seg.shape[1])
        full_dg[pos[free_idx[ana]]] = dg
        full_dg[pos[free_idx[own]]] = lift @ dg
        de = -fac.solve(Seg @ full_dg)
        return de.reshape(P.n_img, 6)[:, :3]

    if not ana.any():
        return out, Estimability(), red, None if lost.any() else reusable()
    est = analyse(G_ana, L, free_idx[ana], nominal[ana], _group_headings(P, heading), ctx, centre_response)
    nulls = est.fixed_modes()
    if nulls and options.on_rank_defect == OnRankDefect.RAISE:
        m = nulls[0]
        raise RankDefectError(f"not estimable: {m.label} ({describe(m.parameters)}): {m.reason}; remedy: "
                              f"{m.remedy}")
    out += [m.entry() for m in est.modes]
    return out, est, red, reusable() if not len(est.constraints) and not lost.any() else None


def _results(block: Block, P: _Problem, roles: _Roles, sol: _Solved, options: AdjustmentOptions
             ) -> tuple[AdjustmentResult, object, object]:
    """The result of a converged adjustment: parameters, points, check points, residuals, accuracies."""
    state, ne, res, sigma0, s2 = sol.state, sol.ne, sol.res, sol.sigma0, sol.s2
    status, ground_xyz, sig_g, ctrl_mask, sigma_mm = (roles.status, roles.ground_xyz, roles.sig_g, roles.ctrl_mask,
                                                     roles.sigma_mm)
    n_obs, n_unk, iterations, converged, log, diagnosis, plan = (sol.n_obs, sol.n_unk, sol.iterations, sol.converged,
                                                                 sol.log, sol.diagnosis, sol.plan)
    L = P.layout
    n_img, n_pts = P.n_img, len(block.point_ids)
    obs = block.observations
    ap = state.g[L.ap_idx] if L.ap_idx.size else np.zeros(0)
    interior = state.g[L.interior_idx] if L.interior_idx is not None else np.zeros(3)
    points = np.full((n_pts, 3), np.nan)
    points[P.unknown_points] = state.X
    fixed = status == "fixed"
    points[fixed] = ground_xyz[fixed]
    # check points: intersected from the adjusted orientations (their rays never entered the estimation)
    chk = np.flatnonzero(status == "check")
    oi, op = np.asarray(obs.image_index, int), np.asarray(obs.point_index, int)
    chk_rows = np.flatnonzero(np.isin(op, chk)) if options.check_rays == CheckRays.INTERSECT else np.zeros(0, int)
    if chk_rows.size:
        Xc, rays_c = intersect_points(oi[chk_rows], op[chk_rows], obs.xy_film_mm[chk_rows], sigma_mm[chk_rows],
                                      n_pts, state.C, state.ang, P.conv, P.camera, P.aps, ap, interior)
        points[chk] = Xc[chk]
    # residuals (adjusted - observed)
    v_img = np.full((len(obs), 2), np.nan)
    v_img[P.obs_rows] = -res["image"]
    m = len(block.pos.image_index) if block.pos is not None else 0
    v_gnss = np.full((m, 3), np.nan)
    v_imu = np.full((m, 3), np.nan)
    if "gnss" in res:
        v_gnss[P.gnss_rows] = -res["gnss"]
    if "imu" in res:
        v_imu[P.imu_rows] = -res["imu"]
    gi = np.asarray(block.ground.point_index, int)
    v_gcp = np.full((len(gi), 3), np.nan)
    used = ctrl_mask.copy() if len(gi) else np.zeros(0, bool)
    if len(gi):
        v_gcp[used] = np.where(np.isfinite(sig_g[used]), points[gi[used]] - ground_xyz[gi[used]], np.nan)
    # covariances
    sig_pts = np.full((n_pts, 3), np.nan)
    sig_pts[fixed] = 0.0
    eo_cov = np.full((n_img, 6, 6), np.nan)
    n_gf = L.n_free
    corr = np.full((n_gf, n_gf), np.nan)
    g_sig = np.zeros(len(L))
    chk_sig = np.full((chk.size, 3), np.nan)
    red = fac = None
    if options.covariance:
        red = reduce(ne, 0.0, plan)
        fac = Factor(red.S, n_img=n_img)
        chk_ne = _check_normals(P, state, chk_rows, block, sigma_mm, points, n_pts) if chk_rows.size else None
        cov_pts, cov_chk, eo_blocks, Qgg = point_covariances(ne, red, fac, chk_ne, options.covariance_method)
        eo_cov = s2 * eo_blocks
        sig_pts[P.unknown_points] = np.sqrt(s2 * np.einsum("nii->ni", cov_pts))
        if cov_chk is not None:
            # check points seen in fewer than two images have no intersection and keep NaN sigmas
            sig_c = np.sqrt(s2 * np.einsum("nii->ni", cov_chk[1]))
            at = np.minimum(np.searchsorted(cov_chk[0], chk), max(len(cov_chk[0]) - 1, 0))
            found = (len(cov_chk[0]) > 0) & (np.asarray(cov_chk[0])[at] == chk) if len(cov_chk[0]) else \
                np.zeros(chk.size, bool)
            chk_sig[found] = sig_c[at[found]]
        if n_gf:
            d = np.sqrt(np.diag(Qgg))
            corr = Qgg / np.outer(d, d)
            g_sig[L.free] = np.sqrt(s2) * d
    if options.check_rays == CheckRays.TIE and options.covariance and chk.size:
        chk_sig = sig_pts[chk]
    kmap = {int(p): k for k, p in enumerate(gi)}
    # control points whose survey was left out (rejected by the quality control)
    gcp_off = set(np.asarray(P.gcp_rows)[np.all(P.gcp_w == 0, axis=1)].tolist()) if P.gcp_rows.size else set()
    chk_survey = np.array([np.asarray(block.ground.sigma_xyz_m, float)[kmap[int(p)]] for p in chk]).reshape(-1, 3)
    return AdjustmentResult(
        options=options, convention=P.conv, image_ids=list(block.image_ids), point_ids=list(block.point_ids),
        centers_m=state.C, angles_rad=state.ang,
        sigma_centers_m=np.sqrt(np.einsum("nii->ni", eo_cov)[:, :3]),
        sigma_angles_rad=np.sqrt(np.einsum("nii->ni", eo_cov)[:, 3:]), eo_covariance=eo_cov,
        points_m=points, sigma_points_m=sig_pts, point_status=np.asarray(status, dtype=str),
        degenerate_points=roles.degenerate if roles.degenerate is not None else np.zeros(len(status), bool),
        global_names=list(L.names), global_values=state.g.copy(), global_sigmas=g_sig,
        global_status=_global_status(P), global_correlation=corr,
        global_free_names=[n for n, f in zip(L.names, L.free) if f],
        v_image_mm=v_img, v_gnss_m=v_gnss, v_imu_rad=v_imu, v_gcp_m=v_gcp,
        v_constraint_sigma=_constraint_residuals(P, state),
        control_ids=[block.point_ids[p] for k, p in enumerate(gi) if ctrl_mask[k] and k not in gcp_off],
        check_ids=[block.point_ids[p] for p in chk], check_delta_m=points[chk] - ground_xyz[chk],
        check_sigma_m=chk_sig, check_survey_sigma_m=chk_survey,
        sigma0=sigma0, sigma_ref_um=float(np.median(1.0 / np.sqrt(P.obs_w[P.obs_w > 0])) * 1e3),
        n_observations=n_obs, n_unknowns=n_unk, iterations=iterations, converged=converged, log=log,
        diagnosis=diagnosis), red, fac


def _constraint_residuals(P: _Problem, state: _State) -> np.ndarray:
    """(c^T p - value) / sigma of every constraint row that enters the adjustment."""
    C, v, sig = P.constraints.free_rows(P.layout.free)
    return (C @ state.g[P.layout.free] - v) / sig if len(v) else np.zeros(0)


def _global_status(P: _Problem) -> list[str]:
    """Status of every global: the layout's, and "not estimable" for a parameter that a minimal constraint
    fixes on its own (its combination is the parameter itself)."""
    st = list(P.layout.status)
    C = P.constraints
    for k in np.flatnonzero(C.fixed) if len(C) else []:
        nz = np.flatnonzero(C.coef[k])
        if nz.size == 1 and P.layout.free[nz[0]]:
            st[nz[0]] = "not estimable"
    return st


def _check_normals(P: _Problem, state: _State, chk_rows, block, sigma_mm, points, n_pts):
    """Point blocks of the normal equations of the check-point rays (for their theoretical accuracy)."""
    obs = block.observations
    L = P.layout
    oi = np.asarray(obs.image_index, int)[chk_rows]
    op = np.asarray(obs.point_index, int)[chk_rows]
    ok = np.all(np.isfinite(points[op]), axis=1)
    oi, op, rows = oi[ok], op[ok], chk_rows[ok]
    R = rotation_from_angles(*state.ang.T, conv=P.conv)
    dR = rotation_derivatives(*state.ang.T, conv=P.conv)
    ap = state.g[L.ap_idx] if L.ap_idx.size else np.zeros(0)
    interior = state.g[L.interior_idx] if L.interior_idx is not None else np.zeros(3)
    J = image_model(P.camera, P.aps, ap, interior, state.C[oi], R[oi], tuple(d[oi] for d in dR), points[op])
    fpos = L.free_position()
    jg, cols = _image_global_jacobian(L, J, fpos, oi.size)
    pts, local = np.unique(op, return_inverse=True)
    image = ImageBlocks(oi, local, 1.0 / sigma_mm[rows] ** 2, np.zeros((oi.size, 2)), J.eo, J.point, jg, cols)
    ne = assemble(P.n_img, pts.size, L.n_free, image, [], np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3)),
                  np.zeros(0, int), np.zeros(0), np.zeros(0))
    return pts, ne
