"""Flight strips from exposure times, positions and headings; reference times t0 of the seed's drift
models (eqs. 7-8: ``dX = a + (t - t0) b`` per strip, t0 the exposure time of the strip's first image).

Headings and courses are azimuths in rad, clockwise from the y axis of the position frame (grid or local
north), so that east is +pi/2. Pure maths; no file I/O.
"""

from __future__ import annotations

import numpy as np

from .errors import AdjustmentError


class StripError(AdjustmentError):
    """Exposure times, positions or headings from which strips cannot be formed."""


def _wrap(a):
    """Angles wrapped into (-pi, pi]."""
    return np.angle(np.exp(1j * np.asarray(a, float)))


def detect_strips(time_s, xy_m, heading_rad=None, max_gap_s: float | None = None, max_turn_deg: float = 20.0,
                  gap_factor: float = 3.0, source: str = "POS") -> tuple[np.ndarray, dict]:
    """Strip number (1, 2, ...) per exposure from time gaps and heading changes, and a report dict.

    ``time_s`` (n,) exposure times in s (None: the given order is the flight order and only headings
    split strips); ``xy_m`` (n, 2) positions in a metric frame (projected or local); ``heading_rad`` (n,)
    IMU headings, or None to use the course between consecutive exposures. A new strip starts after a
    time gap above ``max_gap_s`` (default: ``gap_factor`` times the median interval) or where the course
    turns by more than ``max_turn_deg`` from the strip's mean course. Strips are numbered in time order.
    """
    xy = np.asarray(xy_m, float)
    if xy.ndim != 2 or xy.shape[1] < 2:
        raise StripError(f"{source}: positions must be an (n, 2) array of x, y in metres, got shape {xy.shape}")
    xy = xy[:, :2]
    n = xy.shape[0]
    if n == 0:
        raise StripError(f"{source}: no exposures")
    if not np.all(np.isfinite(xy)):
        raise StripError(f"{source}: positions contain empty or non-numeric values")
    if time_s is None:
        t = None
        order = np.arange(n)
    else:
        t = np.asarray(time_s, float).ravel()
        if t.shape[0] != n:
            raise StripError(f"{source}: {t.shape[0]} exposure times for {n} positions")
        if not np.all(np.isfinite(t)):
            raise StripError(f"{source}: exposure times contain empty or non-numeric values")
        order = np.argsort(t, kind="stable")
        dup = np.flatnonzero(np.diff(t[order]) <= 0.0)
        if dup.size:
            i, j = order[dup[0]], order[dup[0] + 1]
            raise StripError(f"{source}: exposures {i} and {j} have the same time {t[i]:.3f} s; exposure times "
                             f"must be distinct (wrong time column, or a duplicated row?)")
    if heading_rad is not None:
        h = np.asarray(heading_rad, float).ravel()
        if h.shape[0] != n or not np.all(np.isfinite(h)):
            raise StripError(f"{source}: headings must be {n} finite values in rad")
        if np.abs(h).max() > 2.0 * np.pi + 1e-9:
            raise StripError(f"{source}: heading up to {np.abs(h).max():g} exceeds 2 pi: give headings in rad")
    else:
        h = None
    if max_turn_deg <= 0 or (max_gap_s is not None and max_gap_s <= 0):
        raise StripError("max_turn_deg and max_gap_s must be positive")

    strip_sorted = np.ones(n, int)
    breaks: list[dict] = []
    gap_limit = None
    if n >= 2 and t is not None:
        dt = np.diff(t[order])
        gap_limit = float(max_gap_s) if max_gap_s is not None else gap_factor * float(np.median(dt))
    turn_limit = np.radians(max_turn_deg)
    xs = xy[order]
    # course of the segment from exposure k to k + 1 (in flight order)
    d = np.diff(xs, axis=0)
    seg_len = np.hypot(d[:, 0], d[:, 1])
    course = np.arctan2(d[:, 0], d[:, 1])
    hs = None if h is None else h[order]
    current = 1
    ref_sum = 0j  # sum of unit vectors of the strip's directions so far (circular mean)
    for k in range(n - 1):
        reason = None
        if gap_limit is not None:
            gap = float(t[order[k + 1]] - t[order[k]])
            if gap > gap_limit:
                reason = f"time gap {gap:.1f} s > {gap_limit:.1f} s"
        if reason is None:
            if hs is not None:
                direction = hs[k + 1]
                have = True
            else:
                direction = course[k]
                have = seg_len[k] > 0.0
            if have:
                if ref_sum == 0j:
                    if hs is not None:
                        ref_sum = np.exp(1j * hs[k])
                if ref_sum != 0j:
                    turn = abs(float(_wrap(direction - np.angle(ref_sum))))
                    if turn > turn_limit:
                        reason = f"turn {np.degrees(turn):.1f} deg > {max_turn_deg:g} deg"
                if reason is None:
                    ref_sum += np.exp(1j * direction)
        if reason is not None:
            current += 1
            ref_sum = 0j
            breaks.append({"after": int(order[k]), "before": int(order[k + 1]), "reason": reason})
        strip_sorted[k + 1] = current
    strip = np.empty(n, int)
    strip[order] = strip_sorted

    strips = []
    for s in range(1, current + 1):
        idx = order[strip_sorted == s]
        entry = {"strip": s, "n_images": int(idx.size), "first": int(idx[0]), "last": int(idx[-1])}
        if idx.size >= 2:
            dd = xy[idx[-1]] - xy[idx[0]]
            entry["course_deg"] = float(np.degrees(np.mod(np.arctan2(dd[0], dd[1]), 2 * np.pi)))
            entry["length_m"] = float(np.hypot(dd[0], dd[1]))
        if t is not None:
            entry["t0_s"] = float(t[idx[0]])
            entry["duration_s"] = float(t[idx[-1]] - t[idx[0]])
        strips.append(entry)
    report = {
        "n_images": n,
        "n_strips": current,
        "max_gap_s": gap_limit,
        "max_turn_deg": float(max_turn_deg),
        "heading_source": "given headings" if h is not None else "course between consecutive exposures",
        "breaks": breaks,
        "strips": strips,
        "single_image_strips": [e["strip"] for e in strips if e["n_images"] == 1],
    }
    return strip, report


def strip_reference_times(strip, time_s) -> np.ndarray:
    """Reference time t0 (s) per exposure: the time of the first exposure of its strip (seed eqs. 7-8)."""
    s = np.asarray(strip).ravel()
    t = np.asarray(time_s, float).ravel()
    if s.shape != t.shape:
        raise StripError(f"strip numbers ({s.shape[0]}) and exposure times ({t.shape[0]}) differ in length")
    if not np.all(np.isfinite(t)):
        raise StripError("exposure times contain empty or non-numeric values")
    t0 = np.empty_like(t)
    for value in np.unique(s):
        m = s == value
        t0[m] = t[m].min()
    return t0
