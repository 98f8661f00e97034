"""Readers of the project's input files (docs/formats.md). Every bad row raises InputError with the file,
the line number and the problem; nothing is written by a reader."""

from __future__ import annotations

import csv
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from adjustment.camera import Camera, radial_k_from_table

from .errors import InputError, missing_file

ANGLE_UNITS = {"deg": math.pi / 180.0, "rad": 1.0, "gon": math.pi / 200.0}


@dataclass
class Table:
    """Rows of a CSV file as columns of strings, with the source line of each row."""

    path: Path
    header: list[str]
    columns: dict[str, list[str]]
    lines: list[int]
    header_line: int = 1  # the header's line in the file (comment lines may come first)

    def __len__(self) -> int:
        return len(self.lines)

    def has(self, name: str) -> bool:
        """Whether the header has this column."""
        return name in self.columns

    def text(self, name: str) -> list[str]:
        """A column of non-empty strings."""
        values = self.columns[name]
        for v, line in zip(values, self.lines):
            if v == "":
                raise InputError(f"empty value in column {name!r}; fill it in", self.path, line)
        return values

    def numbers(self, name: str, default: float | None = None) -> np.ndarray:
        """A column as finite floats; empty cells take `default` when one is given."""
        if name not in self.columns:
            if default is None:
                raise InputError(f"missing column {name!r}; the header has {', '.join(self.header)}", self.path,
                                 self.header_line)
            return np.full(len(self), float(default))
        out = np.empty(len(self))
        for i, (v, line) in enumerate(zip(self.columns[name], self.lines)):
            if v == "" and default is not None:
                out[i] = default
                continue
            try:
                out[i] = float(v)
            except ValueError:
                raise InputError(f"column {name!r}: {v!r} is not a number", self.path, line) from None
            if not math.isfinite(out[i]):
                raise InputError(f"column {name!r}: {v!r} is not a finite number", self.path, line)
        return out

    def integers(self, name: str) -> np.ndarray:
        """A column as integers."""
        out = np.empty(len(self), int)
        for i, (v, line) in enumerate(zip(self.text(name), self.lines)):
            try:
                out[i] = int(v)
            except ValueError:
                raise InputError(f"column {name!r}: {v!r} is not an integer", self.path, line) from None
        return out

    def line_of(self, row: int) -> int:
        """Source line of row `row`."""
        return self.lines[row]


MAX_LINE_CHARS = 100_000  # below the csv module's field limit (131,072): a longer line is not one of our tables


