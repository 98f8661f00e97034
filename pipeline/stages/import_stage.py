"""Stage `import`: validate every input of the project and write it normalised for the later stages
(internal units: m, mm, rad; a local object frame; one table per kind)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from adjustment.rotation import AngleConvention
from adjustment.strips import detect_strips

from ..artifacts.imported import write_normalized
from ..config import config_to_dict, option
from ..errors import InputError
from ..localframe import convert_inputs
from ..project import Project
from ..readers import (FILM_MARGIN_MM, read_camera, read_film_points, read_gcps, read_geodetic,
                       read_image_points_px, read_manual_fiducials, read_pos, read_pos_eo_export)
from ..runner import Stage, StageContext
from ..scans import probe_scan


class LocalFrameKind(StrEnum):
    """The computation frame of the adjustment."""

    TOPOCENTRIC = "topocentric"
    PROJECTED = "projected"


class HeightKind(StrEnum):
    """What a height is measured from."""

    ORTHOMETRIC = "orthometric"
    ELLIPSOIDAL = "ellipsoidal"


class PosFormat(StrEnum):
    """The layout of the POS file."""

    CSV = "csv"
    EO_EXPORT = "eo_export"


class ExifGps(StrEnum):
    """Whether a digital camera's EXIF GPS positions serve as the POS."""

    AUTO = "auto"
    OFF = "off"


class AngleUnit(StrEnum):
    """Angle unit of an EO export."""

    DEG = "deg"
    RAD = "rad"
    GON = "gon"


@dataclass(frozen=True, kw_only=True)
class ImportConf:
    """Options of the import stage."""

    pos_angles: AngleConvention = option(AngleConvention.PHI_OMEGA_KAPPA,
                                         "order of the POS attitude angles: phi_omega_kappa (seed eq. 2) or "
                                         "omega_phi_kappa")
    default_sigma_xyz_m: float = option(0.10, "GNSS antenna sigma (m) where pos.csv gives none")
    default_sigma_angle_deg: float = option(0.01, "IMU attitude sigma (deg) where pos.csv gives none")
    default_sigma_px: float = option(0.5, "sigma (scan px) of manual image measurements that give none")
    default_sigma_um: float = option(6.0, "sigma (um) of film-mm image measurements that give none")
    local_frame: LocalFrameKind = option(LocalFrameKind.TOPOCENTRIC, "computation frame: topocentric (ENU at the "
                                                                     "block centre, no map distortion or earth "
                                                                     "curvature) or projected (the naive map plane)")
    gcp_heights: HeightKind = option(HeightKind.ORTHOMETRIC, "heights in gcps.csv: orthometric (needs a geoid) or "
                                                             "ellipsoidal")
    pos_heights: HeightKind = option(HeightKind.ELLIPSOIDAL, "GNSS heights in pos.csv: ellipsoidal or orthometric")
    geoid_undulation_m: float | None = option(None, "a constant geoid undulation N (m), h = H + N; or give "
                                                    "[inputs] geoid, a GeoTIFF grid")
    pos_format: PosFormat = option(PosFormat.CSV, "pos file format: csv (docs/formats.md) or eo_export (a POS "
                                                  "post-processing exterior-orientation export: whitespace table "
                                                  "with a header line)")
    pos_angle_unit: AngleUnit = option(AngleUnit.DEG, "angle unit of an eo_export pos file: deg, rad or gon")
    exif_gps: ExifGps = option(ExifGps.AUTO, "a digital camera without [inputs] pos: auto takes the images' EXIF GPS "
                                             "positions (lat/lon/altitude, no attitudes, no times) as the POS; off "
                                             "ignores them")
    exif_sigma_xy_m: float = option(5.0, "sigma of an EXIF GPS position, east and north (m): a consumer receiver")
    exif_sigma_z_m: float = option(10.0, "sigma of an EXIF GPS altitude (m)")
    strip_max_turn_deg: float = option(20.0, "automatic strips (no strip column): a course change above this "
                                             "starts a new strip")

    def validate(self) -> None:
        for k in ("default_sigma_xyz_m", "default_sigma_angle_deg", "default_sigma_px", "default_sigma_um",
                  "exif_sigma_xy_m", "exif_sigma_z_m"):
            if getattr(self, k) <= 0:
                raise ValueError(f"{k} must be positive")


