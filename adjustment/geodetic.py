"""Geodetic observations between object points (WuCAPS function 5): slope distances, horizontal distances
and height differences measured on the ground (total station, tape, levelling), each with its sigma.

Models, with A the start point and B the end point of an observation, in the local Cartesian object frame
of the adjustment (metres; adjustment.frames.LocalFrame, a topocentric ENU tangent frame):

* slope distance      s  = |X_B - X_A|
* horizontal distance sh = |(X_B - X_A) - ((X_B - X_A) . u) u|, u the ellipsoid normal (the plumb line, the
  deflection of the vertical neglected) at the midpoint: the distance reduced to the horizon of the station
* height difference   dh = h(X_B) - h(X_A), h the ellipsoidal height; levelled (orthometric) differences equal
  it where the geoid is parallel to the ellipsoid over the distance (a few mm per km at most in the lowlands)

With a LocalFrame the normal and the heights follow the earth curvature (about 7.8 cm of height over 1 km
from the frame origin); without one (a simulated block) u is the Z axis and h = Z. The Jacobians hold the
derivative of the normal as zero (its change over a distance of a few km is below 1e-3 rad and only turns
the reduction, whose effect on a horizontal distance is second order).

Pure maths: arrays and dataclasses in and out.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import AdjustmentInputError
from .frames import LocalFrame, rotation_enu_from_ecef

KINDS = ("slope_distance", "horizontal_distance", "height_difference")


@dataclass(kw_only=True)
class GeodeticObservations:
    """One row per measurement between two points of the block (indices into Block.point_ids)."""

    kind: np.ndarray  # (n,) str, one of KINDS
    point_a: np.ndarray  # (n,) int, start (station) point
    point_b: np.ndarray  # (n,) int, end (target) point
    value_m: np.ndarray  # (n,) measured value, m (height difference: h_b - h_a)
    sigma_m: np.ndarray  # (n,) a-priori standard deviation, m
    labels: list[str] = field(default_factory=list)  # (n,) how the report names each row ("" for a default)

    def __len__(self) -> int:
        return int(np.asarray(self.kind).shape[0])

    def label(self, i: int, point_ids: list[str]) -> str:
        """'<kind> A-B' unless a label was given."""
        if self.labels and self.labels[i]:
            return self.labels[i]
        return f"{self.kind[i]} {point_ids[int(self.point_a[i])]}-{point_ids[int(self.point_b[i])]}"


def check_geodetic(geo: GeodeticObservations, n_points: int) -> None:
    """Shape and value checks (ValueError naming the first bad row)."""
    n = len(geo)
    for name in ("point_a", "point_b", "value_m", "sigma_m"):
        a = np.asarray(getattr(geo, name))
        if a.shape != (n,):
            raise AdjustmentInputError(f"GeodeticObservations.{name} must have shape ({n},), got {a.shape}")
    kinds = np.asarray(geo.kind, dtype=object)
    bad = np.flatnonzero(~np.isin(kinds, KINDS))
    if bad.size:
        raise AdjustmentInputError(f"geodetic observation {bad[0]}: unknown kind {kinds[bad[0]]!r}; use one of {KINDS}")
    a, b = np.asarray(geo.point_a, int), np.asarray(geo.point_b, int)
    bad = np.flatnonzero((a < 0) | (a >= n_points) | (b < 0) | (b >= n_points) | (a == b))
    if bad.size:
        raise AdjustmentInputError(f"geodetic observation {bad[0]}: points {a[bad[0]]}, {b[bad[0]]} must be two different "
                         f"points of the block")
    v, s = np.asarray(geo.value_m, float), np.asarray(geo.sigma_m, float)
    bad = np.flatnonzero(~np.isfinite(v) | ~np.isfinite(s) | (s <= 0))
    if bad.size:
        raise AdjustmentInputError(f"geodetic observation {bad[0]}: value {v[bad[0]]!r} m and sigma {s[bad[0]]!r} m must be "
                         f"finite, the sigma positive")
    dist = np.isin(kinds, KINDS[:2])
    bad = np.flatnonzero(dist & (v <= 0))
    if bad.size:
        raise AdjustmentInputError(f"geodetic observation {bad[0]}: a distance must be positive, got {v[bad[0]]!r} m")


def _up_and_height(X: np.ndarray, frame: LocalFrame | None) -> tuple[np.ndarray, np.ndarray]:
    """Unit ellipsoid normal (n, 3) in local coordinates and ellipsoidal height (n,) of local points (n, 3)."""
    if frame is None:
        return np.broadcast_to(np.array([0.0, 0.0, 1.0]), X.shape).copy(), X[:, 2].copy()
    lat, lon, h = frame.geodetic_from_local(X)
    up_ecef = rotation_enu_from_ecef(lat, lon)[:, 2, :]  # (n, 3) the normal in ECEF
    up_local = up_ecef @ rotation_enu_from_ecef(frame.lat0_rad, frame.lon0_rad).T
    return up_local, np.asarray(h, float)


def geodetic_model(kind: np.ndarray, XA: np.ndarray, XB: np.ndarray, frame: LocalFrame | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Computed values (n,) and Jacobians d/dX_A, d/dX_B (n, 3) of the observations of ``kind`` (n,)."""
    kind = np.asarray(kind, dtype=object)
    XA, XB = np.asarray(XA, float).reshape(-1, 3), np.asarray(XB, float).reshape(-1, 3)
    n = kind.size
    pred, ja, jb = np.zeros(n), np.zeros((n, 3)), np.zeros((n, 3))
    d = XB - XA
    s = kind == "slope_distance"
    if s.any():
        r = np.linalg.norm(d[s], axis=1)
        pred[s] = r
        jb[s] = d[s] / r[:, None]
        ja[s] = -jb[s]
    hz = kind == "horizontal_distance"
    if hz.any():
        u, _ = _up_and_height(0.5 * (XA[hz] + XB[hz]), frame)
        dh = d[hz] - np.sum(d[hz] * u, axis=1)[:, None] * u
        r = np.linalg.norm(dh, axis=1)
        pred[hz] = r
        jb[hz] = dh / r[:, None]
        ja[hz] = -jb[hz]
    dz = kind == "height_difference"
    if dz.any():
        ua, ha = _up_and_height(XA[dz], frame)
        ub, hb = _up_and_height(XB[dz], frame)
        pred[dz] = hb - ha
        jb[dz] = ub
        ja[dz] = -ua
    return pred, ja, jb