def read_table(path: Path, required: list[str]) -> Table:
    """Read a CSV file (one header row, '#' comment lines); check the required columns and row lengths."""
    path = Path(path)
    if not path.is_file():
        raise missing_file(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputError(f"not a UTF-8 text file ({e.reason}); save it as UTF-8 CSV", path) from None
    rows = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        rows.append((lineno, line))
    if not rows:
        raise InputError("the file is empty; it needs a header row and data rows", path)
    long = next((r for r in rows if len(r[1]) > MAX_LINE_CHARS), None)
    if long is not None:
        raise InputError(f"a line of {len(long[1]):,} characters: is this a CSV table of the documented columns? "
                         "(lines are limited to 100,000 characters)", path, long[0])
    parsed = list(csv.reader([r[1] for r in rows], skipinitialspace=True))
    header = [h.strip() for h in parsed[0]]
    header_line = rows[0][0]
    seen = set()
    for h in header:
        if h in seen:
            raise InputError(f"column {h!r} appears twice in the header", path, header_line)
        seen.add(h)
    missing = [c for c in required if c not in header]
    if missing:
        raise InputError(f"missing column(s) {', '.join(missing)}; the header has {', '.join(header)} "
                         f"(see docs/formats.md)", path, header_line)
    columns = {h: [] for h in header}
    lines = []
    for (lineno, _), values in zip(rows[1:], parsed[1:]):
        if len(values) != len(header):
            raise InputError(f"{len(values)} values but the header has {len(header)} columns", path, lineno)
        for h, v in zip(header, values):
            columns[h].append(v.strip())
        lines.append(lineno)
    if not lines:
        raise InputError("no data rows below the header", path, header_line)
    return Table(path, header, columns, lines, header_line)


def _unique(table: Table, values: list, what: str) -> None:
    seen: dict = {}
    for i, v in enumerate(values):
        if v in seen:
            raise InputError(f"duplicate {what} {v!r} (first on line {table.line_of(seen[v])})", table.path,
                             table.line_of(i))
        seen[v] = i


# ----------------------------------------------------------------------------------------------------------
# camera


@dataclass
class CameraFile:
    """A camera file: the model plus what the image stages need (fiducial appearance, kind)."""

    camera: Camera
    kind: str  # "film" or "digital"
    mark: dict = field(default_factory=dict)
    template_path: Path | None = None
    template_pixel_um: float | None = None
    ppa_mm: tuple[float, float] = (0.0, 0.0)
    data_strip_mm: tuple[float, float, float, float] | None = None  # film-mm rectangle of the data strip


FILM_MARGIN_MM = 10.0  # film positions may lie this far outside the nominal format (fiducials, data strip)
MAX_RADIAL_FRACTION = 0.2  # radial distortion beyond 20 % of the radius is not a lens's (a unit mistake)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_fiducial_positions(xy: np.ndarray, fmt, path: Path, line: int | None) -> None:
    """Finite, distinct fiducial positions on (or just beside) the format."""
    if not np.all(np.isfinite(xy)):
        raise InputError("[fiducials] xy_mm must hold finite numbers (film mm)", path, line)
    for i in range(len(xy)):
        for j in range(i):
            if np.hypot(*(xy[i] - xy[j])) < 1e-3:
                raise InputError(f"[fiducials] xy_mm gives fiducials {j + 1} and {i + 1} the same position "
                                 f"({xy[i, 0]:g}, {xy[i, 1]:g}) mm; copy every fiducial's own coordinates from the "
                                 f"calibration report", path, line)
    if fmt is not None:
        lim = np.asarray(fmt, float) / 2 + FILM_MARGIN_MM
        off = np.flatnonzero(np.any(np.abs(xy) > lim, axis=1))
        if off.size:
            k = int(off[0])
            raise InputError(f"[fiducials] fiducial {k + 1} at ({xy[k, 0]:g}, {xy[k, 1]:g}) mm lies outside the "
                             f"{fmt[0]:g} x {fmt[1]:g} mm format; give the positions in film mm from the format "
                             f"centre", path, line)
    if len(xy) >= 3:
        c = xy - xy.mean(axis=0)
        if np.linalg.svd(c, compute_uv=False)[1] < 1e-3:
            raise InputError("[fiducials] xy_mm: the fiducials lie on one line; an affine transformation needs "
                             "them spread over the format", path, line)


def _check_mark(mark: dict, path: Path, line: int | None) -> None:
    """The fiducial mark description is one the detector can draw (shape, polarity, positive sizes)."""
    from matching.fiducials.marks import DrawnMark, MarkDescriptionError

    try:
        DrawnMark(**mark)
    except TypeError as e:
        raise InputError(f"[fiducials] mark: {e}; keys are shape, diameter_mm, line_mm, polarity, dot_mm", path,
                         line) from None
    except (MarkDescriptionError, ValueError) as e:
        raise InputError(f"[fiducials] {e}", path, line) from None


def _check_distortion(radial_k, fmt, path: Path, line: int | None) -> None:
    """Radial distortion that a lens can have over the format: below MAX_RADIAL_FRACTION of the radius and a
    radius mapping that keeps increasing (else film points cannot be corrected)."""
    k1, k2, k3 = radial_k
    if fmt is None or not any(radial_k):
        return
    r = np.linspace(0.0, float(np.hypot(*fmt)) / 2, 200)
    dr = k1 * r**3 + k2 * r**5 + k3 * r**7
    slope = 1 + 3 * k1 * r**2 + 5 * k2 * r**4 + 7 * k3 * r**6
    worst = float(np.max(np.abs(dr[1:]) / r[1:]))
    if worst > MAX_RADIAL_FRACTION or np.any(slope <= 0):
        raise InputError(f"[distortion] radial_k {list(radial_k)} moves a point at the format corner by "
                         f"{dr[-1]:.3g} mm (radius {r[-1]:.1f} mm), not a lens's distortion; the coefficients are in "
                         f"mm^-2, mm^-4, mm^-6 (a calibration in normalised or um units must be converted)", path,
                         line)


def read_utf8(path: Path, encoding: str = "utf-8") -> str:
    """A text file, or an InputError naming the line of the first byte that is not UTF-8."""
    data = Path(path).read_bytes()
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b"\n") + 1
        raise InputError(f"byte 0x{data[e.start]:02x} is not UTF-8 text ({e.reason}); save the file as UTF-8",
                         path, line) from None


def _toml(path: Path) -> tuple[dict, str]:
    path = Path(path)
    if not path.is_file():
        raise missing_file(path)
    text = read_utf8(path)
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as e:
        line = getattr(e, "lineno", None)
        raise InputError(f"not valid TOML: {e}", path, line) from None


