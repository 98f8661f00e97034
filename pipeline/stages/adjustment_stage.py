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
from pathlib import Path

import numpy as np

from adjustment.bundle import LINK_STATUS, AdjustmentResult
from adjustment.errors import AdjustmentError as MathAdjustmentError
from adjustment.options import AdjustmentOptions, PosMode
from adjustment.posmodel import PosCalibration
from adjustment.quality import adjust_with_quality

from ..config import option
from ..errors import AdjustmentError, InputError
from ..localframe import projected_from_local
from ..normalized import block_from_film_points, load_geoid, load_normalized
from ..project import Project
from ..readers import read_pos_calibration
from ..runner import Stage, StageContext
from .observations import image_observations


@dataclass(frozen=True, kw_only=True)
class AdjustmentConf(AdjustmentOptions):
    """The adjustment's options (adjustment/options.py, every field commented there) plus the stage's own."""

    observations: str = option("auto", "image observations: auto (the film-mm file, the matched tie points, and "
                                       "scan-pixel measurements through the inner orientation where the film "
                                       "file has none), film (the film file only), or scans (matched tie "
                                       "points and scan-pixel measurements only)")
    calibration: str = option("", "for pos_mode = 'calibrated': a TOML file with the known lever arm, "
                                  "boresight, shifts and drifts (relative to the project file)")

    def __post_init__(self):
        # the known calibration comes from the `calibration` file when the stage runs, not from the table
        if str(getattr(self.pos_mode, "value", self.pos_mode)) == "calibrated" and self.pos_calibration is None:
            object.__setattr__(self, "pos_calibration", PosCalibration())
            super().__post_init__()
            object.__setattr__(self, "pos_calibration", None)
        else:
            super().__post_init__()

    def validate(self) -> None:
        if self.observations not in ("auto", "film", "scans"):
            raise ValueError(f"observations must be auto, film or scans, got {self.observations!r}")
        if self.pos_mode == PosMode.CALIBRATED and not self.calibration:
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


def options_from_conf(conf: AdjustmentConf, calibration=None) -> AdjustmentOptions:
    """The pure-maths options from the stage config (the stage-only fields dropped)."""
    values = {f.name: getattr(conf, f.name) for f in dataclasses.fields(AdjustmentOptions)}
    if calibration is not None:
        values["pos_calibration"] = calibration
    return AdjustmentOptions(**values)


def load_block(project: Project, upstream: dict[str, Path], conf: AdjustmentConf):
    """The normalised inputs, the adjustment's Block and a report of the observations used."""
    norm = load_normalized(upstream["import"])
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
    cal = load_calibration(ctx.project, conf, block) if conf.pos_mode == PosMode.CALIBRATED else None
    try:
        result = adjust_with_quality(block, options_from_conf(conf, cal))
    except MathAdjustmentError as e:
        raise AdjustmentError(f"adjustment failed: {e}") from None
    write_result(ctx, result, norm, block)
    summary = result.summary()
    summary.pop("timing_s", None)  # timings live in the manifest: outputs stay reproducible
    summary["observations"] = obs_report
    summary["frame"] = norm.frame
    return summary


