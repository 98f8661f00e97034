"""The global parameters of the adjustment (interior, APs, lever arm, boresight, GNSS/IMU shift and drift):
names, units, values, a-priori sigmas and which are free or fixed."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .additional import INTERIOR_NAMES, APSet
from .posmodel import PosGroups


@dataclass
class GlobalLayout:
    """All potential global parameters; only the ``free`` ones are unknowns of the adjustment."""

    names: list[str] = field(default_factory=list)
    kinds: list[str] = field(default_factory=list)  # interior, ap, lever_arm, boresight, gnss_shift, ...
    groups: list[str] = field(default_factory=list)  # "" or the POS group label ("strip 3", "block")
    value: np.ndarray = field(default_factory=lambda: np.zeros(0))
    prior_value: np.ndarray = field(default_factory=lambda: np.zeros(0))
    prior_sigma: np.ndarray = field(default_factory=lambda: np.zeros(0))  # inf: no prior (free)
    free: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    status: list[str] = field(default_factory=list)  # estimated / known / dropped / insignificant / correlated
    interior_idx: np.ndarray | None = None  # (3,)
    ap_idx: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    lever_idx: np.ndarray | None = None
    bore_idx: np.ndarray | None = None
    gnss_shift_idx: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), int))
    gnss_drift_idx: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), int))
    imu_shift_idx: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), int))
    imu_drift_idx: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), int))

    def _add(self, names, kind, group, value, sigma, free) -> np.ndarray:
        start = len(self.names)
        k = len(names)
        self.names += list(names)
        self.kinds += [kind] * k
        self.groups += [group] * k
        self.value = np.concatenate([self.value, np.broadcast_to(np.asarray(value, float), (k,))])
        self.prior_value = np.concatenate([self.prior_value, np.broadcast_to(np.asarray(value, float), (k,))])
        s = np.inf if sigma is None else float(sigma)
        self.prior_sigma = np.concatenate([self.prior_sigma, np.full(k, s)])
        self.free = np.concatenate([self.free, np.full(k, bool(free))])
        self.status += ["estimated" if free else "known"] * k
        return np.arange(start, start + k)

    def __len__(self) -> int:
        return len(self.names)

    @property
    def n_free(self) -> int:
        """Number of free (estimated) globals."""
        return int(self.free.sum())

    def free_position(self) -> np.ndarray:
        """Column of every parameter among the free ones (-1 when not free)."""
        pos = -np.ones(len(self.names), int)
        pos[self.free] = np.arange(self.n_free)
        return pos

    def fix(self, idx, status: str) -> None:
        """Fix parameters at their current value with a status ("dropped", "insignificant", ...)."""
        for i in np.atleast_1d(idx):
            self.free[i] = False
            self.status[i] = status


def build_layout(aps: APSet, interior: bool, interior_sigma_um: float, ap_sigma_um: float,
                 lever_arm_m, estimate_lever: bool, lever_sigma, boresight_rad, estimate_bore: bool,
                 bore_sigma, gnss_groups: tuple[PosGroups, PosGroups] | None,
                 imu_groups: tuple[PosGroups, PosGroups] | None, pos_sigmas: dict) -> GlobalLayout:
    """The global parameters for the selected AP models and POS compensation (seed eqs. 3-8)."""
    L = GlobalLayout()
    if interior:
        L.interior_idx = L._add(INTERIOR_NAMES, "interior", "", 0.0, interior_sigma_um, True)
    if len(aps):
        L.ap_idx = L._add(aps.names, "ap", "", 0.0, ap_sigma_um, True)
    if gnss_groups is not None:
        L.lever_idx = np.concatenate([L._add([f"lever_arm_{c}_m"], "lever_arm", "", lever_arm_m[i], lever_sigma,
                                             estimate_lever) for i, c in enumerate("uvw")])
    if imu_groups is not None:
        L.bore_idx = np.concatenate([L._add([f"boresight_{c}_rad"], "boresight", "", boresight_rad[i], bore_sigma,
                                            estimate_bore) for i, c in enumerate(("phi", "omega", "kappa"))])
    for kind, groups, comps, unit in (("gnss_shift", gnss_groups and gnss_groups[0], "xyz", "m"),
                                      ("gnss_drift", gnss_groups and gnss_groups[1], "xyz", "m_s"),
                                      ("imu_shift", imu_groups and imu_groups[0], ("phi", "omega", "kappa"), "rad"),
                                      ("imu_drift", imu_groups and imu_groups[1], ("phi", "omega", "kappa"),
                                       "rad_s")):
        if groups is None or groups.n == 0:
            continue
        idx = np.zeros((groups.n, 3), int)
        for g, label in enumerate(groups.labels):
            idx[g] = L._add([f"{kind}_{c}_{unit}[{label}]" for c in comps], kind, label, 0.0, pos_sigmas[kind],
                            True)
        setattr(L, f"{kind}_idx", idx)
    return L
