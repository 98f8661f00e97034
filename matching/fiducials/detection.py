"""Detection of every fiducial of a scan, learning a template from hand measurements, and the inner
orientation with its fit and data snooping, with a status per image."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from adjustment.camera import Camera
from adjustment.interior import (MIN_FIDUCIALS, InteriorOrientation, InteriorOrientationError, TransformModel,
                                 fit_interior)

from .frame import Frame, _Scan, find_frame, overview_from_reader
from .marks import (FiducialDetectionError, MarkAppearance, MarkTemplate, Orientation, WindowReader,
                    _appearances, _odd, _TemplateBank)
from .search import DetectionOptions, _break_tie, _coarse_search, _evaluate, _fine


@dataclass(frozen=True, kw_only=True)
class FiducialDetection:
    """One fiducial: scan position (nan if not found), NCC score, found flag."""

    fiducial_id: str
    colrow_px: np.ndarray
    score: float
    found: bool


@dataclass(frozen=True, kw_only=True)
class OrientationScore:
    """How well one candidate orientation explains the scan."""

    orientation: Orientation
    n_found: int
    mean_score: float
    rms_px: float  # RMS of a similarity fit over the found marks (coarse level), px
    strip_contrast: float = float("nan")  # std of the overview inside the predicted data strip


@dataclass(frozen=True, kw_only=True)
class FiducialDetections:
    """The fiducials found on one scan and the orientation of the film on it."""

    image: str
    detections: tuple[FiducialDetection, ...]
    orientation: Orientation | None
    ambiguous: bool  # True: several orientations explain the scan equally well (see candidates)
    candidates: tuple[OrientationScore, ...]
    frame: Frame
    notes: tuple[str, ...] = ()

    @property
    def fiducial_ids(self) -> tuple[str, ...]:
        """Fiducial ids in the camera's order."""
        return tuple(d.fiducial_id for d in self.detections)

    @property
    def colrow_px(self) -> np.ndarray:
        """(n, 2) scan positions, nan rows for marks not found."""
        return np.array([d.colrow_px if d.found else (np.nan, np.nan) for d in self.detections], float)

    @property
    def found(self) -> np.ndarray:
        """(n,) bool."""
        return np.array([d.found for d in self.detections], bool)

    @property
    def scores(self) -> np.ndarray:
        """(n,) NCC scores."""
        return np.array([d.score for d in self.detections], float)


@dataclass(frozen=True, kw_only=True)
class InnerOrientationResult:
    """Detection, fit and data snooping of one image, with a per-image status."""

    image: str
    status: str  # "ok", "failed: <reason>" or "residuals too large: <rms> um > <threshold> um"
    detections: FiducialDetections | None = None
    interior: InteriorOrientation | None = None

    @property
    def ok(self) -> bool:
        """True if the status is "ok"."""
        return self.status == "ok"


def _check_inputs(camera: Camera, pixel_um: float, scan_shape: tuple[int, int], image: str
                  ) -> tuple[tuple[str, ...], np.ndarray]:
    """The camera's fiducial ids and film coordinates (n, 2) mm, after checking the inputs of a detection."""
    ids = tuple(str(i) for i in camera.fiducial_ids)
    xy_mm = np.asarray(camera.fiducials_mm, float).reshape(-1, 2)
    if len(ids) != xy_mm.shape[0] or len(ids) < 2 or not np.all(np.isfinite(xy_mm)):
        raise FiducialDetectionError(
            f"image {image}: camera {camera.name} has {len(ids)} fiducial ids and {xy_mm.shape[0]} coordinates; "
            f"give at least 2 fiducials with ids and finite xy_mm in the camera file")
    if not pixel_um > 0:
        raise FiducialDetectionError(f"image {image}: pixel_um must be positive, got {pixel_um}")
    if len(scan_shape) != 2 or min(scan_shape) < 1:
        raise FiducialDetectionError(f"image {image}: scan_shape must be (rows, cols), got {scan_shape}")
    return ids, xy_mm


