"""Camera calibration data -> a plain dict in the camera.toml layout (docs/formats.md), and that dict
written as TOML text.

Two sources are read:

* ``camera_model_intrinsics.csv`` as used by hipp / the HISTORY experiment (one row: ``focal_length`` in
  mm, ``pixel_pitch`` of the scan in mm, ``<position>_x_mm, <position>_y_mm`` for the midside and corner
  fiducials, ``principal_point_x_mm, principal_point_y_mm`` = the calibrated principal point of
  symmetry). Empty or ``nan`` fiducial pairs mean "no such fiducial";
* the text of a USGS *Report of Calibration of Aerial Mapping Camera* (pdftotext output of a digital
  report, or a transcription of a scanned one): sections "Calibrated Focal Length", "Radial Distortion"
  (field angle in degrees and the mean distortion in um), "Principal Points and Fiducial Coordinates",
  and the "Distances Between Fiducial Marks" used to check the coordinates.

USGS reports give fiducial coordinates with the principal point of autocollimation as origin, viewed
emulsion up with the data strip on the left: our film frame. Other certificates (e.g. Wild Heerbrugg,
"seen on image plane frame", y down) use other frames and are not read here.
"""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path

from .errors import InputError

FIDUCIAL_POSITIONS = ("midside_left", "midside_top", "midside_right", "midside_bottom",
                      "corner_top_left", "corner_top_right", "corner_bottom_left", "corner_bottom_right")
# USGS numbering of the fiducials (report diagram: viewed emulsion up, data strip on the left)
USGS_ID_OF_POSITION = {"corner_bottom_left": "1", "corner_top_right": "2", "corner_top_left": "3",
                       "corner_bottom_right": "4", "midside_left": "5", "midside_right": "6",
                       "midside_top": "7", "midside_bottom": "8"}

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)"


def _number(text: str, path: Path, line: int, column: str) -> float | None:
    """A CSV cell as a float; None when empty or 'nan'."""
    t = text.strip()
    if t == "" or t.lower() == "nan":
        return None
    try:
        v = float(t)
    except ValueError:
        raise InputError(f"column {column!r}: {t!r} is not a number", path, line) from None
    if not math.isfinite(v):
        raise InputError(f"column {column!r}: {t!r} is not a finite number", path, line)
    return v


def _check_focal(f: float | None, path: Path, line: int | None, where: str) -> float:
    if f is None:
        raise InputError(f"{where}: the focal length is missing; give the calibrated focal length in mm", path, line)
    if not 10.0 <= f <= 3000.0:
        raise InputError(f"{where}: focal length {f:g} is not in mm (expected 10..3000 mm for an aerial camera)",
                         path, line)
    return f


def read_intrinsics_csv(path: str | Path, *, ids: str = "position", name: str | None = None,
                        format_mm: tuple[float, float] | None = None, mark: dict | None = None) -> dict:
    """camera.toml dict from a hipp/HISTORY camera_model_intrinsics.csv; fiducial ids 'position' or 'usgs'."""
    path = Path(path)
    if ids not in ("position", "usgs"):
        raise InputError(f"ids must be 'position' or 'usgs', got {ids!r}", path)
    rows = _csv_rows(path)
    if len(rows) < 2:
        raise InputError("expected a header line and one line of values", path, len(rows) or None)
    header, values = rows[0], rows[1]
    if len(rows) > 2:
        raise InputError(f"{len(rows) - 1} lines of values; this file describes one camera (one line)", path, 3)
    if len(values) != len(header):
        raise InputError(f"{len(values)} values for {len(header)} header columns", path, 2)
    cells = {h.strip(): v for h, v in zip(header, values)}
    known = {"focal_length", "pixel_pitch", "principal_point_x_mm", "principal_point_y_mm"}
    known |= {f"{p}_{a}_mm" for p in FIDUCIAL_POSITIONS for a in "xy"}
    unknown = [h for h in cells if h not in known]
    if unknown:
        raise InputError(f"unknown column(s) {', '.join(map(repr, unknown))}; known: focal_length, pixel_pitch, "
                         f"<position>_x_mm/_y_mm for {', '.join(FIDUCIAL_POSITIONS)}, principal_point_x_mm/_y_mm",
                         path, 1)
    if "focal_length" not in cells:
        raise InputError("missing column 'focal_length' (mm)", path, 1)
    f = _check_focal(_number(cells["focal_length"], path, 2, "focal_length"), path, 2, "column 'focal_length'")
    camera: dict = {"name": name or path.parent.name or path.stem, "kind": "film", "focal_length_mm": f}
    ppx = _number(cells.get("principal_point_x_mm", ""), path, 2, "principal_point_x_mm")
    ppy = _number(cells.get("principal_point_y_mm", ""), path, 2, "principal_point_y_mm")
    if (ppx is None) != (ppy is None):
        raise InputError("principal_point_x_mm and principal_point_y_mm must both be given or both be empty", path, 2)
    if ppx is not None:
        _check_film_mm(ppx, ppy, path, 2, "principal_point", limit=5.0)
        camera["ppbs_mm"] = [ppx, ppy]
    if format_mm is not None:
        camera["format_mm"] = [float(format_mm[0]), float(format_mm[1])]
    out: dict = {"camera": camera}
    fid_ids, fid_xy = [], []
    for p in FIDUCIAL_POSITIONS:
        cx, cy = f"{p}_x_mm", f"{p}_y_mm"
        if cx not in cells and cy not in cells:
            continue
        x = _number(cells.get(cx, ""), path, 2, cx)
        y = _number(cells.get(cy, ""), path, 2, cy)
        if (x is None) != (y is None):
            raise InputError(f"fiducial {p}: {cx!r} and {cy!r} must both be given or both be empty", path, 2)
        if x is None:
            continue
        _check_film_mm(x, y, path, 2, p, limit=200.0)
        fid_ids.append(USGS_ID_OF_POSITION[p] if ids == "usgs" else p)
        fid_xy.append([x, y])
    if fid_ids:
        fid: dict = {"ids": fid_ids, "xy_mm": fid_xy}
        if mark:
            fid["mark"] = dict(mark)
        out["fiducials"] = fid
    return out


