"""The measuring workbench: `python -m pipeline measure PROJECT` serves a local web page to measure the ground
points of gcps.csv in the scans, and (`/review`) to look over the adjustment's residuals and findings.

The server is the standard library's `http.server.ThreadingHTTPServer`, bound to 127.0.0.1 only: nothing to
install, and enough for one local user (no accounts; a request whose Host header is not this machine's loopback
address is refused, so that a web page elsewhere cannot write the measurements through the browser).

What it does, and from which files (docs/workbench.md is the user's guide):

- the scans are shown as 256 px PNG tiles at zoom levels of power-of-two reductions, each read through a rasterio
  window (`read(window=..., out_shape=...)`): never the whole scan in memory, whatever its size;
- where each ground point falls in each image: its surveyed coordinates converted into the computation frame of
  `import/frame.json` as the import stage converts them, projected with the camera (`import/camera.json`) from
  the POS (`import/pos.csv`, the antenna minus `[adjustment] lever_arm_m`) and, once the adjustment stage has
  run, from its adjusted orientations (`adjustment/orientations.csv`); film mm to scan pixels through the inner
  orientation (`inner_orientation/transforms.json`);
- a click places or moves a measurement; least-squares matching (matching/lsm.py) refines it against the images
  where the point is already measured;
- every change rewrites the project's `[inputs] image_points` file (or `gcp_image_px.csv` beside the project
  file) atomically, keeping every row it did not touch, and every comment line, as they were; an undo stack
  takes changes back.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import mimetypes
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, unquote, urlsplit

import numpy as np

from .artifacts.imported import IMAGES
from .atomic import write_text_atomic
from .errors import InputError

log = logging.getLogger("pipeline.workbench")

STATIC_DIR = Path(__file__).resolve().parent / "workbench_static"
TILE_PX = 256  # tile width and height, screen pixels of its level
TILE_CACHE_BYTES = 96 << 20  # encoded tiles kept in memory (least recently used dropped first)
GDAL_CACHE_MB = 64  # GDAL's block cache while reading tiles and LSM windows
DEFAULT_PORT = 8765
DEFAULT_FILE = "gcp_image_px.csv"
HEADER = ("point", "image", "col_px", "row_px", "sigma_px")
MIN_REFINED_SIGMA_PX = 0.05  # floor of the sigma written for a refined measurement
LOG_REQUESTS = 5000  # requests kept in the server-side log (/api/log)
KEYS = [("n / Shift+N", "next / previous image (of those that see the point)"),
        ("p / Shift+P", "next / previous point"),
        ("click", "place or move the measurement at the cursor (drag pans, the wheel zooms)"),
        ("r", "refine the measurement by least-squares matching against the images where it is measured"),
        ("u or Ctrl+Z", "undo the last change"),
        ("Delete or x", "delete the measurement of this point in this image"),
        ("c", "centre on the measurement, else on the prediction"),
        ("+ / -", "zoom in / out (factor 2); 0: whole scan; 1: one scan pixel per screen pixel"),
        ("arrow keys", "pan"),
        ("v", "show / hide the adjustment's residual vectors of this image")]


class NotFound(InputError):
    """An unknown image, point, tile or page: HTTP 404."""


class Conflict(InputError):
    """A request that cannot be done in the current state (nothing to refine, nothing to undo): HTTP 409."""


# ------------------------------------------------------------------------------------------ ground points


def local_from_project_crs(frame: dict, crs: str, xyz: np.ndarray, geoid, heights: str) -> np.ndarray:
    """Ground points (n, 3) from the project CRS into the computation frame of import/frame.json, as the import
    stage converts them (pipeline.localframe.convert_inputs): heights `orthometric` go through the geoid."""
    from adjustment.frames import LocalFrame

    xyz = np.asarray(xyz, float).reshape(-1, 3)
    if frame.get("kind") == "projected":
        z = xyz[:, 2].copy()
        if geoid.kind != "none" and heights == "orthometric":
            lat, lon = LocalFrame(crs_input=crs, lat0_rad=0.0, lon0_rad=0.0).geodetic_from_projected(
                xyz[:, 0], xyz[:, 1])
            z = z + geoid.undulation_m(lat, lon)
        origin = np.asarray(frame["origin_m"], float)
        return np.column_stack([xyz[:, :2] - origin[:2], z])
    lf = LocalFrame.from_dict(frame["local_frame"])
    lat, lon = lf.geodetic_from_projected(xyz[:, 0], xyz[:, 1])
    h = xyz[:, 2]
    if heights == "orthometric":
        h = geoid.ellipsoidal_from_orthometric(h, lat, lon)
    return lf.local_from_geodetic(lat, lon, h)


@dataclass
class GroundPoint:
    """A point to measure: its id, role, class and computation-frame coordinates (None: no coordinates)."""

    id: str
    role: str  # control, check, or "measured" (in the measurement file only)
    cls: str  # full, xy, z
    xyz_local_m: np.ndarray | None
    xyz_crs: list | None


# ------------------------------------------------------------------------------------- measurement file


class MeasurementFile:
    """The scan-pixel measurements file, edited row by row: untouched rows and comment lines stay as they are."""

    def __init__(self, path: Path):
        self.path = Path(path)

    def _load(self) -> tuple[list[str], int | None, list[str], str]:
        """(lines with their endings, header line index or None, header cells, newline) of the file."""
        if not self.path.is_file():
            return [], None, list(HEADER), "\n"
        raw = self.path.read_bytes()
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise InputError(f"not a UTF-8 text file ({e.reason}); save it as UTF-8 CSV", self.path) from None
        lines = text.splitlines(keepends=True)
        newline = "\r\n" if any(ln.endswith("\r\n") for ln in lines) else "\n"
        for k, ln in enumerate(lines):
            if _is_data(ln):
                header = [h.strip().lstrip("\ufeff") for h in next(csv.reader([ln.rstrip("\r\n")]))]
                for need in ("point", "image", "col_px", "row_px"):
                    if need not in header:
                        raise InputError(f"missing column {need!r}; the header has {', '.join(header)}", self.path,
                                         k + 1)
                return lines, k, header, newline
        return lines, None, list(HEADER), newline

    def rows(self) -> list[dict]:
        """Every measurement row: point, image, col_px, row_px, sigma_px (None where empty), line (1-based)."""
        lines, h, header, _ = self._load()
        if h is None:
            return []
        out = []
        for k in range(h + 1, len(lines)):
            cells = _cells(lines[k])
            if cells is None:
                continue
            d = dict(zip(header, cells))
            try:
                col, row = float(d.get("col_px", "")), float(d.get("row_px", ""))
            except ValueError:
                raise InputError("col_px / row_px is not a number", self.path, k + 1) from None
            s = d.get("sigma_px", "")
            try:
                sigma = float(s) if s not in ("", None) else None
            except ValueError:
                raise InputError(f"sigma_px {s!r} is not a number", self.path, k + 1) from None
            out.append({"point": d.get("point", ""), "image": d.get("image", ""), "col_px": col, "row_px": row,
                        "sigma_px": sigma, "line": k + 1})
        return out

    def _find(self, lines: list[str], h: int | None, header: list[str], point: str, image: str) -> int | None:
        if h is None:
            return None
        ip, ii = header.index("point"), header.index("image")
        for k in range(h + 1, len(lines)):
            cells = _cells(lines[k])
            if cells is not None and len(cells) > max(ip, ii) and cells[ip] == point and cells[ii] == image:
                return k
        return None

    def _write(self, lines: list[str]) -> None:
        write_text_atomic(self.path, "".join(lines))

    def set(self, point: str, image: str, col_px: float, row_px: float, sigma_px: float | None
            ) -> tuple[str | None, int]:
        """Write (add or replace) one row; returns the row's previous line (None: it was new) and its index."""
        lines, h, header, nl = self._load()
        if h is None:
            lines = list(lines)
            if lines and not lines[-1].endswith(("\n", "\r")):
                lines[-1] += nl
            lines.append(",".join(header) + nl)
            h = len(lines) - 1
        k = self._find(lines, h, header, point, image)
        old_cells = _cells(lines[k]) if k is not None else None
        values = {"point": point, "image": image, "col_px": _fmt(col_px, 3), "row_px": _fmt(row_px, 3)}
        if sigma_px is not None:
            values["sigma_px"] = _fmt(sigma_px, 3)
        cells = [values.get(c, (old_cells[j] if old_cells is not None and j < len(old_cells) else ""))
                 for j, c in enumerate(header)]
        if k is not None:
            previous = lines[k]
            ending = previous[len(previous.rstrip("\r\n")):] or ""
            lines[k] = _line(cells, ending)
        else:
            previous = None
            if lines and not lines[-1].endswith(("\n", "\r")):
                lines[-1] += nl
            lines.append(_line(cells, nl))
            k = len(lines) - 1
        self._write(lines)
        return previous, k

    def delete(self, point: str, image: str) -> tuple[str | None, int]:
        """Remove one row; returns its line (None: there was none) and where it was."""
        lines, h, header, _ = self._load()
        k = self._find(lines, h, header, point, image)
        if k is None:
            return None, -1
        previous = lines.pop(k)
        self._write(lines)
        return previous, k

    def restore(self, point: str, image: str, previous: str | None, index: int) -> None:
        """Put a row back as it was before a change: its old line, or no row."""
        lines, h, header, nl = self._load()
        k = self._find(lines, h, header, point, image)
        if previous is None:
            if k is not None:
                lines.pop(k)
        elif k is not None:
            lines[k] = previous
        else:
            at = min(max(index, (h + 1) if h is not None else 0), len(lines))
            if at == len(lines) and lines and not lines[-1].endswith(("\n", "\r")):
                lines[-1] += nl
            if not previous.endswith(("\n", "\r")) and at < len(lines):
                previous += nl
            lines.insert(at, previous)
        self._write(lines)


