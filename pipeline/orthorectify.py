"""`pipeline orthorectify`: orthophotos and a mosaic from given orientations and a DEM, without matching or
adjustment (what a user with a finished triangulation from another tool, or a POS good enough for direct
georeferencing, wants in one command).

The project gives the camera, the scans, the CRS and, in `[orthophoto]`, the DEM (`dem`) and the cell (`cell_m`,
0: the images' mean ground pixel); the import and inner orientation stages run as usual (cached; a digital
camera's inner orientation is its pixel grid). The orientations file is one of:

* orthority / PATB-style CSV: `filename,x,y,z,omega,phi,kappa` (project CRS, metres; angles in degrees,
  R = Rx(omega) Ry(phi) Rz(kappa) camera to world, x right, y up, z back; `filename` with or without suffix);
* our `adjustment/orientations.csv` of a projected computation frame (`crs_x, crs_y, crs_z` and the angles in
  the convention of its header comment);
* a PAT-B orientation file (`*.ori`: `photo X0 Y0 Z0 omega phi kappa`, project CRS, angles in gon of
  R = Rx(omega) Ry(phi) Rz(kappa); the photo numbers named by an `id_map.csv` beside it, as `pipeline export`
  writes, else the numbers are the image ids);
* an OpenSfM / OpenDroneMap `reconstruction.json` (its largest reconstruction: every shot's angle-axis rotation
  and translation, world to camera with x right, y down, z forward, in the topocentric frame of its
  `reference_lla` (or of a `reference_lla.json` beside it)), converted to the project CRS with the meridian
  convergence and earth curvature at every camera.

Outputs in work/<project>/orthorectify/: `<image>.tif` per image (COG), `mosaic.tif` and `seams.tif`,
`summary.json`; written into a staging folder and renamed into place.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from adjustment.rotation import AngleConvention, rotation_from_angles

from .artifacts import SUMMARY, inner
from .artifacts.imported import load_normalized
from .artifacts.products import MOSAIC, SEAMS
from .atomic import staged_folder, write_json_atomic
from .errors import InputError
from .runner import ProjectLock, Runner

OUT = "orthorectify"


def read_orientations(path: Path, crs: str | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{image id: (centre (3,) m, R (3, 3) camera -> object)} in the project CRS (`crs`) from an orthority CSV,
    our orientations.csv, a PAT-B .ori file or an OpenSfM reconstruction.json (module text)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("orientations file not found", path)
    if path.suffix.lower() == ".json":
        return read_opensfm(path, crs)
    if path.suffix.lower() == ".ori":
        return read_patb_orientations(path)
    lines = path.read_text(encoding="utf-8-sig").splitlines()
    comments = [ln for ln in lines if ln.startswith("#")]
    body = [ln for ln in lines if ln.strip() and not ln.startswith("#")]
    if not body:
        raise InputError("the orientations file is empty", path)
    rows = list(csv.DictReader(body))
    header = [h.strip() for h in next(csv.reader(body[:1]))]
    out = {}
    if {"filename", "x", "y", "z", "omega", "phi", "kappa"} <= set(header):
        conv, keys, name = AngleConvention.OMEGA_PHI_KAPPA, ("x", "y", "z"), "filename"
        ang_keys = ("omega", "phi", "kappa")
    elif {"image", "crs_x", "crs_y", "crs_z", "phi_deg", "omega_deg", "kappa_deg"} <= set(header):
        text = " ".join(comments)
        if "local projected" not in text:
            raise InputError("these orientations are in a topocentric computation frame: their angles are not "
                             "the CRS's; orthorectify them through the project's own orthophoto stage", path)
        conv = AngleConvention.OMEGA_PHI_KAPPA if "omega_phi_kappa convention" in text \
            else AngleConvention.PHI_OMEGA_KAPPA
        keys, name, ang_keys = ("crs_x", "crs_y", "crs_z"), "image", ("omega_deg", "phi_deg", "kappa_deg")
    else:
        raise InputError(f"unknown orientations format (header {', '.join(header)}); give filename,x,y,z,omega,phi,"
                         f"kappa (degrees) or a filmtri orientations.csv", path, 1)
    for k, r in enumerate(rows, start=2):
        try:
            c = np.array([float(r[q]) for q in keys])
            omega, phi, kappa = np.radians([float(r[q]) for q in ang_keys])
        except (TypeError, ValueError):
            raise InputError("a position or angle is not a number", path, k) from None
        if not np.all(np.isfinite(c)) or not np.all(np.isfinite([omega, phi, kappa])):
            raise InputError("a position or angle is not finite", path, k)
        image = Path(r[name].strip()).stem if "." in r[name] else r[name].strip()
        if image in out:
            raise InputError(f"image {image!r} is given twice", path, k)
        out[image] = (c, rotation_from_angles(phi, omega, kappa, conv=conv))
    return out


def read_patb_orientations(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """A PAT-B orientation file (and the id_map.csv beside it, when there is one), read by the PAT-B reader's own
    record parser (pipeline.exchange)."""
    from .exchange import _Parsed, _read_patb_orientation, read_id_map

    path = Path(path)
    names = read_id_map(path.parent / "id_map.csv").images if (path.parent / "id_map.csv").is_file() else {}
    parsed = _Parsed()
    _read_patb_orientation(path, parsed)
    if not parsed.eo:
        raise InputError("no orientation records", path)
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for ph, (xyz, opk, line) in parsed.eo.items():
        image = names.get(ph, str(ph))
        if image in out:
            raise InputError(f"photo {ph} is named {image!r} like another photo; check id_map.csv", path, line)
        omega, phi, kappa = opk
        out[image] = (np.asarray(xyz, float),
                      rotation_from_angles(phi, omega, kappa, conv=AngleConvention.OMEGA_PHI_KAPPA))
    return out


def read_opensfm(path: Path, crs: str | None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """An OpenSfM reconstruction.json (its largest reconstruction) in the project CRS."""
    import json

    from adjustment.frames import FrameError, LocalFrame

    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8-sig"))
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(f"not a JSON file ({e})", path) from None
    recs = [r for r in (data if isinstance(data, list) else [data]) if isinstance(r, dict) and r.get("shots")]
    if not recs:
        raise InputError("no reconstruction with shots: expected OpenSfM's reconstruction.json (a list of "
                         "reconstructions with 'shots' and 'reference_lla')", path)
    rec = max(recs, key=lambda r: len(r["shots"]))
    ref = rec.get("reference_lla")
    if ref is None and (path.parent / "reference_lla.json").is_file():
        ref = json.loads((path.parent / "reference_lla.json").read_text())
    if not ref or not all(k in ref for k in ("latitude", "longitude", "altitude")):
        raise InputError("the reconstruction has no reference_lla (latitude, longitude, altitude of its "
                         "topocentric frame); put OpenSfM's reference_lla.json beside it", path)
    if crs is None:
        raise InputError("an OpenSfM reconstruction needs the project's [project] crs to be converted", path)
    try:
        frame = LocalFrame.from_origin_deg(crs, float(ref["latitude"]), float(ref["longitude"]), float(ref["altitude"]))
    except (FrameError, ValueError) as e:
        raise InputError(f"reference_lla: {e}", path) from None
    flip = np.diag([1.0, -1.0, -1.0])  # OpenSfM's camera (x right, y down, z forward) -> ours (x right, y up)
    out = {}
    for name, shot in rec["shots"].items():
        try:
            rvec = np.asarray(shot["rotation"], float).reshape(3)
            t = np.asarray(shot["translation"], float).reshape(3)
        except (KeyError, ValueError, TypeError):
            raise InputError(f"shot {name!r}: 'rotation' and 'translation' need 3 numbers each", path) from None
        R_cw = _rotation_from_rotvec(rvec)
        c_local = -R_cw.T @ t
        x, y, h = frame.projected_from_local(c_local[None, :])
        lat, lon, _ = frame.geodetic_from_local(c_local[None, :])
        R_grid = np.swapaxes(frame.rotation_local_from_grid(lat, lon), -1, -2)[0] @ (R_cw.T @ flip)
        image = Path(name).stem if Path(name).suffix.lower() in (".jpg", ".jpeg", ".tif", ".tiff", ".png") else name
        out[image] = (np.array([float(x[0]), float(y[0]), float(h[0])]), R_grid)
    return out


def _rotation_from_rotvec(r: np.ndarray) -> np.ndarray:
    """Rotation matrix of an angle-axis vector (Rodrigues)."""
    theta = float(np.linalg.norm(r))
    if theta < 1e-15:
        return np.eye(3)
    k = r / theta
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * K @ K


def orthorectify(project_path: Path, orientations_path: Path, quiet: bool = True) -> dict:
    """Orthophotos of every oriented scan on the project's DEM and their mosaic; returns the summary."""
    from orthophoto import Mosaic, OrientedImage, orthophoto_grid
    from orthophoto.rectify import footprint_bounds

    from .project import load_project
    from .rasters import (RasterWindowReader, read_surface, surface_height_range, write_mosaic,
                          write_orthophotos)
    from .stages import registered, stage_configs
    from .stages.products import OrthophotoConf

    project = load_project(Path(project_path), stage_configs())
    conf: OrthophotoConf = project.stage_conf("orthophoto", OrthophotoConf)
    if not conf.dem:
        raise InputError("orthorectify needs a DEM: set [orthophoto] dem = \"dem.tif\"", project.path)
    dem_path = (project.path.parent / conf.dem).resolve()
    eo = read_orientations(orientations_path, project.crs)
    runner = Runner(project, registered(), quiet=quiet)
    runner.run(until="inner_orientation")
    norm = load_normalized(project.stage_dir("import"), project.path.parent)
    transforms = inner.read_transforms(project.stage_dir("inner_orientation"))
    scans = {r["image"]: r for r in norm.images if r["scan"]}
    unknown = sorted(set(eo) - set(scans))
    if unknown:
        raise InputError(f"orientations for images without a scan: {', '.join(unknown[:4])}; the image ids are the "
                         f"scans' file names without suffix", orientations_path)
    images = []
    for im in sorted(eo):
        if im not in transforms:
            continue  # an unreadable scan or a failed inner orientation: named by the inner orientation stage
        r = scans[im]
        c, R = eo[im]
        images.append(OrientedImage(name=im, read_window=RasterWindowReader(r["scan"]),
                                    size_px=(int(r["width_px"]), int(r["height_px"])), pixel_film=transforms[im],
                                    camera=norm.camera, center_m=c, R=R))
    if not images:
        raise InputError("no scan has both an orientation and an inner orientation", orientations_path)
    z_range = surface_height_range(dem_path)  # (the DEM's heights: its CRS does not matter for them)
    b = np.array([footprint_bounds(im, z_range) for im in images])
    bounds = (b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max())
    dem, _ = read_surface(dem_path, bounds, crs=project.crs)  # (a DEM in another CRS is warped to the project's)
    grid = orthophoto_grid(images, dem, conf.cell_m or None)
    out = project.work_dir / OUT
    # under the project's lock: a concurrent `run` cleans the work folder's leftover staging folders
    with ProjectLock(project.work_dir, "orthorectify", quiet=quiet), staged_folder(out) as staging:
        per_image = write_orthophotos([(im, grid, dem, staging / f"{im.name}.tif") for im in images], project.crs,
                                      workers=conf.workers)
        write_mosaic(staging / MOSAIC, Mosaic(images, grid, dem), project.crs, seams_path=staging / SEAMS,
                     workers=conf.workers)
        summary = {"n_images": len(images), "images": [im.name for im in images],
                   "orientations": str(Path(orientations_path).resolve()), "dem": str(dem_path),
                   "grid": {"cell_m": grid.cell_m, "width": grid.width, "height": grid.height, "x0_m": grid.x0_m,
                            "y0_m": grid.y0_m},
                   "files": {"per_image": [p.name for p in per_image], "mosaic": MOSAIC, "seams": SEAMS}}
        write_json_atomic(staging / SUMMARY, summary)
    summary["folder"] = str(out)
    return summary