def detect_fiducials(read_window: WindowReader, scan_shape: tuple[int, int], camera: Camera, pixel_um: float,
                     mark: MarkAppearance, *, image: str = "image", options: DetectionOptions | None = None,
                     overview: np.ndarray | None = None) -> FiducialDetections:
    """Find the camera's fiducial marks (scan px) and the film's orientation on a scan read through read_window.

    ``pixel_um`` is the approximate scan pixel size in film um; ``overview`` (optional) a decimated image of the
    whole scan whose pixel (i, j) covers the scan block of (rows / h, cols / w) px starting at its corner.
    """
    opts = options or DetectionOptions()
    ids, xy_mm = _check_inputs(camera, pixel_um, scan_shape, image)
    bank = _TemplateBank(_appearances(mark, ids, pixel_um), pixel_um, opts.coarse_template_px)
    scan = _Scan(read_window, scan_shape, image)
    if overview is None:
        overview, _ = overview_from_reader(read_window, scan_shape, opts.overview_max_px, image)
    ov = np.asarray(overview, np.float32)
    fy, fx = scan.rows / ov.shape[0], scan.cols / ov.shape[1]
    frame = find_frame(ov, scan_shape, camera.format_mm, pixel_um)
    notes = [frame.note] if frame.note else []

    cache: dict = {}
    hyps = [_evaluate(scan, bank, ids, xy_mm, o, frame, pixel_um, opts, cache) for o in opts.orientations]
    hyps.sort(key=lambda h: (-h.n_found, -h.mean_score, h.rms_px if np.isfinite(h.rms_px) else 1e9))
    best = hyps[0]
    tied = [h for h in hyps if h.n_found == best.n_found and h.mean_score >= best.mean_score - opts.tie_score]
    ambiguous = False
    if best.n_found == 0:
        ambiguous = len(opts.orientations) > 1
    elif len(tied) > 1:
        if opts.data_strip_mm is not None:
            best, note = _break_tie(ov, fx, fy, tied, opts.data_strip_mm, opts.strip_ratio)
            if note:
                ambiguous = True
                notes.append(note)
        else:
            ambiguous = True
            notes.append(f"orientations {', '.join(str(h.orientation) for h in tied)} explain the marks equally "
                         f"well; give data_strip_mm or restrict the orientations")
    candidates = tuple(OrientationScore(orientation=h.orientation, n_found=h.n_found, mean_score=h.mean_score,
                                        rms_px=h.rms_px, strip_contrast=h.strip) for h in hyps)

    # fine stage for the chosen orientation: re-predict from the fit, search again where nothing was found,
    # and refine every mark at full resolution with the template turned by the measured small rotation
    o = best.orientation
    base = o.scan_from_film()
    rel = best.matrix @ np.linalg.inv(base) if best.n_found >= 2 else None
    angle = float(math.atan2(-rel[1, 0], rel[0, 0])) if rel is not None else frame.angle_rad
    pred = xy_mm @ best.matrix.T + best.offset
    s = 1000.0 / pixel_um
    dets = []
    for i, fid in enumerate(ids):
        hit = best.hits[fid] if best.used[fid] else None
        if hit is None and best.n_found >= 2:
            r2 = max(opts.outlier_mm * s, 3.0 * bank.level(fid))
            h2 = _coarse_search(scan, bank, fid, o, pred[i], r2, cache)
            hit = h2 if h2.score >= opts.min_score else None
        if hit is None:
            dets.append(FiducialDetection(fiducial_id=fid, colrow_px=np.array([np.nan, np.nan]),
                                          score=float(best.hits[fid].score), found=False))
            continue
        fine = _fine(scan, bank, fid, o, angle, hit.colrow, opts.subpixel)
        ok = fine.score >= opts.min_score and bool(np.all(np.isfinite(fine.colrow)))
        dets.append(FiducialDetection(fiducial_id=fid, colrow_px=fine.colrow if ok else np.array([np.nan, np.nan]),
                                      score=fine.score, found=ok))
    return FiducialDetections(image=image, detections=tuple(dets), orientation=None if best.n_found == 0 else o,
                              ambiguous=ambiguous, candidates=candidates, frame=frame, notes=tuple(notes))


# ---------------------------------------------------------------------------------------------------------
# learning a template from hand measurements