def _pair(d: dict, key: str, path: Path, text: str, table: str, default=None) -> tuple[float, float]:
    from .config import line_of_key

    v = d.get(key, default)
    if v is None:
        raise InputError(f"[{table}] {key} is missing; give two numbers, e.g. {key} = [0.0, 0.0]", path,
                         line_of_key(text, table, None))
    if (not isinstance(v, (list, tuple)) or len(v) != 2
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
        raise InputError(f"[{table}] {key} must be two numbers, got {v!r}", path, line_of_key(text, table, key))
    if not all(math.isfinite(float(x)) for x in v):
        raise InputError(f"[{table}] {key} must be two finite numbers, got {v!r}", path,
                         line_of_key(text, table, key))
    if key == "format_mm" and not all(float(x) > 0 for x in v):
        raise InputError(f"[{table}] format_mm must be two positive lengths (mm), got {v!r}", path,
                         line_of_key(text, table, key))
    return float(v[0]), float(v[1])


def _sensor(d: dict, path: Path, text: str) -> tuple[float, tuple[int, int]]:
    """The [sensor] table of a digital camera: pixel pitch (um) and size (width, height px)."""
    from .config import line_of_key

    s = d.get("sensor")
    if not isinstance(s, dict) or "pixel_pitch_um" not in s or "size_px" not in s:
        raise InputError("a digital camera needs a [sensor] table with size_px = [width, height] and "
                         "pixel_pitch_um", path, line_of_key(text, "sensor", None) if "sensor" in d else None)
    known = {"size_px", "pixel_pitch_um"}
    for k in s:
        if k not in known:
            raise InputError(f"[sensor] unknown key {k!r}; known: {', '.join(sorted(known))}", path,
                             line_of_key(text, "sensor", k))
    pitch = s["pixel_pitch_um"]
    if not _is_number(pitch) or not 0.1 <= pitch <= 100:
        raise InputError(f"[sensor] pixel_pitch_um must be the sensor's pixel size in um (0.1 to 100), got {pitch!r}",
                         path, line_of_key(text, "sensor", "pixel_pitch_um"))
    size = s["size_px"]
    if not isinstance(size, list) or len(size) != 2 or not all(isinstance(v, int) and not isinstance(v, bool)
                                                               and v > 0 for v in size):
        raise InputError(f"[sensor] size_px must be [width, height] in whole pixels, got {size!r}", path,
                         line_of_key(text, "sensor", "size_px"))
    return float(pitch), (int(size[0]), int(size[1]))


def read_camera(path: Path) -> CameraFile:
    """Read a camera file (docs/formats.md): focal length, principal point, distortion, fiducials or sensor."""
    from .config import line_of_key

    path = Path(path)
    d, text = _toml(path)
    known_tables = {"camera", "distortion", "fiducials", "sensor"}
    for t in d:
        if t not in known_tables:
            raise InputError(f"unknown table [{t}]; known: {', '.join(sorted(known_tables))}", path,
                             line_of_key(text, t, None))
    cam = d.get("camera")
    if not isinstance(cam, dict):
        raise InputError("the [camera] table is missing", path)
    known = {"name", "kind", "focal_length_mm", "ppa_mm", "ppbs_mm", "format_mm"}
    for k in cam:
        if k not in known:
            raise InputError(f"[camera] unknown key {k!r}; known: {', '.join(sorted(known))}", path,
                             line_of_key(text, "camera", k))
    kind = cam.get("kind", "film")
    if kind not in ("film", "digital"):
        raise InputError(f"[camera] kind must be 'film' or 'digital', got {kind!r}", path,
                         line_of_key(text, "camera", "kind"))
    f = cam.get("focal_length_mm")
    if not isinstance(f, (int, float)) or isinstance(f, bool) or not f > 0 or not math.isfinite(f):
        raise InputError(f"[camera] focal_length_mm must be a positive number, got {f!r}", path,
                         line_of_key(text, "camera", "focal_length_mm"))
    ppa = _pair(cam, "ppa_mm", path, text, "camera", (0.0, 0.0))
    ppbs = _pair(cam, "ppbs_mm", path, text, "camera", ppa)
    pitch = sensor = None
    if kind == "digital":
        pitch, sensor = _sensor(d, path, text)
        derived = (sensor[0] * pitch * 1e-3, sensor[1] * pitch * 1e-3)
        fmt = _pair(cam, "format_mm", path, text, "camera", None) if "format_mm" in cam else derived
        if any(abs(a - b) > pitch * 1e-3 for a, b in zip(fmt, derived)):
            raise InputError(f"[camera] format_mm {list(fmt)} is not the sensor's {sensor[0]} x {sensor[1]} px of "
                             f"{pitch:g} um ({derived[0]:.3f} x {derived[1]:.3f} mm); leave format_mm out for a "
                             f"digital camera, or correct it", path, line_of_key(text, "camera", "format_mm"))
    else:
        fmt = _pair(cam, "format_mm", path, text, "camera", None)

    dist = d.get("distortion", {})
    known = {"radial_k", "decentering_p", "radius_mm", "distortion_um"}
    for k in dist:
        if k not in known:
            raise InputError(f"[distortion] unknown key {k!r}; known: {', '.join(sorted(known))}", path,
                             line_of_key(text, "distortion", k))
    radial_k = (0.0, 0.0, 0.0)
    if "radius_mm" in dist or "distortion_um" in dist:
        r, du = dist.get("radius_mm"), dist.get("distortion_um")
        if not isinstance(r, list) or not isinstance(du, list) or len(r) != len(du):
            raise InputError("[distortion] radius_mm and distortion_um must be lists of the same length", path,
                             line_of_key(text, "distortion", "radius_mm"))
        try:
            radial_k = radial_k_from_table(r, du)
        except ValueError as e:
            raise InputError(f"[distortion] {e}", path, line_of_key(text, "distortion", "radius_mm")) from None
    if "radial_k" in dist:
        k = dist["radial_k"]
        if not isinstance(k, list) or not 1 <= len(k) <= 3 or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in k):
            raise InputError(f"[distortion] radial_k must be a list of 1 to 3 finite numbers (k1, k2, k3 in mm^-2, "
                             f"mm^-4, mm^-6), got {k!r}", path, line_of_key(text, "distortion", "radial_k"))
        radial_k = tuple(float(x) for x in list(k) + [0.0] * (3 - len(k)))
    dec = _pair(dist, "decentering_p", path, text, "distortion", (0.0, 0.0))
    _check_distortion(radial_k, fmt, path, line_of_key(text, "distortion", "radial_k" if "radial_k" in dist
                                                       else "radius_mm"))

    fid_ids: tuple[str, ...] = ()
    fid_xy = np.zeros((0, 2))
    mark: dict = {}
    data_strip = None
    template_path = None
    template_um = None
    if kind == "film" and "fiducials" in d:
        fids = d.get("fiducials")
        if not isinstance(fids, dict):
            raise InputError("[fiducials] must be a table with ids and xy_mm", path,
                             line_of_key(text, "fiducials", None))
        known = {"ids", "xy_mm", "template", "template_pixel_um", "mark", "data_strip_mm"}
        for k in fids:
            if k not in known:
                raise InputError(f"[fiducials] unknown key {k!r}; known: {', '.join(sorted(known))}", path,
                                 line_of_key(text, "fiducials", k))
        ids = fids.get("ids")
        xy = fids.get("xy_mm")
        if not isinstance(ids, list) or not isinstance(xy, list) or len(ids) != len(xy) or len(ids) < 3:
            raise InputError("[fiducials] ids and xy_mm must be lists of the same length (at least 3)", path,
                             line_of_key(text, "fiducials", "xy_mm"))
        try:
            fid_xy = np.array(xy, float).reshape(len(ids), 2)
        except (TypeError, ValueError):
            raise InputError("[fiducials] xy_mm must be a list of [x, y] pairs", path,
                             line_of_key(text, "fiducials", "xy_mm")) from None
        fid_ids = tuple(str(i) for i in ids)
        if len(set(fid_ids)) != len(fid_ids):
            raise InputError("[fiducials] ids has duplicates", path, line_of_key(text, "fiducials", "ids"))
        _check_fiducial_positions(fid_xy, fmt, path, line_of_key(text, "fiducials", "xy_mm"))
        mark = fids.get("mark", {})
        if not isinstance(mark, dict):
            raise InputError("[fiducials] mark must be a table, e.g. { shape = \"dot_ring\", diameter_mm = 1.6 }",
                             path, line_of_key(text, "fiducials", "mark"))
        mark = dict(mark)
        if mark:
            _check_mark(mark, path, line_of_key(text, "fiducials", "mark"))
        if "data_strip_mm" in fids:
            ds = fids["data_strip_mm"]
            line = line_of_key(text, "fiducials", "data_strip_mm")
            if not isinstance(ds, list) or len(ds) != 4 or not all(_is_number(v) for v in ds):
                raise InputError(f"[fiducials] data_strip_mm must be [x_min, x_max, y_min, y_max] in film mm, got "
                                 f"{ds!r}", path, line)
            data_strip = tuple(float(v) for v in ds)
            x0, x1, y0, y1 = data_strip
            if not (x0 < x1 and y0 < y1):
                raise InputError(f"[fiducials] data_strip_mm {list(data_strip)} is not a rectangle: it needs "
                                 f"x_min < x_max and y_min < y_max (film mm)", path, line)
            if fmt is not None and max(abs(v) for v in data_strip) > 0.75 * max(fmt):
                raise InputError(f"[fiducials] data_strip_mm {list(data_strip)} lies beyond the film of a {fmt[0]:g} "
                                 f"x {fmt[1]:g} mm format; give it in film mm from the format centre", path, line)
        if "template" in fids:
            template_path = (path.parent / fids["template"]).resolve()
            if not template_path.is_file():
                raise InputError(f"[fiducials] template {fids['template']!r} not found next to the camera file",
                                 path, line_of_key(text, "fiducials", "template"))
            template_um = float(fids.get("template_pixel_um", 0.0)) or None
            if template_um is None:
                raise InputError("[fiducials] template_pixel_um is needed with a template image", path,
                                 line_of_key(text, "fiducials", "template"))
        if not mark and template_path is None:
            raise InputError("[fiducials] give a mark description or a template image", path,
                             line_of_key(text, "fiducials", None))
    camera = Camera(name=str(cam.get("name", path.stem)), focal_mm=float(f), pp_mm=ppbs, radial_k=radial_k,
                    decentering_p=dec, format_mm=fmt, fiducial_ids=fid_ids, fiducials_mm=fid_xy,
                    pixel_pitch_um=pitch, sensor_px=sensor)
    return CameraFile(camera=camera, kind=kind, mark=mark, template_path=template_path,
                      template_pixel_um=template_um, ppa_mm=ppa, data_strip_mm=data_strip)


