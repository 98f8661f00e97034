"""Blocks from other tools (COLMAP, OpenSfM / ODM, MicMac) as the project's documented inputs.

Every reader (pipeline/foreign_*.py) returns a `ForeignBlock`: the other tool's cameras, image orientations and
tie-point observations in *its* pixels, with the conventions spelled out below, so that one writer
(`write_project`) turns any of them into a film-mm project (camera.toml, observations_film.csv, pos_<tool>.csv with
the approximate orientations, project.toml) that `filmtri run` adjusts. docs/import.md is the user's side.

Conventions of a ForeignBlock (each reader converts to them):

* pixels: ours (scan pixels of docs/formats.md): x = column to the right, y = row down, the centre of the
  top-left pixel at (0, 0) (COLMAP's 0.5 offset is removed by its reader);
* camera: pinhole with focal length ``focal_px`` and principal point ``pp_px`` in those pixels, plus the
  tool's distortion as ``distortion`` (name -> value, in the tool's own convention, informational) and, where
  it converts, Brown's ``radial_k`` (k1..k3 per mm^2.. at ``pixel_um``) is left to the writer: a reader gives
  ``distortion_px``, a function (N, 2) ideal pixels -> (N, 2) distorted pixels (measured), or None;
* orientation: projection centre ``center_m`` in the object frame of ``crs`` (metres; None: a free frame) and
  ``R_world_from_cam`` mapping *our* camera frame (x right, y up, z back, docs/formats.md) to the object frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class ForeignCamera:
    """A camera of the other tool, in its pixels (our pixel convention)."""

    id: str
    width_px: int
    height_px: int
    focal_px: float
    pp_px: tuple[float, float]
    model: str = "PINHOLE"  # the tool's model name, informational
    distortion: dict[str, float] = field(default_factory=dict)  # the tool's coefficients, informational
    # ideal pixel (N, 2) -> distorted (measured) pixel (N, 2) in this camera; None: no distortion
    distortion_px: Callable[[np.ndarray], np.ndarray] | None = None


@dataclass
class ForeignImage:
    """An oriented image of the other tool."""

    name: str  # our image id (the file name without folder and extension)
    camera_id: str
    center_m: np.ndarray  # (3,) object frame
    R_world_from_cam: np.ndarray  # (3, 3): our camera frame (x right, y up, z back) -> object frame


@dataclass
class ForeignBlock:
    """Cameras, oriented images and tie-point observations read from another tool."""

    tool: str  # "colmap", "opensfm", "micmac"
    source: str  # the path read, for the records
    cameras: dict[str, ForeignCamera]
    images: list[ForeignImage]
    # observations: one row per measurement of a tie point in an image
    obs_image: np.ndarray  # (N,) int, index into images
    obs_point: np.ndarray  # (N,) int, tie-point number (0..n_points-1)
    obs_xy_px: np.ndarray  # (N, 2) float, our pixel convention, as measured (distorted)
    points_xyz_m: np.ndarray | None = None  # (n_points, 3) the tool's object coordinates, or None
    crs: str | None = None  # CRS of centres and points; None: the tool's own (free) frame
    notes: list[str] = field(default_factory=list)  # what the reader left out and why
    point_names: list[str] | None = None  # the tool's point ids (e.g. GCP names), else numbered on writing


# ----------------------------------------------------------------------------------------------------------
# the foreign camera as ours


@dataclass
class CameraConversion:
    """Our camera of a foreign block: camera.toml values and each image's pixel -> film mm mapping."""

    camera: dict  # camera.toml tables
    pixel_um: float
    brown_fit_rms_px: float  # how well Brown's k1..k3, p1, p2 reproduce the tool's distortion (px)
    brown_fit_max_px: float