def _inputs(project: Project, conf: ImportConf) -> dict[str, Path]:
    return project.inputs.files()


def read_project_inputs(project: Project, conf: ImportConf) -> dict:
    """Read and cross-check every input in memory; raises InputError naming the file and line."""
    cam = read_camera(project.inputs.camera)
    scan_paths: dict[str, Path] = {}
    for p in project.inputs.scans:
        image = p.stem
        if image in scan_paths:
            raise InputError(f"two scans have the image id {image!r} ({scan_paths[image].name}, {p.name}); "
                             f"image ids are the file names without suffix and must be unique", p)
        scan_paths[image] = p
    exif_report = None
    if project.inputs.pos is None:
        pos = None
        if conf.exif_gps == ExifGps.AUTO and cam.kind == "digital" and scan_paths:
            pos, exif_report = _pos_from_exif(scan_paths, conf)
    elif conf.pos_format == "eo_export":
        pos = read_pos_eo_export(project.inputs.pos, conf.pos_angle_unit)
    else:
        pos = read_pos(project.inputs.pos)
    gcps = read_gcps(project.inputs.gcps) if project.inputs.gcps else None
    img_px = read_image_points_px(project.inputs.image_points, conf.default_sigma_px) \
        if project.inputs.image_points else None
    film = read_film_points(project.inputs.film_points, conf.default_sigma_um) if project.inputs.film_points else None
    fids = read_manual_fiducials(project.inputs.fiducials, cam.camera.fiducial_ids) \
        if project.inputs.fiducials else None

    # the image list: the scans when there are any, else every image that has POS or measurements
    if scan_paths:
        images = list(scan_paths)
    else:
        images = list(dict.fromkeys((pos.image_ids if pos else []) + (film.image_ids if film else [])))
    known = set(images)
    if pos is not None:
        for i, im in enumerate(pos.image_ids):
            if im not in known:
                raise InputError(f"image {im!r} has POS but no scan; add the scan or remove the row", pos.path,
                                 pos.lines[i])
    if pos is not None and not scan_paths:
        # without scans an image's only observations are its measurements: one without POS needs enough of them
        # for a resection (fewer are most likely a typo in the image column)
        from adjustment.approximations import MIN_RESECTION

        counts: dict[str, int] = {}
        first_line: dict[str, tuple] = {}
        for table in (img_px, film):
            for i, im in enumerate(table.image_ids if table is not None else []):
                counts[im] = counts.get(im, 0) + 1
                first_line.setdefault(im, (table.path, table.lines[i]))
        with_pos = set(pos.image_ids)
        for im in images:
            if im not in with_pos and counts.get(im, 0) < MIN_RESECTION:
                path, line = first_line.get(im, (pos.path, None))
                raise InputError(f"image {im!r} has no POS row and only {counts.get(im, 0)} measurement(s), too few "
                                 f"to orient it (a resection needs {MIN_RESECTION}); is the image id a typo? add its "
                                 f"POS row or measure more points in it", path, line)
    for table in (img_px, film, fids):
        if table is None:
            continue
        for i, im in enumerate(table.image_ids):
            if im not in known:
                raise InputError(f"unknown image {im!r}; images are {', '.join(images[:4])}"
                                 f"{', ...' if len(images) > 4 else ''}", table.path, table.lines[i])
    if pos is not None:
        if pos.angle_kind != "none":
            _check_attitudes(pos)
        _check_pos_heights(pos)
        if not np.all(np.isnan(pos.time_s)):
            _check_times(pos)
    if film is not None:
        _check_film_points(film, cam.camera.format_mm)
    # the scans last, when every table is known to be right (headers only; the far corner of a TIFF, the end
    # marker of a JPEG or PNG)
    scans = {image: probe_scan(p) for image, p in scan_paths.items()}
    if img_px is not None:
        for i, (im, xy) in enumerate(zip(img_px.image_ids, img_px.xy)):
            if im in scans and scans[im]["status"] != "ok":
                continue  # the scan is excluded by name (inner orientation) and the block goes on without it
            if im in scans:
                h, w = scans[im]["height"], scans[im]["width"]
                if not (-0.5 <= xy[0] <= w - 0.5 and -0.5 <= xy[1] <= h - 0.5):
                    raise InputError(f"({xy[0]:.1f}, {xy[1]:.1f}) px lies outside scan {im!r} ({w} x {h} px)",
                                     img_px.path, img_px.lines[i])
    geodetic = read_geodetic(project.inputs.geodetic) if project.inputs.geodetic else None
    if geodetic is not None:
        # its points must be measured (manually) or surveyed: automatic tie points get their ids later
        named = set(gcps.ids if gcps else []) | set(film.point_ids if film else []) | \
            set(img_px.point_ids if img_px else [])
        for i, (pa, pb) in enumerate(zip(geodetic.from_ids, geodetic.to_ids)):
            for pid in (pa, pb):
                if pid not in named:
                    raise InputError(f"point {pid!r} is neither in the gcps nor measured in image_points / "
                                     f"film_points; measure it in at least two images or remove the row",
                                     geodetic.path, geodetic.lines[i])
    conversion, local = convert_inputs(project.crs, conf, pos, gcps, project.inputs.geoid)
    if pos is not None and gcps is not None:
        _check_above_ground(pos, gcps, local, conf)
    if pos is not None and pos.strip is not None and np.all(np.isfinite(pos.time_s)):
        _check_time_order(pos, local["pos_xyz"])
    strips, strip_report = None, None
    if pos is not None:
        if pos.strip is not None:
            strips = pos.strip
            strip_report = {"from": "file"}
        else:
            timed = bool(np.all(np.isfinite(pos.time_s)))
            try:
                # without times the rows' order (the file's, or the EXIF capture times') is the flight order
                strips, strip_report = detect_strips(pos.time_s if timed else None, local["pos_xyz"][:, :2],
                                                     max_turn_deg=conf.strip_max_turn_deg, source=str(pos.path))
            except ValueError as e:
                raise InputError(f"cannot find the strips automatically ({e}); add a strip column", pos.path) \
                    from None
            strip_report = {"from": "time gaps and course changes" if timed else "course changes in the rows' "
                                                                                 "order (no times)", **strip_report}
    pos_report = None
    if pos is not None:
        without = [im for im in images if im not in set(pos.image_ids)]
        pos_report = {"source": "exif" if exif_report is not None else "file", "rows": len(pos.image_ids),
                      "attitudes": pos.angle_kind != "none", "times": bool(np.all(np.isfinite(pos.time_s))),
                      "images_without_pos": without, **(exif_report or {})}
    return {"conversion": conversion, "local": local, "strips": strips, "strip_report": strip_report,
            "pos_report": pos_report,
            "camera": cam, "scans": scans, "images": images, "pos": pos, "gcps": gcps, "image_points": img_px,
            "film_points": film, "fiducials": fids, "geodetic": geodetic}