def scan_pixel_um_from_intrinsics_csv(path: str | Path) -> float | None:
    """The scan pixel size (um) of a camera_model_intrinsics.csv ('pixel_pitch' in mm), None if absent."""
    path = Path(path)
    rows = _csv_rows(path)
    if len(rows) < 2:
        raise InputError("expected a header line and one line of values", path)
    cells = {h.strip(): v for h, v in zip(rows[0], rows[1])}
    p = _number(cells.get("pixel_pitch", ""), path, 2, "pixel_pitch")
    if p is None:
        return None
    if not 0.001 <= p <= 0.2:
        raise InputError(f"column 'pixel_pitch': {p:g} is not a scan pixel size in mm (expected 0.001..0.2)", path, 2)
    return p * 1000.0


def _csv_rows(path: Path) -> list[list[str]]:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as e:
        raise InputError(f"cannot read the file ({e.strerror})", path) from None
    return [r for r in csv.reader(text.splitlines()) if r and not r[0].lstrip().startswith("#")]


def _check_film_mm(x: float, y: float, path: Path, line: int, what: str, limit: float) -> None:
    if abs(x) > limit or abs(y) > limit:
        raise InputError(f"{what}: ({x:g}, {y:g}) is not a film coordinate in mm (|value| <= {limit:g})", path, line)


# ---------------------------------------------------------------------------------------------------
# USGS Report of Calibration, as text