def brown_from_distortion(cam: ForeignCamera, pixel_um: float, grid: int = 25
                          ) -> tuple[tuple[float, float, float], tuple[float, float], float, float]:
    """Brown's radial k1..k3 (mm^-2, ^-4, ^-6) and decentering p1, p2 (mm^-1) of our film frame fitted to a
    camera's ideal -> measured pixel distortion over its image; returns (k, p, rms_px, max_px) of the fit."""
    from adjustment.camera import distortion_mm

    if cam.distortion_px is None:
        return (0.0, 0.0, 0.0), (0.0, 0.0), 0.0, 0.0
    p = pixel_um * 1e-3
    u = np.linspace(-0.5, cam.width_px - 0.5, grid)
    v = np.linspace(-0.5, cam.height_px - 0.5, grid)
    ideal_px = np.stack(np.meshgrid(u, v), axis=-1).reshape(-1, 2)
    measured_px = np.asarray(cam.distortion_px(ideal_px), float).reshape(-1, 2)
    ok = np.all(np.isfinite(measured_px), axis=1)
    c = np.asarray(cam.pp_px, float)

    def film(px):  # mm relative to the principal point, y up
        return (px - c) * p * np.array([1.0, -1.0])

    xi, d = film(ideal_px[ok]), film(measured_px[ok]) - film(ideal_px[ok])
    scale = 0.5 * max(cam.width_px, cam.height_px) * p  # conditioning: unknowns at the format's half side
    cols = []
    for j in range(5):
        e = np.zeros(5)
        e[j] = 1.0
        k, pp = e[:3] / scale ** (2 * np.arange(1, 4)), e[3:] / scale
        cols.append(distortion_mm(xi, tuple(k), tuple(pp)).reshape(-1))
    A = np.column_stack(cols)
    sol, *_ = np.linalg.lstsq(A, d.reshape(-1), rcond=None)
    k = tuple(float(v) for v in sol[:3] / scale ** (2 * np.arange(1, 4)))
    pp = tuple(float(v) for v in sol[3:] / scale)
    res = (A @ sol - d.reshape(-1)).reshape(-1, 2) / p
    n = np.hypot(res[:, 0], res[:, 1])
    return k, pp, float(np.sqrt(np.mean(n**2))), float(n.max())


def digital_camera(fb: ForeignBlock, pixel_um: float, name: str | None = None) -> CameraConversion:
    """A digital camera.toml for a foreign block whose images share one camera size (the first camera's
    intrinsics; the others' pixels are mapped to its film frame by `film_from_pixel`)."""
    if not pixel_um > 0:
        raise ValueError(f"pixel_um must be positive, got {pixel_um}")
    cams = list(fb.cameras.values())
    used = {im.camera_id for im in fb.images}
    cam = next(c for c in cams if c.id in used) if used else cams[0]
    sizes = {(fb.cameras[c].width_px, fb.cameras[c].height_px) for c in used}
    if len(sizes) > 1:
        raise ValueError(f"the {fb.tool} block has cameras of different image sizes {sorted(sizes)}: one project "
                         f"holds one camera; import the images of each size as a project of their own")
    p = pixel_um * 1e-3
    w, h = cam.width_px, cam.height_px
    k, dp, rms, mx = brown_from_distortion(cam, pixel_um)
    x0 = (cam.pp_px[0] - 0.5 * (w - 1)) * p
    y0 = (0.5 * (h - 1) - cam.pp_px[1]) * p
    table = {"camera": {"name": name or f"{fb.tool} camera {cam.id}", "kind": "digital",
                        "focal_length_mm": float(cam.focal_px * p), "ppbs_mm": [float(x0), float(y0)]},
             "distortion": {"radial_k": list(k), "decentering_p": list(dp)},
             "sensor": {"size_px": [int(w), int(h)], "pixel_pitch_um": float(pixel_um)}}
    return CameraConversion(table, float(pixel_um), rms, mx)


def film_from_pixel(fb: ForeignBlock, conv: CameraConversion) -> dict[str, np.ndarray]:
    """{camera id: (2, 3) affine} mapping each foreign camera's pixels to the film mm of our camera: its principal
    point onto ours and its focal length onto ours (x right, y up)."""
    cam = conv.camera["camera"]
    f_mm = float(cam["focal_length_mm"])
    x0, y0 = cam["ppbs_mm"]
    out = {}
    for cid, c in fb.cameras.items():
        s = f_mm / c.focal_px
        out[cid] = np.array([[s, 0.0, x0 - s * c.pp_px[0]], [0.0, -s, y0 + s * c.pp_px[1]]])
    return out


# ----------------------------------------------------------------------------------------------------------
# the project written


@dataclass
class ImportSettings:
    """How a foreign block becomes a project (the `filmtri import-block` options; docs/import.md)."""

    pixel_um: float = 10.0  # the images' pixel as film um of the generated digital camera
    sigma_px: float = 0.5  # a-priori sigma of every imported image coordinate, the tool's pixels
    crs: str | None = None  # the CRS of the tool's object frame (None: the block's own, or a free frame)
    position_sigma_m: float = 1.0  # the imported projection centres as weighted positions (m)
    attitude_sigma_deg: float | None = None  # the imported attitudes as weighted observations; None: approximations
    additional_parameters: tuple[str, ...] = ("interior", "brown")  # self-calibration of the converted camera
    name: str | None = None
    min_rays: int = 2  # tie points seen in fewer images are left out


