"""Stage `adjustment`: the POS-supported self-calibrating bundle block adjustment (seed section 2).

Reads the image observations (film-mm measurements when the project gives them; scan-pixel measurements
through the inner orientation), the POS and the GCPs from the upstream stages, runs the adjustment with its
quality control (`adjustment.quality.adjust_with_quality`: data snooping, VCE, reliability; the options'
defaults) and writes orientations, points, residuals and parameters (CSV), rejected.csv and reliability.csv
(every observation's redundancy, w-value, MDB and external reliability) and summary.json (seed Table 2
figures, and under "quality" the counts per group and the variance components). Fiducial marks are snooped in
the inner_orientation stage."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from adjustment.errors import AdjustmentError as MathAdjustmentError
from adjustment.options import AdjustmentOptions, PosMode
from adjustment.posmodel import PosCalibration
from adjustment.quality import adjust_with_quality

from ..artifacts.adjusted import write_adjustment
from ..artifacts.imported import block_from_film_points, load_normalized
from ..config import group, option
from ..errors import InputError, StageError
from ..project import Project
from ..readers import read_pos_calibration
from ..runner import Stage, StageContext
from .observations import image_observations


class Screening(StrEnum):
    """What the gross-error screening before the adjustment does with its findings."""

    WARN = "warn"
    STOP = "stop"
    OFF = "off"


class StripAdjustment(StrEnum):
    """Whether every strip is also adjusted alone before the block (adjustment.stripwise)."""

    AUTO = "auto"
    ON = "on"
    OFF = "off"


class Registration(StrEnum):
    """How an adjustment without ground control is registered to the GCP frame afterwards."""

    NONE = "none"
    COLLOCATION = "collocation"


class ObservationSource(StrEnum):
    """Which image observations the adjustment takes."""

    AUTO = "auto"
    FILM = "film"
    SCANS = "scans"


@dataclass(frozen=True, kw_only=True)
class AdjustmentConf:
    """The adjustment's options: the stage's own, and every option of adjustment.options.AdjustmentOptions
    (contained as `options`, written in the same [adjustment] table)."""

    observations: ObservationSource = option(ObservationSource.AUTO, "image observations: auto (the film-mm file, "
                                                                     "the matched tie points, and scan-pixel "
                                                                     "measurements through the inner orientation "
                                                                     "where the film file has none), film (the film "
                                                                     "file only), or scans (matched tie points and "
                                                                     "scan-pixel measurements only)")
    calibration: str = option("", "for pos_mode = 'calibrated': a TOML file with the known lever arm, "
                                  "boresight, shifts and drifts (relative to the project file)")
    screening: Screening = option(Screening.WARN, "gross-error screening of the POS and the surveyed points before "
                                                  "the adjustment (docs/adjustment.md): warn (findings are printed, "
                                                  "kept in summary.json and lead the message if the adjustment "
                                                  "fails), stop (a gross error stops the stage before the "
                                                  "adjustment, exit 2) or off")

    strip_adjustment: StripAdjustment = option(
        StripAdjustment.AUTO, "every flight strip also adjusted alone before the block, with the block's options "
                              "(its sigma0, gross errors and POS shift and drift: strips.csv): auto (when the POS "
                              "has 2 or more strips), on or off")

    subblocks: int | tuple[tuple[str, ...], ...] = option(
        0, "sub-blocks adjusted alone (each with the quality control, on the executor) and then merged rigorously "
           "into the block's solution (Helmert blocking, adjustment/subblocks.py): 0 = one block; N >= 2 = N "
           "sub-blocks of contiguous strips; or lists of image ids, one list per sub-block (every image in one)")

    registration: Registration = option(
        Registration.NONE, "after an adjustment without control points (control_plan = 'none': POS only or "
                           "free), register the block to the surveyed points of role 'control' of gcps.csv by a "
                           "3-D similarity plus a collocated smooth correction (least-squares collocation, "
                           "docs/adjustment.md), evaluated at the role-'check' points: none or collocation")

    options: AdjustmentOptions = group(AdjustmentOptions, "the bundle adjustment's options")

    @staticmethod
    def group_values(name: str, values: dict) -> dict:
        """The known calibration comes from the `calibration` file when the stage runs: a placeholder until then."""
        if str(values.get("pos_mode", "")) == "calibrated":
            values.setdefault("pos_calibration", PosCalibration())
        return values

    def validate(self) -> None:
        if self.options.pos_mode == PosMode.CALIBRATED and not self.calibration:
            raise ValueError("pos_mode = 'calibrated' needs calibration = 'file.toml' with the known POS "
                             "corrections; or use pos_mode = 'uncalibrated'")


def _calibration_path(project: Project, conf: AdjustmentConf) -> Path | None:
    if not conf.calibration:
        return None
    p = (project.path.parent / conf.calibration).resolve()
    if not p.is_file():
        raise InputError(f"[adjustment] calibration file {conf.calibration!r} not found ({p})", project.path)
    return p


def _inputs(project: Project, conf: AdjustmentConf) -> dict[str, Path]:
    p = _calibration_path(project, conf)
    return {"calibration": p} if p else {}


def options_from_conf(conf: AdjustmentConf, calibration=None, **changes) -> AdjustmentOptions:
    """The maths options of the stage config, with the known calibration and any changes applied."""
    if calibration is not None:
        changes["pos_calibration"] = calibration
    return dataclasses.replace(conf.options, **changes) if changes else conf.options


def load_block(project: Project, upstream: dict[str, Path], conf: AdjustmentConf):
    """The normalised inputs, the adjustment's Block and a report of the observations used."""
    norm = load_normalized(upstream["import"], project.path.parent)
    extra, obs_report = image_observations(upstream, norm, conf.observations)
    block = block_from_film_points(norm, extra, film=conf.observations != "scans")
    if len(block.observations) == 0:
        raise InputError("no image observations: give film_points, or scans with measured points", project.path)
    return norm, block, obs_report