# ----------------------------------------------------------------------------------------------------------
# POS


@dataclass
class PosTable:
    """POS rows as read (angles converted to radians, positions as given)."""

    path: Path
    lines: list[int]
    image_ids: list[str]
    time_s: np.ndarray  # (m,) s; NaN where the file gives no time
    position: np.ndarray  # (m, 3): x, y, z in the project CRS, or lat, lon (deg), h
    position_kind: str  # "projected" or "geodetic"
    angles_rad: np.ndarray  # (m, 3) (phi, omega, kappa) or (roll, pitch, heading); NaN without attitudes
    angle_kind: str  # "phi_omega_kappa", "roll_pitch_heading" or "none" (positions only)
    strip: np.ndarray | None
    sigma_xyz_m: np.ndarray | None
    sigma_angle_rad: np.ndarray | None
    header_line: int = 1  # the header's line in the file


def _angle_columns(table: Table, names: tuple[str, str, str]) -> tuple[np.ndarray, str] | None:
    found = []
    for n in names:
        cols = [(u, f"{n}_{u}") for u in ANGLE_UNITS if f"{n}_{u}" in table.columns]
        if len(cols) > 1:
            raise InputError(f"angle {n!r} is given twice ({', '.join(c for _, c in cols)}); keep one",
                             table.path, table.header_line)
        found.append(cols[0] if cols else None)
    if all(c is None for c in found):
        return None
    if any(c is None for c in found):
        missing = [n for n, c in zip(names, found) if c is None]
        raise InputError(f"attitude columns incomplete: missing {', '.join(missing)} (with _deg, _rad or _gon)",
                         table.path, table.header_line)
    values = np.column_stack([table.numbers(col) * ANGLE_UNITS[u] for u, col in found])
    units = {u for u, _ in found}
    if units == {"rad"} and np.abs(values).max() > 2 * math.pi:
        i = int(np.argmax(np.abs(values).max(axis=1)))
        raise InputError(f"angles declared in radians but {np.abs(values[i]).max():.3f} exceeds 2 pi; "
                         f"are they degrees? rename the columns to *_deg", table.path, table.line_of(i))
    return values, "|".join(sorted(units))