def _csv(s: str) -> str:
    return f'"{s}"' if any(c in s for c in ',"\n') else s


def observation_rows(fb: ForeignBlock, film_maps: dict[str, np.ndarray], sigma_um: dict[str, float],
                     min_rays: int = 2) -> tuple[list[str], int, int]:
    """observations_film.csv lines of the tie points seen in min_rays or more images, and (points, rows) counts.

    ``film_maps``: {image name: (2, 3) pixel -> film mm affine}; ``sigma_um``: {image name: sigma um}."""
    names = [im.name for im in fb.images]
    counts = np.bincount(np.asarray(fb.obs_point, int), minlength=int(np.max(fb.obs_point, initial=-1)) + 1)
    keep = counts[np.asarray(fb.obs_point, int)] >= min_rays
    lines = ["point,image,x_mm,y_mm,sigma_um"]
    rows = 0
    for k in np.flatnonzero(keep):
        im = names[int(fb.obs_image[k])]
        A = film_maps.get(im)
        if A is None:
            continue
        col, row = fb.obs_xy_px[k]
        x, y = A @ np.array([col, row, 1.0])
        n = int(fb.obs_point[k])
        pid = fb.point_names[n] if fb.point_names is not None else f"{fb.tool}_{n}"
        lines.append(f"{_csv(pid)},{_csv(im)},{x:.6f},{y:.6f},{sigma_um[im]:.3f}")
        rows += 1
    return lines, int(np.sum(counts >= min_rays)), rows


def pos_name(fb: ForeignBlock) -> str:
    """The file name of the imported orientations as a POS (docs/formats.md pos.csv format)."""
    return f"pos_{fb.tool}.csv"


def pos_rows(fb: ForeignBlock, settings: ImportSettings, R_fix: dict[str, np.ndarray] | None = None) -> list[str]:
    """POS lines (docs/formats.md): the imported centres and attitudes (omega, phi, kappa of R = Rx Ry Rz) with
    their sigmas."""
    from adjustment.rotation import AngleConvention, angles_from_rotation

    head = "image,x_m,y_m,z_m,omega_deg,phi_deg,kappa_deg,sigma_xyz_m"
    if settings.attitude_sigma_deg is not None:
        head += ",sigma_angle_deg"
    lines = [head]
    for im in fb.images:
        R = np.asarray(im.R_world_from_cam, float)
        if R_fix and im.name in R_fix:
            R = R @ R_fix[im.name]
        phi, omega, kappa = angles_from_rotation(R, AngleConvention.OMEGA_PHI_KAPPA)
        c = np.asarray(im.center_m, float)
        row = (f"{_csv(im.name)},{c[0]:.4f},{c[1]:.4f},{c[2]:.4f},{math.degrees(float(omega)):.8f},"
               f"{math.degrees(float(phi)):.8f},{math.degrees(float(kappa)):.8f},{settings.position_sigma_m:g}")
        if settings.attitude_sigma_deg is not None:
            row += f",{settings.attitude_sigma_deg:g}"
        lines.append(row)
    return lines


def project_tables(name: str, crs: str, inputs: dict, settings: ImportSettings, extra: dict | None = None) -> dict:
    """The project.toml tables of an imported block (observations only: no scans, so no matching)."""
    adjustment = {
        # the imported centres hold the datum; a photo-flight POS error model does not apply to them
        "gnss_shift": "none", "gnss_drift": "none", "estimate_boresight": False,
        "use_imu": settings.attitude_sigma_deg is not None,
        "imu_shift": "none", "imu_drift": "none",
        "additional_parameters": list(settings.additional_parameters),
        # the other tool's adjusted centres hold the datum: weighted, neither tested nor reweighted (rejecting a
        # few of six would leave the block free to tilt)
        "snooping_groups": ["image", "gcp", "geodetic"], "danish_groups": ["image"],
        # the image sigma is the user's (--sigma-px): on matcher tie points with long-tailed errors, variance
        # components re-estimated between rejections shrink the sigma round by round and peel the block (MicMac's
        # six 1971 frames: 28 % of the observations rejected and a sigma of 0.07 px with them, 1.7 % without)
        "vce": False,
    }
    tables = {"project": {"name": name, "crs": crs}, "inputs": inputs,
              "import": {"pos_angles": "omega_phi_kappa", "local_frame": "projected"},
              "adjustment": adjustment}
    for k, v in (extra or {}).items():
        tables.setdefault(k, {}).update(v)
    return tables


