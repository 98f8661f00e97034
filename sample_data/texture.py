"""A synthetic ground texture that looks like farmland seen from the air, as a raster (no file I/O).

Field blocks (Voronoi cells) between farm tracks, cut into strip fields with their own grey level and
furrow or crop-row texture, grass margins, a few main roads, villages of buildings with shadows, forests
and tree clumps (dark crowns with shadows), signalised targets at surveyed points, and fine grain. Every
size is in metres, so the texture looks alike at any texel size; everything is drawn from one seed.
Texel (c, r) has its centre at X = x0_m + c * texel_m, Y = y0_m - r * texel_m (row 0 is the north edge).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import cv2
import numpy as np

_SHIFT = 4  # sub-texel precision of the cv2 drawing calls (coordinates are multiplied by 2**_SHIFT)


class TextureError(ValueError):
    """Bad texture parameters."""


@dataclass(frozen=True, kw_only=True)
class TextureParams:
    """Sizes (m) and grey levels (DN, 0..255) of the ground texture's features."""

    seed: int = 11
    margin_m: float = 60.0  # texture drawn this far beyond the requested extent
    block_m: float = 380.0  # mean size of the field blocks (between farm tracks) ...
    field_width_m: tuple[float, float] = (30.0, 110.0)  # ... cut into strip fields of these widths ...
    cross_cut_fraction: float = 0.4  # ... some of which are cut across once more
    furrow_m: tuple[float, float] = (2.0, 5.0)  # range of furrow / crop-row spacings
    margin_strip_m: float = 2.0  # width of the grass margins between fields
    track_fraction: float = 0.5  # share of field-block boundaries that carry a bright farm track
    track_m: float = 3.5
    n_roads: int = 4
    road_m: float = 7.0
    n_villages: int = 3
    buildings_per_village: int = 45
    building_m: tuple[float, float] = (7.0, 24.0)  # range of building side lengths
    building_height_m: tuple[float, float] = (3.0, 10.0)
    sun_azimuth_deg: float = 150.0  # shadows fall away from the sun
    sun_elevation_deg: float = 40.0
    forest_fraction: float = 0.08  # share of field blocks that are forest
    n_clumps_per_km2: float = 25.0  # isolated tree clumps
    crown_m: tuple[float, float] = (2.0, 5.0)  # tree crown radius range
    target_m: float = 1.6  # side of the white square of a signalised point
    grain_dn: float = 7.0  # fine grain, standard deviation
    low_freq_dn: float = 14.0  # large-scale brightness variation

    @classmethod
    def from_dict(cls, values: dict) -> "TextureParams":
        """Parameters from a TOML table; unknown keys are an error that lists the known ones."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise TextureError(f"unknown texture parameter(s) {unknown}; known: {sorted(known)}")
        return replace(cls(), **{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


@dataclass(frozen=True)
class GroundTexture:
    """A grey-level raster of the ground in the local object frame."""

    image: np.ndarray  # (rows, cols) uint8
    x0_m: float  # X of the centre of texel column 0
    y0_m: float  # Y of the centre of texel row 0 (north edge)
    texel_m: float

    def texel_from_ground(self, x_m, y_m) -> tuple[np.ndarray, np.ndarray]:
        """Texel coordinates (col, row) of local ground coordinates X, Y (m)."""
        return ((np.asarray(x_m, float) - self.x0_m) / self.texel_m,
                (self.y0_m - np.asarray(y_m, float)) / self.texel_m)

    def sample(self, x_m, y_m) -> np.ndarray:
        """Bilinearly interpolated grey levels (float) at ground coordinates X, Y (m); any array shape."""
        c, r = self.texel_from_ground(x_m, y_m)
        shape = c.shape
        mc = c.reshape(1, -1).astype(np.float32)
        mr = r.reshape(1, -1).astype(np.float32)
        out = cv2.remap(self.image, mc, mr, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        return out.reshape(shape).astype(float)


def _pts(xy_tex: np.ndarray) -> np.ndarray:
    """Texel coordinates -> int32 points for cv2 drawing with _SHIFT fractional bits."""
    return np.round(np.asarray(xy_tex) * (1 << _SHIFT)).astype(np.int32)


def _clip_halfplane(poly: np.ndarray, normal: np.ndarray, c: float) -> np.ndarray:
    """The part of a convex polygon (n, 2) where normal . p <= c (Sutherland-Hodgman, one edge)."""
    out = []
    d = poly @ normal - c
    for i in range(len(poly)):
        j = (i + 1) % len(poly)
        if d[i] <= 0:
            out.append(poly[i])
        if d[i] * d[j] < 0:
            out.append(poly[i] + (poly[j] - poly[i]) * d[i] / (d[i] - d[j]))
    return np.asarray(out).reshape(-1, 2)


def _noise_octaves_into(rng, out: np.ndarray, texel_m: float, scales_m, amps) -> np.ndarray:
    """Add smooth random fields with the given feature sizes (m) and amplitudes into `out` (float32)."""
    rows, cols = out.shape
    # sum the octaves at a quarter of the resolution, then upsample once into a scratch buffer
    q_r, q_c = max(rows // 4, 4), max(cols // 4, 4)
    acc = np.zeros((q_r, q_c), np.float32)
    for s, a in zip(scales_m, amps):
        n_r = max(int(rows * texel_m / s) + 3, 3)
        n_c = max(int(cols * texel_m / s) + 3, 3)
        small = rng.standard_normal((n_r, n_c)).astype(np.float32) * np.float32(a)
        acc += cv2.resize(small, (q_c, q_r), interpolation=cv2.INTER_CUBIC)
    return cv2.resize(acc, (cols, rows), dst=out, interpolation=cv2.INTER_LINEAR)


def _fill_cells(out: np.ndarray, cells: list[np.ndarray], values) -> np.ndarray:
    """Fill each Voronoi cell (texel polygon) of `out` with its value (a per-cell attribute raster)."""
    for poly, v in zip(cells, values):
        cv2.fillPoly(out, [poly], float(v), cv2.LINE_8, _SHIFT)
        cv2.polylines(out, [poly], True, float(v), 1, cv2.LINE_8, _SHIFT)  # no seams between neighbours
    return out


def make_texture(extent_m: tuple[float, float, float, float], texel_m: float,
                 params: TextureParams = TextureParams(), targets_xy_m: np.ndarray | None = None
                 ) -> GroundTexture:
    """Draw the ground texture over the extent (xmin, ymin, xmax, ymax) in local m at texel_m per texel."""
    if not texel_m > 0:
        raise TextureError(f"texel_m must be positive, got {texel_m}; derive it from the ground sample distance")
    x_min, y_min, x_max, y_max = (float(v) for v in extent_m)
    if not (x_max > x_min and y_max > y_min):
        raise TextureError(f"extent_m {extent_m} is empty; give (xmin, ymin, xmax, ymax) with max > min")
    p = params
    x0 = x_min - p.margin_m
    y0 = y_max + p.margin_m
    cols = int(np.ceil((x_max + p.margin_m - x0) / texel_m)) + 1
    rows = int(np.ceil((y0 - (y_min - p.margin_m)) / texel_m)) + 1
    if max(rows, cols) >= 32000:
        raise TextureError(f"texture of {rows} x {cols} texels exceeds OpenCV's remap limit of 32000; "
                           "increase texel_m (or the scan pixel size) or render a smaller block")
    rng = np.random.default_rng(p.seed)
    t = float(texel_m)
    w_m, h_m = cols * t, rows * t
    one = 1 << _SHIFT

    def tex(xy_m):  # local metres (n, 2) -> texel coordinates (n, 2)
        xy_m = np.atleast_2d(np.asarray(xy_m, float))
        return np.column_stack([(xy_m[:, 0] - x0) / t, (y0 - xy_m[:, 1]) / t])

    # --- field blocks (jittered-grid Voronoi cells), cut into strip fields, some cut across -------------
    ng_c = int(np.ceil(w_m / p.block_m)) + 2
    ng_r = int(np.ceil(h_m / p.block_m)) + 2
    gc, gr = np.meshgrid(np.arange(ng_c) - 0.5, np.arange(ng_r) - 0.5)
    sites_tex = (np.column_stack([gc.ravel(), gr.ravel()]) + rng.uniform(-0.4, 0.4, (gc.size, 2))) * p.block_m / t
    big = float(max(rows, cols) * 4)
    subdiv = cv2.Subdiv2D((int(-big), int(-big), int(3 * big), int(3 * big)))
    subdiv.insert([(float(a), float(b)) for a, b in sites_tex])
    facets, _ = subdiv.getVoronoiFacetList([])
    blocks = []
    for f in facets:  # the cells clipped to the raster (plus a small border)
        f = np.asarray(f, float)
        for normal, c in (((-1, 0), 2.0), ((0, -1), 2.0), ((1, 0), cols + 2.0), ((0, 1), rows + 2.0)):
            f = _clip_halfplane(f, np.array(normal, float), c)
            if len(f) < 3:
                break
        else:
            blocks.append(f)
    fields_tex, field_theta, field_block = [], [], []
    for b, poly in enumerate(blocks):
        th = rng.uniform(0, np.pi)
        along = np.array([np.cos(th), -np.sin(th)])  # the strips' direction in texel (col, row) units
        across = np.array([-along[1], along[0]])
        proj = poly @ across
        cuts = [proj.min()]
        while cuts[-1] < proj.max():
            cuts.append(cuts[-1] + rng.uniform(*p.field_width_m) / t)
        for s0, s1 in zip(cuts[:-1], cuts[1:]):
            strip = _clip_halfplane(_clip_halfplane(poly, -across, -s0), across, s1)
            if len(strip) < 3:
                continue
            parts = [strip]
            if rng.random() < p.cross_cut_fraction:
                a = strip @ along
                c = rng.uniform(a.min() + 0.3 * (a.max() - a.min()), a.max() - 0.3 * (a.max() - a.min()))
                parts = [_clip_halfplane(strip, along, c), _clip_halfplane(strip, -along, -c)]
            for part in parts:
                if len(part) >= 3:
                    fields_tex.append(part)
                    field_block.append(b)
                    # furrows mostly along the field, sometimes across it
                    field_theta.append(th + (np.pi / 2 if rng.random() < 0.2 else 0.0) + rng.normal(0, 0.03))
    cells = [_pts(f) for f in fields_tex]
    n_par = len(cells)

    # kinds: 0 ploughed (furrows), 1 crop rows, 2 meadow (mottled), 3 forest
    kind = rng.choice(4, n_par, p=[0.46, 0.26, 0.26, 0.02])  # a few single forest strips (shelterbelts) ...
    kind[(rng.random(len(blocks)) < p.forest_fraction)[np.asarray(field_block, int)]] = 3  # ... and forest blocks
    base = rng.uniform(85, 190, n_par)
    base[kind == 3] = rng.uniform(55, 75, int((kind == 3).sum()))
    theta = np.asarray(field_theta)
    lam = rng.uniform(p.furrow_m[0], p.furrow_m[1], n_par)
    amp = np.where(kind == 0, rng.uniform(10, 22, n_par), np.where(kind == 1, rng.uniform(5, 12, n_par), 0.0))
    # furrow phase per texel = 2 pi (X cos th + Y sin th) / lambda + phi0, in texel units (row = -Y)
    fc = 2 * np.pi * t * np.cos(theta) / lam
    fr = -2 * np.pi * t * np.sin(theta) / lam
    ph0 = rng.uniform(0, 2 * np.pi, n_par)
    col_idx = np.arange(cols, dtype=np.float32)[None, :]
    row_idx = np.arange(rows, dtype=np.float32)[:, None]
    img = _fill_cells(np.empty((rows, cols), np.float32), cells, fc)
    img *= col_idx
    tmp = _fill_cells(np.empty((rows, cols), np.float32), cells, fr)
    tmp *= row_idx
    img += tmp
    img += _fill_cells(tmp, cells, ph0)
    np.sin(img, out=img)
    img *= _fill_cells(tmp, cells, amp)
    img += _fill_cells(tmp, cells, base)
    img += _noise_octaves_into(rng, tmp, t, (400.0, 90.0, 22.0),
                               (p.low_freq_dn, 0.6 * p.low_freq_dn, 0.4 * p.low_freq_dn))
    # meadows get a stronger mottled texture
    meadow = _fill_cells(np.empty((rows, cols), np.float32), cells, (kind == 2).astype(float))
    meadow *= _noise_octaves_into(rng, tmp, t, (8.0, 3.0), (9.0, 6.0))
    img += meadow
    del meadow

    # --- trees: drawn as crowns with a sunlit side and a shadow ---------------------------------------
    shadow = np.zeros((rows, cols), np.uint8)
    sun_az = np.deg2rad(p.sun_azimuth_deg)
    away = -np.array([np.sin(sun_az), np.cos(sun_az)])  # unit vector (east, north) away from the sun
    away_tex = away * np.array([1.0, -1.0])  # the same direction in texel (col, row) units
    shadow_len = 1.0 / np.tan(np.deg2rad(p.sun_elevation_deg))

    def trees(xy_m, radius_m, grey):
        c = tex(xy_m)
        r = np.asarray(radius_m, float)[:, None] / t
        centre = _pts(c)
        shade = _pts(c + away_tex * r * 1.6 * shadow_len)
        lit = _pts(c - 0.35 * away_tex * r)
        r_i = np.round(r[:, 0] * one).astype(int)
        r_l = np.round(0.45 * r[:, 0] * one).astype(int)
        for k in range(len(c)):
            cv2.circle(shadow, (int(shade[k, 0]), int(shade[k, 1])), int(r_i[k]), 255, -1, cv2.LINE_8, _SHIFT)
            cv2.circle(img, (int(centre[k, 0]), int(centre[k, 1])), int(r_i[k]), float(grey[k]), -1,
                       cv2.LINE_8, _SHIFT)
            cv2.circle(img, (int(lit[k, 0]), int(lit[k, 1])), int(r_l[k]), float(grey[k] + 18), -1,
                       cv2.LINE_8, _SHIFT)

    # forests: crowns on a jittered grid, kept where the kind raster says forest
    kind_img = _fill_cells(np.zeros((rows, cols), np.uint8), cells, kind)
    spacing = 2.0 * p.crown_m[1]
    fx, fy = np.meshgrid(np.arange(x0, x0 + w_m, spacing), np.arange(y0 - h_m, y0, spacing))
    fxy = np.column_stack([fx.ravel(), fy.ravel()]) + rng.uniform(-0.4, 0.4, (fx.size, 2)) * spacing
    fcr = np.clip(tex(fxy), 0, [cols - 1, rows - 1]).astype(int)
    fxy = fxy[kind_img[fcr[:, 1], fcr[:, 0]] == 3]
    del kind_img
    trees(fxy, rng.uniform(*p.crown_m, len(fxy)), rng.uniform(35, 70, len(fxy)))

    # --- grass margins between fields, farm tracks along some field-block boundaries ---------------------
    margin_w = max(int(round(p.margin_strip_m / t)), 1)
    for poly, k in zip(cells, kind):
        if k != 3:  # no margins inside a forest
            cv2.polylines(img, [poly], True, float(rng.uniform(110, 150)), margin_w, cv2.LINE_8, _SHIFT)
    track_w = max(int(round(p.track_m / t)), 1)
    for poly in blocks:
        poly = _pts(poly)
        for j in np.flatnonzero(rng.random(len(poly)) < p.track_fraction / 2):  # edges are shared by 2 cells
            seg = np.stack([poly[j], poly[(j + 1) % len(poly)]])
            cv2.polylines(img, [seg], False, float(rng.uniform(185, 215)), track_w, cv2.LINE_8, _SHIFT)

    # --- main roads: gently curving polylines across the area ------------------------------------------
    road_paths = []
    for _ in range(p.n_roads):
        horizontal = rng.random() < 0.6
        if horizontal:
            start = np.array([x0 - 100.0, rng.uniform(y0 - h_m, y0)])
            heading = rng.normal(0.0, 0.25)
        else:
            start = np.array([rng.uniform(x0, x0 + w_m), y0 + 100.0])
            heading = -np.pi / 2 + rng.normal(0.0, 0.25)
        n_seg = int((w_m if horizontal else h_m) / 50.0) + 6
        headings = heading + np.cumsum(rng.normal(0.0, 0.05, n_seg))
        steps = 50.0 * np.column_stack([np.cos(headings), np.sin(headings)])
        path = np.vstack([start, start + np.cumsum(steps, axis=0)])
        road_paths.append(path)
        cv2.polylines(img, [_pts(tex(path))], False, 70.0, int(round((p.road_m + 2.0) / t)), cv2.LINE_8,
                      _SHIFT)
        cv2.polylines(img, [_pts(tex(path))], False, float(rng.uniform(115, 140)), int(round(p.road_m / t)),
                      cv2.LINE_8, _SHIFT)

    # --- villages: buildings along the roads, with yards and shadows -----------------------------------
    square = np.array([(-1, -1), (1, -1), (1, 1), (-1, 1)], float)
    for _ in range(p.n_villages if road_paths else 0):
        path = road_paths[rng.integers(len(road_paths))]
        j = int(rng.integers(2, len(path) - 2))
        centre = path[j]
        d = path[j + 1] - path[j]
        road_angle = np.arctan2(d[1], d[0])
        u = np.array([np.cos(road_angle), np.sin(road_angle)])
        v = np.array([-u[1], u[0]])
        for _ in range(p.buildings_per_village):
            c_m = centre + rng.normal(0.0, 120.0) * u + rng.choice([-1, 1]) * rng.uniform(p.road_m + 6, 70) * v
            a_m, b_m = rng.uniform(*p.building_m), rng.uniform(p.building_m[0], 0.7 * p.building_m[1])
            ang = road_angle + rng.normal(0.0, 0.08) + (np.pi / 2 if rng.random() < 0.3 else 0.0)
            h = rng.uniform(*p.building_height_m)
            ex, ey = np.array([np.cos(ang), np.sin(ang)]), np.array([-np.sin(ang), np.cos(ang)])
            corners = c_m + 0.5 * (square[:, :1] * a_m * ex + square[:, 1:] * b_m * ey)
            yard = c_m + square[:, :1] * (0.5 * a_m + 4) * ex + square[:, 1:] * (0.5 * b_m + 4) * ey
            cv2.fillPoly(img, [_pts(tex(yard))], float(rng.uniform(140, 175)), cv2.LINE_8, _SHIFT)
            hull = cv2.convexHull(_pts(tex(np.vstack([corners, corners + away * h * shadow_len]))))
            cv2.fillPoly(shadow, [hull], 255, cv2.LINE_8, _SHIFT)
            # a gable roof: two halves of different brightness
            g1 = rng.uniform(55, 95) if rng.random() < 0.4 else rng.uniform(185, 240)
            g2 = g1 * rng.uniform(0.65, 0.85)
            mid_a, mid_b = 0.5 * (corners[0] + corners[3]), 0.5 * (corners[1] + corners[2])
            cv2.fillPoly(img, [_pts(tex(np.array([corners[0], corners[1], mid_b, mid_a])))], float(g1),
                         cv2.LINE_8, _SHIFT)
            cv2.fillPoly(img, [_pts(tex(np.array([mid_a, mid_b, corners[2], corners[3]])))], float(g2),
                         cv2.LINE_8, _SHIFT)
            cv2.fillPoly(shadow, [_pts(tex(corners))], 0, cv2.LINE_8, _SHIFT)  # no shadow on the roof
        n_garden = p.buildings_per_village // 3
        trees(centre + rng.normal(0.0, 90.0, (n_garden, 2)), rng.uniform(*p.crown_m, n_garden),
              rng.uniform(35, 70, n_garden))

    # --- isolated tree clumps ------------------------------------------------------------------------
    n_clumps = int(p.n_clumps_per_km2 * w_m * h_m * 1e-6)
    sizes = rng.integers(1, 14, n_clumps)
    centres = np.column_stack([x0 + rng.uniform(0, w_m, n_clumps), y0 - rng.uniform(0, h_m, n_clumps)])
    cxy = np.repeat(centres, sizes, axis=0) + rng.normal(0.0, 6.0, (int(sizes.sum()), 2))
    trees(cxy, rng.uniform(*p.crown_m, len(cxy)), rng.uniform(30, 65, len(cxy)))

    # shadows darken what lies under them (soft edge from a small blur)
    shadow = cv2.GaussianBlur(shadow, (0, 0), max(0.5, 0.6 / t))
    np.copyto(tmp, shadow, casting="unsafe")
    del shadow
    tmp *= np.float32(-0.55 / 255.0)
    tmp += np.float32(1.0)
    img *= tmp

    # --- signalised targets at surveyed points: a white square on a black square ---------------------
    if targets_xy_m is not None:
        for c in tex(np.asarray(targets_xy_m, float).reshape(-1, 2)):
            for side, grey in ((3.0 * p.target_m, 25.0), (p.target_m, 245.0)):
                cv2.fillPoly(img, [_pts(c + 0.5 * side / t * square)], grey, cv2.LINE_8, _SHIFT)

    # --- fine grain: uniform noise on a grid of 2 texels, interpolated (so that a scan pixel, which may
    # cover more than a texel off-nadir, does not alias it into noise), scaled to grain_dn -------------
    g_r, g_c = rows // 2 + 2, cols // 2 + 2
    grain = np.frombuffer(rng.bytes(g_r * g_c), np.uint8).reshape(g_r, g_c).astype(np.float32)
    grain -= np.float32(127.5)
    # uniform 0..255 has a standard deviation of 73.9; bilinear interpolation by 2 keeps about 0.66 of it
    grain *= np.float32(p.grain_dn / (73.9 * 0.66))
    img += cv2.resize(grain, (g_c * 2, g_r * 2), interpolation=cv2.INTER_LINEAR)[1:rows + 1, 1:cols + 1]
    del grain
    del tmp
    np.clip(img, 0, 255, out=img)
    return GroundTexture(image=img.astype(np.uint8), x0_m=x0, y0_m=y0, texel_m=t)
