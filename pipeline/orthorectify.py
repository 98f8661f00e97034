"""`pipeline orthorectify`: orthophotos and a mosaic from given orientations and a DEM, without matching or
adjustment (what a user with a finished triangulation from another tool, or a POS good enough for direct
georeferencing, wants in one command).

The project gives the camera, the scans, the CRS and, in `[orthophoto]`, the DEM (`dem`) and the cell (`cell_m`,
0: the images' mean ground pixel); the import and inner orientation stages run as usual (cached; a digital
camera's inner orientation is its pixel grid). The orientations file is one of:

* orthority / PATB-style CSV: `filename,x,y,z,omega,phi,kappa` (project CRS, metres; angles in degrees,
  R = Rx(omega) Ry(phi) Rz(kappa) camera to world, x right, y up, z back; `filename` with or without suffix);
* our `adjustment/orientations.csv` of a projected computation frame (`crs_x, crs_y, crs_z` and the angles in
  the convention of its header comment).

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


def read_orientations(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{image id: (centre (3,) m, R (3, 3) camera -> object)} from an orthority CSV or our orientations.csv."""
    path = Path(path)
    if not path.is_file():
        raise InputError("orientations file not found", path)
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
    eo = read_orientations(orientations_path)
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