def write_project(fb: ForeignBlock, out: Path, settings: ImportSettings) -> dict:
    """Write a foreign block as a film-mm project in folder ``out``: camera.toml (a digital camera of the tool's
    pixels), observations_film.csv, pos_<tool>.csv (the imported orientations) and project.toml. Returns a summary."""
    from .atomic import write_text_atomic
    from .calibration_report import camera_toml_text
    from .errors import InputError

    out = Path(out)
    crs = settings.crs or fb.crs
    if crs is None:
        raise InputError(f"the {fb.tool} block's object frame has no CRS: give the CRS its coordinates are in "
                         f"(--crs EPSG:...); a free network (no georeference) cannot be imported as weighted "
                         f"positions", Path(fb.source))
    if not fb.images:
        raise InputError(f"the {fb.tool} block has no oriented images", Path(fb.source))
    if not all(np.all(np.isfinite(im.center_m)) for im in fb.images):
        raise InputError(f"the {fb.tool} source has no orientations (a COLMAP database): import it into a project "
                         f"of its scans with --project PROJECT.toml, whose POS gives the approximations",
                         Path(fb.source))
    conv = digital_camera(fb, settings.pixel_um)
    for c in fb.cameras.values():
        fx, fy = c.distortion.get("fx"), c.distortion.get("fy")
        if fx and fy and abs(fx - fy) > 1e-6 * fx:
            fb.notes.append(f"camera {c.id}: fx {fx:.3f} and fy {fy:.3f} px differ; their mean is the focal length "
                            f"and the difference (an affinity) is left to the self-calibration")
    maps = film_from_pixel(fb, conv)
    film_maps = {im.name: maps[im.camera_id] for im in fb.images}
    sigma_um = {im.name: settings.sigma_px * abs(film_maps[im.name][0, 0]) * 1e3 for im in fb.images}
    obs, n_points, n_rows = observation_rows(fb, film_maps, sigma_um, max(2, settings.min_rays))
    if n_rows == 0:
        raise InputError(f"the {fb.tool} block has no tie point seen in two oriented images ({'; '.join(fb.notes)})"
                         f"; to rectify images with its orientations alone use filmtri orthorectify --orientations",
                         Path(fb.source))
    out.mkdir(parents=True, exist_ok=True)
    comments = [f"imported by filmtri import-block from {fb.tool}: {fb.source}",
                f"pixels of {settings.pixel_um:g} um; Brown's k1..k3, p1, p2 reproduce the tool's distortion to "
                f"{conv.brown_fit_rms_px:.3g} px RMS ({conv.brown_fit_max_px:.3g} px at most) over the image"]
    write_text_atomic(out / "camera.toml", camera_toml_text(conv.camera, comments))
    write_text_atomic(out / "observations_film.csv", "\n".join(obs) + "\n")
    write_text_atomic(out / pos_name(fb), "\n".join(pos_rows(fb, settings)) + "\n")
    name = settings.name or out.name
    tables = project_tables(name, crs, {"camera": "camera.toml", "film_points": "observations_film.csv",
                                        "pos": pos_name(fb)}, settings)
    write_text_atomic(out / "project.toml", camera_toml_text(tables, [
        f"a {fb.tool} block imported by filmtri import-block (docs/import.md); run: filmtri run project.toml"]))
    summary = {"tool": fb.tool, "source": fb.source, "project": str(out / "project.toml"),
               "n_images": len(fb.images), "n_points": n_points, "n_observations": n_rows, "crs": crs,
               "pixel_um": settings.pixel_um, "brown_fit_rms_px": conv.brown_fit_rms_px,
               "brown_fit_max_px": conv.brown_fit_max_px, "notes": list(fb.notes)}
    write_text_atomic(out / "import_summary.json", __import__("json").dumps(summary, indent=2) + "\n")
    return summary


# ----------------------------------------------------------------------------------------------------------
# a model of an existing project's scans


