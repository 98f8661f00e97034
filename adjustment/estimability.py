"""Estimability of the global parameters of the adjustment: which combinations of the POS shifts and drifts
(seed eqs. 7-8), the boresight and lever arm (eqs. 3-5), the interior corrections and the additional
parameters the observations determine, which only weakly, which not at all, and the minimal constraints
that make the adjustment regular.

Sigma units. Every free global p_i is divided by a nominal magnitude n_i: its a-priori sigma when it has one,
else the size such an error typically has (``AdjustmentOptions.nominal_*``). The normal matrix of the free
globals with the orientations and points eliminated (its Schur complement G) becomes Gs = D G D with
D = diag(n). An eigen-direction u of Gs (unit length) with eigenvalue lambda is the combination
u^T D^-1 p; the observations determine it with the standard deviation 1 / sqrt(lambda) nominal magnitudes,
its *sigma ratio*:

* not estimable: ratio above ``null_sigma_ratio`` (a rank defect: no residual changes along it);
* weak: ratio above ``weak_sigma_ratio`` (its sigma exceeds the size it plausibly has: the observations
  cannot tell it from zero);
* estimable otherwise.

Named combinations. Per-strip parameters of one kind and component are read in the basis a photogrammetrist
thinks in: the block-common part (the mean over the strips), the parts that depend on the flight direction
(e.g. alternating between the strips flown east and those flown west) and the per-strip remainder; the
boresight, the lever arm and every AP are their own combinations. A not-estimable subspace of dimension k is
made regular by fixing k named combinations (each the one that makes up most of what is left of the
subspace), at their approximate values: minimal constraints, which leave sigma0 and every estimable quantity
unchanged. A weak direction is fixed, held by a prior of one nominal magnitude along it, or estimated as it
is (``weak_parameters``). Every such combination is described in words: which named combinations it consists
of, what it does to the block (a shift, scale, rotation or tilt of the whole block, found from the response
of the projection centres) and why the observations cannot determine it.

Pure maths: arrays and dataclasses in and out.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from .parameters import GlobalLayout

# what a user can do about a combination, by the kinds of parameters in it
REMEDY = {
    "gnss_shift": "add ground control (full GCPs, or XY and height points) or set gnss_shift='block' / 'none'",
    "gnss_drift": "add control spread over the block (GCPs at its ends, height chains across the strips) or "
                  "cross strips, give gnss_drift_sigma_m_s, or use gnss_drift='block' / 'none'",
    "imu_shift": "add control spread over the block, give imu_shift_sigma_rad, or set imu_shift='block' / "
                 "'none'",
    "imu_drift": "give imu_drift_sigma_rad_s, or use imu_drift='block' / 'none'",
    "lever_arm": "measure the lever arm and set estimate_lever_arm = false (or give lever_arm_sigma_m)",
    "boresight": "fly strips in opposite directions, or fix the boresight from a calibration "
                 "(estimate_boresight = false with boresight_rad)",
    "ap": "use fewer additional parameters or a smaller ap_sigma_um",
    "interior": "use a smaller interior_sigma_um or drop 'interior'",
}
POS_KINDS = ("gnss_shift", "gnss_drift", "imu_shift", "imu_drift")
WORDS = {"gnss_shift": "GNSS {c} shift", "gnss_drift": "GNSS {c} drift", "imu_shift": "IMU {c} shift",
         "imu_drift": "IMU {c} drift", "boresight": "boresight {c}", "lever_arm": "lever arm {c}",
         "interior": "interior correction {c}", "ap": "additional parameter {c}"}
FIX_SIGMA = 1e-3  # sigma (nominal magnitudes) of the pseudo-observation that fixes a combination
MOVES_BLOCK_M = 1e-5  # a mode that moves no projection centre by more than this per nominal magnitude (m)
#   changes no datum (e.g. the boresight kappa against the IMU kappa shifts: the attitudes rotate in place)


@dataclass(frozen=True)
class Combination:
    """A named direction in the space of the free globals (unit length in sigma units)."""

    key: str  # e.g. "gnss_shift_x:common"
    label: str  # words, e.g. "common GNSS X shift"
    kind: str  # gnss_shift, ..., boresight, ap
    pattern: str  # parameter, block, common, direction, strip, remainder
    vector: np.ndarray  # (n_free,) in sigma units


@dataclass
class Mode:
    """A not-estimable or weak combination, what was done with it and why."""

    klass: str  # "not estimable" or "weak"
    sigma_ratio: float  # sigma of the combination / its nominal magnitude (inf: none at all)
    label: str  # the named combination it is (or consists of most)
    composition: list[tuple[str, float]]  # (named combination, share of the direction) with share >= 0.05
    parameters: list[str]  # the parameters with the largest part in it
    kinds: list[str]
    effect: str  # what it does to the block ("a scale of the block", ...; "" when not a datum change)
    reason: str
    action: str  # "fixed at ...", "held by a prior of ...", "estimated"
    remedy: str
    direction: np.ndarray  # (n_free,) the direction (sigma units)
    similarity: np.ndarray | None = None  # (7,) t (m), rotation (rad), scale of the centres per unit of the mode

    def entry(self) -> dict:
        """The diagnosis entry (JSON-serialisable)."""
        msg = f"{self.klass}: {self.label} ({self.reason}); {self.action}"
        return {"kind": self.klass, "combination": self.label, "parameters": list(self.parameters),
                "composition": [{"combination": c, "share": round(float(s), 3)} for c, s in self.composition],
                "sigma_ratio": None if not np.isfinite(self.sigma_ratio) else float(self.sigma_ratio),
                "effect": self.effect, "reason": self.reason, "action": self.action, "remedy": self.remedy,
                "message": msg}


@dataclass
class Constraints:
    """Pseudo-observations c_k^T p = value_k +- sigma_k on the globals (coefficients over the whole layout)."""

    names: list[str] = field(default_factory=list)  # the combination of each row
    coef: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # (k, n_globals)
    value: np.ndarray = field(default_factory=lambda: np.zeros(0))
    sigma: np.ndarray = field(default_factory=lambda: np.zeros(0))
    fixed: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # a fix (True) or a prior (False)

    def __len__(self) -> int:
        return len(self.names)

    def free_rows(self, free: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(C over the free globals (k, n_free), value, sigma) of the rows that touch a free parameter."""
        if not len(self):
            return np.zeros((0, int(free.sum()))), np.zeros(0), np.zeros(0)
        C = self.coef[:, free]
        keep = np.any(C != 0, axis=1)
        return C[keep], self.value[keep], self.sigma[keep]


