"""Raster file I/O of the products (rasterio): windowed reading of scans and DEMs, and tiled, compressed
GeoTIFF writing in the Cloud-Optimized layout (overviews, nodata, the project CRS), one window at a time.

Arrays in memory follow OpenCV's layout, (rows, cols[, bands]); rasterio's band-first layout stays in here.
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path
from typing import Iterable

import numpy as np
import rasterio
import rasterio.shutil
from rasterio.enums import Resampling
from rasterio.windows import Window

from orthophoto.grid import Grid, GridError, Surface

from .errors import InputError


class RasterError(InputError):
    """A raster that cannot be read or written as asked."""


class RasterWindowReader:
    """``read_window(row0, col0, height, width)`` over a raster file: (h, w) or (h, w, bands) pixels.

    The file is opened on first use, once per thread (rasterio datasets are not thread-safe), and
    re-opened after pickling (for process executors).
    """

    def __init__(self, path: str | Path, bands: list[int] | None = None):
        self.path = Path(path)
        try:
            with rasterio.open(self.path) as ds:
                self.width, self.height, self.count = ds.width, ds.height, ds.count
                self.dtype = np.dtype(ds.dtypes[0])
        except rasterio.errors.RasterioIOError as e:
            raise RasterError(f"cannot open the raster ({e}); check the path and that it is a GeoTIFF/TIFF",
                              self.path) from None
        self.bands = list(bands) if bands is not None else list(range(1, self.count + 1))
        if any(b < 1 or b > self.count for b in self.bands):
            raise RasterError(f"bands {self.bands} outside 1..{self.count}", self.path)
        self._local = threading.local()

    @property
    def size_px(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height

    def __getstate__(self):
        d = dict(self.__dict__)
        del d["_local"]
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        self._local = threading.local()

    def __call__(self, row0: int, col0: int, height: int, width: int) -> np.ndarray:
        ds = getattr(self._local, "ds", None)
        if ds is None:
            ds = self._local.ds = rasterio.open(self.path)
        if row0 < 0 or col0 < 0 or row0 + height > self.height or col0 + width > self.width:
            raise RasterError(f"window rows {row0}..{row0 + height}, cols {col0}..{col0 + width} outside the "
                              f"{self.width} x {self.height} scan", self.path)
        a = ds.read(self.bands, window=Window(col0, row0, width, height))
        return a[0] if a.shape[0] == 1 else np.ascontiguousarray(np.moveaxis(a, 0, -1))

    def close(self) -> None:
        """Close this thread's handle (it re-opens on the next read)."""
        ds = getattr(self._local, "ds", None)
        if ds is not None:
            ds.close()
            self._local.ds = None


def read_surface(path: str | Path, bounds_m: tuple[float, float, float, float] | None = None, band: int = 1,
                 margin_cells: int = 2) -> tuple[Surface, object]:
    """The part of a DEM/DSM raster covering bounds (xmin, ymin, xmax, ymax; all if None) and its CRS."""
    path = Path(path)
    with rasterio.open(path) as ds:
        try:
            full = Grid.from_transform(ds.transform, ds.width, ds.height)
        except GridError as e:
            raise RasterError(str(e), path) from None
        if bounds_m is None:
            r0, c0, r1, c1 = 0, 0, ds.height, ds.width
        else:
            c_lo, r_hi = full.colrow_of_xy(bounds_m[0], bounds_m[1])
            c_hi, r_lo = full.colrow_of_xy(bounds_m[2], bounds_m[3])
            c0 = max(int(np.floor(c_lo)) - margin_cells, 0)
            r0 = max(int(np.floor(r_lo)) - margin_cells, 0)
            c1 = min(int(np.ceil(c_hi)) + margin_cells + 1, ds.width)
            r1 = min(int(np.ceil(r_hi)) + margin_cells + 1, ds.height)
            if c1 <= c0 or r1 <= r0:
                raise RasterError(f"the DEM does not cover the area {bounds_m}; give a DEM of the block", path)
        a = ds.read(band, window=Window(c0, r0, c1 - c0, r1 - r0), masked=True)
        h = a.filled(np.nan).astype(np.float32) if np.ma.is_masked(a) else np.asarray(a.data, np.float32)
        if ds.nodata is not None and not np.isnan(ds.nodata):
            h[h == np.float32(ds.nodata)] = np.nan
        return Surface(h, full.window(r0, c0, r1 - r0, c1 - c0)), ds.crs


def _profile(grid: Grid, crs, count: int, dtype, nodata, block: int, compress: str) -> dict:
    p = dict(driver="GTiff", width=grid.width, height=grid.height, count=count, dtype=np.dtype(dtype).name,
             crs=crs, transform=rasterio.Affine(*grid.transform), tiled=True, blockxsize=block,
             blockysize=block, compress=compress, interleave="pixel", BIGTIFF="IF_SAFER")
    if nodata is not None:
        p["nodata"] = nodata
    if compress in ("deflate", "lzw", "zstd"):
        p["predictor"] = 3 if np.dtype(dtype).kind == "f" else 2
    return p