def _scan_film_maps(fb: ForeignBlock, runner, log) -> tuple[dict, dict, list[str]]:
    """Per foreign image of the project's scans: pixel -> film (a callable on (N, 2) px), the rotation that
    turns the tool's camera axes (the scan's pixel axes) into the film's, and notes."""
    from adjustment.imaging import PixelFilm

    from .artifacts import inner
    from .artifacts.imported import load_normalized
    from .exchange import colmap_scan_camera

    p = runner.project
    runner.run(until="inner_orientation")
    transforms = inner.read_transforms(p.stage_dir("inner_orientation"))
    norm = load_normalized(p.stage_dir("import"), p.path.parent)
    camera = norm.camera
    sizes = {r["image"]: (int(r["width_px"]), int(r["height_px"])) for r in norm.images if r["scan"]}
    maps, turns, notes = {}, {}, []
    fw, fh = camera.format_mm
    for im in fb.images:
        cam = fb.cameras[im.camera_id]
        if im.name not in sizes:
            notes.append(f"image {im.name!r} is not a scan of the project: left out")
            continue
        if im.name not in transforms:
            notes.append(f"image {im.name!r} has no inner orientation (its fiducials failed): left out")
            continue
        w, h = sizes[im.name]
        if (cam.width_px, cam.height_px) == (w, h):
            pf = PixelFilm(transforms[im.name], (w, h))
            maps[im.name] = pf.film_from_pixel
            A = pf.affine if pf.affine is not None else _local_affine(pf, w, h)
            try:
                Q = colmap_scan_camera(camera, A, w, h)[2]
            except ValueError:
                notes.append(f"image {im.name!r}: a mirrored scan; its pose in the model is not a rotation of "
                             f"ours, so its orientation comes from the project's POS")
                continue
            Q3 = np.eye(3)
            Q3[:2, :2] = Q
            F = np.diag([1.0, -1.0, -1.0])
            turns[im.name] = F @ Q3 @ F
        elif abs(cam.width_px * fh - cam.height_px * fw) <= max(fw, fh) / max(cam.width_px, cam.height_px) * 2:
            # the film grid of `filmtri export --format colmap` (images without a usable scan grid)
            s = fw / cam.width_px

            def grid(xy, s=s):
                xy = np.asarray(xy, float)
                return np.column_stack([(xy[:, 0] + 0.5) * s - 0.5 * fw, 0.5 * fh - (xy[:, 1] + 0.5) * s])

            maps[im.name] = grid
            turns[im.name] = np.eye(3)
        else:
            notes.append(f"image {im.name!r}: its camera ({cam.width_px} x {cam.height_px} px) is neither the "
                         f"scan's grid ({w} x {h} px) nor the film grid: left out")
    for n in notes:
        log(n)
    return maps, turns, notes


def _local_affine(pf, w: int, h: int) -> np.ndarray:
    """The affine (2, 3) fitted to a pixel -> film mapping at the scan's corners and centre."""
    px = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1], [0.5 * (w - 1), 0.5 * (h - 1)]], float)
    film = np.asarray(pf.film_from_pixel(px), float)
    M, *_ = np.linalg.lstsq(np.column_stack([px, np.ones(len(px))]), film, rcond=None)
    return M.T


def _absolute_inputs(project) -> dict:
    """The project's inputs other than scans and image measurements, as absolute paths."""
    inp = project.inputs
    return {k: str(getattr(inp, k)) for k in ("camera", "pos", "gcps", "geoid", "geodetic")
            if getattr(inp, k) is not None}