@dataclass
class Estimability:
    """The analysis: every mode found, the constraints it led to, and the parameters dropped outright."""

    modes: list[Mode] = field(default_factory=list)
    constraints: Constraints = field(default_factory=Constraints)
    n_free: int = 0
    eigenvalues: np.ndarray = field(default_factory=lambda: np.zeros(0))  # of the scaled G, ascending

    def fixed_modes(self) -> list[Mode]:
        """The not-estimable modes (fixed by minimal constraints)."""
        return [m for m in self.modes if m.klass == "not estimable"]


# ----------------------------------------------------------------------------------------------- basis
def heading_clusters(headings_rad: np.ndarray, tol_deg: float = 45.0) -> np.ndarray:
    """Cluster index per heading (rad): headings within tol_deg of a cluster's first member share it."""
    h = np.asarray(headings_rad, float)
    ref: list[float] = []
    out = np.zeros(h.size, int)
    for i, a in enumerate(h):
        for c, r in enumerate(ref):
            if abs(np.angle(np.exp(1j * (a - r)))) <= np.radians(tol_deg):
                out[i] = c
                break
        else:
            ref.append(float(a))
            out[i] = len(ref) - 1
    return out


def _component(kind: str, name: str) -> str:
    """The component letter or name of a parameter (x, y, z, phi, omega, kappa, u, v, w or the AP name)."""
    if kind in POS_KINDS:
        return name.split("_")[2]
    if kind == "boresight":
        return name.split("_")[1]
    if kind == "lever_arm":
        return name.split("_")[2]
    return name