def read_usgs_report_text(path: str | Path, *, format_mm: tuple[float, float] | None = None,
                          mark: dict | None = None, distance_tol_mm: float = 0.003) -> dict:
    """camera.toml dict from the text of a USGS Report of Calibration (pdftotext output or a transcription)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise InputError(f"cannot read the file ({e.strerror})", path) from None
    return parse_usgs_report_text(text, path, format_mm=format_mm, mark=mark, distance_tol_mm=distance_tol_mm)


def parse_usgs_report_text(text: str, path: str | Path = "<report>", *, format_mm: tuple[float, float] | None = None,
                           mark: dict | None = None, distance_tol_mm: float = 0.003) -> dict:
    """camera.toml dict from USGS report text; ``path`` names the source in error messages."""
    path = Path(path)
    lines = text.replace("\u2212", "-").splitlines()
    two_numbers = re.compile(rf"({_NUM})\s*(?:mm)?\s+({_NUM})\s*(?:mm)?\s*$", re.I)

    focal, focal_line = None, None
    camera_type = lens_type = camera_serial = None
    ppa = ppbs = None
    for i, raw in enumerate(lines, 1):
        line = raw.strip()
        m = re.search(rf"calibrated\s+focal\s+length\s*[:=]?\s*({_NUM})\s*mm", line, re.I)
        if m and focal is None:
            focal, focal_line = float(m.group(1)), i
        m = re.search(r"camera\s+type\s*:?\s*(.+?)(?:\s{2,}|\s+camera\s+serial|$)", line, re.I)
        if m and camera_type is None:
            camera_type = m.group(1).rstrip("*# ").strip()
        m = re.search(r"camera\s+serial\s+no\.?\s*:?\s*(\S+)", line, re.I)
        if m and camera_serial is None:
            camera_serial = m.group(1)
        m = re.search(r"lens\s+type\s*:?\s*(.+?)(?:\s{2,}|\s+lens\s+serial|$)", line, re.I)
        if m and lens_type is None:
            lens_type = m.group(1).strip()
        low = line.lower()
        m2 = two_numbers.search(line)
        if m2 and "autocollimation" in low and not low.startswith("indicated"):
            ppa = [float(m2.group(1)), float(m2.group(2))]
        elif m2 and ("point of symmetry" in low or low.startswith("calibrated principal point")):
            ppbs = [float(m2.group(1)), float(m2.group(2))]
    focal = _check_focal(focal, path, focal_line, "'Calibrated Focal Length'")

    name = " ".join(v for v in (camera_type, f"no. {camera_serial}" if camera_serial else None,
                                f"lens {lens_type}" if lens_type else None) if v) or path.stem
    camera: dict = {"name": name, "kind": "film", "focal_length_mm": focal}
    if ppa is not None:
        camera["ppa_mm"] = ppa
    if ppbs is not None:
        camera["ppbs_mm"] = ppbs
    if format_mm is not None:
        camera["format_mm"] = [float(format_mm[0]), float(format_mm[1])]
    out: dict = {"camera": camera}

    # II. Radial Distortion: rows "field angle (deg)  mean Dc (um)  Dc per azimuth ..."
    radius, dist = [], []
    start = _find(lines, r"radial\s+distortion")
    if start is not None:
        row = re.compile(rf"^\s*({_NUM})((?:\s+{_NUM}){{1,8}})\s*$")
        for i in range(start + 1, len(lines)):
            line = lines[i].strip()
            m = row.match(line)
            if not m:
                if radius and line:
                    break
                continue
            angle = float(m.group(1))
            mean_um = float(m.group(2).split()[0])
            if not 0.0 <= angle < 60.0:
                raise InputError(f"radial distortion: field angle {angle:g} deg is not in 0..60 deg", path, i + 1)
            if abs(mean_um) > 500.0:
                raise InputError(f"radial distortion: {mean_um:g} um is implausible (> 0.5 mm)", path, i + 1)
            radius.append(round(focal * math.tan(math.radians(angle)), 4))
            dist.append(mean_um)
        if radius:
            out["distortion"] = {"radius_mm": radius, "distortion_um": dist}

    # VII. fiducial marks: rows "id  x [mm]  y [mm]"
    start = _find(lines, r"^\s*fiducial\s+marks?\s*$")
    if start is None:
        raise InputError("no 'Fiducial Marks' table found; this reader understands USGS Reports of Calibration "
                         "(section VII. Principal Points and Fiducial Coordinates)", path)
    fid_ids, fid_xy, fid_lines = [], [], {}
    row = re.compile(rf"^\s*(\w+)\s+({_NUM})\s*(?:mm)?\s+({_NUM})\s*(?:mm)?\s*$", re.I)
    for i in range(start + 1, len(lines)):
        line = lines[i].strip()
        m = row.match(line)
        if not m:
            if fid_ids and line:
                break
            continue
        fid, x, y = m.group(1), float(m.group(2)), float(m.group(3))
        if fid in fid_lines:
            raise InputError(f"fiducial {fid} is listed twice (also on line {fid_lines[fid]})", path, i + 1)
        _check_film_mm(x, y, path, i + 1, f"fiducial {fid}", limit=200.0)
        fid_ids.append(fid)
        fid_xy.append([x, y])
        fid_lines[fid] = i + 1
    if len(fid_ids) < 3:
        raise InputError(f"the 'Fiducial Marks' table has {len(fid_ids)} rows; at least 3 are needed", path,
                         start + 1)
    fid_table: dict = {"ids": fid_ids, "xy_mm": fid_xy}
    if mark:
        fid_table["mark"] = dict(mark)
    out["fiducials"] = fid_table

    # VIII. distances between fiducial marks: "1-2: 311.128 mm" -> check the coordinates
    start = _find(lines, r"distances\s+between\s+fiducial")
    if start is not None:
        xy = dict(zip(fid_ids, fid_xy))
        pair = re.compile(rf"(\w+)\s*-\s*(\w+)\s*:?\s*({_NUM})\s*mm", re.I)
        for i in range(start + 1, len(lines)):
            for m in pair.finditer(lines[i]):
                a, b, d_report = m.group(1), m.group(2), float(m.group(3))
                if a not in xy or b not in xy:
                    continue
                d = math.dist(xy[a], xy[b])
                if abs(d - d_report) > distance_tol_mm:
                    raise InputError(f"the report gives {d_report:.3f} mm between fiducials {a} and {b}, their "
                                     f"coordinates (lines {fid_lines[a]}, {fid_lines[b]}) give {d:.3f} mm: a "
                                     f"coordinate is mistyped or misread", path, i + 1)
    return out


def _find(lines: list[str], pattern: str) -> int | None:
    rx = re.compile(pattern, re.I)
    for i, line in enumerate(lines):
        if rx.search(line):
            return i
    return None


def fiducial_differences(a: dict, b: dict, tol_mm: float = 0.0005) -> list[str]:
    """Differences (> tol_mm) between the fiducials of two camera dicts, matched by id; one line each."""
    fa = dict(zip(a.get("fiducials", {}).get("ids", []), a.get("fiducials", {}).get("xy_mm", [])))
    fb = dict(zip(b.get("fiducials", {}).get("ids", []), b.get("fiducials", {}).get("xy_mm", [])))
    out = []
    for fid in fa:
        if fid not in fb:
            out.append(f"fiducial {fid}: only in the first")
            continue
        for axis, va, vb in zip("xy", fa[fid], fb[fid]):
            if abs(va - vb) > tol_mm:
                out.append(f"fiducial {fid} {axis}: {va:.10g} vs {vb:.10g} mm")
    out += [f"fiducial {fid}: only in the second" for fid in fb if fid not in fa]
    return out


# ---------------------------------------------------------------------------------------------------
# TOML writer (strings, booleans, integers, floats, lists and inline tables; tables of one level)


_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    if not isinstance(k, str) or k == "":
        raise ValueError(f"TOML keys must be non-empty strings, got {k!r}")
    return k if _BARE_KEY.match(k) else _string(k)


def _string(s: str) -> str:
    out = []
    for ch in s:
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif ch == "\n":
            out.append("\\n")
        elif ch == "\t":
            out.append("\\t")
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _value(v, indent: str = "") -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest text that reads back to the same float; always has '.' or 'e'
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }" if v else "{}"
    if isinstance(v, (list, tuple)):
        items = [_value(x, indent + "    ") for x in v]
        if any(isinstance(x, (list, tuple, dict)) for x in v):
            inner = indent + "    "
            return "[\n" + "".join(f"{inner}{it},\n" for it in items) + indent + "]"
        return "[" + ", ".join(items) + "]"
    if hasattr(v, "ndim") and hasattr(v, "tolist"):  # numpy scalars and arrays
        return _value(v.tolist(), indent)
    raise ValueError(f"cannot write a value of type {type(v).__name__} as TOML: {v!r}")


def camera_toml_text(camera: dict, comments: list[str] | tuple[str, ...] = ()) -> str:
    """TOML text of a camera dict (top-level tables of values), with leading '#' comment lines."""
    lines = [f"# {c}" if c else "#" for c in comments]
    scalars = {k: v for k, v in camera.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in camera.items() if isinstance(v, dict)}
    for k, v in scalars.items():
        lines.append(f"{_key(k)} = {_value(v)}")
    for name, table in tables.items():
        if lines:
            lines.append("")
        lines.append(f"[{_key(name)}]")
        for k, v in table.items():
            lines.append(f"{_key(k)} = {_value(v)}")
    return "\n".join(lines) + "\n"


def intrinsics_csv_to_toml(path: str | Path, **kwargs) -> str:
    """camera.toml text from a camera_model_intrinsics.csv, with its source and scan pixel size as comments."""
    path = Path(path)
    cam = read_intrinsics_csv(path, **kwargs)
    pixel_um = scan_pixel_um_from_intrinsics_csv(path)
    comments = [f"from {path.name} (hipp/HISTORY camera_model_intrinsics.csv)"]
    if pixel_um is not None:
        comments.append(f"scan pixel size {pixel_um:g} um")
    if "ppbs_mm" in cam["camera"]:
        comments.append("ppbs_mm is the file's principal point; ppa_mm is not in the file")
    if "fiducials" in cam and "mark" not in cam["fiducials"]:
        comments.append("add [fiducials] mark = {...} or template = ... before use (docs/formats.md)")
    if "fiducials" not in cam:
        comments.append("no fiducial coordinates in the file: add a [fiducials] table before use")
    return camera_toml_text(cam, comments)