# column names of the exterior-orientation exports of POS post-processing software (whitespace tables with
# a header line such as "EVENT TIME EASTING NORTHING HEIGHT OMEGA PHI KAPPA"), mapped to ours
EO_EXPORT_COLUMNS = {
    "image": ("event", "id", "image", "photo", "photo_id", "frame", "name"),
    "time_s": ("time", "gps_time", "gpstime", "time(s)", "time_s", "event_time", "sow"),
    "x_m": ("easting", "x", "east", "x_m"), "y_m": ("northing", "y", "north", "y_m"),
    "z_m": ("height", "h", "z", "ellipsoid_height", "ortho_height", "altitude", "z_m", "elevation"),
    "lat": ("latitude", "lat"), "lon": ("longitude", "lon", "long"),
    "omega": ("omega",), "phi": ("phi",), "kappa": ("kappa",),
    "roll": ("roll",), "pitch": ("pitch",), "heading": ("heading", "yaw"),
}


def read_pos_eo_export(path: Path, angle_unit: str = "deg") -> PosTable:
    """Read a POS post-processing EO export: a whitespace table with a header line naming event, time, position
    (easting/northing/height or latitude/longitude/height) and attitude (omega/phi/kappa or roll/pitch/heading).

    Angles are in `angle_unit` (deg, rad or gon); lines before the header and '#' lines are skipped."""
    path = Path(path)
    if not path.is_file():
        raise missing_file(path)
    if angle_unit not in ANGLE_UNITS:
        raise InputError(f"angle unit must be one of {', '.join(ANGLE_UNITS)}, got {angle_unit!r}", path)
    lines = path.read_text(encoding="utf-8-sig", errors="replace").splitlines()
    lookup = {alias: ours for ours, aliases in EO_EXPORT_COLUMNS.items() for alias in aliases}
    header_at, mapping = None, None
    for i, line in enumerate(lines):
        words = [w.strip().lower().replace("-", "_") for w in line.replace(",", " ").split()]
        found = {lookup[w]: k for k, w in enumerate(words) if w in lookup}
        if "image" in found and "time_s" in found and (("x_m" in found and "y_m" in found) or
                                                       ("lat" in found and "lon" in found)):
            header_at, mapping = i, found
            break
    if header_at is None:
        raise InputError("no header line naming event/id, time, position and attitude columns was found; "
                         "expected e.g. 'EVENT TIME EASTING NORTHING HEIGHT OMEGA PHI KAPPA'", path)
    geodetic = "lat" in mapping
    pos_cols = ("lat", "lon", "z_m") if geodetic else ("x_m", "y_m", "z_m")
    att = ("phi", "omega", "kappa") if all(k in mapping for k in ("phi", "omega", "kappa")) else \
        ("roll", "pitch", "heading") if all(k in mapping for k in ("roll", "pitch", "heading")) else None
    if att is None or "z_m" not in mapping:
        raise InputError("the header needs a height and omega/phi/kappa or roll/pitch/heading columns", path,
                         header_at + 1)
    ids, times, pos, ang, rows_at = [], [], [], [], []
    f = ANGLE_UNITS[angle_unit]
    for i in range(header_at + 1, len(lines)):
        w = lines[i].replace(",", " ").split()
        if not w or w[0].startswith("#"):
            continue
        if len(w) <= max(mapping.values()):
            raise InputError(f"{len(w)} values but the header names column {max(mapping.values()) + 1}", path, i + 1)
        try:
            vals = {k: float(w[c]) for k, c in mapping.items() if k != "image"}
        except ValueError as e:
            raise InputError(f"not a number: {e}", path, i + 1) from None
        ids.append(w[mapping["image"]])
        times.append(vals["time_s"])
        pos.append([vals[c] for c in pos_cols])
        ang.append([vals[c] * f for c in att])
        rows_at.append(i + 1)
    if not ids:
        raise InputError("no data rows below the header", path, header_at + 1)
    seen = {}
    for k, im in enumerate(ids):
        if im in seen:
            raise InputError(f"duplicate event {im!r} (first on line {rows_at[seen[im]]})", path, rows_at[k])
        seen[im] = k
    position = np.array(pos, float)
    if geodetic and np.any(np.abs(position[:, 0]) > 90):
        k = int(np.flatnonzero(np.abs(position[:, 0]) > 90)[0])
        raise InputError(f"latitude {position[k, 0]} is beyond +/-90: are latitude and longitude swapped?", path,
                         rows_at[k])
    angles = np.array(ang, float)
    if angle_unit == "rad" and np.abs(angles).max() > 2 * math.pi:
        raise InputError("angles declared in radians exceed 2 pi; are they degrees? set [import] pos_angle_unit",
                         path, header_at + 1)
    return PosTable(path=path, lines=rows_at, image_ids=ids, time_s=np.array(times), position=position,
                    position_kind="geodetic" if geodetic else "projected", angles_rad=angles,
                    angle_kind="phi_omega_kappa" if att[0] == "phi" else "roll_pitch_heading", strip=None,
                    sigma_xyz_m=None, sigma_angle_rad=None, header_line=header_at + 1)


