"""Which image observations the adjustment uses: the film-mm file, scan-pixel measurements converted to film
mm through each image's inner orientation, and (once it exists) the tie points of the matching stage."""

from __future__ import annotations

import numpy as np

from ..artifacts import inner
from ..artifacts.tiepoints import read_tie_points


def image_observations(upstream: dict, norm, mode: str) -> tuple[list[dict], dict]:
    """Extra observation rows (point, image, x_mm, y_mm, sigma_mm) beyond the film file, and a report.

    `upstream` maps the adjustment's upstream stage names to their folders."""
    film_pairs = {(r["point"], r["image"]) for r in (norm.film_points or [])} if mode != "scans" else set()
    report = {"mode": mode, "film_file": len(norm.film_points or []) if mode != "scans" else 0,
              "scan_pixel_measurements": 0, "scan_pixel_skipped_in_film_file": 0, "scan_pixel_unused": 0}
    rows: list[dict] = []
    report["matched_tie_points"] = 0
    tie = read_tie_points(upstream["matching"]) if mode != "film" and "matching" in upstream else None
    if tie is not None:
        rows += tie.observation_rows()
        report["matched_tie_points"] = len(tie)
    px = norm.image_points_px or []
    if mode == "film" or not px:
        report["scan_pixel_unused"] = len(px) if mode == "film" else 0
        return rows, report
    if "inner_orientation" not in upstream:
        report["scan_pixel_unused"] = len(px)
        report["note"] = "scan-pixel measurements need the inner_orientation stage"
        return rows, report
    transforms = inner.read_transforms(upstream["inner_orientation"])
    for r in px:
        key = (r["point"], r["image"])
        if key in film_pairs:
            report["scan_pixel_skipped_in_film_file"] += 1
            continue
        io = transforms.get(r["image"])
        if io is None:
            report["scan_pixel_unused"] += 1
            continue
        colrow = np.array([float(r["col_px"]), float(r["row_px"])])
        xy = io.film_from_pixel(colrow)
        scale = np.mean(io.scale_um_per_px) * 1e-3  # mm per px
        rows.append({"point": r["point"], "image": r["image"], "x_mm": float(xy[0]), "y_mm": float(xy[1]),
                     "sigma_mm": float(r["sigma_px"]) * scale})
        report["scan_pixel_measurements"] += 1
    return rows, report