def write_geotiff(path: str | Path, grid: Grid, crs, tiles: Iterable, count: int, dtype, nodata=None,
                  cog: bool = True, compress: str = "deflate", block: int = 512, overviews: bool = True,
                  overview_resampling: str = "average", tags: dict | None = None) -> Path:
    """Write ((row0, col0, h, w), array[, valid]) tiles into a tiled, compressed GeoTIFF; COG layout if cog.

    Cells outside every tile are nodata. Where a ``valid`` mask is given, valid pixels that equal nodata are
    nudged by one (uint8 0 -> 1) so that nodata means "no image". Written to a temporary file and renamed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if block % 16:
        raise RasterError(f"block size {block} must be a multiple of 16", path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.tif")
    final_tmp = path.with_name(f".{path.name}.{os.getpid()}.cog.tif")
    dt = np.dtype(dtype)
    try:
        with rasterio.Env(GDAL_NUM_THREADS="2"):
            prof = _profile(grid, crs, count, dt, nodata, block, compress)
            if cog:  # a fast intermediate: the COG copy compresses once
                prof.update(compress="zstd", zstd_level=1, predictor=1)
            # blocks that no tile touches stay unallocated and read as nodata
            with rasterio.open(tmp, "w", sparse_ok=True, **prof) as ds:
                for item in tiles:
                    (r0, c0, h, w), arr = item[0], np.asarray(item[1])
                    valid = item[2] if len(item) > 2 else None
                    a = arr.reshape(h, w, -1) if arr.ndim == 3 else arr.reshape(h, w, 1)
                    if a.shape[2] != count:
                        raise RasterError(f"tile has {a.shape[2]} bands, the raster {count}", path)
                    a = a.astype(dt, copy=False)
                    if valid is not None and nodata is not None and not np.isnan(nodata):
                        clash = valid[..., None] & (a == nodata)
                        if clash.any():
                            a = a.copy()
                            top = np.iinfo(dt).max if dt.kind in "ui" else np.inf
                            bump = nodata + 1 if nodata < top else nodata - 1
                            a[clash] = bump
                    ds.write(np.moveaxis(a, -1, 0), window=Window(c0, r0, w, h))
                if tags:
                    ds.update_tags(**{k: str(v) for k, v in tags.items()})
                if overviews and not cog:
                    ds.build_overviews(_overview_factors(grid, block), Resampling[overview_resampling])
            if cog:
                rasterio.shutil.copy(tmp, final_tmp, driver="COG", compress=compress.upper(), BLOCKSIZE=block,
                                     OVERVIEWS="AUTO" if overviews else "NONE",
                                     OVERVIEW_RESAMPLING=overview_resampling.upper(), BIGTIFF="IF_SAFER",
                                     NUM_THREADS="2")
                os.replace(final_tmp, path)
                tmp.unlink()
            else:
                os.replace(tmp, path)
    finally:
        for t in (tmp, final_tmp):
            if t.exists():
                t.unlink()
    return path


def _overview_factors(grid: Grid, block: int) -> list[int]:
    f, out = 2, []
    while max(grid.width, grid.height) / f >= block / 2:
        out.append(f)
        f *= 2
    return out or [2]


def write_image(path: str | Path, array: np.ndarray, compress: str = "deflate", block: int = 256) -> Path:
    """Write a plain (not georeferenced) image (h, w[, bands]) as a tiled TIFF, e.g. a normalised image."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    a = np.asarray(array)
    a3 = a[..., None] if a.ndim == 2 else a
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    prof = dict(driver="GTiff", width=a3.shape[1], height=a3.shape[0], count=a3.shape[2], dtype=a3.dtype.name,
                tiled=True, blockxsize=block, blockysize=block, compress=compress)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
        with rasterio.open(tmp, "w", **prof) as ds:
            ds.write(np.moveaxis(a3, -1, 0))
    os.replace(tmp, path)
    return path


def write_epipolar_pair(folder: str | Path, name: str, left: np.ndarray, right: np.ndarray, geometry: dict
                        ) -> dict[str, Path]:
    """Write a normalised stereo pair as <name>_left.tif, <name>_right.tif and <name>.json (model geometry)."""
    folder = Path(folder)
    lp = write_image(folder / f"{name}_left.tif", left)
    rp = write_image(folder / f"{name}_right.tif", right)
    g = dict(geometry)
    g.update(left_image=lp.name, right_image=rp.name)
    jp = folder / f"{name}.json"
    tmp = jp.with_name(f".{jp.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(g, indent=1))
    os.replace(tmp, jp)
    return {"left": lp, "right": rp, "json": jp}


def write_orthophotos(jobs: list[tuple], crs, workers: int = 2, interp: str = "cubic", frame=None,
                      nodata: int = 0, window_cells: int = 512, cog: bool = True) -> list[Path]:
    """Orthorectify and write several images at once: jobs of (OrientedImage, Grid, Surface, path).

    Up to ``workers`` images are processed concurrently (threads; each rectifies and writes its own file),
    so that the compression of one file overlaps the rectification of another. Memory: ``workers`` windows
    and their scan windows, plus GDAL's write buffers.
    """
    from concurrent.futures import ThreadPoolExecutor

    from orthophoto.rectify import IDENTITY, rectify_image

    frame = IDENTITY if frame is None else frame

    def one(job):
        image, grid, surface, path = job
        probe = np.asarray(image.read_window(0, 0, 1, 1))
        bands = 1 if probe.ndim == 2 else probe.shape[2]
        tiles = rectify_image(image, grid, surface, interp=interp, frame=frame, window_cells=window_cells,
                              nodata=nodata)
        return write_geotiff(path, grid, crs, tiles, count=bands, dtype=probe.dtype, nodata=nodata, cog=cog,
                             block=window_cells)

    if workers <= 1:
        return [one(j) for j in jobs]
    with ThreadPoolExecutor(max_workers=workers) as ex:
        return list(ex.map(one, jobs))