def read_pos(path: Path) -> PosTable:
    """Read a POS file: image id, time, antenna position, attitude, optional strip and sigmas."""
    t = read_table(path, ["image"])
    ids = t.text("image")
    _unique(t, ids, "image")
    # the exposure time is optional (a photo index, drone EXIF): NaN, and the POS model then has no drift terms
    time_s = t.numbers("time_s") if t.has("time_s") else np.full(len(ids), np.nan)
    if all(t.has(c) for c in ("x_m", "y_m", "z_m")):
        position = np.column_stack([t.numbers("x_m"), t.numbers("y_m"), t.numbers("z_m")])
        kind = "projected"
    elif all(t.has(c) for c in ("lat_deg", "lon_deg", "h_m")):
        position = np.column_stack([t.numbers("lat_deg"), t.numbers("lon_deg"), t.numbers("h_m")])
        kind = "geodetic"
        bad = np.flatnonzero(np.abs(position[:, 0]) > 90)
        if bad.size:
            raise InputError(f"lat_deg {position[bad[0], 0]} is beyond +/-90: are lat_deg and lon_deg swapped?",
                             t.path, t.line_of(bad[0]))
    else:
        raise InputError("no position columns: give x_m,y_m,z_m (project CRS) or lat_deg,lon_deg,h_m", t.path,
                         t.header_line)
    opk = _angle_columns(t, ("phi", "omega", "kappa"))
    rph = _angle_columns(t, ("roll", "pitch", "heading"))
    if opk and rph:
        raise InputError("both phi/omega/kappa and roll/pitch/heading columns are given; keep one set", t.path,
                         t.header_line)
    # attitudes are optional (GNSS only): NaN, and the approximate attitudes come from the tie points
    angles = (opk or rph)[0] if (opk or rph) else np.full((len(ids), 3), np.nan)
    strip = t.integers("strip") if t.has("strip") else None
    sigma_xyz = None
    if t.has("sigma_xyz_m"):
        s = t.numbers("sigma_xyz_m")
        sigma_xyz = np.column_stack([s, s, s])
    elif all(t.has(c) for c in ("sigma_x_m", "sigma_y_m", "sigma_z_m")):
        sigma_xyz = np.column_stack([t.numbers("sigma_x_m"), t.numbers("sigma_y_m"), t.numbers("sigma_z_m")])
    sigma_ang = None
    for u, f in ANGLE_UNITS.items():
        if t.has(f"sigma_angle_{u}"):
            s = t.numbers(f"sigma_angle_{u}") * f
            sigma_ang = np.column_stack([s, s, s])
    for name, s in (("sigma_xyz_m", sigma_xyz), ("sigma_angle", sigma_ang)):
        if s is not None and np.any(s <= 0):
            i = int(np.flatnonzero(np.any(s <= 0, axis=1))[0])
            raise InputError(f"{name} must be positive", t.path, t.line_of(i))
    return PosTable(path=t.path, lines=t.lines, image_ids=ids, time_s=time_s, position=position,
                    position_kind=kind, angles_rad=angles,
                    angle_kind="phi_omega_kappa" if opk else "roll_pitch_heading" if rph else "none", strip=strip,
                    sigma_xyz_m=sigma_xyz, sigma_angle_rad=sigma_ang, header_line=t.header_line)


# ----------------------------------------------------------------------------------------------------------
# ground points and image measurements


@dataclass
class GcpTable:
    """Surveyed points as read."""

    path: Path
    lines: list[int]
    ids: list[str]
    xyz: np.ndarray  # complete: approximate planimetry / height where a coordinate is not surveyed
    sigma_xyz_m: np.ndarray
    is_check: np.ndarray
    surveyed: np.ndarray = None  # (n, 3) bool: the coordinates that control (or are checked)