def learn_template(read_window: WindowReader, scan_shape: tuple[int, int], colrow_px: np.ndarray, pixel_um: float,
                   size_mm: float, *, fiducial_ids: Sequence[str] | None = None, per_fiducial: bool = False,
                   orientation: Orientation = Orientation(), image: str = "image"
                   ) -> MarkTemplate | dict[str, MarkTemplate]:
    """Template(s) cropped around hand-measured marks (scan px) of one frame, in the standard orientation.

    The crops (size_mm square, re-centred to the sub-pixel measurement, normalised to zero mean and unit std)
    are averaged into one template (marks that look alike), or kept one per fiducial (``per_fiducial``).
    ``orientation`` is the film's orientation on this scan; the crops are turned back from it.
    """
    cr = np.asarray(colrow_px, float).reshape(-1, 2)
    ids = tuple(str(i) for i in (fiducial_ids if fiducial_ids is not None else range(1, len(cr) + 1)))
    if len(ids) != len(cr):
        raise FiducialDetectionError(f"image {image}: {len(ids)} fiducial ids for {len(cr)} measurements")
    ok = np.all(np.isfinite(cr), axis=1)
    if not ok.any():
        raise FiducialDetectionError(f"image {image}: no measured fiducial to learn a template from; measure at "
                                     f"least one mark by hand")
    if not size_mm > 0 or not pixel_um > 0:
        raise FiducialDetectionError(f"image {image}: size_mm and pixel_um must be positive")
    scan = _Scan(read_window, scan_shape, image)
    n = _odd(size_mm * 1000.0 / pixel_um)
    half = (n - 1) // 2
    crops = {}
    inv = _inverse_orientation(orientation)
    for fid, p, good in zip(ids, cr, ok):
        if not good:
            continue
        if not (0 <= p[0] <= scan.cols - 1 and 0 <= p[1] <= scan.rows - 1):
            raise FiducialDetectionError(f"image {image}: fiducial {fid} measured at {p} outside the scan "
                                         f"({scan.rows} x {scan.cols} px)")
        ic, ir = int(round(p[0])), int(round(p[1]))
        win = scan.read(ir - half - 2, ic - half - 2, n + 4, n + 4)
        frac = p - np.array([ic, ir])
        m = np.float32([[1, 0, -frac[0]], [0, 1, -frac[1]]])  # dst(u) = src(u + frac): mark to the centre
        crop = cv2.warpAffine(win, m, (n + 4, n + 4), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        crop = inv.apply(crop[2:-2, 2:-2])
        sd = float(crop.std())
        if sd == 0:
            raise FiducialDetectionError(f"image {image}: the scan is flat around fiducial {fid} at {p}; check "
                                         f"the measurement")
        crops[fid] = ((crop - crop.mean()) / sd).astype(np.float32)
    if per_fiducial:
        return {fid: MarkTemplate(image=c, pixel_um=pixel_um) for fid, c in crops.items()}
    return MarkTemplate(image=np.mean(np.stack(list(crops.values())), axis=0), pixel_um=pixel_um)


def _inverse_orientation(o: Orientation) -> Orientation:
    """The orientation whose `apply` undoes o's."""
    if o.mirrored:
        return o  # flip then turn by k is its own inverse: (R^k F)^-1 = F R^-k = R^k F
    return Orientation((360 - o.rotation_deg) % 360, False)


# ---------------------------------------------------------------------------------------------------------
# detection + fit + data snooping, with a per-image status


def inner_orientation(read_window: WindowReader, scan_shape: tuple[int, int], camera: Camera, pixel_um: float,
                      mark: MarkAppearance, *, image: str = "image", options: DetectionOptions | None = None,
                      overview: np.ndarray | None = None, model: TransformModel | str = "affine",
                      sigma_apriori_um: float | None = None, alpha: float = 0.001, max_rms_um: float | None = None,
                      raise_errors: bool = False) -> InnerOrientationResult:
    """Detect the fiducials, fit the pixel->film transformation with data snooping, and judge the image.

    ``max_rms_um`` (default half a scan pixel) bounds the RMS residual (um) of an accepted image. Problems of
    the image (nothing found, orientation ambiguous, unreadable or truncated scan, too few fiducials) give a
    "failed: ..." status instead of an exception unless ``raise_errors``; bad options always raise.
    """
    m = TransformModel(model)
    opts = options or DetectionOptions()
    limit = 0.5 * pixel_um if max_rms_um is None else max_rms_um
    if not limit > 0:
        raise FiducialDetectionError(f"image {image}: max_rms_um must be positive, got {max_rms_um}")
    ids, _ = _check_inputs(camera, pixel_um, scan_shape, image)  # bad options raise here, not per image
    _appearances(mark, ids, pixel_um)
    det = None
    try:
        det = detect_fiducials(read_window, scan_shape, camera, pixel_um, mark, image=image, options=opts,
                               overview=overview)
        n_found = int(det.found.sum())
        if det.orientation is None:
            raise FiducialDetectionError(
                f"image {image}: no fiducial mark found (best NCC {np.max(det.scores, initial=0):.2f} < "
                f"{opts.min_score}); check the mark description and pixel_um, or measure the marks by hand")
        if det.ambiguous:
            raise FiducialDetectionError(
                f"image {image}: the film's orientation is ambiguous ({'; '.join(det.notes)}); give the data "
                f"strip rectangle (data_strip_mm) or the known orientation")
        if n_found < MIN_FIDUCIALS[m]:
            missing = [d.fiducial_id for d in det.detections if not d.found]
            raise FiducialDetectionError(
                f"image {image}: {n_found} of {len(det.detections)} fiducials found, the {m} model needs "
                f"{MIN_FIDUCIALS[m]}; not found: {', '.join(missing)}; measure them by hand")
        io = fit_interior(det.colrow_px, np.asarray(camera.fiducials_mm, float), model=m,
                          fiducial_ids=det.fiducial_ids, image=image, sigma_apriori_um=sigma_apriori_um,
                          alpha=alpha)
    except (FiducialDetectionError, InteriorOrientationError) as e:
        if raise_errors:
            raise
        return InnerOrientationResult(image=image, status=f"failed: {e}", detections=det)
    except Exception as e:  # the caller's reader failing (I/O error of a truncated file) is a bad image too
        if raise_errors:
            raise
        return InnerOrientationResult(image=image, status=f"failed: image {image}: {type(e).__name__}: {e}",
                                      detections=det)
    if not io.rms_um <= limit:
        status = f"residuals too large: {io.rms_um:.1f} um > {limit:.1f} um"
        if raise_errors:
            raise FiducialDetectionError(f"image {image}: {status}; check the fiducial measurements")
        return InnerOrientationResult(image=image, status=status, detections=det, interior=io)
    return InnerOrientationResult(image=image, status="ok", detections=det, interior=io)