def load_calibration(project: Project, conf: AdjustmentConf, block, required: bool = True):
    """The known POS calibration of the project (None where it gives none and none is required)."""
    path = _calibration_path(project, conf)
    if path is None:
        if required:
            raise InputError("pos_mode = 'calibrated' needs [adjustment] calibration", project.path)
        return None
    strips = sorted({int(s) for s in block.pos.strip}) if block.pos is not None else []
    cal = read_pos_calibration(path, None)
    if cal.gnss_shift_m is not None and cal.grouping.value == "strip" and len(cal.gnss_shift_m) != len(strips):
        raise InputError(f"the calibration has {len(cal.gnss_shift_m)} strip rows but the block has "
                         f"{len(strips)} strips ({strips})", path)
    return cal


def run(ctx: StageContext) -> dict:
    """Adjust the block and write the results."""
    conf: AdjustmentConf = ctx.conf
    norm, block, obs_report = load_block(ctx.project, ctx.upstream, conf)
    cal = load_calibration(ctx.project, conf, block) if conf.options.pos_mode == PosMode.CALIBRATED else None
    _check_approximations(ctx.project, block)
    screening = _screen(ctx, conf, block, cal)
    strips = _strip_adjustment(ctx, conf, block, cal)
    merged = None
    try:
        if conf.subblocks:
            result, merged = _adjust_by_subblocks(ctx, conf, block, cal)
        else:
            result = adjust_with_quality(block, options_from_conf(conf, cal))
    except MathAdjustmentError as e:
        if screening is not None and screening.findings:
            # the gross errors the screening found are the likely cause: named first, as bad input (exit 2)
            found = screening.gross or screening.findings
            where = ctx.project.inputs.gcps if found[0].kind == "gcp" else ctx.project.inputs.pos
            raise InputError("adjustment failed, most likely from what the screening before it found: "
                             + "; ".join(f.message for f in found) + f" (the adjustment: {e})",
                             where or ctx.project.path) from None
        if "has no approximate orientation" in str(e):
            raise InputError(f"{str(e).split('; give')[0]}; give its POS ([inputs] pos), or measure 3 or more GCPs "
                             f"in it ([inputs] image_points or film_points)", ctx.project.path) from None
        raise StageError(f"adjustment failed: {e}") from None
    write_adjustment(ctx, result, norm, block)
    summary = result.summary()
    if strips is not None:
        summary["strips"] = _write_strips(ctx, strips)
    if merged is not None:
        summary["subblocks"] = _write_subblocks(ctx, merged)
    if conf.registration == Registration.COLLOCATION:
        summary["registration"] = _register(ctx, conf, norm, block, result)
    if screening is not None:
        summary["screening"] = screening.summary()
    summary.pop("timing_s", None)  # timings live in the manifest: outputs stay reproducible
    summary["observations"] = obs_report
    if block.meta.get("approximations"):
        summary["approximations"] = block.meta["approximations"]
    summary["frame"] = norm.frame
    summary["angle_convention"] = str(result.convention.value)
    return summary


