"""The matching stage's files: tie_points.csv (one row per observation of a tie point in an image) and the
optional COLMAP database matches.db."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

TIE_POINTS = "tie_points.csv"
MATCHES_DB = "matches.db"
HEADER = ["point", "image", "x_mm", "y_mm", "col_px", "row_px", "sigma_mm", "lsm_sigma_px", "correlation"]


@dataclass
class TiePoints:
    """Tie-point observations: film mm (the adjustment's input), the original scan's pixel (column, row; the
    mirror flip of the matching undone), the sigma given to the adjustment (mm), the least-squares matching's own
    sigma (scan px) and its final correlation."""

    point: list[str]
    image: list[str]
    xy_film_mm: np.ndarray  # (n, 2)
    colrow_px: np.ndarray  # (n, 2)
    sigma_mm: np.ndarray  # (n,)
    lsm_sigma_px: np.ndarray  # (n,)
    correlation: np.ndarray  # (n,)

    def __len__(self) -> int:
        return len(self.point)

    @classmethod
    def empty(cls) -> "TiePoints":
        z = np.zeros(0)
        return cls([], [], np.zeros((0, 2)), np.zeros((0, 2)), z, z, z)

    def observation_rows(self) -> list[dict]:
        """The rows the adjustment takes (point, image, x_mm, y_mm, sigma_mm)."""
        return [{"point": p, "image": i, "x_mm": float(xy[0]), "y_mm": float(xy[1]), "sigma_mm": float(s)}
                for p, i, xy, s in zip(self.point, self.image, self.xy_film_mm, self.sigma_mm)]


def write_tie_points(ctx, tie: TiePoints) -> None:
    """tie_points.csv, always with the same header (also when there are no tie points)."""
    ctx.write_csv(TIE_POINTS, HEADER,
                  [[p, i, *map(float, xy), *map(float, cr), float(s), float(sp), float(c)]
                   for p, i, xy, cr, s, sp, c in zip(tie.point, tie.image, tie.xy_film_mm, tie.colrow_px,
                                                     tie.sigma_mm, tie.lsm_sigma_px, tie.correlation)])


def read_tie_points(stage_dir: Path) -> TiePoints | None:
    """The matching stage's tie points; None when the folder has no tie_points.csv."""
    from .imported import read_csv

    p = Path(stage_dir) / TIE_POINTS
    if not p.is_file():
        return None
    rows = read_csv(p)
    if not rows:
        return TiePoints.empty()
    f = lambda k: np.array([float(r[k]) if r.get(k, "") != "" else np.nan for r in rows])  # noqa: E731
    return TiePoints(point=[r["point"] for r in rows], image=[r["image"] for r in rows],
                     xy_film_mm=np.stack([f("x_mm"), f("y_mm")], 1), colrow_px=np.stack([f("col_px"), f("row_px")], 1),
                     sigma_mm=f("sigma_mm"), lsm_sigma_px=f("lsm_sigma_px"), correlation=f("correlation"))


def matches_db_path(ctx) -> Path:
    """Where the COLMAP database of the features and matches goes."""
    return ctx.path(MATCHES_DB)


def read_matches_db(stage_dir: Path):
    """The COLMAP database as pycolmap opens it (pycolmap.Database), or None when the stage wrote none."""
    p = Path(stage_dir) / MATCHES_DB
    if not p.is_file():
        return None
    import pycolmap

    return pycolmap.Database.open(str(p))
