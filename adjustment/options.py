"""Options of the POS-supported self-calibrating bundle block adjustment (one frozen dataclass)."""

from __future__ import annotations

from dataclasses import dataclass, fields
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


class DanishMode(StrEnum):
    """Whether the iterative reweighting (Danish method) runs before the data snooping."""

    AUTO = "auto"  # when the first w-test fails more than danish_auto_fraction of the observations
    ON = "on"
    OFF = "off"


QC_GROUPS = ("image", "gnss", "imu", "gcp", "geodetic")  # observation groups that are snooped
VCE_GROUPS = ("image", "gnss", "imu", "gcp", "geodetic", "ap", "pos_prior")  # groups that can get a variance component


@dataclass(frozen=True, kw_only=True)
class AdjustmentOptions:
    """Every choice of the adjustment; units in the names, None means "take it from the block"."""

    angle_convention: AngleConvention | None = None  # EO angles; None: the block's convention
    additional_parameters: tuple[str, ...] = ()  # any of "bauer", "ebner", "brown", "interior"
    ap_sigma_um: float = 5.0  # a-priori sigma of every polynomial AP (virtual observation 0 +- sigma), um
    interior_sigma_um: float = 20.0  # a-priori sigma of the f, x0, y0 corrections, um
    image_sigma_um: float | None = None  # overrides the block's per-observation sigmas
    control_plan: ControlPlan = ControlPlan.ALL
    gcp_mode: GcpMode = GcpMode.WEIGHTED
    gcp_sigma_xy_m: float | None = None  # overrides the ground points' sigmas
    gcp_sigma_z_m: float | None = None
    check_rays: CheckRays = CheckRays.INTERSECT
    pos_mode: PosMode = PosMode.UNCALIBRATED
    pos_calibration: PosCalibration | None = None  # required for pos_mode="calibrated"
    use_gnss: bool = True
    use_imu: bool = True
    gnss_sigma_m: float | None = None  # overrides the POS sigmas
    imu_sigma_rad: float | None = None
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # known (or approximate) antenna offset (u, v, w)
    estimate_lever_arm: bool = False
    lever_arm_sigma_m: float | None = None  # None: free when estimated; else weighted about lever_arm_m
    boresight_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)  # known (or approximate) boresight
    estimate_boresight: bool = True
    boresight_sigma_rad: float | None = None
    gnss_shift: Grouping = Grouping.STRIP  # seed eq. 7 a_X, a_Y, a_Z per strip / block / none
    gnss_shift_sigma_m: float | None = None  # None: free; else a weighted virtual observation 0 +- sigma
    gnss_drift: Grouping = Grouping.STRIP  # seed eq. 7 b_X, b_Y, b_Z
    gnss_drift_sigma_m_s: float | None = None
    imu_shift: Grouping = Grouping.STRIP  # seed eq. 8 a_phi, a_omega, a_kappa
    imu_shift_sigma_rad: float | None = None
    imu_drift: Grouping = Grouping.STRIP  # seed eq. 8 b_phi, b_omega, b_kappa
    imu_drift_sigma_rad_s: float | None = None
    max_iterations: int = 30
    tolerance_sigma: float = 1e-2  # converged when every correction < this many of its conditional sigma
    on_rank_defect: OnRankDefect = OnRankDefect.DROP  # not-estimable combinations: fixed ("drop") or an error
    # estimability of the global parameters (adjustment/estimability.py): every free global in units of its
    # nominal magnitude (its a-priori sigma when it has one, else nominal_*), a combination is not estimable
    # when the observations determine it with a sigma above null_sigma_ratio nominal magnitudes, weak above
    # weak_sigma_ratio
    weak_parameters: WeakParameters = WeakParameters.PRIOR
    weak_sigma_ratio: float = 1.0
    null_sigma_ratio: float = 1e3
    nominal_gnss_shift_m: float = 0.5  # size a GNSS shift a_X, a_Y, a_Z typically has (seed eq. 7), m
    nominal_gnss_drift_m_s: float = 0.001  # a GNSS drift b_X, b_Y, b_Z (6 cm per minute), m/s
    nominal_imu_shift_rad: float = 1.75e-4  # an IMU attitude shift (0.01 deg, seed eq. 8), rad
    nominal_imu_drift_rad_s: float = 1.75e-6  # an IMU attitude drift (0.006 deg per minute), rad/s
    nominal_boresight_rad: float = 8.7e-3  # a boresight misalignment (0.5 deg), rad
    # the error of the approximate lever arm, m; None: 0.1 m for a measured lever_arm_m, 3 m when none is given
    # (0, 0, 0: an antenna offset of up to metres)
    nominal_lever_arm_m: float | None = None
    covariance: bool = True  # compute Qxx blocks, point and check-point accuracies
    posterior_scaling: bool = True  # sigmas = sigma0 * sqrt(Qxx) (seed eq. 9); False: a-priori
    covariance_method: str = "banded"  # Qxx blocks: "banded" (Takahashi), "dense" or "solves" (for checks)
    blas_threads: int | None = 1  # OpenBLAS threads while adjusting (adjustment/threads.py); None: unchanged
    # quality control (adjustment/quality.py: adjust_with_quality; the pipeline's adjustment stage runs it)
    snooping: bool = True  # Baarda data snooping (w-test) of the snooping_groups, rejecting and re-adjusting
    snooping_alpha: float = 0.001  # significance level of each (two-sided) w-test: critical |w| = 3.29
    snooping_mode: SnoopingMode = SnoopingMode.LOCAL  # "worst": one rejection per re-adjustment; "local": the
    #   worst of each neighbourhood (observations sharing no image or point cannot mask each other)
    # any of image, gnss, imu, gcp, geodetic (fiducials: inner_orientation)
    snooping_groups: tuple[str, ...] = QC_GROUPS
    snooping_max_correlation: float = 0.95  # two rays of one point whose w-tests correlate above this cannot be
    #   told apart (e.g. the x of a 3-ray point in one strip): the worst is rejected together with the other
    max_rejection_rounds: int = 60  # re-adjustments of the snooping at most (then the report says so)
    danish: DanishMode = DanishMode.AUTO  # iterative reweighting of many blunders before the snooping
    danish_auto_fraction: float = 0.005  # "auto" runs it when more observations than this fraction fail ...
    danish_auto_min: int = 10  # ... and more than this many
    danish_c: float = 3.0  # |w| up to which the weight is kept; above, weight * exp(1 - (|w| / c)^2)
    danish_max_iterations: int = 10  # reweighting iterations at most
    danish_groups: tuple[str, ...] = ("image", "gnss")  # reweighted groups (seed: image points, GNSS stations);
    #   GCPs and IMU are left to the snooping: few and datum-defining, reweighting them all at once is unsafe
    vce: bool = True  # variance component estimation (Foerstner, iterated): the estimated sigmas become weights
    # any of image, gnss, imu, gcp, geodetic, ap (AP/interior priors), pos_prior
    vce_groups: tuple[str, ...] = QC_GROUPS
    vce_per_strip: bool = False  # one component per strip for the image points, GNSS and IMU
    vce_image_by_sigma: bool = False  # one image component per a-priori sigma class (e.g. manual vs automatic)
    vce_image_control: bool = True  # the image rays of control points (measured by hand) form one component of
    #   their own, apart from the tie points (matched; split per strip only these): a few dozen manual rays
    #   would else take the tie points' factor. (Check points adjusted as ties stay with the tie points: on
    #   DBAT's SXB block their marks would inflate the component and hide the marks' blunders.)
    vce_min_redundancy: float = 30.0  # a group with less redundancy keeps its a-priori sigma (reported)
    vce_tolerance: float = 0.01  # converged when every estimated variance factor is within 1 +- this
    vce_max_iterations: int = 20  # VCE iterations at most
    reliability_power: float = 0.80  # power beta0 of the w-test for the minimal detectable blunder
    ap_alpha: float = 0.05  # significance level of the AP t-test (|value| / sigma)
    ap_max_correlation: float = 0.9  # |correlation| above this between estimated parameters is reported
    drop_aps: bool = False  # fix non-significant / over-correlated APs (one per re-adjustment) and re-adjust

    def __post_init__(self):
        for name, enum in (("angle_convention", AngleConvention), ("control_plan", ControlPlan),
                           ("gcp_mode", GcpMode), ("check_rays", CheckRays), ("pos_mode", PosMode),
                           ("gnss_shift", Grouping), ("gnss_drift", Grouping), ("imu_shift", Grouping),
                           ("imu_drift", Grouping), ("on_rank_defect", OnRankDefect), ("weak_parameters", WeakParameters),
                           ("snooping_mode", SnoopingMode), ("danish", DanishMode)):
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
        if self.covariance_method not in ("banded", "dense", "solves"):
            raise AdjustmentInputError(f"AdjustmentOptions.covariance_method={self.covariance_method!r} is not "
                                       f"one of ['banded', 'dense', 'solves']")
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