GCP_CLASSES = {"full": (True, True, True), "xy": (True, True, False), "z": (False, False, True)}


def read_gcps(path: Path) -> GcpTable:
    """Read ground control and check points: id, x, y, z, sigmas, role (control | check) and the optional class
    (full | xy | z: which coordinates are surveyed; an xy point may leave z empty, a z point gives approximate
    x, y to place it)."""
    t = read_table(path, ["id", "x_m", "y_m", "z_m", "role"])
    ids = t.text("id")
    _unique(t, ids, "point id")
    classes = list(t.columns["class"]) if t.has("class") else ["full"] * len(t)  # empty: full
    for i, c in enumerate(classes):
        if (c or "full") not in GCP_CLASSES:
            raise InputError(f"class must be full, xy or z, got {c!r}", t.path, t.line_of(i))
    surveyed = np.array([GCP_CLASSES[c or "full"] for c in classes], bool).reshape(-1, 3)
    x, y = t.numbers("x_m", math.nan), t.numbers("y_m", math.nan)
    z = t.numbers("z_m", math.nan)
    xyz = np.column_stack([x, y, z])
    for i in range(len(t)):
        if not np.all(np.isfinite(xyz[i, :2])):
            raise InputError("x_m and y_m are needed for every point (approximate ones for a height point of "
                             "class z: they place it)", t.path, t.line_of(i))
        if surveyed[i, 2] and not np.isfinite(xyz[i, 2]):
            raise InputError("z_m is empty: give the height, or class = xy for a planimetric point", t.path,
                             t.line_of(i))
    if np.any(~np.isfinite(z)):
        # planimetric points: an approximate height (the median of the others) places them in the local frame
        known = z[np.isfinite(z)]
        xyz[~np.isfinite(z), 2] = float(np.median(known)) if known.size else 0.0
    sig = np.column_stack([t.numbers("sigma_x_m", 0.0), t.numbers("sigma_y_m", 0.0), t.numbers("sigma_z_m", 0.0)])
    if np.any(sig < 0):
        i = int(np.flatnonzero(np.any(sig < 0, axis=1))[0])
        raise InputError("sigmas must be >= 0 (0 makes a fixed control point)", t.path, t.line_of(i))
    roles = t.text("role")
    for i, r in enumerate(roles):
        if r not in ("control", "check"):
            raise InputError(f"role must be 'control' or 'check', got {r!r}", t.path, t.line_of(i))
    return GcpTable(path=t.path, lines=t.lines, ids=ids, xyz=xyz, sigma_xyz_m=sig,
                    is_check=np.array([r == "check" for r in roles]), surveyed=surveyed)


GEODETIC_KINDS = ("slope_distance", "horizontal_distance", "height_difference")


@dataclass
class GeodeticTable:
    """Ground measurements between points as read (geodetic.csv)."""

    path: Path
    lines: list[int]
    kinds: list[str]
    from_ids: list[str]
    to_ids: list[str]
    value_m: np.ndarray  # (n,) m (height difference: h_to - h_from)
    sigma_m: np.ndarray  # (n,) m


def read_geodetic(path: Path) -> GeodeticTable:
    """Read geodetic observations between object points: kind (slope_distance | horizontal_distance |
    height_difference), from, to (point ids), value_m, sigma_m."""
    t = read_table(path, ["kind", "from", "to", "value_m", "sigma_m"])
    kinds, a, b = t.text("kind"), t.text("from"), t.text("to")
    value, sigma = t.numbers("value_m"), t.numbers("sigma_m")
    for i in range(len(t)):
        if kinds[i] not in GEODETIC_KINDS:
            raise InputError(f"kind must be one of {', '.join(GEODETIC_KINDS)}, got {kinds[i]!r}", t.path,
                             t.line_of(i))
        if not a[i] or not b[i] or a[i] == b[i]:
            raise InputError(f"from and to must name two different points, got {a[i]!r} and {b[i]!r}", t.path,
                             t.line_of(i))
        if not (np.isfinite(sigma[i]) and sigma[i] > 0):
            raise InputError(f"sigma_m must be a positive number of metres, got {sigma[i]!r}", t.path, t.line_of(i))
        if kinds[i] != "height_difference" and not value[i] > 0:
            raise InputError(f"a {kinds[i]} must be positive (m), got {value[i]!r}", t.path, t.line_of(i))
    return GeodeticTable(path=t.path, lines=t.lines, kinds=kinds, from_ids=a, to_ids=b, value_m=value,
                         sigma_m=sigma)


@dataclass
class MeasurementTable:
    """Image measurements as read: in scan pixels (col, row) or film mm (x, y)."""

    path: Path
    lines: list[int]
    point_ids: list[str]
    image_ids: list[str]
    xy: np.ndarray  # (n, 2) col/row px or x/y mm
    sigma: np.ndarray  # (n,) px or mm
    unit: str  # "px" or "mm"


