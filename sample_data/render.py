"""Render the film photographs of a simulated block and "scan" them, with exact geometric truth (no file I/O).

A pixel's intensity is found by going backwards through the camera model: scan pixel -> film mm (the
scan's exact affine) -> ideal image coordinates (inverting the lens distortion) -> object-frame ray (seed
eq. 1 inverted) -> intersection with the terrain -> ground texture. The ground coordinates are computed on a
coarse pixel grid and interpolated bilinearly (the mapping is smooth); the film's own features (the dark
surround of the picture, the fiducial marks, the data strip) are drawn analytically in film mm,
anti-aliased, so the marks' centres are exact to a small fraction of a pixel.

Frames (docs/formats.md): film x right, y up, mm, origin at the fiducial centre, viewed emulsion up with
the data strip on the left; scan pixels col right, row down, centre of the top-left pixel at (0, 0).
A scan's ``film_from_pixel`` (2, 3) maps ``(col, row, 1)`` to ``(x_mm, y_mm)``:
``x_mm = x0 + x_col * col + x_row * row``, ``y_mm = y0 + y_col * col + y_row * row``.
Its ``rotation_deg`` (0, 90, 180, 270) says the scan shows the upright film turned counter-clockwise by
that angle; ``mirrored`` that it was scanned emulsion down (the upright film mirrored left-right, before
the turn), so that the data strip appears on the right of an unturned scan.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import cv2
import numpy as np

from adjustment.camera import Camera, ray_from_film
from adjustment.rotation import rotation_from_angles

from .block import SimBlock, Terrain
from .texture import GroundTexture


class RenderError(ValueError):
    """Bad rendering or scanning parameters."""


def _from_dict(cls, values: dict, what: str):
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise RenderError(f"unknown {what} parameter(s) {unknown}; known: {sorted(known)}")
    return replace(cls(), **{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


@dataclass(frozen=True, kw_only=True)
class FilmStyle:
    """What the developed film (a positive) looks like: grey levels in DN 0..255, sizes in film mm."""

    picture_dn: tuple[float, float] = (30.0, 236.0)  # film grey of ground texture 0 and 255
    surround_dn: float = 16.0  # unexposed film around the picture: dark on a positive
    vignetting: float = 0.22  # relative light fall-off of the lens at 160 mm from the centre
    mark_dn: float = 232.0  # fiducial marks: bright on the dark surround
    mark_diameter_mm: float = 1.6  # dot_ring: outer diameter of the ring ...
    mark_line_mm: float = 0.15  # ... its line width ...
    mark_dot_mm: float | None = None  # ... and the diameter of the central dot (None: 2 * mark_line_mm)
    notch_radius_mm: float = 2.4  # the camera masks a dark disc of this radius around every mark
    data_strip_x_mm: tuple[float, float] = (-128.0, -119.0)  # data strip beside the frame (film x range)
    data_strip_y_mm: tuple[float, float] = (-72.0, 72.0)
    data_panel_dn: float = 52.0
    data_text_dn: float = 205.0

    @classmethod
    def from_dict(cls, values: dict) -> "FilmStyle":
        """Style from a TOML table; unknown keys are an error that lists the known ones."""
        return _from_dict(cls, values, "film style")


@dataclass(frozen=True, kw_only=True)
class ScanParams:
    """How the film is scanned: pixel size, placement on the scanner, film deformation and artefacts."""

    pixel_um: float = 80.0
    film_width_mm: float = 241.3  # 9.5 inch roll film; beyond its edges the scanner shows a dark border
    frame_box_mm: tuple[float, float, float, float] = (-132.0, -124.0, 123.0, 124.0)  # scanned film area
    max_rotation_deg: float = 0.5  # small random rotation of the film on the platen
    max_offset_mm: float = 2.0  # random shift of the film on the platen, per axis
    scale_diff: tuple[float, float] = (1.0e-4, 5.0e-4)  # |film scale - 1| per axis, random sign
    shear_sigma: float = 1.0e-4
    border_dn: float = 4.0
    noise_dn: float = 2.0  # scan noise, standard deviation
    blur_px: float = 0.5  # scanner optics, Gaussian sigma
    n_dust: int = 5
    coarse_step_px: int = 16  # ground coordinates are computed every this many pixels and interpolated

    @classmethod
    def from_dict(cls, values: dict) -> "ScanParams":
        """Parameters from a TOML table; unknown keys are an error that lists the known ones."""
        return _from_dict(cls, values, "scan")


@dataclass(frozen=True)
class ScanGeometry:
    """The exact pixel <-> film relation of one scan and how it came about."""

    image_id: str
    shape_px: tuple[int, int]  # (rows, cols)
    film_from_pixel: np.ndarray  # (2, 3), see the module docstring
    pixel_um: float
    rotation_deg: int = 0
    mirrored: bool = False
    small_rotation_deg: float = 0.0
    film_scale: tuple[float, float] = (1.0, 1.0)  # physical / nominal film length along x, y
    film_shear: float = 0.0
    offset_mm: tuple[float, float] = (0.0, 0.0)

    def film_from_pixel_xy(self, colrow_px: np.ndarray) -> np.ndarray:
        """Film coordinates (n, 2) in mm of scan pixel coordinates (n, 2) (col, row)."""
        cr = np.asarray(colrow_px, float)
        return cr @ self.film_from_pixel[:, :2].T + self.film_from_pixel[:, 2]

    def pixel_from_film_xy(self, xy_film_mm: np.ndarray) -> np.ndarray:
        """Scan pixel coordinates (n, 2) (col, row) of film coordinates (n, 2) in mm."""
        a = self.film_from_pixel[:, :2]
        return (np.asarray(xy_film_mm, float) - self.film_from_pixel[:, 2]) @ np.linalg.inv(a).T

    def affine_params(self) -> dict[str, float]:
        """The six affine parameters by name (x0_mm, x_col_mm, x_row_mm, y0_mm, y_col_mm, y_row_mm)."""
        m = self.film_from_pixel
        return {"x0_mm": float(m[0, 2]), "x_col_mm": float(m[0, 0]), "x_row_mm": float(m[0, 1]),
                "y0_mm": float(m[1, 2]), "y_col_mm": float(m[1, 0]), "y_row_mm": float(m[1, 1])}


def _pixel_from_film_matrix(pixel_um, rotation_deg, mirrored, small_rotation_rad, scale, shear) -> np.ndarray:
    """2x2 linear part film mm -> scan pixels: deformation, pixel size, y flip, mirror, turn, small rotation."""
    if rotation_deg not in (0, 90, 180, 270):
        raise RenderError(f"rotation_deg must be 0, 90, 180 or 270, got {rotation_deg!r}")
    deform = np.array([[scale[0], shear], [0.0, scale[1]]])
    to_px = np.diag([1.0, -1.0]) / (pixel_um * 1e-3)
    mirror = np.diag([-1.0, 1.0]) if mirrored else np.eye(2)
    quarter = np.array([[0.0, 1.0], [-1.0, 0.0]])  # a visual counter-clockwise quarter turn, row down
    turn = np.linalg.matrix_power(quarter, rotation_deg // 90)
    c, s = np.cos(small_rotation_rad), np.sin(small_rotation_rad)
    small = np.array([[c, -s], [s, c]])
    return small @ turn @ mirror @ to_px @ deform


def _geometry(image_id, params: ScanParams, rotation_deg, mirrored, small_rad, scale, shear, offset_mm
              ) -> ScanGeometry:
    x_lo, y_lo, x_hi, y_hi = params.frame_box_mm
    if not (x_hi > x_lo and y_hi > y_lo):
        raise RenderError(f"frame_box_mm {params.frame_box_mm} is empty; give (xmin, ymin, xmax, ymax)")
    if not params.pixel_um > 0:
        raise RenderError(f"pixel_um must be positive, got {params.pixel_um}")
    m = _pixel_from_film_matrix(params.pixel_um, rotation_deg, mirrored, small_rad, scale, shear)
    # the canvas holds the unrotated frame box; its centre (plus the offset) lands on the canvas centre
    w = int(np.ceil((x_hi - x_lo) / (params.pixel_um * 1e-3)))
    h = int(np.ceil((y_hi - y_lo) / (params.pixel_um * 1e-3)))
    rows, cols = (h, w) if rotation_deg in (0, 180) else (w, h)
    centre_film = np.array([0.5 * (x_lo + x_hi), 0.5 * (y_lo + y_hi)]) + np.asarray(offset_mm, float)
    t = np.array([(cols - 1) / 2.0, (rows - 1) / 2.0]) - m @ centre_film
    a = np.linalg.inv(m)
    film_from_pixel = np.column_stack([a, -a @ t])
    return ScanGeometry(image_id=image_id, shape_px=(rows, cols), film_from_pixel=film_from_pixel,
                        pixel_um=float(params.pixel_um), rotation_deg=int(rotation_deg), mirrored=bool(mirrored),
                        small_rotation_deg=float(np.rad2deg(small_rad)), film_scale=tuple(map(float, scale)),
                        film_shear=float(shear), offset_mm=tuple(map(float, offset_mm)))


def film_geometry(image_id: str, params: ScanParams = ScanParams()) -> ScanGeometry:
    """The plain film image: film mm on a pixel grid of params.pixel_um, upright, no deformation."""
    return _geometry(image_id, params, 0, False, 0.0, (1.0, 1.0), 0.0, (0.0, 0.0))


def scan_geometry(image_id: str, rng: np.random.Generator, params: ScanParams = ScanParams(), *,
                  rotation_deg: int = 0, mirrored: bool = False) -> ScanGeometry:
    """A random placement of the film on the scanner: small rotation, offset, affine film deformation."""
    small = np.deg2rad(rng.uniform(-params.max_rotation_deg, params.max_rotation_deg))
    lo, hi = params.scale_diff
    scale = 1.0 + rng.choice([-1.0, 1.0], 2) * rng.uniform(lo, hi, 2)
    shear = rng.normal(0.0, params.shear_sigma)
    offset = rng.uniform(-params.max_offset_mm, params.max_offset_mm, 2)
    return _geometry(image_id, params, rotation_deg, mirrored, small, scale, shear, offset)


def ground_from_film(xy_film_mm: np.ndarray, center_m: np.ndarray, R: np.ndarray, camera: Camera,
                     terrain: Terrain, tol_m: float = 1e-5, max_iterations: int = 60) -> np.ndarray:
    """Object points (n, 3), local m, where the rays of film points (n, 2) mm meet the terrain (seed eq. 1)."""
    d = ray_from_film(np.asarray(xy_film_mm, float), R, camera)
    c = np.asarray(center_m, float)
    if np.any(d[:, 2] >= 0):
        raise RenderError("a ray points upwards; the camera must look down (check the rotation of the image)")
    z = np.full(len(d), terrain.mean_m)
    for _ in range(max_iterations):
        s = (z - c[2]) / d[:, 2]
        x, y = c[0] + s * d[:, 0], c[1] + s * d[:, 1]
        z_new = terrain.height(x, y)
        done = np.max(np.abs(z_new - z)) < tol_m
        z = z_new
        if done:
            break
    else:
        raise RenderError(f"ray-terrain intersection did not converge to {tol_m} m in {max_iterations} steps")
    s = (z - c[2]) / d[:, 2]
    return np.column_stack([c[0] + s * d[:, 0], c[1] + s * d[:, 1], z])


def _coverage(signed_distance_mm, pixel_mm):
    """Anti-aliased coverage (0..1) of a shape from the signed distance to its edge (positive inside)."""
    return np.clip(0.5 + signed_distance_mm / pixel_mm, 0.0, 1.0)


def _window(geometry: ScanGeometry, xy_lo_mm, xy_hi_mm, pad_px: int = 2):
    """Pixel slices (rows, cols) covering a film-mm rectangle, clipped to the canvas; None if outside."""
    corners = np.array([[xy_lo_mm[0], xy_lo_mm[1]], [xy_hi_mm[0], xy_lo_mm[1]], [xy_hi_mm[0], xy_hi_mm[1]],
                        [xy_lo_mm[0], xy_hi_mm[1]]])
    cr = geometry.pixel_from_film_xy(corners)
    rows, cols = geometry.shape_px
    c0, r0 = np.floor(cr.min(0)).astype(int) - pad_px
    c1, r1 = np.ceil(cr.max(0)).astype(int) + pad_px + 1
    c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, cols), min(r1, rows)
    if c0 >= c1 or r0 >= r1:
        return None
    return slice(r0, r1), slice(c0, c1)


def _film_xy_window(geometry: ScanGeometry, win):
    """Film coordinates (float64) of every pixel of a window."""
    rs, cs = win
    c, r = np.meshgrid(np.arange(cs.start, cs.stop, dtype=float), np.arange(rs.start, rs.stop, dtype=float))
    m = geometry.film_from_pixel
    return m[0, 0] * c + m[0, 1] * r + m[0, 2], m[1, 0] * c + m[1, 1] * r + m[1, 2]


def _data_strip_raster(image_index: int, style: FilmStyle, res_mm: float = 0.05):
    """The data strip as a raster in film mm (rows along -y, cols along x): panel and text-like bars."""
    (x0, x1), (y0, y1) = style.data_strip_x_mm, style.data_strip_y_mm
    w, h = int(round((x1 - x0) / res_mm)), int(round((y1 - y0) / res_mm))
    rng = np.random.default_rng(10_000 + image_index)
    img = np.full((h, w), style.data_panel_dn, np.float32)
    # two text lines across the strip, characters along it; each character a 3 x 5 pattern of bars
    char_h_mm, char_w_mm, gap_mm = 2.6, 1.8, 0.5
    for line in range(2):
        xl = x0 + 1.0 + line * (char_h_mm + 1.6)
        y = y1 - 3.0 - 9.0 * line  # the lines start at different places: the strip is not symmetric
        n_chars = int(rng.integers(14, 30))
        for _ in range(n_chars):
            if y - char_w_mm < y0 + 2.0:
                break
            if rng.random() < 0.15:  # a word gap
                y -= char_w_mm + gap_mm
                continue
            bits = rng.random((5, 3)) < 0.55
            for i in range(5):
                for j in range(3):
                    if bits[i, j]:
                        bx0 = xl + i * char_h_mm / 5
                        by0 = y - (j + 1) * char_w_mm / 3
                        c0, c1 = (bx0 - x0) / res_mm, (bx0 + char_h_mm / 5 * 0.8 - x0) / res_mm
                        r0, r1 = (y1 - by0 - char_w_mm / 3 * 0.8) / res_mm, (y1 - by0) / res_mm
                        img[int(r0):int(r1), int(c0):int(c1)] = style.data_text_dn
            y -= char_w_mm + gap_mm
    # an orientation bar near the top of the strip
    img[int(1.0 / res_mm):int(2.5 / res_mm), int(1.0 / res_mm):w - int(1.0 / res_mm)] = style.data_text_dn
    return img, res_mm


def _coarse_grid(geometry: ScanGeometry, step: int):
    """Film coordinates (n_r * n_c, 2) of a coarse pixel grid reaching one sample beyond the canvas."""
    rows, cols = geometry.shape_px
    n_c, n_r = -(-cols // step) + 2, -(-rows // step) + 2
    cc, rr = np.meshgrid((np.arange(n_c) - 0.5) * step - 0.5, (np.arange(n_r) - 0.5) * step - 0.5)
    return geometry.film_from_pixel_xy(np.column_stack([cc.ravel(), rr.ravel()])), (n_r, n_c)


def _upsample(values: np.ndarray, shape_rc: tuple[int, int], geometry: ScanGeometry, step: int) -> np.ndarray:
    """Bilinear interpolation of coarse-grid values to every pixel (float32, the canvas' shape)."""
    rows, cols = geometry.shape_px
    n_r, n_c = shape_rc
    # cv2.resize (bilinear) puts coarse sample k at pixel (k + 0.5) * step - 0.5: exactly our grid
    full = cv2.resize(np.asarray(values, np.float32).reshape(n_r, n_c), (n_c * step, n_r * step),
                      interpolation=cv2.INTER_LINEAR)
    return full[step:step + rows, step:step + cols]


def texel_maps(sim: SimBlock, image_index: int, texture: GroundTexture, geometry: ScanGeometry,
               coarse_step_px: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Texel (col, row) maps (float32, the canvas' shape) of the terrain point seen by every pixel (eq. 1)."""
    if coarse_step_px < 1:
        raise RenderError(f"coarse_step_px must be >= 1, got {coarse_step_px}")
    if not 0 <= image_index < len(sim.block.image_ids):
        raise RenderError(f"image_index {image_index} is out of range 0..{len(sim.block.image_ids) - 1}")
    center = sim.truth.centers_m[image_index]
    R = rotation_from_angles(*sim.truth.angles_rad[image_index])
    xy_film, shape = _coarse_grid(geometry, int(coarse_step_px))
    ground = ground_from_film(xy_film, center, R, sim.block.camera, sim.terrain)
    tc, tr = texture.texel_from_ground(ground[:, 0], ground[:, 1])
    return (_upsample(tc, shape, geometry, int(coarse_step_px)),
            _upsample(tr, shape, geometry, int(coarse_step_px)))


def _beyond(out: np.ndarray, geometry: ScanGeometry, axis: int, limit_mm: float, outside_dn: float,
            pixel_mm: float) -> None:
    """Blend `out` to outside_dn where |film coordinate[axis]| > limit_mm (anti-aliased), in place."""
    far = 300.0  # beyond any scanned film area (a smaller rectangle keeps the rotated windows tight)
    for sign in (-1.0, 1.0):
        lo, hi = np.array([-far, -far]), np.array([far, far])
        if sign > 0:
            lo[axis] = limit_mm - 2 * pixel_mm
        else:
            hi[axis] = -limit_mm + 2 * pixel_mm
        win = _window(geometry, lo, hi)
        if win is None:
            continue
        w = _film_xy_window(geometry, win)[axis]
        cov = _coverage(limit_mm - np.abs(w), pixel_mm)
        out[win] = (outside_dn + cov * (out[win] - outside_dn)).astype(np.float32)


def render_film(sim: SimBlock, image_index: int, texture: GroundTexture, geometry: ScanGeometry,
                style: FilmStyle = FilmStyle(), coarse_step_px: int = 16) -> np.ndarray:
    """The film (float32 DN) on a pixel grid: picture by inverted collinearity (seed eq. 1), surround, marks, strip."""
    camera = sim.block.camera
    pixel_mm = float(np.sqrt(abs(np.linalg.det(geometry.film_from_pixel[:, :2]))))
    map_c, map_r = texel_maps(sim, image_index, texture, geometry, coarse_step_px)
    picture = cv2.remap(texture.image, map_c, map_r, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    del map_c, map_r

    # film grey = (lo + (hi - lo) * texture / 255) * vignetting: gain and offset are smooth fields
    step = int(coarse_step_px)
    xy_c, shape = _coarse_grid(geometry, step)
    lo, hi = style.picture_dn
    vig = 1.0 - style.vignetting * np.sum(xy_c**2, axis=1) / 160.0**2
    out = picture.astype(np.float32)
    del picture
    out *= _upsample(vig * (hi - lo) / 255.0, shape, geometry, step)
    out += _upsample(vig * lo, shape, geometry, step)
    # the dark surround outside the picture area
    for axis in (0, 1):
        _beyond(out, geometry, axis, 0.5 * camera.format_mm[axis], style.surround_dn, pixel_mm)

    # fiducial marks in their dark notches (exact, anti-aliased, in float64 film coordinates)
    r_ring = 0.5 * style.mark_diameter_mm - 0.5 * style.mark_line_mm
    dot_mm = 2 * style.mark_line_mm if style.mark_dot_mm is None else style.mark_dot_mm
    reach = style.notch_radius_mm + 2 * pixel_mm
    for fxy in np.asarray(camera.fiducials_mm, float):
        win = _window(geometry, fxy - reach, fxy + reach)
        if win is None:
            continue
        wx, wy = _film_xy_window(geometry, win)
        d = np.hypot(wx - fxy[0], wy - fxy[1])
        notch = _coverage(d - style.notch_radius_mm, pixel_mm)  # 1 outside the notch
        mark = np.maximum(_coverage(0.5 * dot_mm - d, pixel_mm),
                          _coverage(0.5 * style.mark_line_mm - np.abs(d - r_ring), pixel_mm))
        o = out[win]
        o = style.surround_dn + notch * (o - style.surround_dn)
        out[win] = (o + mark * (style.mark_dn - o)).astype(np.float32)

    # the data strip beside the frame
    (dx0, dx1), (dy0, dy1) = style.data_strip_x_mm, style.data_strip_y_mm
    win = _window(geometry, (dx0, dy0), (dx1, dy1))
    if win is not None:
        strip, res = _data_strip_raster(image_index, style)
        wx, wy = _film_xy_window(geometry, win)
        sc = ((wx - dx0) / res - 0.5).astype(np.float32)
        sr = ((dy1 - wy) / res - 0.5).astype(np.float32)
        vals = cv2.remap(strip, sc, sr, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
        panel = np.minimum(_coverage(np.minimum(wx - dx0, dx1 - wx), pixel_mm),
                           _coverage(np.minimum(wy - dy0, dy1 - wy), pixel_mm))
        o = out[win]
        out[win] = (o + panel * (np.maximum(vals, 0.0) - o)).astype(np.float32)
    return out


def render_scan(sim: SimBlock, image_index: int, texture: GroundTexture, geometry: ScanGeometry,
                rng: np.random.Generator, style: FilmStyle = FilmStyle(), params: ScanParams = ScanParams()
                ) -> np.ndarray:
    """The 8-bit scan (rows, cols) of one film: render_film plus film edges, blur, dust and noise."""
    camera = sim.block.camera
    out = render_film(sim, image_index, texture, geometry, style, params.coarse_step_px)
    rows, cols = geometry.shape_px
    m = geometry.film_from_pixel
    pixel_mm = float(np.sqrt(abs(np.linalg.det(m[:, :2]))))
    # beyond the film's long edges the scanner shows its dark border
    _beyond(out, geometry, 1, 0.5 * params.film_width_mm, params.border_dn, pixel_mm)
    if params.blur_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), params.blur_px)
    # dust specks (dark: they block the scanner's light), kept clear of the fiducial marks
    half = 0.5 * np.asarray(camera.format_mm, float)
    fids = np.asarray(camera.fiducials_mm, float).reshape(-1, 2)
    placed = 0
    for _ in range(50 * max(params.n_dust, 1)):
        if placed >= params.n_dust:
            break
        xy = rng.uniform(-half, half)
        if len(fids) and np.min(np.hypot(*(fids - xy).T)) < style.notch_radius_mm + 2.0:
            continue
        radius = rng.uniform(0.05, 0.25)
        elong = rng.uniform(1.0, 3.0)  # fibres are elongated
        ang = rng.uniform(0, np.pi)
        reach = radius * elong + 2 * pixel_mm
        win = _window(geometry, xy - reach, xy + reach)
        if win is None:
            continue
        wx, wy = _film_xy_window(geometry, win)
        u = (wx - xy[0]) * np.cos(ang) + (wy - xy[1]) * np.sin(ang)
        v = -(wx - xy[0]) * np.sin(ang) + (wy - xy[1]) * np.cos(ang)
        d = np.hypot(u / elong, v)
        cov = _coverage(radius - d, pixel_mm)
        out[win] = (out[win] * (1.0 - 0.85 * cov)).astype(np.float32)
        placed += 1
    if params.noise_dn > 0:
        noise = rng.standard_normal((rows, cols), dtype=np.float32)
        noise *= np.float32(params.noise_dn)
        out += noise
        del noise
    out += np.float32(0.5)
    np.clip(out, 0, 255, out=out)
    return out.astype(np.uint8)


def fiducials_px(geometry: ScanGeometry, camera: Camera) -> np.ndarray:
    """True scan pixel positions (n, 2) (col, row) of the camera's fiducial marks."""
    return geometry.pixel_from_film_xy(np.asarray(camera.fiducials_mm, float).reshape(-1, 2))


def dot_ring_patches(m: np.ndarray, c: np.ndarray, xy_mm, ss: int = 4
                     ) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
    """Coverage patches of synthetic dot_ring fiducials for tests and benchmarks: per mark at film xy_mm (mm),
    with scan (col, row) = c + m @ xy, (row0, col0, coverage of the dark 2.5 mm backing disc, coverage of the
    mark: ring 0.65-0.8 mm and dot 0.25 mm in radius), float32, exact to ss x ss supersampling."""
    minv = np.linalg.inv(m)
    h = int(2.7 * float(np.sqrt(abs(np.linalg.det(m))))) + 2
    n = 2 * h + 1
    sub = (np.arange(n * ss) + 0.5) / ss - 0.5
    out = []
    for fx, fy in np.asarray(xy_mm, float).reshape(-1, 2):
        p = c + m @ np.array([fx, fy])
        c0, r0 = int(p[0]) - h, int(p[1]) - h
        sc, sr = np.meshgrid(c0 + sub, r0 + sub)
        dx = minv[0, 0] * (sc - c[0]) + minv[0, 1] * (sr - c[1]) - fx
        dy = minv[1, 0] * (sc - c[0]) + minv[1, 1] * (sr - c[1]) - fy
        r = np.hypot(dx, dy)
        disc = (r <= 2.5).reshape(n, ss, n, ss).mean(axis=(1, 3))
        ink = (((r <= 0.8) & (r >= 0.65)) | (r <= 0.25)).reshape(n, ss, n, ss).mean(axis=(1, 3))
        out.append((r0, c0, disc.astype(np.float32), ink.astype(np.float32)))
    return out
