"""Stage `inner_orientation`: find the fiducial marks in every scan, fit the pixel -> film transformation with
data snooping, and judge each image (issue 5). Manual fiducial measurements override detection per image.

The later stages use the fitted transformation directly instead of resampled film images: it keeps memory
low (no second copy of every scan) and precision high (no interpolation of the image before matching)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from adjustment.interior import TransformModel, fit_interior
from matching.fiducials import DetectionOptions, DrawnMark, MarkTemplate, inner_orientation

from ..artifacts import imported, inner
from ..artifacts.imported import load_normalized
from ..config import option
from ..errors import InputError, StageError
from ..project import Project
from ..runner import Stage, StageContext
from ..scans import WindowReader


class OnFailure(StrEnum):
    """What a scan whose inner orientation fails does to the block."""

    EXCLUDE = "exclude"
    STOP = "stop"


@dataclass(frozen=True, kw_only=True)
class InnerOrientationConf:
    """Options of the inner orientation stage."""

    model: TransformModel = option(TransformModel.AFFINE, "pixel -> film transformation: similarity, affine, "
                                                          "projective or bilinear (8 fiducials)")
    scan_pixel_um: float = option(0.0, "approximate scan pixel size in film um; 0 = from the TIFF resolution tag")
    sigma_apriori_um: float | None = option(None, "a-priori sigma of a fiducial coordinate (um) for Baarda's "
                                                  "w-test; empty: Pope's tau test on the a-posteriori sigma")
    alpha: float = option(0.001, "significance level of the fiducial data snooping")
    max_rms_um: float | None = option(None, "largest accepted RMS residual (um); empty: half a scan pixel")
    search_radius_mm: float = option(8.0, "half-size of the search window around each predicted mark, film mm")
    min_score: float = option(0.5, "normalised cross-correlation a mark must reach to count as found")
    on_failure: OnFailure = option(OnFailure.EXCLUDE, "a scan whose fiducials fail: exclude it (the block continues) "
                                                      "or stop")

    def validate(self) -> None:
        if self.scan_pixel_um < 0:
            raise ValueError("scan_pixel_um must be >= 0")


# ------------------------------------------------------------------------------------------ per image


def _pixel_um_from_tags(path: Path) -> float | None:
    """Scan pixel size (um) from the TIFF resolution tags, if they say dots per inch or per cm."""
    import warnings

    import rasterio

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with rasterio.open(path) as ds:
            tags = ds.tags()
    try:
        res = float(tags.get("TIFFTAG_XRESOLUTION", "0") or 0)
    except ValueError:
        return None
    unit = tags.get("TIFFTAG_RESOLUTIONUNIT", "")
    if res <= 1:
        return None
    if "inch" in unit or unit == "2":
        return 25400.0 / res
    if "cm" in unit or unit == "3":
        return 10000.0 / res
    return None


@dataclass(frozen=True)
class _Job:
    image: str
    scan: str
    camera: object
    mark: object
    pixel_um: float
    conf: InnerOrientationConf
    data_strip_mm: tuple | None
    manual_colrow_px: np.ndarray | None  # (n_fiducials, 2) with nan rows, or None


def _process(job: _Job) -> dict:
    """Detection + fit + judgement of one scan (runs in a worker process)."""
    conf = job.conf
    limit = 0.5 * job.pixel_um if conf.max_rms_um is None else conf.max_rms_um
    if job.manual_colrow_px is not None:
        try:
            io = fit_interior(job.manual_colrow_px, np.asarray(job.camera.fiducials_mm, float), model=conf.model,
                              fiducial_ids=job.camera.fiducial_ids, image=job.image,
                              sigma_apriori_um=conf.sigma_apriori_um, alpha=conf.alpha)
        except ValueError as e:
            return {"image": job.image, "status": f"failed: manual fiducials: {e}", "source": "manual"}
        status = "ok" if io.rms_um <= limit else f"residuals too large: {io.rms_um:.1f} um > {limit:.1f} um"
        return {"image": job.image, "status": status, "source": "manual", "io": io, "orientation": "manual",
                "scores": None}
    opts = DetectionOptions(search_radius_mm=conf.search_radius_mm, min_score=conf.min_score,
                            data_strip_mm=job.data_strip_mm)
    try:
        reader = WindowReader(Path(job.scan))
    except Exception as e:  # rasterio raises several types for a broken file
        return {"image": job.image, "status": f"failed: cannot open the scan: {str(e).splitlines()[0]}",
                "source": "detection"}
    with reader:
        res = inner_orientation(reader, reader.shape, job.camera, job.pixel_um, job.mark, image=job.image,
                                options=opts, model=conf.model, sigma_apriori_um=conf.sigma_apriori_um,
                                alpha=conf.alpha, max_rms_um=conf.max_rms_um)
    det = res.detections
    return {"image": job.image, "status": res.status, "source": "detection", "io": res.interior,
            "orientation": str(det.orientation) if det is not None and det.orientation is not None else None,
            "scores": det.scores.tolist() if det is not None else None,
            "colrow_px": det.colrow_px.tolist() if det is not None else None}


def _mark(info: dict):
    if info.get("template_path"):
        import cv2

        img = cv2.imread(info["template_path"], cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError("cannot read the fiducial template image", info["template_path"])
        return MarkTemplate(image=img, pixel_um=float(info["template_pixel_um"]))
    m = dict(info.get("mark") or {})
    try:
        return DrawnMark(**m)
    except (TypeError, ValueError) as e:
        raise InputError(f"[fiducials] mark {m}: {e}") from None


def _jobs(ctx: StageContext, norm, images: list[dict]) -> list[_Job]:
    """One job per readable scan: its mark, pixel size, data strip and manual fiducials."""
    conf, cam = ctx.conf, norm.camera
    mark = _mark(norm.camera_info)
    manual: dict[str, np.ndarray] = {}
    for r in norm.fiducials_manual or []:
        a = manual.setdefault(r["image"], np.full((len(cam.fiducial_ids), 2), np.nan))
        a[cam.fiducial_ids.index(r["fiducial"])] = (float(r["col_px"]), float(r["row_px"]))
    ds = norm.camera_info.get("data_strip_mm")
    jobs = []
    for r in images:
        px = conf.scan_pixel_um or _pixel_um_from_tags(Path(r["scan"]))
        if not px:
            raise InputError(f"scan {r['image']}: no resolution tag in the TIFF; give [inner_orientation] "
                             f"scan_pixel_um (e.g. 12.5, 15, 21 or 25)", ctx.project.path)
        jobs.append(_Job(r["image"], r["scan"], cam, mark, float(px), conf, tuple(ds) if ds else None,
                         manual.get(r["image"])))
    return jobs


GRID_CORNERS = ("upper_left", "upper_right", "lower_right", "lower_left")


def pixel_grid(image: str, width_px: int, height_px: int, camera) -> dict:
    """A digital frame's pixel -> sensor mm transformation from its pixel grid (no fiducials): the image's
    corners (pixel centres at integer col, row; the image spans -0.5 .. width - 0.5) on the sensor's corners,
    x right and y up from the sensor centre. An image that is a uniformly scaled copy of the sensor (a
    downsampled export) gets the pitch scaled; any other size fails by name."""

    W, H = camera.sensor_px
    if (width_px, height_px) != (W, H):
        if (width_px, height_px) == (H, W):
            why = (f"the image is {width_px} x {height_px} px but the sensor {W} x {H} px: rotated by 90 deg? "
                   f"give [sensor] size_px as the images are stored")
            return {"image": image, "status": f"failed: {why}", "source": "pixel grid"}
        if abs(width_px / height_px - W / H) > 2.0 / min(width_px, height_px):
            why = (f"the image is {width_px} x {height_px} px, neither the sensor's {W} x {H} px nor a scaled copy; "
                   f"check [sensor] size_px")
            return {"image": image, "status": f"failed: {why}", "source": "pixel grid"}
    X, Y = 0.5 * camera.format_mm[0], 0.5 * camera.format_mm[1]
    colrow = np.array([[-0.5, -0.5], [width_px - 0.5, -0.5], [width_px - 0.5, height_px - 0.5],
                       [-0.5, height_px - 0.5]])
    film = np.array([[-X, Y], [X, Y], [X, -Y], [-X, -Y]])
    io = fit_interior(colrow, film, model="affine", fiducial_ids=GRID_CORNERS, image=image, snooping=False)
    return {"image": image, "status": "ok", "source": "pixel grid", "io": io, "orientation": None, "scores": None}


def _tables(results: list[dict]) -> tuple[dict, list, list, dict]:
    """The accepted transformations, the rows of images.csv and fiducials.csv, and the per-image summary."""
    transforms, image_rows, fid_rows, per_image = {}, [], [], {}
    for res in results:
        im, io = res["image"], res.get("io")
        if io is None:
            per_image[im] = {"status": res["status"], "source": res["source"]}
            image_rows.append([im, res["status"], res["source"], "", "", "", "", "", "", "", ""])
            continue
        if res["status"] == "ok":
            transforms[im] = io
        s = io.summary()
        per_image[im] = {"status": res["status"], "source": res["source"], "orientation": res["orientation"],
                         **{k: s[k] for k in ("rms_um", "sigma0_um", "scale_x_um_per_px", "scale_y_um_per_px",
                                              "shear_deg", "rotation_deg", "mirrored", "redundancy")},
                         "rejected": list(io.rejected_ids)}
        image_rows.append([im, res["status"], res["source"], res["orientation"] or "", s["rms_um"],
                           s["scale_x_um_per_px"], s["scale_y_um_per_px"], s["shear_deg"], s["rotation_deg"],
                           int(s["mirrored"]), " ".join(io.rejected_ids)])
        for k, fid in enumerate(io.fiducial_ids):
            score = res["scores"][k] if res.get("scores") else ""
            fid_rows.append([im, fid, *map(float, io.colrow_px[k]), score, int(io.used[k]),
                             *map(float, io.residuals_um[k])])
    return transforms, image_rows, fid_rows, per_image


def run(ctx: StageContext) -> dict:
    """Inner orientation of every scan."""
    conf: InnerOrientationConf = ctx.conf
    norm = load_normalized(ctx.upstream_dir("import"), ctx.project.path.parent)
    images = [r for r in norm.images if r["scan"]]
    if not images:
        inner.write_transforms(ctx, {})
        return {"n_images": 0, "n_ok": 0, "n_failed": 0, "note": "no scans: nothing to orient"}
    digital = norm.camera_info["kind"] != "film"
    failed = {r["image"]: f"failed: {r['scan_status']}" for r in images if r["scan_status"] != "ok"}
    readable = [r for r in images if r["scan_status"] == "ok"]
    if digital:  # the sensor's pixel grid is the transformation: no fiducials to find
        results = [pixel_grid(r["image"], int(r["width_px"]), int(r["height_px"]), norm.camera) for r in readable]
    else:
        results = ctx.map(_process, _jobs(ctx, norm, readable), "fiducials")
    failed.update({res["image"]: res["status"] for res in results if res["status"] != "ok"})
    for im, why in failed.items():
        ctx.log.warning("%s: %s", im, why)
    transforms, image_rows, fid_rows, per_image = _tables(results)
    if failed and conf.on_failure == "stop":
        first = next(iter(failed.items()))
        raise StageError(f"inner orientation failed for {len(failed)} image(s), first {first[0]}: {first[1]}; "
                         f"measure its fiducials in [inputs] fiducials, or set [inner_orientation] on_failure = "
                         f"'exclude'")
    inner.write_transforms(ctx, transforms)
    inner.write_tables(ctx, image_rows, fid_rows)
    ok_rms = [per_image[i]["rms_um"] for i in transforms]
    return {"n_images": len(images), "n_ok": len(transforms), "n_failed": len(failed), "failed": failed,
            "excluded": sorted(failed), "rms_um": float(np.sqrt(np.mean(np.square(ok_rms)))) if ok_rms else None,
            "images": per_image, "model": "pixel grid" if digital else conf.model.value}


def _inputs(project: Project, conf: InnerOrientationConf) -> dict[str, Path]:
    return {}  # reads the import stage's normalised tables and the scans it lists (hashed by import)


def _validate(project: Project, conf: InnerOrientationConf) -> None:
    """Before anything is written: the fiducial template image (if any) reads, and every readable scan's pixel
    size is known (from its TIFF tags or scan_pixel_um). The mark description and the fiducial positions are
    checked where the camera file is read (pipeline.readers.read_camera)."""
    from rasterio.errors import RasterioIOError

    from ..readers import read_camera

    if not project.inputs.scans:
        return
    cam = read_camera(project.inputs.camera)
    if cam.kind != "film":
        return
    if not cam.camera.fiducial_ids:
        raise InputError("a film camera with scans needs a [fiducials] table (ids, xy_mm and the mark or a template) "
                         "for the inner orientation; only a project of film-mm measurements can do without",
                         project.inputs.camera)
    info = {"mark": cam.mark, "template_path": str(cam.template_path) if cam.template_path else None,
            "template_pixel_um": cam.template_pixel_um}
    try:
        _mark(info)
    except InputError as e:
        raise InputError(f"{e.problem}; fix the [fiducials] mark of the camera file", project.inputs.camera) from None
    if conf.scan_pixel_um:
        return
    for p in project.inputs.scans:
        try:  # (the header only: an unreadable scan is the import's to report, and is excluded by name)
            px = _pixel_um_from_tags(Path(p))
        except (RasterioIOError, OSError, ValueError):
            continue
        if not px:
            raise InputError(f"scan {Path(p).stem}: no resolution tag in the TIFF; give [inner_orientation] "
                             f"scan_pixel_um (e.g. 12.5, 15, 21 or 25)", p)


STAGE = Stage(name="inner_orientation", config=InnerOrientationConf, upstream=("import",), run=run,
              inputs=_inputs, version="1", description="fiducial detection and pixel -> film transformation",
              validate=_validate, reads={"import": (imported.CAMERA, imported.IMAGES, imported.FIDUCIALS_MANUAL)})