def _check_approximations(project: Project, block) -> None:
    """Every image has an approximate orientation: a POS row, or 3+ surveyed points measured in it (resection)."""
    import numpy as np

    has_pos = np.zeros(len(block.image_ids), bool)
    if block.pos is not None:
        has_pos[np.asarray(block.pos.image_index, int)] = True
    surveyed = np.isin(block.observations.point_index, np.asarray(block.ground.point_index, int))
    per_image = np.bincount(block.observations.image_index[surveyed], minlength=len(block.image_ids))
    lacking = np.flatnonzero(~has_pos & (per_image < 3))
    if lacking.size and (has_pos | (per_image >= 3)).any():
        # images without POS and ground control are resected on the tie points intersected from the others
        from adjustment.approximations import MIN_RESECTION

        rays = np.bincount(block.observations.image_index, minlength=len(block.image_ids))
        lacking = lacking[rays[lacking] < MIN_RESECTION]
    if lacking.size:
        i = int(lacking[0])
        raise InputError(f"image {block.image_ids[i]!r} has no approximate orientation: no POS row and "
                         f"{per_image[i]} surveyed point(s) measured in it ({lacking.size} image(s) like it); give "
                         f"its POS (approximate positions and attitudes in [inputs] pos) or measure 3 or more GCPs "
                         f"in it ([inputs] image_points or film_points)", project.path)


def _screen(ctx: StageContext, conf: AdjustmentConf, block, cal):
    """The gross-error screening of the POS and the surveyed points (adjustment.screening), reported."""
    if conf.screening == Screening.OFF or block.pos is None:
        return None
    if not np.all(np.isfinite(np.asarray(block.pos.angles_rad, float))) or \
            len(block.pos.image_index) != len(block.image_ids):
        ctx.log.info("screening skipped: it intersects the POS's direct georeferencing, which needs attitudes "
                     "and a POS row for every image")
        return None
    from adjustment.screening import screen_block

    o = conf.options
    lever = cal.lever_arm_m if cal is not None and cal.lever_arm_m is not None else o.lever_arm_m
    bore = cal.boresight_rad if cal is not None and cal.boresight_rad is not None else None
    result = screen_block(block, lever, bore, block.convention)
    for f in result.findings:
        ctx.log.warning("screening: %s", f.message)
    gross = result.gross
    if gross and conf.screening == Screening.STOP:
        inputs = ctx.project.inputs
        where = inputs.gcps if gross[0].kind == "gcp" else inputs.pos
        more = f" ({len(gross) - 1} more in the log)" if len(gross) > 1 else ""
        raise InputError(f"{gross[0].message}{more}; or set [adjustment] screening = \"warn\" to adjust anyway",
                         where or ctx.project.path)
    return result


def _validate(project: Project, conf: AdjustmentConf) -> None:
    """Before anything is written: the calibration file of pos_mode = "calibrated" exists and reads, and its
    strip rows match the strips of a pos file with a strip column (automatic strips are counted at run time)."""
    path = _calibration_path(project, conf)
    if path is None:
        return
    cal = read_pos_calibration(path, None)
    if conf.options.pos_mode != PosMode.CALIBRATED or project.inputs.pos is None or cal.gnss_shift_m is None or \
            cal.grouping.value != "strip":
        return
    from ..readers import read_pos
    from .import_stage import ImportConf

    if project.stage_conf("import", ImportConf).pos_format != "csv":
        return
    pos = read_pos(project.inputs.pos)
    if pos.strip is not None:
        strips = sorted({int(v) for v in pos.strip})
        if len(cal.gnss_shift_m) != len(strips):
            raise InputError(f"the calibration has {len(cal.gnss_shift_m)} strip rows but {project.inputs.pos.name} "
                             f"has {len(strips)} strips ({strips}); give one row per strip, in strip order", path)


STAGE = Stage(name="adjustment", config=AdjustmentConf, upstream=("import", "inner_orientation", "matching"), run=run,
              inputs=_inputs, version="4", validate=_validate,
              description="POS-supported self-calibrating bundle block adjustment with quality control")


STRIP_COLUMNS = ["strip", "n_images", "n_points", "n_observations", "sigma0_um", "converged", "iterations",
                 "n_rejected_image", "n_rejected_gnss", "n_rejected_imu", "n_rejected_gcp", "worst_rejected",
                 "worst_w", "error"]