def write_result(ctx: StageContext, r: AdjustmentResult, norm, block) -> None:
    """Orientations, points, check points, residuals and parameters as CSV (local frame and project CRS)."""
    geoid = load_geoid(norm)
    heights = norm.frame.get("gcp_heights", "orthometric")
    crs_c = projected_from_local(norm.frame, r.centers_m, geoid, heights)
    deg = np.degrees
    ctx.write_csv("orientations.csv",
                  ["image", "x_m", "y_m", "z_m", "phi_deg", "omega_deg", "kappa_deg", "sigma_x_m", "sigma_y_m",
                   "sigma_z_m", "sigma_phi_deg", "sigma_omega_deg", "sigma_kappa_deg", "crs_x", "crs_y", "crs_z"],
                  [[im, *map(float, r.centers_m[i]), *map(float, deg(r.angles_rad[i])),
                    *map(float, r.sigma_centers_m[i]), *map(float, deg(r.sigma_angles_rad[i])),
                    *map(float, crs_c[i])] for i, im in enumerate(r.image_ids)])
    crs_p = projected_from_local(norm.frame, np.nan_to_num(r.points_m), geoid, heights)
    ctx.write_csv("points.csv", ["point", "status", "x_m", "y_m", "z_m", "sigma_x_m", "sigma_y_m", "sigma_z_m",
                                 "crs_x", "crs_y", "crs_z"],
                  [[p, str(r.point_status[i]), *map(float, r.points_m[i]), *map(float, r.sigma_points_m[i]),
                    *(map(float, crs_p[i]) if np.all(np.isfinite(r.points_m[i])) else ["", "", ""])]
                   for i, p in enumerate(r.point_ids)])
    ctx.write_csv("check_points.csv", ["point", "dx_m", "dy_m", "dz_m", "sigma_x_m", "sigma_y_m", "sigma_z_m"],
                  [[p, *map(float, r.check_delta_m[i]), *map(float, r.check_sigma_m[i])]
                   for i, p in enumerate(r.check_ids)])
    ctx.write_csv("parameters.csv", ["parameter", "value", "sigma", "status"],
                  [[n, float(v), float(s), st] for n, v, s, st in zip(r.global_names, r.global_values,
                                                                       r.global_sigmas, r.global_status)
                   if st != LINK_STATUS])  # (the copies of the geodetic points are in points.csv)
    o = block.observations
    ctx.write_csv("residuals.csv", ["point", "image", "vx_um", "vy_um", "sigma_um"],
                  [[block.point_ids[o.point_index[k]], block.image_ids[o.image_index[k]],
                    *map(float, r.v_image_mm[k] * 1e3), float(o.sigma_mm[k] * 1e3)] for k in range(len(o))])
    if block.pos is not None:
        ctx.write_csv("pos_residuals.csv", ["image", "vx_m", "vy_m", "vz_m", "vphi_deg", "vomega_deg", "vkappa_deg"],
                      [[block.image_ids[block.pos.image_index[k]], *map(float, r.v_gnss_m[k]),
                        *map(float, np.degrees(r.v_imu_rad[k]))] for k in range(len(block.pos.image_index))])
    geo = block.geodetic
    if geo is not None and len(geo):
        ctx.write_csv("geodetic_residuals.csv", ["kind", "from", "to", "value_m", "sigma_m", "v_m", "status"],
                      [[str(geo.kind[k]), block.point_ids[geo.point_a[k]], block.point_ids[geo.point_b[k]],
                        float(geo.value_m[k]), float(geo.sigma_m[k]), float(r.v_geodetic_m[k]),
                        r.geodetic_status[k]] for k in range(len(geo))])
    ctx.write_json("correlation.json", {"parameters": list(r.global_free_names),
                                        "correlation": np.round(r.global_correlation, 6).tolist()})
    if r.quality is not None:
        write_quality(ctx, r.quality)


def write_quality(ctx: StageContext, q) -> None:
    """rejected.csv (every rejected or dropped observation with residual, w-value and reason) and
    reliability.csv (one row per observation coordinate: status, residual, redundancy, w, MDB, external
    reliability). Units per row: um (image points), m (GNSS, GCP), deg (IMU), the parameter's (priors)."""
    ctx.write_csv("rejected.csv", ["group", "observation", "point", "image", "component", "reason", "round",
                                   "w_at_rejection", "v_at_rejection", "w_final", "v_final", "sigma", "unit"],
                  [[d["group"], d["observation"], d["point"], d["image"], d["component"], d["reason"],
                    "" if d["round"] is None else d["round"], *(_num(d[k]) for k in (
                        "w_at_rejection", "v_at_rejection", "w_final", "v_final", "sigma")), d["unit"]]
                   for d in q.rejected])
    rows = []
    for g in q.groups.values():
        for i in range(len(g)):
            if g.status[i] == "not used" and g.name == "prior":
                continue
            for c, comp in enumerate(g.components):
                rows.append([g.name, g.labels[i], g.point[i], g.image[i], comp, g.status[i], float(g.v[i, c]),
                             float(g.sigma[i, c]), float(g.redundancy[i, c]), float(g.w[i, c]), float(g.mdb[i, c]),
                             float(g.ext_point_m[i, c]), float(g.ext_factor[i, c]), g.vce_group[i], g.unit])
    ctx.write_csv("reliability.csv", ["group", "observation", "point", "image", "component", "status", "v", "sigma",
                                      "redundancy", "w", "mdb", "ext_point_m", "ext_factor", "vce_group", "unit"],
                  rows)


def _num(v):
    return "" if v is None else float(v)


STAGE = Stage(name="adjustment", config=AdjustmentConf, upstream=("import", "inner_orientation", "matching"), run=run, inputs=_inputs,
              version="4", description="POS-supported self-calibrating bundle block adjustment with quality control")
