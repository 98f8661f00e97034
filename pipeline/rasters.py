"""Raster file I/O of the products (rasterio): windowed reading of scans and DEMs, and tiled, compressed
GeoTIFF writing in the Cloud-Optimized layout (overviews, nodata, the project CRS), one window at a time.

Arrays in memory follow OpenCV's layout, (rows, cols[, bands]); rasterio's band-first layout stays in here.
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
from pathlib import Path
from typing import Iterable

import cv2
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


def _horizontal(crs):
    """The horizontal part of a (possibly compound) CRS, as pyproj."""
    import pyproj

    c = pyproj.CRS.from_user_input(crs.to_wkt() if hasattr(crs, "to_wkt") else crs)
    return c.sub_crs_list[0] if c.is_compound else c


def read_surface(path: str | Path, bounds_m: tuple[float, float, float, float] | None = None, band: int = 1,
                 margin_cells: int = 2, crs=None, cell_m: float | None = None) -> tuple[Surface, object]:
    """The part of a DEM/DSM raster covering bounds (xmin, ymin, xmax, ymax; all if None) and its CRS.

    With ``crs`` (the project CRS) and a DEM in another horizontal CRS, the area is warped (bilinear) onto a
    north-up grid of ``cell_m`` (default: the DEM's cell at the area) in ``crs``; heights are not changed.
    """
    path = Path(path)
    try:
        ds = rasterio.open(path)
    except rasterio.errors.RasterioIOError as e:
        raise RasterError(f"cannot open the DEM ({e}); check [orthophoto] dem in the project file", path) from None
    with ds:
        if ds.crs is None:
            raise RasterError("the DEM has no CRS; give a georeferenced GeoTIFF", path)
        if crs is not None and not _horizontal(ds.crs).equals(_horizontal(crs)):
            return _warped_surface(ds, path, bounds_m, band, crs, cell_m), crs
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


def surface_height_range(path: str | Path, band: int = 1) -> tuple[float, float]:
    """The lowest and highest height of a DEM (m), read block by block (bounded memory, however large the DEM;
    nothing is written beside it)."""
    path = Path(path)
    try:
        ds = rasterio.open(path)
    except rasterio.errors.RasterioIOError as e:
        raise RasterError(f"cannot open the DEM ({e}); check [orthophoto] dem in the project file", path) from None
    lo, hi = np.inf, -np.inf
    with ds:
        for _, window in ds.block_windows(band):
            a = ds.read(band, window=window, masked=True)
            h = a.compressed().astype(np.float64)
            if ds.nodata is not None and not np.isnan(ds.nodata):
                h = h[h != ds.nodata]
            h = h[np.isfinite(h)]
            if h.size:
                lo, hi = min(lo, float(h.min())), max(hi, float(h.max()))
    if not lo <= hi:
        raise RasterError("the DEM holds no height", path)
    return lo, hi


def _warped_surface(ds, path: Path, bounds_m, band: int, crs, cell_m) -> Surface:
    """The DEM warped onto a grid in another CRS over bounds (required)."""
    from rasterio.warp import reproject, transform_bounds

    if bounds_m is None:
        raise RasterError(f"the DEM is in {ds.crs} and the project in {crs}: give the area (bounds) to warp",
                          path)
    if cell_m is None:  # the DEM's cell, measured in the target CRS at the area
        src_b = transform_bounds(crs, ds.crs, *bounds_m)
        cx, cy = 0.5 * (src_b[0] + src_b[2]), 0.5 * (src_b[1] + src_b[3])
        from rasterio.warp import transform

        xs, ys = transform(ds.crs, crs, [cx, cx + ds.res[0]], [cy, cy])
        cell_m = float(np.hypot(xs[1] - xs[0], ys[1] - ys[0]))
    margin = 2 * cell_m
    grid = Grid.covering((bounds_m[0] - margin, bounds_m[1] - margin, bounds_m[2] + margin, bounds_m[3] + margin),
                         cell_m)
    out = np.full((grid.height, grid.width), np.nan, np.float32)
    reproject(rasterio.band(ds, band), out, dst_transform=rasterio.Affine(*grid.transform), dst_crs=crs,
              dst_nodata=np.nan, resampling=Resampling.bilinear)
    if not np.isfinite(out).any():
        raise RasterError(f"the DEM does not cover the area {bounds_m} of {crs}; give a DEM of the block", path)
    return Surface(out, grid)


def _profile(grid: Grid, crs, count: int, dtype, nodata, block: int, compress: str) -> dict:
    p = dict(driver="GTiff", width=grid.width, height=grid.height, count=count, dtype=np.dtype(dtype).name,
             crs=crs, transform=rasterio.Affine(*grid.transform), tiled=True, blockxsize=block,
             blockysize=block, compress=compress, interleave="pixel", BIGTIFF="IF_SAFER")
    if nodata is not None:
        p["nodata"] = nodata
    if compress in ("deflate", "lzw", "zstd"):
        p["predictor"] = 3 if np.dtype(dtype).kind == "f" else 2
    return p


def _overview_factors(grid: Grid, block: int) -> list[int]:
    """Decimation factors 2, 4, ... of the overviews, down to one smaller than a block (GDAL COG's AUTO)."""
    f, out = 2, []
    while max(grid.width, grid.height) / (f // 2) > block:
        out.append(f)
        f *= 2
    return out


class _Overviews:
    """Nodata-aware 2x2 averaging of written tiles into every overview level: one temporary GeoTIFF per
    level, or (in_memory) one array per level, seen by GDAL as a MEM dataset (``sources``)."""

    def __init__(self, path: Path, grid: Grid, factors: list[int], count: int, dtype, nodata, crs, block: int,
                 in_memory: bool = False):
        self.factors, self.dtype, self.nodata, self.files, self.ds = factors, np.dtype(dtype), nodata, [], []
        self.arrays: list[np.ndarray] = []
        self.streamed = [f for f in factors if f <= block]  # coarser levels: from the coarsest streamed one
        for f in factors:
            g = Grid(grid.x0_m, grid.y0_m, grid.cell_m * f, -(-grid.width // f), -(-grid.height // f))
            if in_memory:
                self.arrays.append(_canvas(g, count, self.dtype, nodata))
                continue
            p = path.with_name(f"{path.name}.ovr{f}.tif")
            prof = _profile(g, crs, count, dtype, nodata, 256, "none")
            prof.pop("compress")
            self.files.append((p, g))
            self.ds.append(rasterio.open(p, "w+", sparse_ok=True, **prof))

    @property
    def sources(self) -> list[str]:
        """The GDAL dataset names of the levels, finest first (for the VRT of the COG copy)."""
        return [_mem_name(a) for a in self.arrays] if self.arrays else [str(p) for p, _ in self.files]

    def _write(self, k: int, r0: int, c0: int, out: np.ndarray) -> None:
        """Put (h, w, bands) pixels at (r0, c0) of level k."""
        if self.arrays:
            self.arrays[k][r0:r0 + out.shape[0], c0:c0 + out.shape[1]] = out
        else:
            self.ds[k].write(np.moveaxis(out, -1, 0), window=Window(c0, r0, out.shape[1], out.shape[0]))

    def _read(self, k: int) -> np.ndarray:
        """The whole of level k, (h, w, bands)."""
        return self.arrays[k] if self.arrays else np.moveaxis(self.ds[k].read(), 0, -1)

    def finish(self) -> None:
        """Levels coarser than a tile, each from the level before it (small rasters, read whole)."""
        for k in range(len(self.streamed), len(self.factors)):
            a = self._read(k - 1)
            valid = np.any(a != self.nodata, axis=2) if self.nodata is not None else np.ones(a.shape[:2], bool)
            self._reduce(k, 0, 0, a.astype(np.float32) * valid[..., None], valid.astype(np.float32))

    def _reduce(self, k: int, r0: int, c0: int, v: np.ndarray, wgt: np.ndarray | None):
        """Write the 2x2 mean of v (weighted by wgt; None: all valid, v in the raster's type) at (r0, c0) of
        level k; return the level's (v, wgt) for the next level."""
        h, w = v.shape[:2]
        if h % 2 or w % 2:
            if wgt is None:
                v, wgt = v.astype(np.float32), np.ones((h, w), np.float32)
            v = np.pad(v, ((0, h % 2), (0, w % 2), (0, 0)))
            wgt = np.pad(wgt, ((0, h % 2), (0, w % 2)))
            h, w = wgt.shape
        size = (w // 2, h // 2)
        if wgt is None:  # every pixel valid: OpenCV's exact 2x2 area mean in the raster's type
            out = cv2.resize(v, size, interpolation=cv2.INTER_AREA).reshape(h // 2, w // 2, -1)
            self._write(k, r0, c0, out)
            return out, None
        v = cv2.resize(v, size, interpolation=cv2.INTER_AREA).reshape(h // 2, w // 2, -1)
        wgt = cv2.resize(wgt, size, interpolation=cv2.INTER_AREA)
        mean = v * (np.float32(1) / np.maximum(wgt, np.float32(1e-12)))[..., None]
        if self.dtype == np.uint8 and self.nodata == 0 and mean.shape[2] <= 4:
            # OpenCV's rounding, saturating conversion; valid zeros nudged to 1, no-image cells 0
            out = cv2.convertScaleAbs(mean).reshape(mean.shape)
            out = cv2.copyTo(np.maximum(out, np.uint8(1)), (wgt > 0).view(np.uint8)).reshape(mean.shape)
            self._write(k, r0, c0, out)
            return v, wgt
        if self.dtype.kind in "ui":
            info = np.iinfo(self.dtype)
            mean = np.clip(np.rint(mean), info.min, info.max)
        out = mean.astype(self.dtype)
        if self.nodata is not None:
            _bump(out, wgt > 0, self.nodata, self.dtype)
            out[wgt == 0] = self.nodata
        self._write(k, r0, c0, out)
        return v, wgt

    def _first_level_uint8(self, r0: int, c0: int, a: np.ndarray, valid: np.ndarray):
        """The 2x2 level of a partly valid uint8 tile (nodata 0, even size) in integers: sums of the valid
        pixels over their count, rounded; returns the level's (mean, weight) as _reduce does."""
        h, w, nb = a.shape
        m = valid.view(np.uint8)
        s16 = cv2.copyTo(a, m).reshape(a.shape).astype(np.uint16)
        np.left_shift(s16, 2, out=s16)  # x 4: OpenCV's exact 2x2 area mean of integers is then the sum
        size = (w // 2, h // 2)
        sums = cv2.resize(s16, size, interpolation=cv2.INTER_AREA).reshape(h // 2, w // 2, nb)
        count = cv2.resize(m * np.uint8(4), size, interpolation=cv2.INTER_AREA)  # valid pixels per cell, 0..4
        n = cv2.merge([count.astype(np.uint16)] * nb) if nb > 1 else count.astype(np.uint16)
        out = cv2.divide(sums, n.reshape(sums.shape)).astype(np.uint8)  # rounded; 0 (nodata) where no pixel
        self._write(0, r0 // 2, c0 // 2, out.reshape(h // 2, w // 2, nb))
        return sums.astype(np.float32) * np.float32(0.25), count.astype(np.float32) * np.float32(0.25)

    def add(self, r0: int, c0: int, a: np.ndarray, valid: np.ndarray) -> None:
        """Average a level-0 tile (h, w, bands) with its validity into every streamed level."""
        valid = np.asarray(valid, bool)
        if valid.all() and a.dtype.kind in "uif" and a.shape[2] <= 4:
            v, wgt = a, None
        elif a.dtype == np.uint8 and self.nodata == 0 and a.shape[2] <= 4 and a.shape[0] % 2 == 0 \
                and a.shape[1] % 2 == 0 and self.streamed:
            v, wgt = self._first_level_uint8(r0, c0, a, valid)
            for k in range(1, len(self.streamed)):
                f = self.streamed[k]
                v, wgt = self._reduce(k, r0 // f, c0 // f, v, wgt)
            return
        elif a.shape[2] <= 4 and a.dtype.kind in "uif":  # OpenCV's masked copy: zeros where not valid
            v, wgt = cv2.copyTo(a, valid.view(np.uint8)).reshape(a.shape).astype(np.float32), \
                valid.astype(np.float32)
        else:
            v, wgt = a.astype(np.float32) * valid.astype(np.float32)[..., None], valid.astype(np.float32)
        for k, f in enumerate(self.streamed):
            v, wgt = self._reduce(k, r0 // f, c0 // f, v, wgt)

    def close(self) -> None:
        """Close the level files."""
        for ds in self.ds:
            ds.close()

    def remove(self) -> None:
        """Delete the level files."""
        for p, _ in self.files:
            if p.exists():
                p.unlink()


def _bumped(a: np.ndarray, valid: np.ndarray | None, nodata, dt: np.dtype, out: np.ndarray | None = None
            ) -> np.ndarray:
    """A tile as the raster's type with valid pixels equal to nodata moved off it (_bump), as a new array or
    into ``out`` (an array or view of the tile's shape); the caller's tile is left as it is."""
    if nodata == 0 and dt == np.uint8 and a.dtype == dt and a.ndim == 3 and a.shape[2] <= 4:
        # one pass: max(a, 1), then the pixels outside the valid mask copied back unchanged
        if out is None:
            out = np.empty(a.shape, dt)  # C-contiguous whatever the tile's layout (OpenCV's masked copy needs it)
        np.maximum(a, dt.type(1), out=out)
        if valid is not None:
            invalid = ~np.asarray(valid, bool)
            if invalid.any():
                cv2.copyTo(np.ascontiguousarray(a), invalid.view(np.uint8), out)
        return out
    if out is None:
        out = a.astype(dt, copy=True)
    else:
        out[...] = a
    _bump(out, valid, nodata, dt)
    return out


def _canvas(grid: Grid, count: int, dt: np.dtype, nodata) -> np.ndarray:
    """A (height, width, count) array of the raster's type filled with nodata (0 without one), as a sparse
    GeoTIFF reads where no tile was written."""
    fill = 0 if nodata is None else nodata
    if fill == 0:
        return np.zeros((grid.height, grid.width, count), dt)  # pages the tiles never touch stay unmapped
    return np.full((grid.height, grid.width, count), fill, dt)


def _mem_name(a: np.ndarray) -> str:
    """GDAL's name of a MEM dataset over a C-contiguous (h, w, bands) array (no copy): valid while ``a`` is
    alive, and only with GDAL_MEM_ENABLE_OPEN (and, in a VRT, VRT_ALLOW_MEM_DRIVER) set."""
    from rasterio.dtypes import _gdal_typename

    if not a.flags.c_contiguous or a.ndim != 3:
        raise ValueError("a MEM dataset needs a C-contiguous (rows, cols, bands) array")
    h, w, nb = a.shape
    return (f"MEM:::DATAPOINTER={a.ctypes.data},PIXELS={w},LINES={h},BANDS={nb},"
            f"DATATYPE={_gdal_typename(a.dtype.name)},PIXELOFFSET={a.strides[1]},LINEOFFSET={a.strides[0]},"
            f"BANDOFFSET={a.strides[2]}")


def _bump(a: np.ndarray, valid: np.ndarray, nodata, dt: np.dtype) -> None:
    """Valid pixels equal to nodata move one step away from it (in place), so nodata means "no image"."""
    if nodata is None or (isinstance(nodata, float) and np.isnan(nodata)):
        return
    if nodata == 0 and dt.kind == "u" and a.ndim == 3 and a.shape[2] <= 4 and a.flags.c_contiguous:
        # unsigned with nodata 0: max(a, 1) where valid (OpenCV's masked copy, in place)
        if valid is None:
            np.maximum(a, 1, out=a)
        else:
            cv2.copyTo(np.maximum(a, dt.type(1)), np.asarray(valid, bool).view(np.uint8), a)
        return
    top = np.iinfo(dt).max if dt.kind in "ui" else np.inf
    bump = nodata + 1 if nodata < top else nodata - 1
    clash = a == nodata
    if not clash.any():
        return
    if valid is not None:
        clash &= valid[..., None] if a.ndim == 3 else valid
    a[clash] = bump


def _xml_escape(text: str) -> str:
    """Text for an XML element or a double-quoted attribute (xml.sax.saxutils would import urllib and ssl,
    20 ms at the first orthophoto of a process)."""
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace('"', "&quot;")


def _vrt(base: str, levels: list[str], grid: Grid, crs, count: int, dtype, nodata, tags: dict | None = None
         ) -> str:
    """The XML of a VRT of the base raster with the given overview datasets as its explicit overviews (the
    source of the COG copy); dataset names are absolute paths or MEM dataset names (the base opened
    unshared). Three-band 8- and 16-bit rasters are marked red, green, blue (as GDAL's GeoTIFF does)."""
    from rasterio.dtypes import _gdal_typename

    def src(name: str, b: int) -> str:
        return (f'<SourceFilename relativeToVRT="0" shared="0">{_xml_escape(name)}</SourceFilename>'
                f"<SourceBand>{b}</SourceBand>")

    nd = f"<NoDataValue>{nodata}</NoDataValue>" if nodata is not None else ""
    rgb = count == 3 and np.dtype(dtype) in (np.uint8, np.uint16)
    bands = []
    for b in range(1, count + 1):
        ovr = "".join(f"<Overview>{src(p, b)}</Overview>" for p in levels)
        ci = f"<ColorInterp>{('Red', 'Green', 'Blue')[b - 1]}</ColorInterp>" if rgb else ""
        bands.append(f'<VRTRasterBand dataType="{_gdal_typename(np.dtype(dtype).name)}" band="{b}">{nd}{ci}'
                     f"<SimpleSource>{src(base, b)}</SimpleSource>{ovr}</VRTRasterBand>")
    t = grid.transform
    srs = rasterio.crs.CRS.from_user_input(crs).to_wkt() if crs is not None else ""
    md = "".join(f'<MDI key="{_xml_escape(str(k))}">{_xml_escape(str(v))}</MDI>' for k, v in (tags or {}).items())
    return (f'<VRTDataset rasterXSize="{grid.width}" rasterYSize="{grid.height}">'
            f"<SRS>{_xml_escape(srs)}</SRS><GeoTransform>{t[2]!r},{t[0]!r},{t[1]!r},{t[5]!r},{t[3]!r},{t[4]!r}"
            f"</GeoTransform>{f'<Metadata>{md}</Metadata>' if md else ''}{''.join(bands)}</VRTDataset>")


IN_MEMORY_BYTES = 256 << 20  # a COG whose pixels and overviews (uncompressed) fit is assembled in memory


def write_geotiff(path: str | Path, grid: Grid, crs, tiles: Iterable, count: int, dtype, nodata=None,
                  cog: bool = True, compress: str = "deflate", block: int = 512, overviews: bool = True,
                  level: int | None = None, tags: dict | None = None,
                  in_memory_bytes: int = IN_MEMORY_BYTES) -> Path:
    """Write ((row0, col0, h, w), array[, valid]) tiles into a tiled, compressed GeoTIFF; COG layout if cog.

    Cells outside every tile are nodata. Where a ``valid`` mask is given, valid pixels that equal nodata are
    nudged by one (uint8 0 -> 1) so that nodata means "no image". Overviews (2x2 averages of the valid
    pixels) are computed from the tiles as they stream past when tiles are aligned to the block grid;
    otherwise GDAL computes them. A COG whose pixels and overviews take at most ``in_memory_bytes``
    (uncompressed) is assembled in memory and copied from there (GDAL MEM datasets over the arrays); a larger
    one, and a plain GeoTIFF, go through a temporary file (memory: one tile per level). Written to temporary
    files and renamed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if block % 16 or (cog and block < 128):
        raise RasterError(f"block size {block} must be a multiple of 16 (at least 128 for a COG)", path)
    stem = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}")
    tmp = stem.with_name(stem.name + ".tmp.tif")
    final_tmp = stem.with_name(stem.name + ".cog.tif")
    dt = np.dtype(dtype)
    factors = _overview_factors(grid, block) if overviews else []
    nbytes = grid.width * grid.height * count * dt.itemsize
    in_memory = cog and nbytes + (nbytes // 3 if factors else 0) <= in_memory_bytes  # the levels add < 1/3
    canvas = _canvas(grid, count, dt, nodata) if in_memory else None
    ovr = None
    streamed = True
    ds = None
    try:
        with rasterio.Env(GDAL_NUM_THREADS="2", GDAL_PAM_ENABLED="NO"):
            if cog and factors:
                ovr = _Overviews(stem, grid, factors, count, dt, nodata, crs, block, in_memory=canvas is not None)
            if canvas is None:
                prof = _profile(grid, crs, count, dt, nodata, block, compress)
                if cog:  # a fast intermediate (uncompressed up to 2 GB): the COG copy compresses once
                    if nbytes < 2 << 30:
                        prof.pop("compress")
                        prof.pop("predictor", None)
                    else:
                        prof.update(compress="zstd", zstd_level=1, predictor=1)
                # blocks that no tile touches stay unallocated and read as nodata
                ds = rasterio.open(tmp, "w", sparse_ok=True, **prof)
            for item in tiles:
                (r0, c0, h, w), arr = item[0], np.asarray(item[1])
                valid = item[2] if len(item) > 2 else None
                if r0 < 0 or c0 < 0 or r0 + h > grid.height or c0 + w > grid.width or h <= 0 or w <= 0:
                    raise RasterError(f"tile (row {r0}, col {c0}, {h} x {w}) is outside the raster of "
                                      f"{grid.height} x {grid.width} cells", path)
                a = arr.reshape(h, w, -1) if arr.ndim == 3 else arr.reshape(h, w, 1)
                if a.shape[2] != count:
                    raise RasterError(f"tile has {a.shape[2]} bands, the raster {count}", path)
                if canvas is not None:
                    a = _bumped(a, valid, nodata, dt, out=canvas[r0:r0 + h, c0:c0 + w])
                else:
                    a = _bumped(a, valid, nodata, dt)
                    ds.write(np.moveaxis(a, -1, 0), window=Window(c0, r0, w, h))
                if ovr is not None:
                    if r0 % (block) or c0 % (block) or (h % block and r0 + h != grid.height) or \
                            (w % block and c0 + w != grid.width):
                        streamed = False
                    elif streamed:
                        v = valid if valid is not None else (
                            np.any(a != nodata, axis=2) if nodata is not None else np.ones((h, w), bool))
                        ovr.add(r0, c0, a, v)
            if ds is not None:
                if tags:
                    ds.update_tags(**{k: str(v) for k, v in tags.items()})
                if factors and not cog:
                    ds.build_overviews(factors, Resampling.average)
                ds.close()
            if cog:
                opts = dict(driver="COG", compress=compress.upper(), BLOCKSIZE=block, BIGTIFF="IF_SAFER",
                            NUM_THREADS="2")
                if level is not None:
                    opts["LEVEL"] = level
                levels = []
                if ovr is not None and streamed:
                    ovr.finish()
                    levels = ovr.sources
                    opts["OVERVIEWS"] = "FORCE_USE_EXISTING"
                elif ovr is not None:
                    opts.update(OVERVIEWS="AUTO", OVERVIEW_RESAMPLING="AVERAGE")
                else:
                    opts["OVERVIEWS"] = "NONE"
                if ovr is not None:
                    ovr.close()
                if canvas is not None or levels:  # the VRT gives the georeferencing of MEM datasets
                    base = _mem_name(canvas) if canvas is not None else str(tmp)
                    source = _vrt(base, levels, grid, crs, count, dt, nodata, tags)
                else:
                    source = str(tmp)
                # MEM datasets may be opened by name during the copy only (in the main thread rasterio's
                # options are the process's; GDAL refuses such names by default, for the sake of user VRTs)
                with (rasterio.Env(GDAL_MEM_ENABLE_OPEN="YES", VRT_ALLOW_MEM_DRIVER="YES") if canvas is not None
                      else contextlib.nullcontext()):
                    rasterio.shutil.copy(source, final_tmp, **opts)
                os.replace(final_tmp, path)
            else:
                os.replace(tmp, path)
    finally:
        if ds is not None and not ds.closed:
            ds.close()
        if ovr is not None:
            ovr.close()
            ovr.remove()
        for t in (tmp, final_tmp):
            if t.exists():
                t.unlink()
    return path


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


WHOLE_SCAN_BYTES = 128 << 20  # scans up to this size are read once per image, larger ones window by window


class _WholeScan:
    """``read_window`` over a scan read once into memory (views, no copies)."""

    def __init__(self, pixels: np.ndarray):
        self.pixels = pixels

    def __call__(self, row0: int, col0: int, height: int, width: int) -> np.ndarray:
        return self.pixels[row0:row0 + height, col0:col0 + width]


def _read_once(image):
    """The image with its scan read whole when it is a file no larger than WHOLE_SCAN_BYTES: every output
    window then resamples from memory instead of decoding its scan window again."""
    import dataclasses

    r = image.read_window
    if not isinstance(r, RasterWindowReader):
        return image
    w, h = r.size_px
    if w * h * len(r.bands) * r.dtype.itemsize > WHOLE_SCAN_BYTES:
        return image
    return dataclasses.replace(image, read_window=_WholeScan(r(0, 0, h, w)))


def _ortho_job(job, crs, interp, frame, nodata, window_cells, cog, level, compress="deflate") -> Path:
    """Rectify one image onto its grid and write it (one job of write_orthophotos)."""
    from orthophoto.rectify import rectify_image

    image, grid, surface, path = job
    image = _read_once(image)
    probe = np.asarray(image.read_window(0, 0, 1, 1))
    bands = 1 if probe.ndim == 2 else probe.shape[2]
    tiles = rectify_image(image, grid, surface, interp=interp, frame=frame, window_cells=window_cells,
                          nodata=nodata)
    return write_geotiff(path, grid, crs, tiles, count=bands, dtype=probe.dtype, nodata=nodata, cog=cog,
                         compress=compress, block=window_cells, level=level)


def write_orthophotos(jobs: list[tuple], crs, workers: int = 2, interp: str = "cubic", frame=None,
                      nodata: int = 0, window_cells: int = 512, cog: bool = True, level: int | None = None,
                      compress: str = "deflate") -> list[Path]:
    """Orthorectify and write several images at once: jobs of (OrientedImage, Grid, Surface, path).

    Up to ``workers`` images are processed concurrently (threads: numpy, OpenCV and GDAL release the GIL),
    each rectifying and writing its own file, so that the compression of one file overlaps the
    rectification of another. ``compress``: the GeoTIFF compression (deflate, zstd, lzw, none); ``level``: its
    level (None: GDAL's default, 6 for deflate). Memory per worker: the scan (read once when it is at most
    WHOLE_SCAN_BYTES, else the scan window of each output window), one window, and the orthophoto itself with
    its overviews when they fit in IN_MEMORY_BYTES uncompressed (else GDAL's write buffers of a temporary
    file).
    """
    from concurrent.futures import ThreadPoolExecutor

    from orthophoto.rectify import IDENTITY, single_threaded_opencv

    args = (crs, interp, IDENTITY if frame is None else frame, nodata, window_cells, cog, level, compress)
    if workers <= 1 or len(jobs) <= 1:
        return [_ortho_job(j, *args) for j in jobs]
    with single_threaded_opencv(), ThreadPoolExecutor(max_workers=min(workers, len(jobs))) as ex:
        return list(ex.map(lambda j: _ortho_job(j, *args), jobs))


def write_dsm(folder: str | Path, name: str, fused, crs, cog: bool = True) -> dict[str, Path]:
    """Write a fused DSM (orthophoto.dense.FusedDsm) as <name>.tif (float32 m, holes filled) and
    <name>_count.tif (uint16 models per cell, 0 where filled), both on the DSM's grid in the project CRS."""
    folder = Path(folder)
    g = fused.surface.grid
    h = fused.surface.heights_m
    cnt = fused.count.astype(np.uint16)
    dsm = write_geotiff(folder / f"{name}.tif", g, crs, ((w, h[w[0]:w[0] + w[2], w[1]:w[1] + w[3]])
                                                          for w in g.windows(512)),
                        count=1, dtype="float32", nodata=float("nan"), cog=cog)
    count = write_geotiff(folder / f"{name}_count.tif", g, crs, ((w, cnt[w[0]:w[0] + w[2], w[1]:w[1] + w[3]])
                                                                  for w in g.windows(512)),
                          count=1, dtype="uint16", nodata=None, cog=cog)
    return {"dsm": dsm, "count": count}


def write_mosaic(path: str | Path, mosaic, crs, seams_path: str | Path | None = None, workers: int = 2,
                 cog: bool = True) -> dict[str, Path]:
    """Write an orthophoto.Mosaic as a COG, window by window; optionally its seam raster (uint16 image
    index per cell, 65535 where no image) as a second COG written in the same pass."""
    from orthophoto.mosaic import NO_IMAGE, rectified_tiles

    block = 512
    path = Path(path)
    seam_tmp = None
    seam_ds = None
    if seams_path is not None:
        seams_path = Path(seams_path)
        seams_path.parent.mkdir(parents=True, exist_ok=True)
        seam_tmp = seams_path.with_name(f".{seams_path.name}.{os.getpid()}.{threading.get_ident()}.tmp.tif")
        prof = _profile(mosaic.grid, crs, 1, np.uint16, NO_IMAGE, block, "none")
        prof.pop("compress")
        seam_ds = rasterio.open(seam_tmp, "w", sparse_ok=True, **prof)

    def tiles():
        for (r0, c0, h, w), pix, seam in rectified_tiles(mosaic, window_cells=block, workers=workers):
            if seam_ds is not None:
                seam_ds.write(seam[None], window=Window(c0, r0, w, h))
            yield (r0, c0, h, w), pix, seam != NO_IMAGE

    try:
        out = {"mosaic": write_geotiff(path, mosaic.grid, crs, tiles(), count=mosaic.bands, dtype=mosaic.dtype,
                                       nodata=mosaic.nodata, cog=cog, block=block)}
        if seam_ds is not None:
            seam_ds.close()
            seam_ds = None
            final = seams_path.with_name(f".{seams_path.name}.{os.getpid()}.cog.tif")
            rasterio.shutil.copy(seam_tmp, final, driver="COG" if cog else "GTiff", compress="DEFLATE",
                                 **({"BLOCKSIZE": block, "OVERVIEWS": "NONE"} if cog else
                                    {"tiled": True, "blockxsize": block, "blockysize": block}))
            os.replace(final, seams_path)
            out["seams"] = seams_path
    finally:
        if seam_ds is not None:
            seam_ds.close()
        if seam_tmp is not None and seam_tmp.exists():
            seam_tmp.unlink()
    return out
