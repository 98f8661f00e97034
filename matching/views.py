"""Scans as the matching sees them: the film the right way round, whichever side the scanner saw.

SIFT is not mirror-invariant, so a frame scanned emulsion-down (its inner orientation is mirrored) is matched
through a view flipped left-right. `ScanView` is the one place that knows the flip: the view's window reader,
its pixel <-> film transformation, and the way back from view pixels to the pixels of the original scan."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ScanView:
    """A scan of `width` pixels seen flipped left-right when `flip` (a mirrored inner orientation)."""

    width: int
    flip: bool

    @classmethod
    def of(cls, io, width: int) -> "ScanView":
        """The view of a scan of this width whose inner orientation is `io` (flipped when io.mirrored)."""
        return cls(int(width), bool(getattr(io, "mirrored", False)))

    def scan_from_view(self, colrow_px) -> np.ndarray:
        """Pixels (n, 2) (col, row) of the original scan from pixels of the view (the flip is its own inverse)."""
        c = np.array(colrow_px, float).reshape(-1, 2)
        if self.flip:
            c[:, 0] = self.width - 1 - c[:, 0]
        return c

    view_from_scan = scan_from_view

    def transform(self, io) -> "ViewTransform":
        """The view's pixel <-> film transformation from the scan's inner orientation."""
        return ViewTransform(io, self)

    def reader(self, read_window, shape_px: tuple[int, int]) -> "ViewReader":
        """A window reader of the view from the scan's window reader (shape (rows, cols))."""
        return ViewReader(read_window, self, tuple(shape_px))


@dataclass(frozen=True)
class ViewTransform:
    """Pixel <-> film of a view: the scan's inner orientation composed with the flip."""

    io: object  # film_from_pixel / pixel_from_film of the original scan (adjustment.interior.InteriorOrientation)
    view: ScanView

    def film_from_pixel(self, colrow_px):
        return self.io.film_from_pixel(self.view.scan_from_view(colrow_px))

    def pixel_from_film(self, xy_film_mm):
        return self.view.view_from_scan(self.io.pixel_from_film(np.asarray(xy_film_mm, float).reshape(-1, 2)))


@dataclass(frozen=True)
class ViewReader:
    """`reader(row0, col0, height, width)` of the view, from the scan's reader; `shape` is (rows, cols)."""

    read_window: object
    view: ScanView
    shape: tuple[int, int]

    def __call__(self, row0: int, col0: int, height: int, width: int) -> np.ndarray:
        if not self.view.flip:
            return self.read_window(row0, col0, height, width)
        return self.read_window(row0, self.shape[1] - col0 - width, height, width)[:, ::-1]
