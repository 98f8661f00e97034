"""Options of the POS-supported self-calibrating bundle block adjustment (one frozen dataclass)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from enum import StrEnum

from .additional import AP_MODELS
from .errors import AdjustmentInputError
from .posmodel import Grouping, PosCalibration
from .rotation import AngleConvention


class ControlPlan(StrEnum):
    """Which control candidates are used as GCPs; the others become check points (seed Table 2)."""

    ALL = "all"  # every ground point not marked as check
    CORNERS4 = "corners4"  # the candidates nearest the 4 corners of the block
    DIAGONAL2 = "diagonal2"  # nearest the south-west and north-east corners
    CENTRE1 = "centre1"  # nearest the block centre
    NONE = "none"  # no ground control
    # height control chains: a height point at both ends of every strip (the candidates nearest its first
    # and last projection centres), with full points at the 4 corners or planimetric (XY) points there
    CORNERS4_CHAINS = "corners4_chains"
    XY4_CHAINS = "xy4_chains"


class PosMode(StrEnum):
    """How the POS enters: self-calibrated, corrected with a known calibration, or not at all."""

    UNCALIBRATED = "uncalibrated"
    CALIBRATED = "calibrated"
    NONE = "none"


class GcpMode(StrEnum):
    """Control points as weighted observations (their sigmas) or as fixed (error-free) coordinates."""

    WEIGHTED = "weighted"
    FIXED = "fixed"


class CheckRays(StrEnum):
    """Image rays of check points: kept out and intersected afterwards, or used as tie points."""

    INTERSECT = "intersect"
    TIE = "tie"


class OnRankDefect(StrEnum):
    """What a rank defect does: fix the undetermined parameters and report, or stop."""

    DROP = "drop"
    RAISE = "raise"


class WeakParameters(StrEnum):
    """What happens to a weakly determined combination of global parameters (adjustment/estimability.py)."""

    FIX = "fix"  # fixed at its approximate value (its sigma becomes 0: only where it is known to be small)
    PRIOR = "prior"  # held by a prior of one nominal magnitude along it (honest sigmas; the default)
    ESTIMATE = "estimate"  # estimated from the observations alone (sigmas of many nominal magnitudes)


class SnoopingMode(StrEnum):
    """Which failing observations one re-adjustment of the data snooping rejects."""

    WORST = "worst"  # only the one with the largest |w| in the block (Baarda's strict one-at-a-time rule)
    LOCAL = "local"  # the largest |w| of each neighbourhood: no larger failing |w| shares its image or point


class CovarianceMethod(StrEnum):
    """How the covariance blocks are computed."""

    BANDED = "banded"  # Takahashi recursion on a banded factor (the frontal one from FRONTAL_MIN_IMAGES images on)
    DENSE = "dense"  # the whole inverse (small blocks, checks)
    SOLVES = "solves"  # one solve per column (checks)


class DanishMode(StrEnum):
    """Whether the iterative reweighting (Danish method) runs before the data snooping."""

    AUTO = "auto"  # when the first w-test fails more than danish_auto_fraction of the observations
    ON = "on"
    OFF = "off"


def _opt(default, help: str, **meta):
    """A field with its default and a one-line help text (unit included), shown by `filmtri options`."""
    return field(default=default, metadata={"help": help, **meta})


QC_GROUPS = ("image", "gnss", "imu", "gcp", "geodetic")  # observation groups that are snooped
VCE_GROUPS = ("image", "gnss", "imu", "gcp", "geodetic", "ap", "pos_prior")  # groups that can get a variance component


@dataclass(frozen=True, kw_only=True)
class AdjustmentOptions:
    """Every choice of the adjustment; units in the names, None means "take it from the block"."""

    angle_convention: AngleConvention | None = _opt(None, "angle convention of the adjusted orientations: "
                                                          "phi_omega_kappa or omega_phi_kappa; empty: the POS's "
                                                          "(frame.json)")
    additional_parameters: tuple[str, ...] = _opt((), "self-calibration additional parameters, any of bauer, ebner, "
                                                      "brown, radial (Brown's k1..k3 alone), interior (f, x0, y0)")
    ap_sigma_um: float = _opt(5.0, "a-priori sigma of every polynomial additional parameter (virtual observation 0 +- "
                                   "sigma), film um")
    interior_sigma_um: float = _opt(20.0, "a-priori sigma of the focal length and principal point corrections, film "
                                          "um")
    image_sigma_um: float | None = _opt(None, "sigma of every image coordinate (film um), overriding the "
                                              "observations' own; empty: theirs")
    control_plan: ControlPlan = _opt(ControlPlan.ALL, "which control candidates are GCPs (the others become check "
                                                      "points): all, corners4, diagonal2, centre1, none, "
                                                      "corners4_chains, xy4_chains")
    gcp_mode: GcpMode = _opt(GcpMode.WEIGHTED, "control points as weighted observations (their sigmas) or fixed "
                                               "(error-free): weighted or fixed")
    gcp_sigma_xy_m: float | None = _opt(None, "planimetric sigma of every control point (m), overriding gcps.csv; "
                                              "empty: the file's")
    gcp_sigma_z_m: float | None = _opt(None, "height sigma of every control point (m), overriding gcps.csv; empty: "
                                             "the file's")
    check_rays: CheckRays = _opt(CheckRays.INTERSECT, "image rays of check points: intersect (kept out, intersected "
                                                      "afterwards) or tie (used as tie points)")
    pos_mode: PosMode = _opt(PosMode.UNCALIBRATED, "how the POS enters: uncalibrated (lever arm, boresight, shifts "
                                                   "and drifts estimated), calibrated (corrected with the known "
                                                   "calibration file) or none")
    pos_calibration: PosCalibration | None = _opt(None, "the known POS calibration (pos_mode = \"calibrated\"; the "
                                                        "pipeline reads it from [adjustment] calibration)",
                                                  hidden=True)
    use_gnss: bool = _opt(True, "GNSS antenna positions enter as observations")
    use_imu: bool = _opt(True, "IMU attitudes enter as observations")
    gnss_sigma_m: float | None = _opt(None, "sigma of every GNSS coordinate (m), overriding pos.csv; empty: the "
                                            "file's")
    imu_sigma_rad: float | None = _opt(None, "sigma of every IMU angle (rad), overriding pos.csv; empty: the file's")
    lever_arm_m: tuple[float, float, float] = _opt((0.0, 0.0, 0.0), "known or approximate antenna offset from the "
                                                                    "projection centre in the camera frame (u, v, w), "
                                                                    "m")
    estimate_lever_arm: bool = _opt(False, "estimate the lever arm in the adjustment (seed eq. 3)")
    lever_arm_sigma_m: float | None = _opt(None, "with estimate_lever_arm: sigma (m) of a prior about lever_arm_m; "
                                                 "empty: free")
    boresight_rad: tuple[float, float, float] = _opt((0.0, 0.0, 0.0), "known or approximate boresight misalignment "
                                                                      "(phi, omega, kappa), rad")
    estimate_boresight: bool = _opt(True, "estimate the boresight misalignment in the adjustment (seed eq. 4)")
    boresight_sigma_rad: float | None = _opt(None, "with estimate_boresight: sigma (rad) of a prior about "
                                                   "boresight_rad; empty: free")
    gnss_shift: Grouping = _opt(Grouping.STRIP, "GNSS shift a_X, a_Y, a_Z (seed eq. 7): one per strip, one for the "
                                                "block, or none")
    gnss_shift_sigma_m: float | None = _opt(None, "sigma (m) of a prior 0 +- sigma on every GNSS shift; empty: free")
    gnss_drift: Grouping = _opt(Grouping.STRIP, "GNSS linear drift b_X, b_Y, b_Z (seed eq. 7): strip, block or none")
    gnss_drift_sigma_m_s: float | None = _opt(None, "sigma (m/s) of a prior 0 +- sigma on every GNSS drift; empty: "
                                                    "free")
    imu_shift: Grouping = _opt(Grouping.STRIP, "IMU attitude shift a_phi, a_omega, a_kappa (seed eq. 8): strip, block "
                                               "or none")
    imu_shift_sigma_rad: float | None = _opt(None, "sigma (rad) of a prior 0 +- sigma on every IMU shift; empty: free")
    imu_drift: Grouping = _opt(Grouping.STRIP, "IMU attitude drift b_phi, b_omega, b_kappa (seed eq. 8): strip, block "
                                               "or none")
    imu_drift_sigma_rad_s: float | None = _opt(None, "sigma (rad/s) of a prior 0 +- sigma on every IMU drift; empty: "
                                                     "free")
    min_ray_angle_deg: float = _opt(1.0, "tie points whose rays all meet at a smaller angle (seen only from nearly "
                                         "the same place: no depth) are left out (deg; 0 keeps them)")
    max_iterations: int = _opt(30, "Gauss-Newton iterations at most")
    tolerance_sigma: float = _opt(1e-2, "converged when every correction is below this many of its conditional sigma")
    on_rank_defect: OnRankDefect = _opt(OnRankDefect.DROP, "not-estimable combinations: drop (fixed and reported) or "
                                                           "raise (stop with an error)")
    # estimability of the global parameters (adjustment/estimability.py): every free global in units of its
    # nominal magnitude (its a-priori sigma when it has one, else nominal_*), a combination is not estimable
    # when the observations determine it with a sigma above null_sigma_ratio nominal magnitudes, weak above
    # weak_sigma_ratio
    weak_parameters: WeakParameters = _opt(WeakParameters.PRIOR, "weakly determined combinations of global "
                                                                 "parameters: prior (held by one nominal magnitude, "
                                                                 "honest sigmas), fix or estimate")
    weak_sigma_ratio: float = _opt(1.0, "a combination is weak when the data determine it with a sigma above this "
                                        "many nominal magnitudes")
    null_sigma_ratio: float = _opt(1e3, "a combination is not estimable above this many nominal magnitudes")
    nominal_gnss_shift_m: float = _opt(0.5, "typical size of a GNSS shift, for the estimability classes (m)")
    nominal_gnss_drift_m_s: float = _opt(0.001, "typical size of a GNSS drift (m/s; 0.001 = 6 cm per minute)")
    nominal_imu_shift_rad: float = _opt(1.75e-4, "typical size of an IMU attitude shift (rad; 1.75e-4 = 0.01 deg)")
    nominal_imu_drift_rad_s: float = _opt(1.75e-6, "typical size of an IMU attitude drift (rad/s; 1.75e-6 = 0.006 deg "
                                                   "per minute)")
    nominal_boresight_rad: float = _opt(8.7e-3, "typical size of a boresight misalignment (rad; 8.7e-3 = 0.5 deg)")
    nominal_lever_arm_m: float | None = _opt(None, "typical error of the approximate lever arm (m); empty: 0.1 m for "
                                                   "a measured lever_arm_m, 3 m when none is given")
    covariance: bool = _opt(True, "compute the covariance blocks: sigmas of orientations, points and check points")
    posterior_scaling: bool = _opt(True, "sigmas scaled by the a-posteriori sigma0 (seed eq. 9); false: a-priori")
    covariance_method: CovarianceMethod = _opt(CovarianceMethod.BANDED, "covariance blocks by the Takahashi "
                                                                         "recursion (on a band; from 1,000 images "
                                                                         "on the nested-dissection fronts), dense "
                                                                         "inverse or solves (for checks)")
    blas_threads: int | None = _opt(1, "OpenBLAS threads while adjusting; empty: unchanged (speed only: results are "
                                       "the same)", affects_results=False)
    # quality control (adjustment/quality.py: adjust_with_quality; the pipeline's adjustment stage runs it)
    snooping: bool = _opt(True, "Baarda data snooping (w-test) of the snooping_groups, rejecting and re-adjusting")
    snooping_alpha: float = _opt(0.001, "significance level of each two-sided w-test (0.001: critical |w| = 3.29)")
    snooping_mode: SnoopingMode = _opt(SnoopingMode.LOCAL, "rejections per re-adjustment: worst (the largest |w| of "
                                                           "the block) or local (the largest of each neighbourhood of "
                                                           "images and points)")
    snooping_groups: tuple[str, ...] = _opt(QC_GROUPS, "observation groups that are snooped, any of image, gnss, imu, "
                                                       "gcp, geodetic")
    snooping_max_correlation: float = _opt(0.95, "two observations whose w-tests correlate above this cannot be told "
                                                 "apart and are rejected together")
    max_rejection_rounds: int = _opt(60, "re-adjustments of the data snooping at most (the report says when it "
                                         "stopped there)")
    danish: DanishMode = _opt(DanishMode.AUTO, "iterative reweighting (Danish method) before the snooping: auto, on "
                                               "or off")
    danish_auto_fraction: float = _opt(0.005, "auto runs the reweighting when more observations than this fraction "
                                              "fail the first w-test ...")
    danish_auto_min: int = _opt(10, "... and more than this many")
    danish_c: float = _opt(3.0, "|w| up to which an observation keeps its weight; above, weight * exp(1 - (|w| / "
                                "c)^2)")
    danish_max_iterations: int = _opt(10, "reweighting iterations at most")
    danish_groups: tuple[str, ...] = _opt(("image", "gnss"), "reweighted groups, any of image, gnss (GCPs and IMU are "
                                                             "left to the snooping; the GNSS too when no ground "
                                                             "control holds the datum)")
    vce: bool = _opt(True, "variance component estimation (Foerstner, iterated): the estimated sigmas become the "
                           "weights")
    vce_groups: tuple[str, ...] = _opt(QC_GROUPS, "groups that get a variance component, any of image, gnss, imu, "
                                                  "gcp, geodetic, ap, pos_prior")
    vce_per_strip: bool = _opt(False, "one component per strip for the image points, GNSS and IMU")
    vce_image_by_sigma: bool = _opt(False, "one image component per a-priori sigma class (e.g. manual and automatic "
                                           "measurements)")
    vce_image_control: bool = _opt(True, "the image rays of control points form a component of their own, apart from "
                                         "the tie points")
    vce_min_redundancy: float = _opt(30.0, "a group with less redundancy keeps its a-priori sigma (reported)")
    vce_tolerance: float = _opt(0.01, "VCE converged when every variance factor is within 1 +- this")
    vce_max_iterations: int = _opt(20, "VCE iterations at most")
    reliability_power: float = _opt(0.80, "power beta0 of the w-test for the minimal detectable blunder (MDB)")
    ap_alpha: float = _opt(0.05, "significance level of the additional parameters' t-test (|value| / sigma)")
    ap_max_correlation: float = _opt(0.9, "|correlation| between estimated parameters above this is reported")
    drop_aps: bool = _opt(False, "fix non-significant or over-correlated additional parameters (one per "
                                 "re-adjustment) and re-adjust")

    def __post_init__(self):
        for name, enum in (("angle_convention", AngleConvention), ("control_plan", ControlPlan),
                           ("gcp_mode", GcpMode), ("check_rays", CheckRays), ("pos_mode", PosMode),
                           ("gnss_shift", Grouping), ("gnss_drift", Grouping), ("imu_shift", Grouping),
                           ("imu_drift", Grouping), ("on_rank_defect", OnRankDefect), ("weak_parameters", WeakParameters),
                           ("snooping_mode", SnoopingMode), ("danish", DanishMode),
                           ("covariance_method", CovarianceMethod)):
            v = getattr(self, name)
            if v is None and name == "angle_convention":
                continue
            try:
                object.__setattr__(self, name, enum(v))
            except ValueError:
                raise AdjustmentInputError(f"AdjustmentOptions.{name}={v!r} is not one of "
                                           f"{[e.value for e in enum]}") from None
        aps = tuple(self.additional_parameters)
        bad = [a for a in aps if a not in AP_MODELS]
        if bad:
            raise AdjustmentInputError(f"AdjustmentOptions.additional_parameters has unknown model(s) {bad}; "
                                       f"choose from {list(AP_MODELS)}")
        if len(set(aps)) != len(aps):
            raise AdjustmentInputError(f"AdjustmentOptions.additional_parameters lists a model twice: {aps}")
        if "brown" in aps and "radial" in aps:
            raise AdjustmentInputError("AdjustmentOptions.additional_parameters: 'radial' is the radial part of "
                                       "'brown'; give one of them")
        object.__setattr__(self, "additional_parameters", aps)
        for name in ("ap_sigma_um", "interior_sigma_um", "tolerance_sigma", "weak_sigma_ratio", "null_sigma_ratio",
                     "nominal_gnss_shift_m", "nominal_gnss_drift_m_s", "nominal_imu_shift_rad",
                     "nominal_imu_drift_rad_s", "nominal_boresight_rad", "nominal_lever_arm_m"):
            if getattr(self, name) is None and name == "nominal_lever_arm_m":
                continue
            if not getattr(self, name) > 0:
                raise AdjustmentInputError(f"AdjustmentOptions.{name} must be positive, got {getattr(self, name)}")
        for f in fields(self):
            if f.name.endswith(("_sigma_m", "_sigma_rad", "_sigma_m_s", "_sigma_rad_s", "_sigma_um",
                                "sigma_xy_m", "sigma_z_m")):
                v = getattr(self, f.name)
                if v is not None and not v > 0:
                    raise AdjustmentInputError(f"AdjustmentOptions.{f.name} must be positive or None, got {v}")
        for name in ("lever_arm_m", "boresight_rad"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 3:
                raise AdjustmentInputError(f"AdjustmentOptions.{name} needs 3 values, got {v}")
            object.__setattr__(self, name, v)
        if not self.null_sigma_ratio > self.weak_sigma_ratio:
            raise AdjustmentInputError(f"AdjustmentOptions.null_sigma_ratio ({self.null_sigma_ratio:g}) must exceed "
                                       f"weak_sigma_ratio ({self.weak_sigma_ratio:g})")
        if self.pos_mode == PosMode.CALIBRATED and self.pos_calibration is None:
            raise AdjustmentInputError("pos_mode='calibrated' needs pos_calibration=PosCalibration(...) with the "
                                       "known lever arm, boresight, shifts and drifts; or use 'uncalibrated'")
        if self.blas_threads is not None and int(self.blas_threads) < 1:
            raise AdjustmentInputError(f"AdjustmentOptions.blas_threads must be >= 1 or None, got "
                                       f"{self.blas_threads}")
        if self.max_iterations < 1:
            raise AdjustmentInputError(f"AdjustmentOptions.max_iterations must be >= 1, got {self.max_iterations}")
        for name, known in (("snooping_groups", QC_GROUPS), ("danish_groups", QC_GROUPS), ("vce_groups", VCE_GROUPS)):
            v = tuple(getattr(self, name))
            bad = [g for g in v if g not in known]
            if bad:
                raise AdjustmentInputError(f"AdjustmentOptions.{name} has unknown group(s) {bad}; choose from "
                                           f"{list(known)}")
            object.__setattr__(self, name, v)
        for name in ("snooping_alpha", "ap_alpha"):
            if not 0 < getattr(self, name) < 0.5:
                raise AdjustmentInputError(f"AdjustmentOptions.{name} must lie in (0, 0.5), got "
                                           f"{getattr(self, name)}")
        if not 0.5 <= self.reliability_power < 1:
            raise AdjustmentInputError(f"AdjustmentOptions.reliability_power must lie in [0.5, 1), got "
                                       f"{self.reliability_power}")
        if not 0 < self.snooping_max_correlation <= 1:
            raise AdjustmentInputError(f"AdjustmentOptions.snooping_max_correlation must lie in (0, 1], got "
                                       f"{self.snooping_max_correlation}")
        if not 0 < self.ap_max_correlation <= 1:
            raise AdjustmentInputError(f"AdjustmentOptions.ap_max_correlation must lie in (0, 1], got "
                                       f"{self.ap_max_correlation}")
        for name in ("danish_c", "vce_tolerance", "danish_auto_fraction"):
            if getattr(self, name) is None and name == "nominal_lever_arm_m":
                continue
            if not getattr(self, name) > 0:
                raise AdjustmentInputError(f"AdjustmentOptions.{name} must be positive, got {getattr(self, name)}")
        for name in ("max_rejection_rounds", "danish_max_iterations", "vce_max_iterations", "danish_auto_min"):
            if getattr(self, name) < 1:
                raise AdjustmentInputError(f"AdjustmentOptions.{name} must be >= 1, got {getattr(self, name)}")
        if self.vce_min_redundancy < 0:
            raise AdjustmentInputError(f"AdjustmentOptions.vce_min_redundancy must be >= 0, got "
                                       f"{self.vce_min_redundancy}")