def _is_data(line: str) -> bool:
    s = line.strip().lstrip("\ufeff")
    return bool(s) and not s.startswith("#")


def _cells(line: str) -> list[str] | None:
    """The stripped cells of a data line (None for a blank or comment line)."""
    if not _is_data(line):
        return None
    return [c.strip() for c in next(csv.reader([line.rstrip("\r\n")], skipinitialspace=True))]


def _line(cells: list[str], ending: str) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="").writerow(cells)
    return buf.getvalue() + ending


def _fmt(v: float, decimals: int) -> str:
    s = f"{float(v):.{decimals}f}"
    return s.rstrip("0").rstrip(".") if "." in s else s


# ------------------------------------------------------------------------------------------------ scans


@dataclass
class Scan:
    """One scan as the workbench shows it."""

    image: str
    path: Path
    width_px: int
    height_px: int
    dtype: str
    levels: int  # zoom levels 0..levels-1; level z reduces by 2**z; the last shows the scan in one tile
    stretch: tuple[float, float] | None = None  # grey values mapped to 0 and 255 (None: uint8 as it is)


def _levels(width: int, height: int) -> int:
    n = 1
    while TILE_PX * (1 << (n - 1)) < max(width, height):
        n += 1
    return n


def tile_extent(width: int, height: int, z: int, tx: int, ty: int) -> tuple[int, int, int, int, int, int]:
    """(col0, row0, width, height) in scan px of the window tile (z, tx, ty) reads, and its size (w, h) in
    tile pixels: one tile pixel is 2**z x 2**z scan pixels (a scan edge that is not a multiple is trimmed)."""
    f = 1 << z
    span = TILE_PX * f
    c0, r0 = tx * span, ty * span
    cw, rh = min(span, width - c0), min(span, height - r0)
    ow, oh = max(1, cw // f), max(1, rh // f)
    ww, wh = (cw if cw < f else ow * f), (rh if rh < f else oh * f)
    return c0, r0, ww, wh, ow, oh


def read_tile(path: Path, width: int, height: int, z: int, tx: int, ty: int) -> np.ndarray:
    """Band 1 of tile (z, tx, ty) of a scan, (h, w) of at most TILE_PX: one rasterio window read (averaged
    over 2**z x 2**z pixels for z > 0)."""
    import rasterio
    from rasterio.enums import Resampling
    from rasterio.windows import Window

    c0, r0, ww, wh, ow, oh = tile_extent(width, height, z, tx, ty)
    with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_MB), rasterio.open(path) as ds:
        return ds.read(1, window=Window(c0, r0, ww, wh), out_shape=(oh, ow),
                       resampling=Resampling.average if z else Resampling.nearest)


class ScanWindow:
    """`read_window(row0, col0, height, width)` of band 1 of a scan, zero-padded outside it (matching/lsm.py's
    protocol): one rasterio window read per call."""

    def __init__(self, path: Path, width: int, height: int):
        self.path, self.width, self.height = Path(path), int(width), int(height)
        self.shape = (self.height, self.width)

    def __call__(self, row0: int, col0: int, height: int, width: int) -> np.ndarray:
        import rasterio
        from rasterio.windows import Window

        r0, c0 = max(row0, 0), max(col0, 0)
        r1, c1 = min(row0 + height, self.height), min(col0 + width, self.width)
        with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_MB), rasterio.open(self.path) as ds:
            dtype = np.dtype(ds.dtypes[0])
            out = np.zeros((height, width), dtype)
            if r1 > r0 and c1 > c0:
                out[r0 - row0:r1 - row0, c0 - col0:c1 - col0] = ds.read(1, window=Window(c0, r0, c1 - c0, r1 - r0))
        return out


