"""The project: one TOML file naming the inputs and holding per-stage options. The `Project` object is the
only code that knows the work-folder layout."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

from .config import line_of_key, option, parse_config
from .errors import ConfigError, InputError

SCAN_SUFFIXES = (".tif", ".tiff", ".png", ".jpg", ".jpeg")


class ExecutorKind(StrEnum):
    """Where per-image and per-pair jobs run."""

    PROCESS = "process"
    THREAD = "thread"
    SERIAL = "serial"
    DASK = "dask"


@dataclass(frozen=True, kw_only=True)
class ExecutorConf:
    """Where per-image and per-pair work runs (does not change results, so it is not part of any key)."""

    kind: ExecutorKind = option(ExecutorKind.PROCESS, "process | thread | serial | dask (needs dask.distributed "
                                                      "installed)")
    workers: int = option(0, "number of workers; 0 = one per CPU core")
    address: str = option("", "dask scheduler address for kind = 'dask', e.g. tcp://host:8786 (empty: a local "
                              "cluster; docs/scaling.md)")

    def validate(self) -> None:
        if self.workers < 0:
            raise ValueError("workers must be >= 0")


@dataclass(frozen=True)
class Inputs:
    """The input files of a project, as absolute paths (None where the project gives none)."""

    camera: Path
    scans: tuple[Path, ...]
    pos: Path | None
    gcps: Path | None
    image_points: Path | None
    film_points: Path | None
    fiducials: Path | None
    geoid: Path | None
    geodetic: Path | None = None

    def files(self) -> dict[str, Path]:
        """Every named input file (scans as scan:<name>)."""
        out = {k: getattr(self, k) for k in ("camera", "pos", "gcps", "image_points", "film_points",
                                              "fiducials", "geoid", "geodetic")}
        out = {k: v for k, v in out.items() if v is not None}
        out.update({f"scan:{p.name}": p for p in self.scans})
        return out


INPUT_KEYS = ("camera", "scans", "pos", "gcps", "image_points", "film_points", "fiducials", "geoid", "geodetic")

# the keys of [project] and [inputs] with their help (docs/formats.md describes each file)
PROJECT_HELP = {
    "name": "project name (default: the project file's folder name); names the default work folder",
    "crs": "CRS of the ground coordinates (GCPs, projected POS, products), e.g. \"EPSG:32632\"",
    "work_dir": "folder of the stage outputs, relative to the project file (default work/<name>)",
}
INPUT_HELP = {
    "camera": "camera calibration file (camera.toml), required",
    "scans": "folder of scans (.tif, .tiff, .png, .jpg) or a list of scan files",
    "pos": "POS file: GNSS positions and IMU attitudes per exposure (pos.csv, or an EO export)",
    "gcps": "ground control and check points (gcps.csv)",
    "image_points": "image measurements of ground points in scan pixels (CSV)",
    "film_points": "image measurements in film millimetres (CSV)",
    "fiducials": "manual fiducial measurements in scan pixels (CSV); override detection per image",
    "geoid": "geoid grid (GeoTIFF, geoid height above the ellipsoid, m)",
    "geodetic": "geodetic observations between ground points: distances, height differences (CSV)",
}


@dataclass
class Project:
    """A loaded, validated project file."""

    path: Path
    name: str
    crs: str
    work_dir: Path
    inputs: Inputs
    executor: ExecutorConf
    stage_tables: dict[str, dict] = field(default_factory=dict)
    text: str = ""

    # -------------------------------------------------------------------------------- layout
    def stage_dir(self, stage: str) -> Path:
        """Folder of a stage's outputs: work/<project>/<stage>/."""
        return self.work_dir / stage

    def staging_dir(self, stage: str, token: str) -> Path:
        """Temporary folder a running stage writes into before it is renamed into place."""
        return self.work_dir / f".{stage}.partial-{token}"

    def retired_dir(self, stage: str, token: str) -> Path:
        """Where the previous outputs of a stage wait to be deleted during the swap."""
        return self.work_dir / f".{stage}.old-{token}"

    def hash_cache_path(self) -> Path:
        """Cache of input-file content hashes keyed by path, size and modification time."""
        return self.work_dir / ".file-hashes.json"

    def stage_conf(self, stage: str, cls):
        """The frozen config of `stage` parsed from its table (defaults where the table is absent)."""
        return parse_config(cls, self.stage_tables.get(stage), self.path, stage, self.text)


def _path(base: Path, value, key: str, project_path: Path, text: str, must_exist: bool = True) -> Path:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"[inputs] {key} must be a path string", project_path, line_of_key(text, "inputs", key))
    p = (base / value).resolve()
    if must_exist and not p.exists():
        raise InputError(f"[inputs] {key}: {value!r} not found (looked for {p}); fix the path (relative "
                         f"paths are relative to the project file)", project_path, line_of_key(text, "inputs", key))
    return p


