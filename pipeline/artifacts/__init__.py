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

import json
from pathlib import Path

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
