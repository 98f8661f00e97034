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
    try:
        result = adjust_with_quality(block, options_from_conf(conf, cal))
    except MathAdjustmentError as e:
        raise StageError(f"adjustment failed: {e}") from None
    write_adjustment(ctx, result, norm, block)
    summary = result.summary()
    summary.pop("timing_s", None)  # timings live in the manifest: outputs stay reproducible
    summary["observations"] = obs_report
    summary["frame"] = norm.frame
    summary["angle_convention"] = str(result.convention.value)
    return summary


def _validate(project: Project, conf: AdjustmentConf) -> None:
    """Before anything is written: the calibration file of pos_mode = "calibrated" exists and reads."""
    path = _calibration_path(project, conf)
    if path is not None:
        read_pos_calibration(path, None)


STAGE = Stage(name="adjustment", config=AdjustmentConf, upstream=("import", "inner_orientation", "matching"), run=run,
              inputs=_inputs, version="4", validate=_validate,
              description="POS-supported self-calibrating bundle block adjustment with quality control")