def _scan_list(base: Path, value, project_path: Path, text: str, exclude: set[Path] = frozenset()
               ) -> tuple[Path, ...]:
    """The scans: a folder's image files (without the project's rasters that are not scans: the DEM, the geoid
    grid), or the files listed."""
    line = line_of_key(text, "inputs", "scans")
    if isinstance(value, str):
        p = _path(base, value, "scans", project_path, text)
        if p.is_dir():
            files = sorted(q for q in p.iterdir() if q.suffix.lower() in SCAN_SUFFIXES and q.is_file()
                           and q.resolve() not in exclude)
            if not files:
                raise InputError(f"[inputs] scans: the folder {value!r} holds no "
                                 f"{'/'.join(SCAN_SUFFIXES)} files", project_path, line)
            return tuple(files)
        return (p,)
    if isinstance(value, list) and value:
        return tuple(_path(base, v, "scans", project_path, text) for v in value)
    raise ConfigError("[inputs] scans must be a folder or a list of files", project_path, line)


def load_project(path: str | Path, stage_configs: dict[str, type]) -> Project:
    """Read and validate a project file; `stage_configs` maps each registered stage to its config class."""
    path = Path(path).resolve()
    if not path.is_file():
        raise InputError("project file not found; give the path of a project.toml", path)
    from .readers import read_utf8

    text = read_utf8(path)
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"not valid TOML: {e}", path, getattr(e, "lineno", None)) from None
    known = ["project", "inputs", "executor", *stage_configs]
    for t in d:
        if t not in known:
            raise ConfigError(f"unknown table [{t}]; known tables: {', '.join(known)}", path,
                              line_of_key(text, t, None))
        if not isinstance(d[t], dict):
            raise ConfigError(f"{t} must be a table ([{t}])", path, line_of_key(text, None, t))
    proj = d.get("project", {})
    for k in proj:
        if k not in ("name", "crs", "work_dir"):
            raise ConfigError(f"[project] unknown key {k!r}; known keys: name, crs, work_dir", path,
                              line_of_key(text, "project", k))
    name = proj.get("name", path.parent.name)
    if not isinstance(name, str) or not name or "/" in name:
        raise ConfigError("[project] name must be a non-empty string without '/'", path,
                          line_of_key(text, "project", "name"))
    crs = proj.get("crs")
    if not isinstance(crs, str) or not crs:
        raise ConfigError("[project] crs is missing: give the CRS of the ground coordinates, e.g. "
                          "crs = \"EPSG:32632\"", path, line_of_key(text, "project", None))
    try:
        import pyproj

        pyproj.CRS.from_user_input(crs)
    except Exception as e:  # pyproj raises CRSError, a subclass of Exception only
        raise ConfigError(f"[project] crs {crs!r} is not a CRS pyproj understands ({e}); use e.g. "
                          f"\"EPSG:32632\"", path, line_of_key(text, "project", "crs")) from None
    base = path.parent
    work = proj.get("work_dir", f"work/{name}")
    if not isinstance(work, str):
        raise ConfigError("[project] work_dir must be a path string", path, line_of_key(text, "project", "work_dir"))
    work_dir = (base / work).resolve()

    inp = d.get("inputs", {})
    for k in inp:
        if k not in INPUT_KEYS:
            raise ConfigError(f"[inputs] unknown key {k!r}; known keys: {', '.join(INPUT_KEYS)}", path,
                              line_of_key(text, "inputs", k))
    if "camera" not in inp:
        raise ConfigError("[inputs] camera is missing: name the camera calibration file", path,
                          line_of_key(text, "inputs", None))
    if "scans" not in inp and "film_points" not in inp:
        raise ConfigError("[inputs] give scans (a folder or list) or film_points (measurements in film mm)",
                          path, line_of_key(text, "inputs", None))
    opt = {k: (_path(base, inp[k], k, path, text) if k in inp else None)
           for k in ("pos", "gcps", "image_points", "film_points", "fiducials", "geoid", "geodetic")}
    rasters = {opt["geoid"].resolve()} if opt["geoid"] else set()
    dem = (d.get("orthophoto") or {}).get("dem")
    if isinstance(dem, str) and dem:
        rasters.add((base / dem).resolve())
    inputs = Inputs(camera=_path(base, inp["camera"], "camera", path, text),
                    scans=_scan_list(base, inp["scans"], path, text, rasters) if "scans" in inp else (), **opt)
    executor = parse_config(ExecutorConf, d.get("executor"), path, "executor", text)
    tables = {k: v for k, v in d.items() if k in stage_configs}
    project = Project(path=path, name=name, crs=crs, work_dir=work_dir, inputs=inputs, executor=executor,
                      stage_tables=tables, text=text)
    for stage, cls in stage_configs.items():  # parse every stage table now so typos fail before any work
        project.stage_conf(stage, cls)
    return project
