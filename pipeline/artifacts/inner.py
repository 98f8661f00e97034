"""The inner orientation stage's files.

transforms.json: {image: the fitted pixel -> film transformation (adjustment.interior.InteriorOrientation as
JSON)} for every scan whose inner orientation was accepted; images.csv: one row per scan; fiducials.csv: one
row per fiducial mark of every scan."""

from __future__ import annotations

import dataclasses
import enum
import json
from pathlib import Path

import numpy as np

from adjustment.interior import InteriorOrientation, Rejection, TransformModel

TRANSFORMS = "transforms.json"
IMAGES = "images.csv"
FIDUCIALS = "fiducials.csv"

IMAGES_HEADER = ["image", "status", "source", "orientation", "rms_um", "scale_x_um_per_px", "scale_y_um_per_px",
                 "shear_deg", "rotation_deg", "mirrored", "rejected"]
FIDUCIALS_HEADER = ["image", "fiducial", "col_px", "row_px", "score", "used", "vx_um", "vy_um"]


def _plain(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, enum.Enum):
        return v.value
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if dataclasses.is_dataclass(v):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def io_to_json(io: InteriorOrientation) -> dict:
    """A JSON-able dict of a fitted inner orientation."""
    return _plain(io)


def io_from_json(d: dict) -> InteriorOrientation:
    """The inner orientation back from `io_to_json`'s dict."""
    arrays = {"params", "params_sigma", "colrow_px", "xy_film_mm", "used", "residuals_um", "redundancy_numbers", "w"}
    kw = {}
    for f in dataclasses.fields(InteriorOrientation):
        v = d[f.name]
        if f.name in arrays:
            v = np.array(v, dtype=bool if f.name == "used" else float)
        elif f.name == "model":
            v = TransformModel(v)
        elif f.name in ("fiducial_ids", "notes"):
            v = tuple(v)
        elif f.name == "rejections":
            v = tuple(Rejection(**r) for r in v)
        kw[f.name] = v
    return InteriorOrientation(**kw)


def write_transforms(ctx, transforms: dict[str, InteriorOrientation]) -> None:
    """transforms.json of the accepted scans."""
    ctx.write_json(TRANSFORMS, {im: io_to_json(io) for im, io in transforms.items()})


def read_transforms(stage_dir: Path) -> dict[str, InteriorOrientation]:
    """{image: inner orientation} of every scan the stage accepted."""
    raw = json.loads((Path(stage_dir) / TRANSFORMS).read_text())
    return {im: io_from_json(t) for im, t in raw.items()}


def write_tables(ctx, image_rows: list[list], fiducial_rows: list[list]) -> None:
    """images.csv and fiducials.csv (columns IMAGES_HEADER and FIDUCIALS_HEADER)."""
    ctx.write_csv(IMAGES, IMAGES_HEADER, image_rows)
    ctx.write_csv(FIDUCIALS, FIDUCIALS_HEADER, fiducial_rows)


def read_fiducials(stage_dir: Path):
    """fiducials.csv as a OutputTable (image, fiducial, col_px, row_px, score, used, vx_um, vy_um)."""
    from . import read_output_table

    return read_output_table(Path(stage_dir) / FIDUCIALS, text=("image", "fiducial"))


def read_images(stage_dir: Path) -> list[dict]:
    """images.csv as dicts (strings), [] when the stage wrote none."""
    from .imported import read_csv

    p = Path(stage_dir) / IMAGES
    return read_csv(p) if p.is_file() else []
