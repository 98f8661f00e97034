"""What the packages that read scans (matching, orthophoto) share: the read-window protocol and the one
pixel <-> film mapping of a scan.

A scan enters the maths only as a callable ``read_window(row0, col0, height, width) -> ndarray`` of one band
(uint8, uint16 or float; zero-padded outside the scan), or ``(height, width, bands)`` with 1-4 bands last
(grey, grey + alpha, RGB, RGBA: read as grey). The pipeline opens the files; the maths never do."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .errors import AdjustmentError

ReadWindow = Callable[[int, int, int, int], np.ndarray]


def window_of_array(img: np.ndarray, row0: int, col0: int, height: int, width: int) -> np.ndarray:
    """The (height, width) window at (row0, col0) of an image in memory, zero-padded outside it: the
    read-window protocol over an array."""
    out = np.zeros((height, width) + img.shape[2:], img.dtype)
    r0, c0 = max(row0, 0), max(col0, 0)
    r1, c1 = min(row0 + height, img.shape[0]), min(col0 + width, img.shape[1])
    if r1 > r0 and c1 > c0:
        out[r0 - row0:r1 - row0, c0 - col0:c1 - col0] = img[r0:r1, c0:c1]
    return out


class PixelFilmError(AdjustmentError):
    """A pixel <-> film transformation that cannot be used (wrong shape, singular, not a transformation)."""


class PixelFilm:
    """Scan pixels (col, row) <-> film mm of one scan: the one pixel-film mapping of matching and orthophoto.

    Built from a 2x3 affine or 3x3 projective matrix (pixel (col, row, 1) -> film), an object with
    ``film_from_pixel`` (and ``pixel_from_film``; e.g. adjustment.interior.InteriorOrientation), a pair of
    callables (film_from_pixel, pixel_from_film), or one callable pixel -> film (inverted by Newton
    iterations). ``affine`` and ``affine_inverse`` (2x3) are set when the mapping is affine: a 2x3 matrix, or a
    transformation that is exactly affine at the corners and centre of a scan of ``size_px`` (width, height;
    default 1000 x 1000) -- the fast paths of the rectification use them. Picklable when its transformation is.
    """

    def __init__(self, transform, size_px: tuple[int, int] | None = None):
        self._matrix = self._obj = self._fn = self._inv = None
        self.affine = self.affine_inverse = None
        if isinstance(transform, PixelFilm):
            self.__dict__.update(transform.__dict__)
            return
        pair = isinstance(transform, (list, tuple)) and len(transform) == 2 and all(callable(v) for v in transform)
        if pair:
            self._fn, self._inv = transform
        elif hasattr(transform, "film_from_pixel"):
            self._obj = transform
        elif callable(transform):
            self._fn = transform
        else:
            m = np.asarray(transform, float)
            if m.shape == (2, 3):
                m = np.vstack([m, [0.0, 0.0, 1.0]])
            if m.shape != (3, 3) or not np.isfinite(m).all() or abs(np.linalg.det(m)) < 1e-18:
                raise PixelFilmError(f"the pixel -> film transformation must be a 2x3 or 3x3 invertible matrix, "
                                     f"an object with film_from_pixel, a callable or a pair of callables; got an "
                                     f"array of shape {m.shape}")
            self._matrix = m
            if np.allclose(m[2], [0.0, 0.0, 1.0], rtol=0, atol=0):
                self._set_affine(m[:2])
            return
        self._probe_affine(size_px)

    # ---- construction helpers
    def _set_affine(self, a: np.ndarray) -> None:
        lin = a[:, :2]
        if abs(np.linalg.det(lin)) < 1e-15:
            raise PixelFilmError("the pixel -> film affine is singular; check the inner orientation of the image")
        inv_lin = np.linalg.inv(lin)
        self.affine = np.array(a, float)
        self.affine_inverse = np.column_stack([inv_lin, -inv_lin @ a[:, 2]])

    def _probe_affine(self, size_px) -> None:
        w, h = size_px if size_px is not None else (1000, 1000)
        probe = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1], [0.5 * (w - 1), 0.5 * (h - 1)],
                          [0.25 * w, 0.7 * h]], float)
        xy = self.film_from_pixel(probe)
        a = np.column_stack([probe, np.ones(len(probe))])
        coef, *_ = np.linalg.lstsq(a, xy, rcond=None)
        if np.all(np.isfinite(coef)) and np.abs(a @ coef - xy).max() < 1e-9 and \
                abs(np.linalg.det(coef.T[:, :2])) >= 1e-15:
            self._set_affine(coef.T)

    # ---- the mapping
    def film_from_pixel(self, colrow_px: np.ndarray) -> np.ndarray:
        """Film coordinates (..., 2) mm of scan pixels (..., 2) (col, row)."""
        shape = np.shape(colrow_px)[:-1] + (2,)
        c = np.asarray(colrow_px, float).reshape(-1, 2)
        if self._matrix is not None:
            hm = c @ self._matrix[:, :2].T + self._matrix[:, 2]
            out = hm[:, :2] / hm[:, 2:3]
        elif self._obj is not None:
            out = np.asarray(self._obj.film_from_pixel(c), float)
        else:
            out = np.asarray(self._fn(c), float)
        return out.reshape(shape)

    def jacobian(self, colrow_px: np.ndarray, step_px: float = 0.5) -> np.ndarray:
        """d(x, y)_film_mm / d(col, row)_px, (n, 2, 2), by central differences."""
        c = np.asarray(colrow_px, float).reshape(-1, 2)
        ex, ey = np.array([step_px, 0.0]), np.array([0.0, step_px])
        dx = (self.film_from_pixel(c + ex) - self.film_from_pixel(c - ex)) / (2 * step_px)
        dy = (self.film_from_pixel(c + ey) - self.film_from_pixel(c - ey)) / (2 * step_px)
        return np.stack([dx, dy], axis=-1)

    def pixel_from_film(self, xy_film_mm: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Scan pixels (n, 2) of film coordinates (n, 2) mm: exact for matrices and given inverses, else Newton
        iterations from the affine fitted at three pixels."""
        shape = np.shape(xy_film_mm)[:-1] + (2,)
        xy = np.asarray(xy_film_mm, float).reshape(-1, 2)
        if self._matrix is not None:
            inv = np.linalg.inv(self._matrix)
            hm = xy @ inv[:, :2].T + inv[:, 2]
            return (hm[:, :2] / hm[:, 2:3]).reshape(shape)
        if self._obj is not None and hasattr(self._obj, "pixel_from_film"):
            return np.asarray(self._obj.pixel_from_film(xy), float).reshape(shape)
        if self._inv is not None:
            return np.asarray(self._inv(xy), float).reshape(shape)
        return self._newton(xy, iterations).reshape(shape)

    def _newton(self, xy: np.ndarray, iterations: int) -> np.ndarray:
        base = np.array([[0.0, 0.0], [1000.0, 0.0], [0.0, 1000.0]])
        f = self.film_from_pixel(base)
        a = np.column_stack([f[1] - f[0], f[2] - f[0]]) / 1000.0
        c = (xy - f[0]) @ np.linalg.inv(a).T
        for _ in range(iterations):
            r = xy - self.film_from_pixel(c)
            c = c + np.einsum("nij,nj->ni", np.linalg.inv(self.jacobian(c)), r)
            if np.abs(r).max(initial=0.0) < 1e-10:
                break
        return c

    def pixel_mm(self, colrow_px=(0.0, 0.0)) -> float:
        """Mean pixel size (mm) at a scan position: sqrt |det J|."""
        return float(np.sqrt(abs(np.linalg.det(self.jacobian(np.asarray(colrow_px, float))[0]))))