def _cap(c: str) -> str:
    return c.upper() if len(c) == 1 else c


def combinations(layout: GlobalLayout, free_idx: np.ndarray, group_heading_rad: dict[str, np.ndarray]
                 ) -> list[Combination]:
    """The named combinations over the free globals: one per single parameter; per strip kind and component
    the common part, the flight-direction parts, each strip alone and the remainder (unit vectors in sigma
    units, where every parameter of a kind and component has the same nominal magnitude).

    ``group_heading_rad`` maps a POS kind to the mean heading (rad) of each of its groups (strips).
    """
    pos = -np.ones(len(layout), int)
    pos[free_idx] = np.arange(free_idx.size)
    n = free_idx.size
    out: list[Combination] = []

    def unit(cols, w=None):
        v = np.zeros(n)
        v[cols] = 1.0 if w is None else w
        return v / np.linalg.norm(v)

    done = set()
    for i in free_idx:
        kind, name = layout.kinds[i], layout.names[i]
        if kind not in POS_KINDS or not layout.groups[i] or layout.groups[i] == "block":
            c = _component(kind, name)
            label = WORDS.get(kind, "{c}").format(c=_cap(c)) if kind in WORDS else name
            if kind in POS_KINDS:
                label += " (block)"
            out.append(Combination(f"{name}", label, kind, "parameter" if kind not in POS_KINDS else "block",
                                   unit([pos[i]])))
            continue
        key = name.split("[")[0]
        if key in done:
            continue
        done.add(key)
        idx = getattr(layout, f"{kind}_idx")  # (n_groups, 3)
        comp = list(np.flatnonzero(np.any(idx == i, axis=0)))[0]
        members = idx[:, comp]
        cols = pos[members]
        ok = cols >= 0
        members, cols = members[ok], cols[ok]
        if cols.size == 0:
            continue
        word = WORDS[kind].format(c=_cap(_component(kind, name)))
        if cols.size == 1:
            out.append(Combination(key, f"{word} ({layout.groups[members[0]]})", kind, "strip", unit(cols)))
            continue
        heads = np.asarray(group_heading_rad.get(kind, np.zeros(idx.shape[0])), float)[np.flatnonzero(ok)]
        basis = [np.ones(cols.size) / np.sqrt(cols.size)]
        out.append(Combination(f"{key}:common", f"common {word}", kind, "common", unit(cols)))
        cl = heading_clusters(heads)
        n_cl = int(cl.max()) + 1 if cl.size else 1
        for c in range(1, n_cl):
            v = (cl == c).astype(float)
            for b in basis:
                v = v - b * (b @ v)
            if np.linalg.norm(v) < 1e-9:
                continue
            v /= np.linalg.norm(v)
            basis.append(v)
            mean_h = [float(np.degrees(np.angle(np.mean(np.exp(1j * heads[cl == k]))))) % 360 for k in (0, c)]
            if n_cl == 2 and abs(((mean_h[1] - mean_h[0]) + 180) % 360 - 180) > 135:
                lab = f"{word} alternating with the flight direction"
            else:
                lab = f"{word} depending on the flight direction (heading {mean_h[1]:.0f} vs {mean_h[0]:.0f} deg)"
            out.append(Combination(f"{key}:direction{c}", lab, kind, "direction", unit(cols, v)))
        for s, (m, col) in enumerate(zip(members, cols)):
            out.append(Combination(f"{key}:{layout.groups[m]}", f"{word} of {layout.groups[m]}", kind, "strip",
                                   unit([col])))
        # the remainder: orthonormal complement of the common and direction parts within these columns
        B = np.column_stack(basis)
        Q, _ = np.linalg.qr(np.column_stack([B, np.eye(cols.size)]))
        R = Q[:, B.shape[1]:cols.size]
        for r in range(R.shape[1]):
            v = np.zeros(n)
            v[cols] = R[:, r]
            out.append(Combination(f"{key}:remainder{r}", f"per-strip remainder of the {word}", kind, "remainder",
                                   v))
    return out


