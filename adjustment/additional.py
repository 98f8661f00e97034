"""Additional parameters (APs) for systematic image errors, as polynomials in normalised film coordinates.

Every AP model is a set of parameters p_j (micrometres in the image) with basis functions so that the
correction added to the film coordinate of a point with ideal coordinates (x, y) (mm, relative to the
principal point) is ``dxy_mm = 1e-3 * sum_j p_j * B_j(x / s, y / s)``. The normalising length s makes every
parameter the size (um) of its effect near the format edge, which keeps the normal equations balanced:

* ``bauer`` (seed eq. 6), s = half the format side; the seed's ``x^2 + y^2 - 100`` (cm^2, r0 = 10 cm)
  becomes ``u^2 + v^2 - (100 mm / s)^2``: ``dx = s1 u (r^2 - r0^2) - s3 u``, ``dy = s1 v (r^2 - r0^2) + s2 u
  + s3 v``.
* ``ebner`` (Ebner 1976, 12 parameters orthogonal on the 3 x 3 grid of a 60 % overlap photograph),
  s = the photo base, 0.4 x the format side.
* ``brown``: radial k1..k3 (``u r^2``, ``u r^4``, ``u r^6``), decentering p1, p2, affinity and shear
  (``dx = a1 u + a2 v``), s = half the format side. These correct the camera's known Brown distortion.
* ``radial``: Brown's radial terms k1..k3 alone (named radial_k1_um ...), s = half the format side: the lens
  distortion of a consumer camera. In a block without ground control, decentering, affinity and shear are
  hardly told apart from the images' tilts and the block's shape, and the iterations crawl along that valley.

Interior self-calibration (f, x0, y0) is not a polynomial and lives in `adjustment.jacobians`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import AdjustmentInputError

Poly = dict[tuple[int, int], float]  # {(power of u, power of v): coefficient}


@dataclass(frozen=True)
class APTerm:
    """One additional parameter: its name and its polynomial effect on x and y."""

    name: str
    px: Poly
    py: Poly


def _mul(a: Poly, b: Poly) -> Poly:
    out: Poly = {}
    for (i, j), c in a.items():
        for (k, l), d in b.items():
            out[(i + k, j + l)] = out.get((i + k, j + l), 0.0) + c * d
    return out


def _add(*polys: Poly) -> Poly:
    out: Poly = {}
    for p in polys:
        for k, c in p.items():
            out[k] = out.get(k, 0.0) + c
    return {k: c for k, c in out.items() if c != 0.0}


U: Poly = {(1, 0): 1.0}
V: Poly = {(0, 1): 1.0}
ONE: Poly = {(0, 0): 1.0}
R2: Poly = {(2, 0): 1.0, (0, 2): 1.0}


def _scale(p: Poly, c: float) -> Poly:
    return {k: c * v for k, v in p.items()}


def _bauer(r0n2: float) -> list[APTerm]:
    r2m = _add(R2, {(0, 0): -r0n2})
    return [APTerm("bauer_s1_um", _mul(U, r2m), _mul(V, r2m)),
            APTerm("bauer_s2_um", {}, U),
            APTerm("bauer_s3_um", _scale(U, -1.0), V)]


def _ebner() -> list[APTerm]:
    u2m = _add({(2, 0): 1.0}, {(0, 0): -2.0 / 3.0})  # u^2 - 2/3
    v2m = _add({(0, 2): 1.0}, {(0, 0): -2.0 / 3.0})
    uv: Poly = {(1, 1): 1.0}
    t = [
        ("b1", U, _scale(V, -1.0)),
        ("b2", V, U),
        ("b3", _add({(2, 0): -2.0}, {(0, 0): 4.0 / 3.0}), uv),
        ("b4", uv, _add({(0, 2): -2.0}, {(0, 0): 4.0 / 3.0})),
        ("b5", v2m, {}),
        ("b6", {}, u2m),
        ("b7", _mul(U, v2m), {}),
        ("b8", {}, _mul(V, u2m)),
        ("b9", _mul(V, u2m), {}),
        ("b10", {}, _mul(U, v2m)),
        ("b11", _mul(u2m, v2m), {}),
        ("b12", {}, _mul(u2m, v2m)),
    ]
    return [APTerm(f"ebner_{n}_um", px, py) for n, px, py in t]


def _brown() -> list[APTerm]:
    r4 = _mul(R2, R2)
    r6 = _mul(r4, R2)
    uv2: Poly = {(1, 1): 2.0}
    return [APTerm("brown_k1_um", _mul(U, R2), _mul(V, R2)),
            APTerm("brown_k2_um", _mul(U, r4), _mul(V, r4)),
            APTerm("brown_k3_um", _mul(U, r6), _mul(V, r6)),
            APTerm("brown_p1_um", _add(R2, {(2, 0): 2.0}), uv2),
            APTerm("brown_p2_um", uv2, _add(R2, {(0, 2): 2.0})),
            APTerm("brown_affinity_um", U, {}),
            APTerm("brown_shear_um", V, {})]


def _radial() -> list[APTerm]:
    return [APTerm(t.name.replace("brown_", "radial_"), t.px, t.py) for t in _brown()[:3]]


POLYNOMIAL_MODELS = ("bauer", "ebner", "brown", "radial")
AP_MODELS = POLYNOMIAL_MODELS + ("interior",)
INTERIOR_NAMES = ("interior_df_um", "interior_dx0_um", "interior_dy0_um")


@dataclass(frozen=True)
class APSet:
    """The selected polynomial AP terms with the normalising length of each (mm)."""

    terms: tuple[APTerm, ...]
    scale_mm: np.ndarray  # (k,)

    @property
    def names(self) -> list[str]:
        """Parameter names, e.g. 'bauer_s1_um'."""
        return [t.name for t in self.terms]

    def __len__(self) -> int:
        return len(self.terms)


def ap_set(models, format_mm: tuple[float, float]) -> APSet:
    """The AP terms of the selected models ('bauer', 'ebner', 'brown', 'radial'; 'interior' is handled
    elsewhere)."""
    terms, scales = [], []
    side = float(max(format_mm))
    for m in models:
        if m == "interior":
            continue
        if m == "bauer":
            s = 0.5 * side
            new = _bauer((100.0 / s) ** 2)
        elif m == "ebner":
            s = 0.4 * side
            new = _ebner()
        elif m in ("brown", "radial"):
            s = 0.5 * side
            new = _brown() if m == "brown" else _radial()
        else:
            raise AdjustmentInputError(f"unknown additional-parameter model {m!r}; choose from {AP_MODELS}")
        terms += new
        scales += [s] * len(new)
    return APSet(tuple(terms), np.asarray(scales, float))


def _eval_poly(p: Poly, u: np.ndarray, v: np.ndarray, du: int = 0, dv: int = 0) -> np.ndarray:
    out = np.zeros_like(u)
    for (i, j), c in p.items():
        if i < du or j < dv:
            continue
        ci = c
        for k in range(du):
            ci *= i - k
        for k in range(dv):
            ci *= j - k
        out = out + ci * u ** (i - du) * v ** (j - dv)
    return out


def ap_basis(aps: APSet, xy_ideal_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Basis B (n, 2, k) in mm per um of parameter, and its derivatives dB/dx, dB/dy (n, 2, k) in 1/um."""
    xy = np.asarray(xy_ideal_mm, float)
    n, k = xy.shape[0], len(aps)
    b = np.zeros((n, 2, k))
    bx = np.zeros((n, 2, k))
    by = np.zeros((n, 2, k))
    for j, (t, s) in enumerate(zip(aps.terms, aps.scale_mm)):
        u, v = xy[:, 0] / s, xy[:, 1] / s
        for c, p in enumerate((t.px, t.py)):
            if not p:
                continue
            b[:, c, j] = 1e-3 * _eval_poly(p, u, v)
            bx[:, c, j] = 1e-3 * _eval_poly(p, u, v, du=1) / s
            by[:, c, j] = 1e-3 * _eval_poly(p, u, v, dv=1) / s
    return b, bx, by


def ap_correction_mm(aps: APSet, params_um: np.ndarray, xy_ideal_mm: np.ndarray) -> np.ndarray:
    """Film-coordinate correction (n, 2) in mm of the APs at ideal coordinates (mm, relative to the pp)."""
    b, _, _ = ap_basis(aps, xy_ideal_mm)
    return b @ np.asarray(params_um, float)