def _pos_from_exif(scan_paths: dict[str, Path], conf: ImportConf):
    """The POS of a digital block from its images' EXIF GPS (geodetic positions, no attitudes, no times), the rows
    in capture-time order (then by name); None when no image has a position."""
    from ..readers import PosTable
    from ..scans import exif_gps

    found, missing = {}, {}
    for image, p in scan_paths.items():
        g = exif_gps(p)
        (missing if "missing" in g else found)[image] = g
    if not found:
        return None, None
    order = sorted(found, key=lambda im: (found[im]["time"] or "~", im))
    n = len(order)
    folder = Path(scan_paths[order[0]]).parent
    table = PosTable(path=folder, lines=[None] * n, image_ids=order, time_s=np.full(n, np.nan),
                     position=np.array([[found[im]["lat_deg"], found[im]["lon_deg"], found[im]["h_m"]]
                                        for im in order], float),
                     position_kind="geodetic", angles_rad=np.full((n, 3), np.nan), angle_kind="none", strip=None,
                     sigma_xyz_m=np.tile([conf.exif_sigma_xy_m, conf.exif_sigma_xy_m, conf.exif_sigma_z_m], (n, 1)),
                     sigma_angle_rad=None, header_line=None)
    report = {"exif_images": n, "exif_missing": {im: g["missing"] for im, g in missing.items()},
              "exif_heights": f"GPSAltitude taken as {conf.pos_heights} heights ([import] pos_heights); many drones "
                              f"write it relative to the take-off point"}
    return table, report