# ------------------------------------------------------------------------------------------- the workbench


class Workbench:
    """The state behind the page: the project, its scans, ground points, orientations and measurement file."""

    def __init__(self, project_path: str | Path, prepare: bool = True, quiet: bool = False):
        from .project import load_project
        from .stages import stage_configs

        self.project = load_project(project_path, stage_configs())
        self.quiet = quiet
        if prepare:
            self._prepare()
        self._lock = threading.RLock()
        self._undo: list[tuple[str, str, str | None, int, str]] = []
        self._tiles: OrderedDict[tuple, bytes] = OrderedDict()
        self._tile_bytes = 0
        self._tile_lock = threading.Lock()
        self.requests: deque = deque(maxlen=LOG_REQUESTS)
        self._cache: dict[str, tuple] = {}
        self._load()

    # ---------------------------------------------------------------------------------- set-up
    def _prepare(self) -> None:
        """Run the import and the inner orientation when their outputs are missing (they give the images,
        the POS, the camera and the pixel -> film transformations)."""
        from .artifacts import read_manifest
        from .runner import Runner
        from .stages import registered

        p = self.project
        if all(read_manifest(p.stage_dir(s)) is not None for s in ("import", "inner_orientation")):
            return
        if not self.quiet:
            print("running the import and inner orientation stages first (their outputs are missing)")
        Runner(p, registered(), quiet=self.quiet).run(until="inner_orientation")

    def _load(self) -> None:
        from .artifacts import inner
        from .artifacts.imported import load_geoid, load_normalized
        from .readers import read_gcps
        from .stages.adjustment_stage import AdjustmentConf
        from .stages.import_stage import ImportConf

        p = self.project
        imp = p.stage_dir("import")
        if not (imp / IMAGES).is_file():
            raise InputError("the import stage has no outputs; run `python -m pipeline run PROJECT --until "
                             "inner_orientation` first", imp)
        self.norm = load_normalized(imp, p.path.parent)
        self._pos_eo = None
        self.frame = self.norm.frame
        self.camera = self.norm.camera
        io_dir = p.stage_dir("inner_orientation")
        self.transforms = inner.read_transforms(io_dir) if (io_dir / inner.TRANSFORMS).is_file() else {}
        self.import_conf = p.stage_conf("import", ImportConf)
        adj_conf = p.stage_conf("adjustment", AdjustmentConf)
        self.lever_arm_m = np.asarray(adj_conf.options.lever_arm_m, float)
        self.images = [r["image"] for r in self.norm.images]
        self.scans: dict[str, Scan] = {}
        self.scan_status: dict[str, str] = {}
        for r in self.norm.images:
            self.scan_status[r["image"]] = r["scan_status"]
            if r["scan"] and r["scan_status"] == "ok":
                w, h = int(r["width_px"]), int(r["height_px"])
                self.scans[r["image"]] = Scan(r["image"], Path(r["scan"]), w, h, "", _levels(w, h))
        self.geoid = load_geoid(self.norm)
        heights = self.frame.get("gcp_heights", str(self.import_conf.gcp_heights))
        self.points: dict[str, GroundPoint] = {}
        if p.inputs.gcps is not None:
            g = read_gcps(p.inputs.gcps)
            local = local_from_project_crs(self.frame, p.crs, g.xyz, self.geoid, heights)
            for i, pid in enumerate(g.ids):
                sv = g.surveyed[i]
                cls = "full" if sv.all() else ("xy" if sv[:2].all() else "z")
                self.points[pid] = GroundPoint(pid, "check" if g.is_check[i] else "control", cls, local[i],
                                               [float(v) for v in g.xyz[i]])
        if p.inputs.image_points is not None:
            self.file = MeasurementFile(p.inputs.image_points)
            self.file_named = True
        else:
            self.file = MeasurementFile(p.path.parent / DEFAULT_FILE)
            self.file_named = False
        self.file.rows()  # a file the workbench cannot read fails here, naming its line

    @property
    def file_note(self) -> str | None:
        """What to add to the project file when it names no image_points file (None when it does)."""
        if self.file_named:
            return None
        return (f"the project file names no [inputs] image_points: the measurements are written to "
                f"{self.file.path}; add the line  image_points = \"{self.file.path.name}\"  to the [inputs] "
                f"table of {self.project.path} so that the import reads them")

    # ------------------------------------------------------------------------------- lookups
    def scan(self, image: str) -> Scan:
        """The scan of an image, or NotFound naming the id."""
        if image in self.scans:
            return self.scans[image]
        if image in self.scan_status:
            raise NotFound(f"image {image!r} has no usable scan ({self.scan_status[image]})",
                           self.project.stage_dir("import") / IMAGES)
        known = ", ".join(list(self.scans)[:6]) + (", ..." if len(self.scans) > 6 else "")
        raise NotFound(f"unknown image {image!r}; the project's images are {known}",
                       self.project.stage_dir("import") / IMAGES)

    def point(self, point: str) -> GroundPoint:
        """A ground point (of gcps.csv, or measured in the file only), or NotFound naming the id."""
        if point in self.points:
            return self.points[point]
        if any(r["point"] == point for r in self.file.rows()):
            return GroundPoint(point, "measured", "", None, None)
        known = ", ".join(list(self.points)[:6]) + (", ..." if len(self.points) > 6 else "")
        where = self.project.inputs.gcps or self.project.path
        raise NotFound(f"unknown point {point!r}; the ground points are {known or 'none (no [inputs] gcps)'}", where)

    def _stage_cached(self, stage: str, key: str, build):
        """`build()` cached until the stage's manifest changes (None while the stage has no outputs)."""
        from .artifacts import MANIFEST

        m = self.project.stage_dir(stage) / MANIFEST
        try:
            stamp = m.stat().st_mtime_ns
        except OSError:
            return None
        hit = self._cache.get(key)
        if hit is not None and hit[0] == stamp:
            return hit[1]
        value = build()
        self._cache[key] = (stamp, value)
        return value

    # ------------------------------------------------------------------------------- orientations
    def pos_orientations(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """{image: (centre (3,), rotation (3, 3))} from the POS: the antenna minus the lever arm, IMU attitudes."""
        from adjustment.rotation import rotation_from_angles

        if self._pos_eo is not None:
            return self._pos_eo
        out = {}
        for r in self.norm.pos or []:
            c = np.array([float(r[k]) for k in ("x_m", "y_m", "z_m")])
            a = np.array([float(r[k]) for k in ("phi_rad", "omega_rad", "kappa_rad")])
            if not (np.all(np.isfinite(c)) and np.all(np.isfinite(a))):
                continue
            R = rotation_from_angles(a[0], a[1], a[2], self.frame.get("angles", "phi_omega_kappa"))
            out[r["image"]] = (c - R @ self.lever_arm_m, R)
        self._pos_eo = out
        return out

    def adjusted_orientations(self) -> dict[str, tuple[np.ndarray, np.ndarray]] | None:
        """{image: (centre, rotation)} of the adjustment stage (None before it has run)."""
        from .artifacts import adjusted

        def build():
            eo = adjusted.read_orientations(self.project.stage_dir("adjustment"))
            C, R = eo.for_images(eo.image_ids)
            return {im: (C[k], R[k]) for k, im in enumerate(eo.image_ids)}

        try:
            return self._stage_cached("adjustment", "orientations", build)
        except (OSError, ValueError, KeyError) as e:
            log.warning("cannot read the adjusted orientations: %s", e)
            return None

    def predict(self, image: str) -> dict[str, dict]:
        """{point: {"pos": [col, row] or None, "adjusted": ...}} of the ground points that fall in the scan."""
        from adjustment.camera import camera_from_object, film_from_camera

        sc = self.scan(image)
        io_ = self.transforms.get(image)
        pts = [p for p in self.points.values() if p.xyz_local_m is not None]
        out: dict[str, dict] = {}
        if io_ is None or not pts:
            return out
        xyz = np.array([p.xyz_local_m for p in pts])
        half = 0.5 * np.asarray(self.camera.format_mm, float) + 5.0
        for source, eo in (("pos", self.pos_orientations()), ("adjusted", self.adjusted_orientations() or {})):
            if image not in eo:
                continue
            C, R = eo[image]
            cam = camera_from_object(xyz, C, R)
            with np.errstate(all="ignore"):
                xy = film_from_camera(cam, self.camera)
                cr = io_.pixel_from_film(xy)
            ok = (cam[:, 2] < 0) & np.all(np.abs(xy) <= half, axis=1) & np.all(np.isfinite(cr), axis=1)
            ok &= (cr[:, 0] >= -0.5) & (cr[:, 0] <= sc.width_px - 0.5) & (cr[:, 1] >= -0.5) & \
                (cr[:, 1] <= sc.height_px - 0.5)
            for k in np.flatnonzero(ok):
                d = out.setdefault(pts[k].id, {"pos": None, "adjusted": None})
                d[source] = [round(float(cr[k, 0]), 3), round(float(cr[k, 1]), 3)]
        return out

    def film_affine(self, image: str) -> tuple[list | None, bool]:
        """(pixel -> film mm affine as 2x3 rows, exact) of an image: exact for affine inner orientations, else
        the tangent affine at the scan centre (None without an inner orientation)."""
        io_ = self.transforms.get(image)
        if io_ is None:
            return None, False
        from adjustment.imaging import PixelFilm

        sc = self.scan(image)
        pf = PixelFilm(io_, (sc.width_px, sc.height_px))
        if pf.affine is not None:
            return np.asarray(pf.affine, float).tolist(), True
        c = np.array([0.5 * sc.width_px, 0.5 * sc.height_px])
        J = np.asarray(io_.jacobian_px(c), float)
        t = np.asarray(io_.film_from_pixel(c), float) - J @ c
        return np.column_stack([J, t]).tolist(), False

    def film_mm(self, image: str, col_px: float, row_px: float) -> list | None:
        """Film mm (x, y) of a scan position (None without an inner orientation)."""
        io_ = self.transforms.get(image)
        if io_ is None:
            return None
        xy = np.asarray(io_.film_from_pixel(np.array([col_px, row_px], float)), float)
        return [round(float(xy[0]), 5), round(float(xy[1]), 5)]

    # ------------------------------------------------------------------------------- pages' data
    def overview(self) -> dict:
        """The project for the page: images, points with their measurement counts, the file, the keys."""
        rows = self.file.rows()
        count: dict[str, int] = {}
        for r in rows:
            count[r["point"]] = count.get(r["point"], 0) + 1
        points = [{"id": p.id, "role": p.role, "class": p.cls, "xyz_crs": p.xyz_crs, "n_measured": count.get(p.id, 0)}
                  for p in self.points.values()]
        points += [{"id": q, "role": "measured", "class": "", "xyz_crs": None, "n_measured": n}
                   for q, n in count.items() if q not in self.points]
        adjusted = self.adjusted_orientations() is not None
        sees: dict[str, list[str]] = {}
        for im in self.scans:
            for q in self.predict(im):
                sees.setdefault(q, []).append(im)
        for r in rows:
            if r["image"] in self.scans and r["image"] not in sees.setdefault(r["point"], []):
                sees[r["point"]].append(r["image"])
        order = {im: k for k, im in enumerate(self.images)}
        sees = {q: sorted(v, key=lambda im: order.get(im, 0)) for q, v in sees.items()}
        return {"project": self.project.name, "project_file": str(self.project.path),
                "measurements_file": str(self.file.path), "file_named": self.file_named, "note": self.file_note,
                "images": [{"id": im, "scan": im in self.scans, "status": self.scan_status.get(im, ""),
                            "inner_orientation": im in self.transforms,
                            **({"width_px": self.scans[im].width_px, "height_px": self.scans[im].height_px}
                               if im in self.scans else {})} for im in self.images],
                "points": points, "measurements": rows, "adjusted": adjusted, "sees": sees,
                "frame": self.frame.get("kind"), "keys": [{"key": k, "does": d} for k, d in KEYS],
                "default_sigma_px": float(self.import_conf.default_sigma_px), "tile_px": TILE_PX}

    def image_info(self, image: str) -> dict:
        """An image for the page: size, zoom levels, pixel -> film affine, predictions, its measurements."""
        sc = self.scan(image)
        aff, exact = self.film_affine(image)
        rows = [r for r in self.file.rows() if r["image"] == image]
        return {"id": image, "width_px": sc.width_px, "height_px": sc.height_px, "levels": sc.levels,
                "tile_px": TILE_PX, "film_affine": aff, "film_affine_exact": exact,
                "predictions": self.predict(image), "measurements": rows,
                "residuals": self.residual_vectors(image)}

    # ------------------------------------------------------------------------------- tiles
    def tile(self, image: str, z: int, tx: int, ty: int) -> tuple[bytes, bool]:
        """(PNG bytes, served from the cache) of a tile; NotFound for a tile outside the scan or its levels."""
        import cv2

        sc = self.scan(image)
        if not 0 <= z < sc.levels:
            raise NotFound(f"image {image!r} has zoom levels 0..{sc.levels - 1}, not {z}")
        span = TILE_PX << z
        nx, ny = -(-sc.width_px // span), -(-sc.height_px // span)
        if not (0 <= tx < nx and 0 <= ty < ny):
            raise NotFound(f"image {image!r} level {z} has tiles 0..{nx - 1} x 0..{ny - 1}, not {tx}, {ty}")
        key = (image, z, tx, ty)
        with self._tile_lock:
            hit = self._tiles.get(key)
            if hit is not None:
                self._tiles.move_to_end(key)
                return hit, True
        a = read_tile(sc.path, sc.width_px, sc.height_px, z, tx, ty)
        png = cv2.imencode(".png", self._grey8(sc, a), [cv2.IMWRITE_PNG_COMPRESSION, 1])[1].tobytes()
        with self._tile_lock:
            self._tiles[key] = png
            self._tile_bytes += len(png)
            while self._tile_bytes > TILE_CACHE_BYTES and self._tiles:
                _, old = self._tiles.popitem(last=False)
                self._tile_bytes -= len(old)
        return png, False

    def _grey8(self, sc: Scan, a: np.ndarray) -> np.ndarray:
        """8-bit grey values of a tile: uint8 as it is, other types stretched between the scan's 0.2 and 99.8
        percentiles (from its most reduced level)."""
        if a.dtype == np.uint8:
            return a
        if sc.stretch is None:
            top = read_tile(sc.path, sc.width_px, sc.height_px, sc.levels - 1, 0, 0).astype(float)
            lo, hi = np.percentile(top[np.isfinite(top)], [0.2, 99.8]) if np.isfinite(top).any() else (0.0, 1.0)
            sc.stretch = (float(lo), float(hi) if hi > lo else float(lo) + 1.0)
        lo, hi = sc.stretch
        with np.errstate(invalid="ignore"):
            return np.clip((np.nan_to_num(a.astype(float), nan=lo) - lo) * (255.0 / (hi - lo)), 0, 255).astype(
                np.uint8)

    # ------------------------------------------------------------------------------- changes
    def _check_position(self, sc: Scan, col_px, row_px) -> tuple[float, float]:
        try:
            c, r = float(col_px), float(row_px)
        except (TypeError, ValueError):
            raise InputError(f"col_px and row_px must be numbers, got {col_px!r}, {row_px!r}") from None
        if not (math.isfinite(c) and math.isfinite(r)):
            raise InputError("col_px and row_px must be finite numbers")
        if not (-0.5 <= c <= sc.width_px - 0.5 and -0.5 <= r <= sc.height_px - 0.5):
            raise InputError(f"({c:.1f}, {r:.1f}) px lies outside scan {sc.image!r} ({sc.width_px} x "
                             f"{sc.height_px} px)")
        return c, r

    def measure(self, point: str, image: str, col_px, row_px, sigma_px=None, what: str = "measured") -> dict:
        """Place or move the measurement of `point` in `image`; the file is rewritten atomically."""
        sc = self.scan(image)
        self.point(point)
        c, r = self._check_position(sc, col_px, row_px)
        if sigma_px is None:
            sigma_px = float(self.import_conf.default_sigma_px)
        try:
            s = float(sigma_px)
        except (TypeError, ValueError):
            raise InputError(f"sigma_px must be a number, got {sigma_px!r}") from None
        if not (math.isfinite(s) and s > 0):
            raise InputError(f"sigma_px must be a positive number, got {sigma_px!r}")
        with self._lock:
            previous, index = self.file.set(point, image, c, r, s)
            self._undo.append((point, image, previous, index, what))
        log.info("%s %s in %s at (%.3f, %.3f) px -> %s", what, point, image, c, r, self.file.path)
        return {"point": point, "image": image, "col_px": round(c, 3), "row_px": round(r, 3),
                "sigma_px": round(s, 3), "film_mm": self.film_mm(image, c, r), "file": str(self.file.path),
                "note": self.file_note}

    def delete(self, point: str, image: str) -> dict:
        """Remove the measurement of `point` in `image` (Conflict when there is none)."""
        self.scan(image)
        self.point(point)
        with self._lock:
            previous, index = self.file.delete(point, image)
            if previous is None:
                raise Conflict(f"point {point!r} is not measured in image {image!r}", self.file.path)
            self._undo.append((point, image, previous, index, "deleted"))
        return {"point": point, "image": image, "deleted": True, "file": str(self.file.path)}

    def undo(self) -> dict:
        """Take the last change back (Conflict when there is none)."""
        with self._lock:
            if not self._undo:
                raise Conflict("nothing to undo")
            point, image, previous, index, what = self._undo.pop()
            self.file.restore(point, image, previous, index)
        return {"point": point, "image": image, "undone": what, "restored": previous is not None,
                "file": str(self.file.path)}

    # ------------------------------------------------------------------------------- refinement
    def _pixel_jacobian(self, image: str, X: np.ndarray, eo) -> np.ndarray | None:
        """d(col, row)/d(east, north) (2, 2) px per m of an image at ground point X (None without orientation)."""
        from adjustment.camera import project

        io_ = self.transforms.get(image)
        if io_ is None or image not in eo:
            return None
        C, R = eo[image]
        d = 1.0
        g = np.array([X, X + [d, 0.0, 0.0], X + [0.0, d, 0.0]])
        cr = np.asarray(io_.pixel_from_film(project(g, C, R, self.camera)), float)
        J = np.column_stack([cr[1] - cr[0], cr[2] - cr[0]]) / d
        return J if np.all(np.isfinite(J)) and abs(np.linalg.det(J)) > 1e-9 else None

    def _search_affine(self, point: str, ref: str, image: str, at_px: np.ndarray) -> tuple[np.ndarray, str]:
        """Reference -> search pixel offsets (2, 2) at the point: through the ground with the orientations, else
        through the film frames (taken as parallel)."""
        gp = self.points.get(point)
        if gp is not None and gp.xyz_local_m is not None:
            for source, eo in (("adjusted", self.adjusted_orientations() or {}), ("pos", self.pos_orientations())):
                Jr, Js = self._pixel_jacobian(ref, gp.xyz_local_m, eo), self._pixel_jacobian(image, gp.xyz_local_m, eo)
                if Jr is not None and Js is not None:
                    return Js @ np.linalg.inv(Jr), f"ground ({source} orientations)"
        ir, is_ = self.transforms.get(ref), self.transforms.get(image)
        if ir is not None and is_ is not None:
            Fr = np.asarray(ir.jacobian_px(np.asarray(at_px[0], float)), float)
            Fs = np.asarray(is_.jacobian_px(np.asarray(at_px[1], float)), float)
            return np.linalg.inv(Fs) @ Fr, "film frames"
        return np.eye(2), "identity"

    def _view(self, image: str):
        """How LSM sees a scan: matching.views.ScanView (flipped left-right when its inner orientation is
        mirrored)."""
        from matching.views import ScanView

        return ScanView(self.scans[image].width_px, bool(getattr(self.transforms.get(image), "mirrored", False)))

    def refine(self, point: str, image: str, reference: str | None = None, write: bool = True) -> dict:
        """Least-squares matching of the point's patch in the images where it is measured (or `reference`) into
        this image, from its measurement here; the weighted mean of the matches is written (unless `write` is
        false). Returns each match (shift, sigma, correlation) and the result."""
        from matching.lsm import STATUS_NAMES, LsmOptions, reference_patches, refine_points

        sc = self.scan(image)
        self.point(point)
        rows = self.file.rows()
        here = next((r for r in rows if r["point"] == point and r["image"] == image), None)
        if here is None:
            raise Conflict(f"point {point!r} is not measured in image {image!r}: click it first, then refine",
                           self.file.path)
        refs = [r for r in rows if r["point"] == point and r["image"] != image and r["image"] in self.scans]
        if reference is not None:
            self.scan(reference)
            refs = [r for r in refs if r["image"] == reference]
            if not refs:
                raise Conflict(f"point {point!r} is not measured in the reference image {reference!r}",
                               self.file.path)
        if not refs:
            raise Conflict(f"point {point!r} is measured in no other image: least-squares matching needs one; "
                           f"measure it by hand in one image first", self.file.path)
        opts = LsmOptions(half_window_px=12, max_shift_px=6.0, min_correlation=0.7)
        start = np.array([here["col_px"], here["row_px"]], float)
        # a mirrored scan is matched flipped left-right, as the matching stage does (LSM wants det A > 0)
        sv = self._view(image)
        search = sv.reader(ScanWindow(sc.path, sc.width_px, sc.height_px), (sc.height_px, sc.width_px))
        start_view = sv.view_from_scan(start)[0]
        default_sigma = float(self.import_conf.default_sigma_px)
        matches, cols, weights = [], [], []
        for r in refs:
            rs = self.scans[r["image"]]
            at = np.array([r["col_px"], r["row_px"]], float)
            A, how = self._search_affine(point, r["image"], image, np.array([at, start]))
            rv = self._view(r["image"])
            A_view = np.diag([-1.0 if sv.flip else 1.0, 1.0]) @ A @ np.diag([-1.0 if rv.flip else 1.0, 1.0])
            reader = rv.reader(ScanWindow(rs.path, rs.width_px, rs.height_px), (rs.height_px, rs.width_px))
            patch = reference_patches(reader, rv.view_from_scan(at), opts)
            res = refine_points(search, patch, start_view[None], A_view[None], opts,
                                shape_px=(sc.height_px, sc.width_px))
            status = int(res.status[0])
            cr = sv.scan_from_view(np.asarray(res.colrow_px[0], float))[0]
            ref_sigma = (r["sigma_px"] if r["sigma_px"] is not None else default_sigma) * math.sqrt(
                abs(np.linalg.det(A)))
            sigma = math.hypot(float(res.sigma_px[0]), ref_sigma) if status == 0 else None
            matches.append({"reference": r["image"], "status": STATUS_NAMES[status], "affine_from": how,
                            "col_px": round(float(cr[0]), 3), "row_px": round(float(cr[1]), 3),
                            "shift_px": [round(float(cr[0] - start[0]), 3), round(float(cr[1] - start[1]), 3)],
                            "lsm_sigma_px": round(float(res.sigma_px[0]), 4),
                            "sigma_px": None if sigma is None else round(sigma, 4),
                            "correlation": round(float(res.correlation[0]), 4)})
            if status == 0:
                cols.append(cr)
                weights.append(1.0 / sigma ** 2)
        out = {"point": point, "image": image, "start_px": [float(start[0]), float(start[1])], "matches": matches}
        if not cols:
            out.update(ok=False, message="least-squares matching failed against every reference (" +
                       "; ".join(f"{m['reference']}: {m['status']}" for m in matches) + "); the measurement is "
                       "unchanged: place it closer, or keep it as clicked")
            return out
        w = np.array(weights)
        best = (np.array(cols) * w[:, None]).sum(axis=0) / w.sum()
        sigma = max(float(1.0 / math.sqrt(w.sum())), MIN_REFINED_SIGMA_PX)
        out.update(ok=True, col_px=round(float(best[0]), 3), row_px=round(float(best[1]), 3),
                   shift_px=[round(float(best[0] - start[0]), 3), round(float(best[1] - start[1]), 3)],
                   sigma_px=round(sigma, 3), n_references=len(cols))
        if write:
            out["written"] = self.measure(point, image, best[0], best[1], round(sigma, 3), what="refined")
        return out

    # ------------------------------------------------------------------------------- review
    def _adjustment_tables(self):
        """(block, used, residual rows) of the adjustment stage, cached by its manifest (None before it ran)."""
        from .artifacts import adjusted

        def build():
            folder = self.project.stage_dir("adjustment")
            ab = adjusted.read_block(folder)
            res = adjusted.read_residuals(folder)
            return ab.block, ab.used, res

        try:
            return self._stage_cached("adjustment", "tables", build)
        except (OSError, ValueError, KeyError) as e:
            log.warning("cannot read the adjustment's block and residuals: %s", e)
            return None

    def residual_vectors(self, image: str) -> list[dict]:
        """The adjustment's image residuals in this scan: position (px), residual (px and film um), rejected."""
        t = self._adjustment_tables()
        io_ = self.transforms.get(image)
        if t is None or io_ is None:
            return []
        block, used, res = t
        if image not in block.image_ids:
            return []
        o = block.observations
        i = block.image_ids.index(image)
        rows = np.flatnonzero(o.image_index == i)
        if len(res) != len(o):
            return []
        xy = np.asarray(o.xy_film_mm, float)[rows]
        cr = np.asarray(io_.pixel_from_film(xy), float)
        v_mm = np.column_stack([res["vx_um"][rows], res["vy_um"][rows]]) * 1e-3
        J = np.asarray(io_.jacobian_px(cr), float).reshape(-1, 2, 2)
        with np.errstate(all="ignore"):
            v_px = np.einsum("nij,nj->ni", np.linalg.inv(J), np.nan_to_num(v_mm))
        out = []
        for k, r in enumerate(rows):
            if not np.all(np.isfinite(v_mm[k])):
                continue
            out.append({"point": block.point_ids[o.point_index[r]], "col_px": round(float(cr[k, 0]), 2),
                        "row_px": round(float(cr[k, 1]), 2), "v_px": [round(float(v_px[k, 0]), 4),
                                                                      round(float(v_px[k, 1]), 4)],
                        "v_um": [round(float(v_mm[k, 0] * 1e3), 3), round(float(v_mm[k, 1] * 1e3), 3)],
                        "used": bool(used[r])})
        return out

    def review(self, n_largest_w: int = 30) -> dict:
        """The adjustment's outcome for the review page: coverage (image footprints and points on the ground),
        rejected observations, the largest |w|, the weak or not estimable parameter combinations."""
        from .artifacts import adjusted, read_summary

        folder = self.project.stage_dir("adjustment")
        eo = self.adjusted_orientations()
        if eo is None:
            return {"available": False, "message": f"the adjustment stage has no outputs in {folder} yet; run "
                                                   f"`python -m pipeline run {self.project.path} --until adjustment`"}
        summary = read_summary(folder)
        pts = adjusted.read_points(folder)
        z = [p.xyz_local_m[2] for p in self.points.values() if p.xyz_local_m is not None]
        fin = pts.xyz_m[np.all(np.isfinite(pts.xyz_m), axis=1)]
        ground_z = float(np.median(z)) if z else (float(np.median(fin[:, 2])) if len(fin) else 0.0)
        footprints = []
        for im, (C, R) in eo.items():
            poly = self._footprint(im, C, R, ground_z)
            if poly is not None:
                footprints.append({"image": im, "xy_m": poly, "centre_m": [float(C[0]), float(C[1])]})
        surveyed = {p: g.role for p, g in self.points.items()}
        points = [{"point": q, "status": s, "xy_m": [float(x[0]), float(x[1])], "role": surveyed.get(q, "tie")}
                  for q, s, x in zip(pts.ids, pts.status, pts.xyz_m) if np.all(np.isfinite(x[:2]))]
        rej = adjusted.read_rejected(folder)
        rejected = []
        if rej is not None:
            for k in range(len(rej)):
                rejected.append({c: _plain(rej[c][k]) for c in rej.columns})
        rel = adjusted.read_reliability(folder)
        largest = []
        if rel is not None and len(rel):
            w = np.abs(np.asarray(rel["w"], float))
            order = np.argsort(-np.nan_to_num(w, nan=-1.0))[:n_largest_w]
            for k in order:
                if not np.isfinite(w[k]):
                    continue
                largest.append({c: _plain(rel[c][k]) for c in ("group", "observation", "point", "image", "component",
                                                               "status", "v", "sigma", "w", "redundancy", "mdb",
                                                               "unit")})
        diag = summary.get("diagnosis") or []
        weak = [{k: d.get(k) for k in ("kind", "combination", "parameters", "sigma_ratio", "action", "effect",
                                       "remedy", "message")} for d in diag if isinstance(d, dict)]
        est = summary.get("estimability")
        return {"available": True, "frame": self.frame.get("kind"), "ground_z_m": ground_z,
                "footprints": footprints, "points": points, "rejected": rejected, "largest_w": largest,
                "diagnosis": weak, "estimability": est,
                "figures": {k: summary.get(k) for k in ("sigma0_um", "n_images", "n_points", "n_observations",
                                                        "redundancy", "check_rmse_xy_m", "check_rmse_z_m",
                                                        "converged")},
                "screening": (summary.get("screening") or {}).get("findings")}

    def _footprint(self, image: str, C: np.ndarray, R: np.ndarray, ground_z: float) -> list | None:
        """The scan's corners on the horizontal plane at ground_z (local frame x, y m), or None."""
        from adjustment.camera import ray_from_film

        io_ = self.transforms.get(image)
        sc = self.scans.get(image)
        if io_ is None or sc is None:
            return None
        corners = np.array([[0, 0], [sc.width_px - 1, 0], [sc.width_px - 1, sc.height_px - 1],
                            [0, sc.height_px - 1]], float)
        d = ray_from_film(np.asarray(io_.film_from_pixel(corners), float), np.broadcast_to(R, (4, 3, 3)),
                          self.camera)
        with np.errstate(all="ignore"):
            t = (ground_z - C[2]) / d[:, 2]
        if not np.all(np.isfinite(t)) or np.any(t <= 0):
            return None
        g = C + t[:, None] * d
        return [[round(float(x), 2), round(float(y), 2)] for x, y in g[:, :2]]


def _plain(v):
    if isinstance(v, (np.floating, float)):
        return None if not math.isfinite(float(v)) else float(v)
    if isinstance(v, np.integer):
        return int(v)
    return v


# ------------------------------------------------------------------------------------------------ the server


def _static_files() -> dict[str, Path]:
    return {p.name: p for p in STATIC_DIR.iterdir() if p.is_file()} if STATIC_DIR.is_dir() else {}


class _Handler(BaseHTTPRequestHandler):
    """One request: the pages, their static files and the JSON API (errors as JSON with status 4xx)."""

    server_version = "filmtri-workbench/1"
    protocol_version = "HTTP/1.1"

    @property
    def wb(self) -> Workbench:
        return self.server.workbench  # type: ignore[attr-defined]

    def log_message(self, format, *args):  # noqa: A002 (the base class's name)
        log.debug("%s %s", self.address_string(), format % args)

    def do_GET(self):  # noqa: N802
        self._handle("GET")

    def do_POST(self):  # noqa: N802
        self._handle("POST")

    def _handle(self, method: str) -> None:
        t0 = time.perf_counter()
        url = urlsplit(self.path)
        record = {"t": time.time(), "method": method, "path": url.path, "client": self.client_address[0]}
        try:
            self._check_host()
            status, ctype, body, extra = self._route(method, url)
        except NotFound as e:
            status, ctype, body, extra = _error(404, e)
        except Conflict as e:
            status, ctype, body, extra = _error(409, e)
        except _Forbidden as e:
            status, ctype, body, extra = 403, "application/json", _json({"error": str(e)}), {}
        except InputError as e:
            status, ctype, body, extra = _error(400, e)
        except Exception as e:  # a bug: still a JSON answer, the traceback in the log
            log.exception("internal error on %s %s", method, self.path)
            status, ctype, body, extra = 500, "application/json", _json(
                {"error": f"internal error ({type(e).__name__}: {e})"}), {}
        record.update(status=status, bytes=len(body), seconds=round(time.perf_counter() - t0, 4), **extra)
        self.wb.requests.append(record)
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store" if not url.path.startswith("/api/tiles/") else "max-age=3600")
        self.send_header("Content-Security-Policy", "default-src 'self'; img-src 'self' data:; "
                                                    "style-src 'self'; script-src 'self'; connect-src 'self'")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        if method != "HEAD":
            self.wfile.write(body)

    def _check_host(self) -> None:
        host = (self.headers.get("Host") or "").strip().lower()
        port = self.server.server_address[1]
        if host not in (f"127.0.0.1:{port}", f"localhost:{port}"):
            raise _Forbidden(f"Host {host!r} refused: the workbench answers http://127.0.0.1:{port}/ only")

    def _body(self) -> dict:
        n = int(self.headers.get("Content-Length") or 0)
        if "application/json" not in (self.headers.get("Content-Type") or ""):
            raise InputError("the request body must be JSON (Content-Type: application/json)")
        try:
            d = json.loads(self.rfile.read(n) or b"{}")
        except json.JSONDecodeError as e:
            raise InputError(f"the request body is not JSON ({e})") from None
        if not isinstance(d, dict):
            raise InputError("the request body must be a JSON object")
        return d

    def _route(self, method: str, url) -> tuple[int, str, bytes, dict]:
        parts = [unquote(p) for p in url.path.split("/") if p]
        wb = self.wb
        q = {k: v[-1] for k, v in parse_qs(url.query).items()}
        if method == "GET":
            if not parts or parts == ["index.html"]:
                return self._static("index.html")
            if parts == ["review"]:
                return self._static("review.html")
            if len(parts) == 2 and parts[0] == "static":
                return self._static(parts[1])
            if parts == ["api", "project"]:
                return 200, "application/json", _json(wb.overview()), {}
            if len(parts) == 3 and parts[:2] == ["api", "images"]:
                return 200, "application/json", _json(wb.image_info(parts[2])), {}
            if len(parts) == 6 and parts[:2] == ["api", "tiles"] and parts[5].endswith(".png"):
                try:
                    z, tx, ty = int(parts[3]), int(parts[4]), int(parts[5][:-4])
                except ValueError:
                    raise NotFound(f"tile {'/'.join(parts[3:])}: level, column and row must be integers") from None
                png, cached = wb.tile(parts[2], z, tx, ty)
                return 200, "image/png", png, {"tile": [parts[2], z, tx, ty], "cached": cached}
            if len(parts) == 3 and parts[:2] == ["api", "film"]:
                sc = wb.scan(parts[2])
                c, r = wb._check_position(sc, q.get("col_px"), q.get("row_px"))
                return 200, "application/json", _json({"image": parts[2], "col_px": c, "row_px": r,
                                                        "film_mm": wb.film_mm(parts[2], c, r)}), {}
            if parts == ["api", "log"]:
                return 200, "application/json", _json({"requests": list(wb.requests)}), {}
            if parts == ["api", "review"]:
                return 200, "application/json", _json(wb.review()), {}
            raise NotFound(f"no page {url.path!r}; the pages are / (measuring) and /review")
        if method == "POST":
            d = self._body()
            if parts == ["api", "measurements"]:
                _need(d, "point", "image", "col_px", "row_px")
                return 200, "application/json", _json(wb.measure(str(d["point"]), str(d["image"]), d["col_px"],
                                                                 d["row_px"], d.get("sigma_px"))), {}
            if parts == ["api", "delete"]:
                _need(d, "point", "image")
                return 200, "application/json", _json(wb.delete(str(d["point"]), str(d["image"]))), {}
            if parts == ["api", "undo"]:
                return 200, "application/json", _json(wb.undo()), {}
            if parts == ["api", "refine"]:
                _need(d, "point", "image")
                ref = d.get("reference")
                return 200, "application/json", _json(wb.refine(str(d["point"]), str(d["image"]),
                                                                None if ref in (None, "") else str(ref),
                                                                write=bool(d.get("write", True)))), {}
            raise NotFound(f"no API {url.path!r} for POST; POST /api/measurements, /api/delete, /api/undo or "
                           f"/api/refine")
        raise NotFound(f"method {method} is not served")

    def _static(self, name: str) -> tuple[int, str, bytes, dict]:
        files = _static_files()
        if name not in files:
            raise NotFound(f"no static file {name!r}")
        ctype = mimetypes.guess_type(name)[0] or "application/octet-stream"
        if ctype.startswith("text/") or ctype in ("application/javascript",):
            ctype += "; charset=utf-8"
        return 200, ctype, files[name].read_bytes(), {}


class _Forbidden(Exception):
    """A request from a page that is not the workbench's own (a foreign Host header)."""


def _need(d: dict, *keys: str) -> None:
    missing = [k for k in keys if d.get(k) in (None, "")]
    if missing:
        raise InputError(f"the request needs {', '.join(missing)}")


def _finite(v):
    """JSON-able: NaN and infinities as null, numpy values as Python ones."""
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    if isinstance(v, np.ndarray):
        return _finite(v.tolist())
    if isinstance(v, (np.floating, float)):
        return float(v) if math.isfinite(float(v)) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def _json(value) -> bytes:
    return json.dumps(_finite(value), allow_nan=False).encode("utf-8")


def _error(status: int, e: InputError) -> tuple[int, str, bytes, dict]:
    return status, "application/json", _json({"error": str(e), "problem": e.problem,
                                              "file": None if e.path is None else str(e.path),
                                              "line": e.line}), {}


def make_server(workbench: Workbench, port: int = DEFAULT_PORT) -> ThreadingHTTPServer:
    """The workbench's HTTP server on 127.0.0.1:`port` (0: any free port), not yet serving."""
    import errno

    try:
        server = ThreadingHTTPServer(("127.0.0.1", int(port)), _Handler)
    except OSError as e:
        if e.errno == errno.EADDRINUSE:
            raise InputError(f"port {port} on 127.0.0.1 is in use (another workbench?); give another with --port N "
                             f"(0: any free port)") from None
        raise
    server.daemon_threads = True
    server.workbench = workbench  # type: ignore[attr-defined]
    return server


def serve(project_path: str | Path, port: int = DEFAULT_PORT, open_browser: bool = False, quiet: bool = False
          ) -> int:
    """`pipeline measure`: serve the workbench of a project until Ctrl+C."""
    wb = Workbench(project_path, quiet=quiet)
    server = make_server(wb, port)
    url = f"http://127.0.0.1:{server.server_address[1]}/"
    print(f"measuring workbench of project {wb.project.name}: {url}   (review of the adjustment: {url}review)")
    print(f"measurements are written to {wb.file.path}")
    if wb.file_note:
        print(f"note: add this line to the [inputs] table of {wb.project.path}:  "
              f"image_points = \"{wb.file.path.name}\"")
    print("Ctrl+C stops the server", flush=True)
    if open_browser:
        import webbrowser

        threading.Timer(0.3, webbrowser.open, args=(url,)).start()
    try:
        server.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        print("\nworkbench stopped")
    finally:
        server.server_close()
    return 0