def _strip_adjustment(ctx: StageContext, conf: AdjustmentConf, block, cal):
    """Every strip adjusted alone (adjustment.stripwise) on the executor, or None when not asked for / possible."""
    if conf.strip_adjustment == StripAdjustment.OFF:
        return None
    strips = set() if block.pos is None else {int(s) for s in np.asarray(block.pos.strip)}
    if len(strips) < 2:
        if conf.strip_adjustment == StripAdjustment.ON:
            ctx.log.warning("strip-wise adjustment skipped: the POS has %d strip(s)", len(strips))
        return None
    from adjustment.stripwise import adjust_strips

    return adjust_strips(block, options_from_conf(conf, cal), map_fn=lambda fn, jobs: ctx.map(fn, list(jobs), "strips"))


def _write_strips(ctx: StageContext, strips) -> list[dict]:
    """strips.csv (one row per strip), strip_rejections.csv (each rejection of a strip's own adjustment) and
    the summary's list of strips (parameters in the units of parameters.csv)."""
    rows, rej_rows, out = [], [], []
    for s in strips:
        d = s.summary()
        worst = max(d["rejected"], key=lambda r: abs(r["w"] or 0.0), default=None)
        rows.append([d["strip"], d["n_images"], d["n_points"], d["n_observations"], d["sigma0_um"], d["converged"],
                     d["iterations"], *(d["n_rejected"].get(g, 0) for g in ("image", "gnss", "imu", "gcp")),
                     f"{worst['group']} {worst['observation']} {worst['component']}".strip() if worst else "",
                     abs(worst["w"]) if worst and worst["w"] is not None else "", d["error"]])
        rej_rows += [[d["strip"], r["group"], r["observation"], r["component"], r["w"] if r["w"] is not None else "",
                      r["v"] if r["v"] is not None else "", r["unit"]] for r in d["rejected"]]
        out.append({k: v for k, v in d.items() if k != "rejected"})
    ctx.write_csv("strips.csv", STRIP_COLUMNS, rows, comment="every strip adjusted alone with the block's options "
                                                          "(docs/outputs.md); sigma0 in film um")
    ctx.write_csv("strip_rejections.csv", ["strip", "group", "observation", "component", "w", "v", "unit"], rej_rows,
                  comment="observations rejected in a strip's own adjustment (v in the unit given)")
    return out


def _adjust_by_subblocks(ctx: StageContext, conf: AdjustmentConf, block, cal):
    """The sub-blocks adjusted alone on the executor and merged rigorously: (the merged AdjustmentResult, the
    MergedBlock)."""
    from adjustment.subblocks import adjust_subblocks, merge_subblocks, partition_images

    options = options_from_conf(conf, cal)
    if isinstance(conf.subblocks, int):
        if conf.subblocks < 2:
            raise InputError(f"[adjustment] subblocks = {conf.subblocks}: give 0 (one block), 2 or more (sub-blocks "
                             f"of contiguous strips) or lists of image ids", ctx.project.path)
        parts = partition_images(block, by="strips", n=conf.subblocks)
    else:
        known = set(block.image_ids)
        for ids in conf.subblocks:
            for im in ids:
                if im not in known:
                    raise InputError(f"[adjustment] subblocks: image {im!r} is not an image of the block",
                                     ctx.project.path)
        parts = partition_images(block, by="images", images=[list(ids) for ids in conf.subblocks])
    subs = adjust_subblocks(block, parts, options, map_fn=lambda fn, jobs: ctx.map(fn, list(jobs), "sub-blocks"))
    merged = merge_subblocks(block, parts, subs, options)
    return merged.result, merged


def _write_subblocks(ctx: StageContext, merged) -> dict:
    """subblocks.csv (one row per sub-block) and the summary of the merge."""
    s = merged.summary()
    s.pop("timing_s", None)  # timings live in the manifest: outputs stay reproducible
    rows = [[k, s["part_images"][k], s["part_sigma0"][k], s["part_converged"][k], s["part_n_rejected"][k]]
            for k in range(s["n_parts"])]
    ctx.write_csv("subblocks.csv", ["subblock", "n_images", "sigma0", "converged", "n_rejected"], rows,
                  comment="every sub-block adjusted alone before the rigorous merge (docs/outputs.md); sigma0 as "
                          "a ratio to the a-priori sigmas")
    return s