MAX_TILT_DEG = 30.0  # vertical aerial frames: phi / omega (roll / pitch) beyond this are not attitudes of one
MIN_HEIGHT_M = -600.0  # below every place on earth (Dead Sea shore -430 m, geoid down to -106 m)


def _check_pos_heights(pos) -> None:
    """No camera below every place on earth (a sign, unit or datum mistake in the height column)."""
    z = np.asarray(pos.position, float)[:, 2]
    bad = np.flatnonzero(~(z > MIN_HEIGHT_M))
    if bad.size:
        i = int(bad[0])
        raise InputError(f"image {pos.image_ids[i]!r}: camera height {z[i]:g} m is below every place on earth "
                         f"(at most {-MIN_HEIGHT_M:g} m below sea level); check the height column's sign, unit and "
                         f"datum", pos.path, pos.lines[i])


def _check_times(pos) -> None:
    """Every exposure has its own time (the POS drift model and the automatic strips order the images by it)."""
    t = np.asarray(pos.time_s, float)
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        i = int(bad[0])
        raise InputError(f"image {pos.image_ids[i]!r}: time_s must be a finite number, got {t[i]}", pos.path,
                         pos.lines[i])
    first: dict[float, int] = {}
    for i, ti in enumerate(t.tolist()):
        j = first.setdefault(ti, i)
        if j != i:
            same = int(np.count_nonzero(t == ti))
            raise InputError(f"images {pos.image_ids[j]!r} (line {pos.lines[j]}) and {pos.image_ids[i]!r} have the "
                             f"same time_s {ti:g}{f' ({same} rows share it)' if same > 2 else ''}; every exposure "
                             f"needs its own time (s), as the POS export gives it", pos.path, pos.lines[i])


def _check_time_order(pos, xyz: np.ndarray) -> None:
    """Within every strip of the file, the exposures ordered by time progress along the strip: a time that puts
    an image out of its place (a typo, two times exchanged) would bend the POS drift model."""
    strips = np.asarray(pos.strip)
    t = np.asarray(pos.time_s, float)
    for s in np.unique(strips):
        idx = np.flatnonzero(strips == s)
        if idx.size < 3:
            continue
        idx = idx[np.argsort(t[idx], kind="stable")]
        xy = np.asarray(xyz, float)[idx, :2]
        axis = xy[-1] - xy[0]
        length = float(np.hypot(*axis))
        if length == 0:
            continue
        along = (xy - xy[0]) @ (axis / length)
        steps = np.diff(along)
        spacing = float(np.median(np.abs(steps)))
        back = np.flatnonzero(steps < -0.5 * spacing)
        if back.size:
            k = int(back[0]) + 1  # the image that falls behind its predecessor in time order
            i, j = int(idx[k]), int(idx[k - 1])
            raise InputError(f"image {pos.image_ids[i]!r} (time_s {t[i]:g}) lies {-steps[k - 1]:.0f} m behind image "
                             f"{pos.image_ids[j]!r} (time_s {t[j]:g}) along strip {s}, although it was exposed later; "
                             f"check the two rows' time_s and strip, and that their positions are not each "
                             f"other's", pos.path, pos.lines[i])


def _check_above_ground(pos, gcps, local: dict, conf) -> None:
    """Every camera above the ground control it flies over: the flying height over the lowest surveyed height
    (both in the computation frame, after the height conversions) must be positive, and no camera of a strip
    given in the file may lie farther from the strip's median height than the strip's flying height (one height
    row wrong: at or below the ground, or twice as high as its strip)."""
    surveyed = gcps.surveyed[:, 2] if gcps.surveyed is not None else np.ones(len(gcps.ids), bool)
    if not surveyed.any() or "gcp_xyz" not in local:
        return
    gz = np.asarray(local["gcp_xyz"], float)[surveyed, 2]
    cz = np.asarray(local["pos_xyz"], float)[:, 2]
    low = int(np.argmin(gz))
    gid = str(np.asarray(gcps.ids)[surveyed][low])
    ground = float(np.median(gz))
    below = np.flatnonzero(cz <= gz[low])
    if below.size:
        i = int(below[0])
        raise InputError(f"image {pos.image_ids[i]!r}: the camera ({cz[i]:.1f} m) is not above the lowest surveyed "
                         f"point {gid!r} ({gz[low]:.1f} m) in the computation frame; check the camera "
                         f"height, and that [import] pos_heights ({conf.pos_heights}) and gcp_heights "
                         f"({conf.gcp_heights}) name the heights' datums", pos.path, pos.lines[i])
    if pos.strip is None:
        return
    strips = np.asarray(pos.strip)
    for s in np.unique(strips):
        idx = np.flatnonzero(strips == s)
        if idx.size < 3:
            continue
        med = float(np.median(cz[idx]))
        if med <= ground:
            continue
        dev = np.abs(cz[idx] - med)
        k = int(np.argmax(dev))
        if dev[k] > med - ground:
            i = int(idx[k])
            raise InputError(f"image {pos.image_ids[i]!r}: camera height {cz[i]:.1f} m is {dev[k]:.0f} m from its "
                             f"strip's median {med:.1f} m, more than the strip's flying height ({med - ground:.0f} m "
                             f"over the median ground control); check the height of this row", pos.path, pos.lines[i])