def import_into_project(fb: ForeignBlock, project_path: Path, out: Path, settings: ImportSettings,
                        log=print) -> dict:
    """A foreign model of a project's own scans (e.g. COLMAP run on them) as a film-mm copy of that project in
    ``out``: the model's tie points through the project's inner orientation, the project's image measurements
    (GCPs, check points) in film mm beside them, its camera, POS and control as they are."""
    import tomllib

    from .atomic import write_text_atomic
    from .calibration_report import camera_toml_text
    from .cli import _runner
    from .errors import InputError
    from .readers import read_film_points, read_image_points_px

    runner = _runner(str(project_path), True)
    p = runner.project
    maps, turns, notes = _scan_film_maps(fb, runner, log)
    if not maps:
        raise InputError(f"none of the {fb.tool} model's {len(fb.images)} images is a scan of the project with an "
                         f"inner orientation (image names must be the scans' file names)", Path(fb.source))
    norm_scale = {}
    for name, fn in maps.items():
        a = np.asarray(fn(np.array([[0.0, 0.0], [1.0, 0.0]])), float)
        norm_scale[name] = float(np.hypot(*(a[1] - a[0]))) * 1e3  # um per pixel
    names = [im.name for im in fb.images]
    lines = ["point,image,x_mm,y_mm,sigma_um"]
    counts = np.bincount(np.asarray(fb.obs_point, int), minlength=int(np.max(fb.obs_point, initial=-1)) + 1)
    seen: set[tuple[str, str]] = set()
    rows = 0
    min_rays = max(2, settings.min_rays)
    keep = np.flatnonzero(counts[np.asarray(fb.obs_point, int)] >= min_rays)
    film = np.full((len(fb.obs_image), 2), np.nan)
    for i, name in enumerate(names):  # one vectorised pixel -> film mapping per image
        k = keep[np.asarray(fb.obs_image, int)[keep] == i]
        if k.size and name in maps:
            film[k] = np.asarray(maps[name](fb.obs_xy_px[k]), float)
    for k in keep:
        im = names[int(fb.obs_image[k])]
        if im not in maps:
            continue
        x, y = film[k]
        n = int(fb.obs_point[k])
        pid = fb.point_names[n] if fb.point_names is not None else f"{fb.tool}_{n}"
        seen.add((pid, im))
        lines.append(f"{_csv(pid)},{_csv(im)},{x:.6f},{y:.6f},{settings.sigma_px * norm_scale[im]:.3f}")
        rows += 1
    extra = 0
    conf_import = tomllib.loads(p.text).get("import", {})
    if p.inputs.image_points is not None:  # the project's own measurements (GCPs, check points) in film mm
        from adjustment.imaging import PixelFilm

        from .artifacts import inner

        transforms = inner.read_transforms(p.stage_dir("inner_orientation"))
        t = read_image_points_px(p.inputs.image_points, float(conf_import.get("default_sigma_px", 0.5)))
        for k, (pid, im) in enumerate(zip(t.point_ids, t.image_ids)):
            if (pid, im) in seen or im not in transforms:
                continue
            pf = PixelFilm(transforms[im])
            ends = np.asarray(pf.film_from_pixel(t.xy[k] + np.array([[0.0, 0.0], [1.0, 0.0]])), float)
            um_per_px = float(np.hypot(*(ends[1] - ends[0]))) * 1e3
            lines.append(f"{_csv(pid)},{_csv(im)},{ends[0, 0]:.6f},{ends[0, 1]:.6f},{t.sigma[k] * um_per_px:.3f}")
            seen.add((pid, im))
            extra += 1
    if p.inputs.film_points is not None:
        fp = read_film_points(p.inputs.film_points, float(conf_import.get("default_sigma_um", 6.0)))
        for k, (pid, im) in enumerate(zip(fp.point_ids, fp.image_ids)):
            if (pid, im) not in seen:
                lines.append(f"{_csv(pid)},{_csv(im)},{fp.xy[k, 0]:.6f},{fp.xy[k, 1]:.6f},{fp.sigma[k] * 1e3:.3f}")
                extra += 1
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    inputs = _absolute_inputs(p)
    inputs["film_points"] = "observations_film.csv"
    write_text_atomic(out / "observations_film.csv", "\n".join(lines) + "\n")
    if p.inputs.pos is None:
        if fb.crs is None and settings.crs is None:
            raise InputError(f"the project has no POS and the {fb.tool} model no CRS: give the CRS of a georeferenced "
                             f"model (--crs), or add the POS to the project", p.path)
        kept = ForeignBlock(**{**fb.__dict__, "images": [im for im in fb.images if im.name in turns]})
        write_text_atomic(out / pos_name(fb), "\n".join(pos_rows(kept, settings, turns)) + "\n")
        inputs["pos"] = pos_name(fb)
    tables = tomllib.loads(p.text)
    tables["project"] = {"name": settings.name or f"{p.name}_{fb.tool}", "crs": p.crs, "work_dir": "work"}
    tables["inputs"] = inputs
    base = p.path.parent
    for table, key in (("adjustment", "calibration"), ("orthophoto", "dem")):
        v = tables.get(table, {}).get(key)
        if isinstance(v, str) and v:
            tables[table][key] = str((base / v).resolve())
    tables.setdefault("adjustment", {})["observations"] = "film"  # no scans: the film-mm file is every observation
    write_text_atomic(out / "project.toml", camera_toml_text(
        tables, [f"{p.path} with the tie points of a {fb.tool} model ({fb.source}); filmtri import-block "
                 f"(docs/import.md)"]))
    summary = {"tool": fb.tool, "source": fb.source, "project": str(out / "project.toml"), "from_project": str(p.path),
               "n_images": len(maps), "n_points": int(np.sum(counts >= min_rays)), "n_observations": rows,
               "n_project_measurements": extra, "notes": list(fb.notes) + notes}
    write_text_atomic(out / "import_summary.json", __import__("json").dumps(summary, indent=2) + "\n")
    return summary