REGISTRATION_COLUMNS = ["point", "role", "x_m", "y_m", "z_m", "dx_similarity_m", "dy_similarity_m",
                        "dz_similarity_m", "dx_m", "dy_m", "dz_m", "correction_x_m", "correction_y_m",
                        "correction_z_m"]


def _register(ctx: StageContext, conf: AdjustmentConf, norm, block, result) -> dict:
    """Least-squares collocation registration of the adjusted points onto the gcps.csv control points, checked at
    the check points (adjustment.collocation): registration.csv, registered_points.csv and the report."""
    from adjustment.collocation import register_by_collocation

    if conf.options.control_plan.value != "none":
        raise InputError("[adjustment] registration = 'collocation' registers a block adjusted without control: set "
                         "control_plan = 'none' (the control points then register the block instead of entering "
                         "it)", ctx.project.path)
    roles = {r["id"]: r["role"] for r in (norm.gcps or [])}
    at = {p: k for k, p in enumerate(result.point_ids)}
    g = block.ground
    ctrl, chk = [], []
    for k, pi in enumerate(np.asarray(g.point_index, int)):
        pid = block.point_ids[pi]
        if pid in at and np.all(np.isfinite(result.points_m[at[pid]])):
            (ctrl if roles.get(pid) == "control" else chk).append((k, at[pid], pid))
    if len(ctrl) < 4:
        raise InputError(f"[adjustment] registration = 'collocation' needs 4 or more control points of gcps.csv "
                         f"determined in the block; {len(ctrl)} are", ctx.project.inputs.gcps or ctx.project.path)
    gxyz = np.asarray(g.xyz_m, float)
    gsig = np.asarray(g.sigma_xyz_m, float)
    # the block's relative precision at the points: the image sigma at the photo scale (height twice as poor)
    depth = float(np.median(result.centers_m[:, 2]) - np.nanmedian(result.points_m[:, 2]))
    sxy = result.sigma0 * result.sigma_ref_um * 1e-6 * depth / block.camera.focal_mm * 1e3
    block_sigma = np.tile([sxy, sxy, 2 * sxy], (len(ctrl), 1))
    pts = np.array([result.points_m[i] for _, i, _ in ctrl + chk])
    check = np.full((len(pts), 3), np.nan)
    for j, (k, _, _) in enumerate(chk):
        check[len(ctrl) + j] = gxyz[k]
    r = register_by_collocation(pts[:len(ctrl)], gxyz[[k for k, _, _ in ctrl]],
                                np.maximum(gsig[[k for k, _, _ in ctrl]], 1e-4), pts, block_sigma_m=block_sigma,
                                check_xyz_m=check)
    rows = []
    for j, (k, _, pid) in enumerate(ctrl + chk):
        d_sim = r.similarity_only_xyz_m[j] - gxyz[k]
        d_col = r.corrected_xyz_m[j] - gxyz[k]
        rows.append([pid, "control" if j < len(ctrl) else "check", *r.corrected_xyz_m[j], *d_sim, *d_col,
                     *r.signal_xyz_m[j]])
    ctx.write_csv("registration.csv", REGISTRATION_COLUMNS, rows,
                  comment="least-squares collocation registration (docs/outputs.md): registered coordinates (local "
                          "frame, m), registered minus surveyed by the similarity alone and with the collocation, "
                          "and the collocated correction (m)")
    all_pts = np.asarray(result.points_m, float)
    ok = np.all(np.isfinite(all_pts), axis=1)
    reg = register_by_collocation(pts[:len(ctrl)], gxyz[[k for k, _, _ in ctrl]],
                                  np.maximum(gsig[[k for k, _, _ in ctrl]], 1e-4), all_pts[ok],
                                  block_sigma_m=block_sigma, covariance=r.covariance if r.collocated else None)
    out = np.full_like(all_pts, np.nan)
    out[ok] = reg.corrected_xyz_m
    ctx.write_csv("registered_points.csv", ["point", "x_m", "y_m", "z_m"],
                  [[p, *out[i]] for i, p in enumerate(result.point_ids)],
                  comment="every adjusted point registered by the collocation (local frame of import/frame.json, m)")
    report = {k: v for k, v in r.report.items()}
    report.update({"n_control": len(ctrl), "n_check": len(chk), "collocated": bool(r.collocated),
                   "status": r.status, "block_sigma_xy_m": sxy})
    return report
