"""The files of the product stages: dg (comparison.json, models.csv, epipolar/), orthophoto (dsm.tif,
dsm_count.tif, mosaic.tif, seams.tif, mosaic_dg.tif, dense_models.csv, images/) and report (report.html)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

COMPARISON = "comparison.json"
MODELS = "models.csv"
EPIPOLAR = "epipolar"
DSM_STEM = "dsm"  # dsm.tif and dsm_count.tif
MOSAIC = "mosaic.tif"
SEAMS = "seams.tif"
MOSAIC_DG = "mosaic_dg.tif"
DENSE_MODELS = "dense_models.csv"
PER_IMAGE = "images"
REPORT = "report.html"


def write_comparison(ctx, comparison: dict) -> None:
    """comparison.json and models.csv (y-parallax RMS per model and orientation set, um)."""
    ctx.write_json(COMPARISON, comparison)
    rows = [[name, model, v] for name, res in comparison["orientations"].items()
            for model, v in res.get("y_parallax_rms_um_per_model", {}).items()]
    ctx.write_csv(MODELS, ["orientation", "model", "y_parallax_rms_um"], rows)


def read_comparison(stage_dir: Path) -> dict:
    """The dg stage's comparison.json ({} when it wrote none)."""
    p = Path(stage_dir) / COMPARISON
    return json.loads(p.read_text()) if p.is_file() else {}


def read_models(stage_dir: Path):
    """models.csv as a OutputTable (orientation, model, y_parallax_rms_um)."""
    from . import read_output_table

    return read_output_table(Path(stage_dir) / MODELS, text=("orientation", "model"))


def read_dense_models(stage_dir: Path):
    """dense_models.csv as a OutputTable (None without dense matching)."""
    from . import read_output_table

    p = Path(stage_dir) / DENSE_MODELS
    return read_output_table(p, text=("model",)) if p.is_file() else None


def epipolar_folder(ctx) -> Path:
    """The folder of the normalised pairs (<left>__<right>_left.tif, _right.tif and .json)."""
    return ctx.path(EPIPOLAR)


def write_dense_models(ctx, per_model: list[dict]) -> None:
    """dense_models.csv: per stereo model, the matched share, normalised pixel (um) and disparity range (px)."""
    ctx.write_csv(DENSE_MODELS, ["model", "matched_share", "pixel_um", "disparity_range_px"],
                  [[r["model"], r["matched_share"], r["pixel_um"], r["disparity_range_px"]] for r in per_model])


def orthophoto_paths(ctx) -> dict[str, Path]:
    """Where the orthophoto stage's rasters go: the DSM folder and stem, mosaic, seams, DG mosaic."""
    return {"folder": ctx.out_dir, "dsm_stem": DSM_STEM, "mosaic": ctx.path(MOSAIC), "seams": ctx.path(SEAMS),
            "mosaic_dg": ctx.path(MOSAIC_DG)}


def read_previews(stage_dir: Path, max_px: int = 900) -> dict[str, np.ndarray]:
    """Decimated copies of the mosaic (its bands; no-data 0) and of the DSM (heights, NaN where none) of an
    orthophoto stage folder, at most max_px on their longer side (read with rasterio's resampling: bounded
    memory); missing files are left out."""
    import rasterio
    from rasterio.enums import Resampling

    out = {}
    for key, name in (("mosaic", MOSAIC), ("dsm", f"{DSM_STEM}.tif")):
        p = Path(stage_dir) / name
        if not p.is_file():
            continue
        with rasterio.open(p) as ds:
            f = max(1, int(np.ceil(max(ds.width, ds.height) / max_px)))
            shape = (ds.count, max(1, ds.height // f), max(1, ds.width // f))
            a = ds.read(out_shape=shape, resampling=Resampling.average if key == "dsm" else Resampling.nearest,
                        masked=key == "dsm")
        out[key] = np.ma.filled(a.astype(np.float32), np.nan) if key == "dsm" else a
    return out


def per_image_path(ctx, image: str) -> Path:
    """images/<image>.tif."""
    return ctx.path(f"{PER_IMAGE}/{image}.tif")


def write_report(ctx, html_text: str) -> None:
    """report.html."""
    ctx.write_text(REPORT, html_text)


def report_path(stage_dir: Path) -> Path:
    """The report stage's report.html."""
    return Path(stage_dir) / REPORT