# ----------------------------------------------------------------------------------------------- analysis
@dataclass(frozen=True)
class Context:
    """What the words need: the control, the block's geometry and the options in force."""

    n_control_xy: int  # control points that fix planimetry (full or XY)
    n_control_z: int  # control points that fix height (full or Z)
    n_geodetic: int  # geodetic observations between points
    centers_m: np.ndarray  # (n_img, 3) approximate projection centres
    flight_heading_rad: float  # mean flight axis (mod pi)
    weak_mode: str  # fix / prior / estimate
    null_sigma_ratio: float
    weak_sigma_ratio: float


def similarity_fit(centers_m: np.ndarray, delta_m: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares 3-D similarity (t, omega, s) explaining centre displacements delta = t + w x (C - c0) +
    s (C - c0) (linearised); returns the 7 parameters and the share of |delta|^2 they explain."""
    C = np.asarray(centers_m, float)
    ok = np.all(np.isfinite(C), axis=1) & np.all(np.isfinite(delta_m), axis=1)
    C, d = C[ok], np.asarray(delta_m, float)[ok]
    if C.shape[0] < 3 or not np.any(d):
        return np.zeros(7), 0.0
    X = C - C.mean(axis=0)
    n = X.shape[0]
    A = np.zeros((n, 3, 7))
    A[:, :, :3] = np.eye(3)
    # w x X = [[0, -wz, wy], [wz, 0, -wx], [-wy, wx, 0]] X
    A[:, 0, 4], A[:, 0, 5] = X[:, 2], -X[:, 1]
    A[:, 1, 3], A[:, 1, 5] = -X[:, 2], X[:, 0]
    A[:, 2, 3], A[:, 2, 4] = X[:, 1], -X[:, 0]
    A[:, :, 6] = X
    A2 = A.reshape(-1, 7)
    p, *_ = np.linalg.lstsq(A2, d.ravel(), rcond=None)
    res = d.ravel() - A2 @ p
    share = 1.0 - float(res @ res) / float(d.ravel() @ d.ravel())
    return p, share


def similarity_at(sim: np.ndarray, centers_m: np.ndarray, xyz_m: np.ndarray) -> np.ndarray:
    """Displacements (n, 3) of points xyz_m under a linearised similarity fitted about the centres' mean."""
    c0 = np.nanmean(np.asarray(centers_m, float), axis=0)
    X = np.asarray(xyz_m, float) - c0
    t, w, s = sim[:3], sim[3:6], sim[6]
    return t + np.cross(w, X) + s * X


def _effect(sim: np.ndarray, share: float, ctx: Context) -> str:
    """The similarity that a mode's centre response mostly is, in words ("" when it is not one)."""
    if share < 0.8:
        return ""
    C = ctx.centers_m[np.all(np.isfinite(ctx.centers_m), axis=1)]
    rad = float(np.sqrt(np.mean(np.sum((C[:, :2] - C[:, :2].mean(axis=0)) ** 2, axis=1)))) or 1.0
    t, w, s = sim[:3], sim[3:6], sim[6]
    a = ctx.flight_heading_rad  # azimuth from +Y (north) clockwise: flight axis unit (sin a, cos a)
    along = np.array([np.sin(a), np.cos(a), 0.0])
    across = np.array([np.cos(a), -np.sin(a), 0.0])
    parts = {"a shift of the whole block": float(np.linalg.norm(t)),
             "a scale of the whole block": abs(s) * rad,
             "a rotation of the whole block about the vertical": abs(w[2]) * rad,
             "a tilt of the whole block along the flight lines": abs(w @ across) * rad,
             "a tilt of the whole block across the flight lines": abs(w @ along) * rad}
    best = max(parts, key=parts.get)
    if best == "a shift of the whole block":
        axes = [c for c, v in zip("XYZ", np.abs(t)) if v >= 0.3 * np.abs(t).max()]
        return f"a shift of the whole block in {'/'.join(axes)}"
    return best


def _pattern(sub: np.ndarray, parts: list[Combination], cols: np.ndarray) -> str:
    """Words for the pattern of a direction over the strips of one kind and component (sub: its values there,
    unit length): its common or flight-direction part when that is most of it, else the strips it lies on."""
    for c in parts:
        if c.pattern in ("common", "direction") and float(c.vector[cols] @ sub) ** 2 >= 0.8:
            return c.label
    strips = [c for c in parts if c.pattern == "strip"]
    amp = np.array([float(c.vector[cols] @ sub) for c in strips])
    e = amp**2
    order = np.argsort(-e)
    word = parts[0].label.removeprefix("common ")
    if e[order[:2]].sum() >= 0.8:
        names = [strips[i].label.split(" of ")[-1] for i in order[:2] if e[i] >= 0.2]
        return f"{word} of {' and '.join(names)}"
    k = np.arange(amp.size, dtype=float)
    if amp.std() > 0 and abs(np.corrcoef(k, amp)[0, 1]) > 0.9:
        return f"{word} linear across the strips"
    return f"per-strip {word} (varying from strip to strip)"


def composition(direction: np.ndarray, comb: list[Combination], balance: np.ndarray | None = None
                ) -> list[tuple[str, float]]:
    """What a direction (unit, sigma units) consists of: (words, share) per parameter, or per kind and
    component of the per-strip parameters with the pattern over the strips, shares >= 5 %.

    ``balance`` (n_free,): weights applied to the direction first (the square root of the diagonal of the
    scaled G: each parameter counted by how much the observations see it, so that a boresight, seen by every
    exposure, weighs as much as the per-strip shifts it is confounded with).
    """
    if balance is not None:
        direction = direction * balance
        direction = direction / max(np.linalg.norm(direction), 1e-300)
    groups: dict[str, list[Combination]] = {}
    for c in comb:
        groups.setdefault(c.key.split(":")[0], []).append(c)
    out = []
    for key, parts in groups.items():
        cols = np.flatnonzero(np.any([c.vector != 0 for c in parts], axis=0))
        sub = direction[cols]
        share = float(sub @ sub)
        if share < 0.05:
            continue
        if len(parts) == 1:
            out.append((parts[0].label, share))
        else:
            out.append((_pattern(sub / np.sqrt(share), parts, cols), share))
    out.sort(key=lambda t: -t[1])
    return out


def _reason(mode_kinds: set[str], comp: list[tuple[str, float]], effect: str, ctx: Context, klass: str) -> str:
    """Why the observations do not determine a combination, in words."""
    labs = " ".join(lab for lab, _ in comp)
    has = lambda s: s in labs  # noqa: E731
    ctrl = (f"{ctx.n_control_xy} planimetric and {ctx.n_control_z} height control point(s)"
            + (f", {ctx.n_geodetic} geodetic observation(s)" if ctx.n_geodetic else ""))
    for c in ("phi", "omega"):
        if has(f"boresight {c}") and has(f"IMU {c} shift alternating") or \
                has(f"boresight {c}") and has(f"IMU {c} shift depending on the flight direction"):
            return (f"flight-direction-dependent IMU {c} shift: confounded with the boresight {c} in a block "
                    f"flown in opposite directions (the boresight flips sign with the heading)")
        if has(f"boresight {c}") and has(f"common IMU {c} shift"):
            return (f"the boresight {c} and a common IMU {c} shift are one rotation when the strips are flown in "
                    f"one direction")
    if has("boresight kappa") and (has("common IMU kappa shift") or has("IMU kappa shift (block)")):
        return "the boresight kappa and a common IMU kappa shift are one rotation about the near-vertical camera axis"
    if has("lever arm W") and (has("common GNSS Z shift") or has("GNSS Z shift (block)")):
        return "the vertical lever arm moves every antenna by the same height as a common GNSS height shift"
    if (has("lever arm U") or has("lever arm V")) and "GNSS" in labs:
        return ("the horizontal lever arm is a horizontal antenna shift that changes sign with the flight "
                "direction, like a flight-direction-dependent GNSS shift")
    if effect.startswith("a shift of the whole block"):
        axes = effect.rsplit(" ", 1)[-1]
        missing = []
        if any(a in axes for a in "XY") and ctx.n_control_xy == 0:
            missing.append("no planimetric control")
        if "Z" in axes and ctx.n_control_z == 0:
            missing.append("no height control")
        why = " and ".join(missing) or f"the control ({ctrl}) does not fix it"
        what = "common GNSS " + "/".join(axes.split("/")) + " shift"
        return f"{what}: {why}"
    if effect:
        absorbers = [lab.split(" (")[0] for lab, _ in comp]
        return (f"{effect}, which the {', '.join(absorbers[:3])} absorb: the control ({ctrl}) does not fix it"
                + ("" if klass == "not estimable" else " well"))
    if " of strip " in labs:
        nums = sorted({int(n) for lab, _ in comp if " of strip " in lab
                       for n in re.findall(r"strip (\d+)", lab.split(" of ", 1)[-1])})
        strips = "strip " + ", ".join(str(n) for n in nums) if len(nums) < 2 else \
            "strips " + ", ".join(str(n) for n in nums[:-1]) + f" and {nums[-1]}"
        return (f"{strips}: nothing ties it to the rest of the block firmly enough (tie points to "
                f"the neighbouring strips, or control in it)")
    return ("the observations tell it apart from the other parameters only "
            + ("not at all" if klass == "not estimable" else "weakly"))


def analyse(G: np.ndarray, layout: GlobalLayout, free_idx: np.ndarray, nominal: np.ndarray,
            group_heading_rad: dict[str, np.ndarray], ctx: Context, centre_response=None) -> Estimability:
    """Classify the combinations of the free globals from their Schur complement G (n_free x n_free) and
    build the constraints (module docstring).

    ``nominal`` (n_free,) nominal magnitudes; ``centre_response(dg)`` gives the projection centres' response
    (n_img, 3) to a change dg of the free globals (None: no effect named).
    """
    n = free_idx.size
    out = Estimability(n_free=n)
    if n == 0:
        return out
    D = np.asarray(nominal, float)
    Gs = G * D[:, None] * D[None, :]
    Gs = 0.5 * (Gs + Gs.T)
    w, V = np.linalg.eigh(Gs)
    out.eigenvalues = w
    comb = combinations(layout, free_idx, group_heading_rad)
    lam_null = 1.0 / ctx.null_sigma_ratio**2
    lam_weak = 1.0 / ctx.weak_sigma_ratio**2
    null = w < lam_null
    weak = ~null & (w < lam_weak)
    rows_c, rows_v, rows_s, rows_f, rows_n = [], [], [], [], []
    prior_value = layout.prior_value[free_idx]

    balance = np.sqrt(np.maximum(np.diag(Gs), 0.0))

    def describe_mode(d: np.ndarray, klass: str, ratio: float, label: str | None, action: str) -> Mode:
        comp = composition(d, comb, balance)
        sim, share, effect = None, 0.0, ""
        if centre_response is not None:
            dc = centre_response(D * d)
            if np.sqrt(np.nanmean(np.sum(dc**2, axis=1))) > MOVES_BLOCK_M:
                sim, share = similarity_fit(ctx.centers_m, dc)
                effect = _effect(sim, share, ctx)
        jd = d * balance
        big = np.argsort(-np.abs(jd))
        d_ = jd / max(np.linalg.norm(jd), 1e-300)
        mass = d_[big] ** 2
        keep = big[: max(1, int(np.searchsorted(np.cumsum(mass), 0.9) + 1))][:12]
        params = [layout.names[free_idx[j]] for j in keep]
        kinds = sorted({layout.kinds[free_idx[j]] for j in keep})
        if label is None:
            label = comp[0][0] if comp else params[0]
        reason = _reason(set(kinds), comp, effect, ctx, klass)
        remedy = "; ".join(f"{k}: {REMEDY[k]}" for k in kinds if k in REMEDY)
        return Mode(klass, ratio, label, comp, params, kinds, effect, reason, action, remedy, d,
                    sim if share >= 0.8 else None)

    # not estimable: minimal constraints on named combinations, chosen greedily
    if null.any():
        N = V[:, null]
        cand = [c for c in comb if c.pattern != "remainder"]
        for _ in range(N.shape[1]):
            proj = np.array([float(np.sum((N.T @ c.vector) ** 2)) for c in cand])
            j = int(np.argmax(proj))
            c = cand[j]
            d = N @ (N.T @ c.vector)
            d /= np.linalg.norm(d)
            val = float(c.vector @ (prior_value / D))
            what = "fixed at 0 (its approximate value)" if abs(val) < 1e-12 else \
                f"fixed at its approximate value"
            others = composition(d, comb, balance)
            absorbed = [lab for lab, _ in others if lab != c.label][:2]
            if absorbed:
                what += f"; {' and '.join(absorbed)} take{'s' if len(absorbed) == 1 else ''} up its effect"
            out.modes.append(describe_mode(d, "not estimable", np.inf, c.label, what))
            rows_c.append(c.vector / D)
            rows_v.append(val)
            rows_s.append(FIX_SIGMA)
            rows_f.append(True)
            rows_n.append(c.label)
            # deflate: remove d from the subspace
            U, s, _ = np.linalg.svd(N - np.outer(d, d @ N), full_matrices=False)
            N = U[:, : N.shape[1] - 1]
            cand.pop(j)
    # weak: one mode per eigen-direction
    for k in np.flatnonzero(weak):
        d = V[:, k]
        ratio = float(1.0 / np.sqrt(max(w[k], 1e-300)))
        if ctx.weak_mode == "fix":
            action = "fixed at its approximate value along this direction"
        elif ctx.weak_mode == "prior":
            action = "held by a prior of one nominal magnitude along this direction"
        else:
            action = f"estimated (its sigma is {ratio:.1f} nominal magnitudes)"
        m = describe_mode(d, "weak", ratio, None, action)
        m.label = f"{m.label}" + ("" if len(m.composition) < 2 else " with " + ", ".join(
            lab for lab, _ in m.composition[1:3]))
        out.modes.append(m)
        if ctx.weak_mode in ("fix", "prior"):
            rows_c.append(d / D)
            rows_v.append(float(d @ (prior_value / D)))
            rows_s.append(FIX_SIGMA if ctx.weak_mode == "fix" else 1.0)
            rows_f.append(ctx.weak_mode == "fix")
            rows_n.append(m.label)
    if rows_c:
        coef = np.zeros((len(rows_c), len(layout)))
        coef[:, free_idx] = np.array(rows_c)
        out.constraints = Constraints(rows_n, coef, np.array(rows_v), np.array(rows_s), np.array(rows_f))
    return out


def remove_datum(modes: list[Mode], centers_m: np.ndarray, xyz_m: np.ndarray, delta_m: np.ndarray
                 ) -> dict | None:
    """Check-point differences with the undetermined datum taken out: the not-estimable modes that move the
    block (a shift, say, when no GCP fixes it) were fixed at their approximate values, so the adjusted block
    sits wherever that puts it; their effect on the check points, fitted to the differences by least squares,
    is reported and removed. Returns None when no fixed mode moves the block."""
    moving = [m for m in modes if m.klass == "not estimable" and m.similarity is not None and m.effect]
    ok = np.all(np.isfinite(delta_m), axis=1) & np.all(np.isfinite(xyz_m), axis=1)
    if not moving or ok.sum() < 2:
        return None
    U = np.stack([similarity_at(m.similarity, centers_m, xyz_m[ok]).ravel() for m in moving], axis=1)
    a, *_ = np.linalg.lstsq(U, delta_m[ok].ravel(), rcond=None)
    fit = (U @ a).reshape(-1, 3)
    out = np.full_like(np.asarray(delta_m, float), np.nan)
    out[ok] = delta_m[ok] - fit
    centre = np.nanmean(centers_m, axis=0)
    fitted = []
    for m, amp in zip(moving, a):
        eff = similarity_at(m.similarity * amp, centers_m, centre[None, :])[0]
        fitted.append({"combination": m.label, "effect": m.effect, "amount_nominal": float(amp),
                       "shift_at_block_centre_m": [float(v) for v in eff]})
    return {"modes": fitted, "delta_m": out}