def _measurements(t: Table, cols: tuple[str, str], sigma_col: str, sigma_scale: float, default_sigma: float,
                  unit: str) -> MeasurementTable:
    pts, imgs = t.text("point"), t.text("image")
    _unique(t, list(zip(pts, imgs)), "measurement (point, image)")
    xy = np.column_stack([t.numbers(cols[0]), t.numbers(cols[1])])
    sigma = t.numbers(sigma_col, default_sigma) * sigma_scale
    if np.any(sigma <= 0):
        i = int(np.flatnonzero(sigma <= 0)[0])
        raise InputError(f"{sigma_col} must be positive", t.path, t.line_of(i))
    return MeasurementTable(path=t.path, lines=t.lines, point_ids=pts, image_ids=imgs, xy=xy, sigma=sigma,
                            unit=unit)


def read_image_points_px(path: Path, default_sigma_px: float = 0.5) -> MeasurementTable:
    """Read manual image measurements in scan pixels: point, image, col_px, row_px, [sigma_px]."""
    t = read_table(path, ["point", "image", "col_px", "row_px"])
    return _measurements(t, ("col_px", "row_px"), "sigma_px", 1.0, default_sigma_px, "px")


def read_film_points(path: Path, default_sigma_um: float = 6.0) -> MeasurementTable:
    """Read image coordinates already in film mm: point, image, x_mm, y_mm, [sigma_um]."""
    t = read_table(path, ["point", "image", "x_mm", "y_mm"])
    return _measurements(t, ("x_mm", "y_mm"), "sigma_um", 1e-3, default_sigma_um, "mm")


@dataclass
class FiducialTable:
    """Manual fiducial measurements: image, fiducial id, col, row (scan pixels)."""

    path: Path
    lines: list[int]
    image_ids: list[str]
    fiducial_ids: list[str]
    colrow_px: np.ndarray


def read_manual_fiducials(path: Path, fiducial_ids: tuple[str, ...]) -> FiducialTable:
    """Read a manual fiducial override file; fiducial ids must be the camera's."""
    t = read_table(path, ["image", "fiducial", "col_px", "row_px"])
    imgs, fids = t.text("image"), t.text("fiducial")
    _unique(t, list(zip(imgs, fids)), "(image, fiducial)")
    for i, f in enumerate(fids):
        if f not in fiducial_ids:
            raise InputError(f"fiducial {f!r} is not one of the camera's ({', '.join(fiducial_ids)})", t.path,
                             t.line_of(i))
    return FiducialTable(path=t.path, lines=t.lines, image_ids=imgs, fiducial_ids=fids,
                         colrow_px=np.column_stack([t.numbers("col_px"), t.numbers("row_px")]))


# ----------------------------------------------------------------------------------------------------------
# known POS calibration (for the adjustment's "calibrated" mode)

POS_CALIBRATION_KEYS = {"lever_arm_m", "boresight_deg", "grouping", "gnss_shift_m", "gnss_drift_m_s",
                        "imu_shift_deg", "imu_drift_deg_s"}


def read_pos_calibration(path: Path, n_groups: int | None = None):
    """A known POS calibration (TOML): lever arm, boresight and per-strip (or block) shifts and drifts."""
    from adjustment.posmodel import Grouping, PosCalibration

    from .config import line_of_key

    path = Path(path)
    d, text = _toml(path)
    for k in d:
        if k not in POS_CALIBRATION_KEYS:
            raise InputError(f"unknown key {k!r}; known: {', '.join(sorted(POS_CALIBRATION_KEYS))}", path,
                             line_of_key(text, None, k))
    try:
        grouping = Grouping(d.get("grouping", "strip"))
    except ValueError:
        raise InputError(f"grouping must be strip, block or none, got {d.get('grouping')!r}", path,
                         line_of_key(text, None, "grouping")) from None

    def vec(key, scale=1.0):
        v = d.get(key, [0.0, 0.0, 0.0])
        if not isinstance(v, list) or len(v) != 3 or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
            raise InputError(f"{key} must be three finite numbers, got {v!r}", path, line_of_key(text, None, key))
        return tuple(float(x) * scale for x in v)

    def row_text(key):
        return "[phi, omega, kappa]" if key.startswith("imu_") else "[x, y, z]"

    def rows(key, scale=1.0):
        if key not in d:
            return None
        try:
            a = np.array(d[key], float) * scale
            if not np.all(np.isfinite(a)):
                raise ValueError("not finite")
        except (TypeError, ValueError):
            raise InputError(f"{key} must be a list of {row_text(key)} rows", path,
                             line_of_key(text, None, key)) from None
        if a.ndim != 2 or a.shape[1] != 3 or (n_groups is not None and a.shape[0] != n_groups):
            raise InputError(f"{key} needs one {row_text(key)} row per {grouping.value} group"
                             f"{f' ({n_groups})' if n_groups is not None else ''}, got shape {a.shape}", path,
                             line_of_key(text, None, key))
        return a

    deg = math.pi / 180.0
    return PosCalibration(lever_arm_m=vec("lever_arm_m"), boresight_rad=vec("boresight_deg", deg), grouping=grouping,
                          gnss_shift_m=rows("gnss_shift_m"), gnss_drift_m_s=rows("gnss_drift_m_s"),
                          imu_shift_rad=rows("imu_shift_deg", deg), imu_drift_rad_s=rows("imu_drift_deg_s", deg))