def _check_attitudes(pos) -> None:
    """Every attitude within a full turn and the tilts (phi, omega or roll, pitch) of a vertical frame."""
    a = np.degrees(np.asarray(pos.angles_rad, float))
    bad = np.flatnonzero(np.any(np.abs(a) > 360.0, axis=1))
    if bad.size:
        i = int(bad[0])
        raise InputError(f"image {pos.image_ids[i]!r}: an attitude angle of {np.abs(a[i]).max():g} deg exceeds a "
                         f"full turn; check the angle columns and their unit", pos.path, pos.lines[i])
    tilt = np.abs(((a[:, :2] + 180.0) % 360.0) - 180.0)
    bad = np.flatnonzero(np.any(tilt > MAX_TILT_DEG, axis=1))
    if bad.size:
        i = int(bad[0])
        raise InputError(f"image {pos.image_ids[i]!r}: tilt {tilt[i].max():.1f} deg (of the first two attitude "
                         f"angles) is not a vertical frame's (at most {MAX_TILT_DEG:g} deg); are the columns in the "
                         f"right order and unit?", pos.path, pos.lines[i])


def _check_film_points(film, format_mm) -> None:
    """Film measurements inside the format (plus a margin)."""
    lim = 0.5 * np.asarray(format_mm, float) + FILM_MARGIN_MM
    bad = np.flatnonzero(~np.all(np.abs(film.xy) <= lim, axis=1))
    if bad.size:
        i = int(bad[0])
        raise InputError(f"film point {film.point_ids[i]!r} in image {film.image_ids[i]!r} at "
                         f"({film.xy[i, 0]:g}, {film.xy[i, 1]:g}) mm lies outside the {format_mm[0]:g} x "
                         f"{format_mm[1]:g} mm format; film coordinates are mm from the principal point",
                         film.path, film.lines[i])


def run(ctx: StageContext) -> dict:
    """Validate and normalise the project's inputs."""
    data = read_project_inputs(ctx.project, ctx.conf)
    for image, info in data["scans"].items():
        if info["status"] != "ok":  # excluded by name from the inner orientation on; the block goes on
            ctx.log.warning("scan %s (%s) cannot be used and is left out: %s", image, info["path"], info["status"])
    rep = data.get("pos_report")
    if rep and rep["images_without_pos"]:
        ctx.log.warning("%d image(s) have no POS (%s%s): their approximate orientation comes from the tie points",
                        len(rep["images_without_pos"]), ", ".join(rep["images_without_pos"][:4]),
                        ", ..." if len(rep["images_without_pos"]) > 4 else "")
    if rep and rep["source"] == "exif":
        ctx.log.info("POS from the EXIF GPS of %d image(s) (sigma %.1f m east/north, %.1f m height); %s",
                     rep["exif_images"], ctx.conf.exif_sigma_xy_m, ctx.conf.exif_sigma_z_m, rep["exif_heights"])
    summary = write_normalized(ctx, data, ctx.conf)
    summary["pos"] = rep
    summary["config"] = config_to_dict(ctx.conf)
    return summary


STAGE = Stage(name="import", config=ImportConf, upstream=(), run=run, inputs=_inputs, version="1",
              description="validate and normalise the project's inputs",
              validate=lambda project, conf: (read_project_inputs(project, conf), None)[1])
