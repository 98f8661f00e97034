"""Every file a stage writes, with its one writer and its one reader.

The stages, the report, the CLI and the exports read upstream data only through this package: a file's
columns, units and conventions are decided here once (and documented in docs/outputs.md). Submodules:

- `imported`: the import stage's normalised tables (frame, camera, POS, control, observations)
- `inner`: the inner orientation stage's transformations and fiducial tables
- `tiepoints`: the matching stage's tie points and COLMAP database
- `adjusted`: the adjustment stage's block, orientations, points, residuals and quality tables
- `products`: the dg, orthophoto and report stages' files
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SUMMARY = "summary.json"  # every stage: the figures its run returned
MANIFEST = "manifest.json"  # every stage: key, components, outputs (written by the runner, last)

# the files of each stage ("name/" is a folder); docs/outputs.md documents every one of them
OUTPUTS: dict[str, tuple[str, ...]] = {
    "import": ("frame.json", "geoid.npz", "camera.json", "pos.csv", "images.csv", "gcps.csv", "geodetic.csv",
               "film_points.csv", "image_points_px.csv", "fiducials_manual.csv"),
    "inner_orientation": ("transforms.json", "images.csv", "fiducials.csv"),
    "matching": ("tie_points.csv", "matches.db"),
    "adjustment": ("block.npz", "orientations.csv", "points.csv", "check_points.csv", "parameters.csv",
                   "residuals.csv", "pos_residuals.csv", "geodetic_residuals.csv", "correlation.json",
                   "rejected.csv", "reliability.csv"),
    "dg": ("comparison.json", "models.csv", "epipolar/"),
    "orthophoto": ("dsm.tif", "dsm_count.tif", "mosaic.tif", "seams.tif", "mosaic_dg.tif", "dense_models.csv",
                   "images/"),
    "report": ("report.html",),
}


@dataclass
class OutputTable:
    """A CSV output read back: its columns in file order, numbers as float arrays (NaN where a cell is empty),
    text as lists of strings. (Unlike pipeline.readers.Table, which checks the user's input tables, NaN and inf
    are values here.)"""

    path: Path
    columns: dict[str, object]

    def __len__(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0

    def __getitem__(self, name: str):
        return self.columns[name]


def read_output_table(path: Path, text: tuple[str, ...] = ()) -> OutputTable:
    """A CSV output of a stage as a OutputTable; the columns named in `text` stay strings, the others are numbers."""
    path = Path(path)
    with open(path, newline="") as f:
        rows = [r for r in csv.reader(f) if not (r and r[0].startswith("#"))]
    header, body = (rows[0], rows[1:]) if rows else ([], [])
    cols: dict[str, object] = {}
    for k, name in enumerate(header):
        values = [r[k] if k < len(r) else "" for r in body]
        if name in text:
            cols[name] = values
        else:
            cols[name] = np.array([float(v) if v != "" else np.nan for v in values], float)
    return OutputTable(path, cols)


def read_summary(stage_dir: Path) -> dict:
    """A stage's summary.json ({} when the stage has none)."""
    p = Path(stage_dir) / SUMMARY
    if not p.is_file():
        return {}
    return json.loads(p.read_text())


def read_manifest(stage_dir: Path) -> dict | None:
    """A stage's manifest.json (None when it is missing or unreadable: the stage did not finish)."""
    p = Path(stage_dir) / MANIFEST
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except (json.JSONDecodeError, OSError):
        return None
