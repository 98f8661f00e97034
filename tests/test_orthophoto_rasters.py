"""GeoTIFF/COG writing and windowed reading (pipeline/rasters.py) on synthetic rasters with known content."""

from __future__ import annotations

import numpy as np
import pytest
import rasterio

from orthophoto import Grid, Surface
from orthophoto.dense import FusedDsm
from pipeline.rasters import RasterError, RasterWindowReader, read_surface, write_dsm, write_geotiff


def _tiles(a, valid, size):
    h, w = a.shape[:2]
    for r in range(0, h, size):
        for c in range(0, w, size):
            yield (r, c, min(size, h - r), min(size, w - c)), a[r:r + size, c:c + size], valid[r:r + size, c:c + size]


def _mean2(a, valid):
    """Reference: nodata-aware 2x2 mean (rounded), 0 where no valid pixel."""
    h, w = valid.shape
    a = np.pad(a.astype(float), ((0, h % 2), (0, w % 2), (0, 0)))
    v = np.pad(valid.astype(float), ((0, h % 2), (0, w % 2)))
    s = (a * v[..., None]).reshape(a.shape[0] // 2, 2, a.shape[1] // 2, 2, -1).sum(axis=(1, 3))
    n = v.reshape(v.shape[0] // 2, 2, v.shape[1] // 2, 2).sum(axis=(1, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        m = np.where(n[..., None] > 0, np.rint(s / np.maximum(n, 1)[..., None]), 0)
    return m, n > 0


@pytest.mark.parametrize("block,aligned", [(128, True), (128, False)])
def test_cog_overviews_are_nodata_aware_means(tmp_path, block, aligned):
    rng = np.random.default_rng(5)
    grid = Grid(1000.0, 2000.0, 0.5, 601, 427)
    a = rng.integers(1, 256, (grid.height, grid.width, 2)).astype(np.uint8)
    yy, xx = np.mgrid[:grid.height, :grid.width]
    valid = (xx - 300) ** 2 + (yy - 210) ** 2 < 240 ** 2
    a[~valid] = 0
    a[5:7, 150:152] = 0  # valid zeros: nudged to 1
    valid[5:7, 150:152] = True
    given = a.copy()
    path = write_geotiff(tmp_path / "t.tif", grid, "EPSG:32633", _tiles(a, valid, block if aligned else 50),
                         count=2, dtype="uint8", nodata=0, block=block)
    assert np.array_equal(a, given)  # the caller's tiles are not modified (valid zeros nudged in a copy)
    expect = np.where(valid[..., None], np.maximum(a, 1), 0)
    with rasterio.open(path) as ds:
        assert ds.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG"
        assert np.array_equal(np.moveaxis(ds.read(), 0, -1), expect)
        assert ds.overviews(1)[0] == 2
        ov = np.moveaxis(ds.read(out_shape=(2, -(-grid.height // 2), -(-grid.width // 2))), 0, -1)
        n_levels = len(ds.overviews(1))
    m, has = _mean2(expect, valid)
    if aligned:  # streamed: exact nodata-aware means (GDAL's own AVERAGE differs by rounding otherwise)
        assert np.abs(ov[has].astype(int) - m[has]).max() <= 1
        assert np.all(ov[~has] == 0)
    else:  # GDAL's own overviews (its sizes are floor(n / 2)): the same mean brightness
        assert abs(float(ov[ov > 0].mean()) - float(expect[valid].mean())) < 2.0
    assert max(grid.width, grid.height) / 2 ** (n_levels - 1) > block  # down to one below a block


def _levels(path):
    """Every level of a GeoTIFF (base first), with its georeferencing, nodata, tags and layout."""
    with rasterio.open(path) as ds:
        out = [ds.read()]
        for f in ds.overviews(1):
            out.append(ds.read(out_shape=(ds.count, -(-ds.height // f), -(-ds.width // f))))
        return out, (ds.crs, ds.transform, ds.nodata, ds.dtypes, ds.block_shapes, ds.overviews(1),
                     ds.tags(), ds.tags(ns="IMAGE_STRUCTURE").get("LAYOUT"), ds.compression, ds.colorinterp)


@pytest.mark.parametrize("dtype,nodata,aligned", [("uint8", 0, True), ("uint8", 0, False), ("float32", np.nan, True),
                                                  ("uint16", 7, True), ("uint8", None, True)])
def test_cog_assembled_in_memory_equals_the_one_through_a_file(tmp_path, dtype, nodata, aligned):
    """A COG assembled in memory (MEM datasets behind a VRT) and the same COG streamed through a temporary
    file (in_memory_bytes=0) are the same raster: every level's pixels, CRS, transform, nodata, tags."""
    rng = np.random.default_rng(11)
    grid = Grid(1000.0, 2000.0, 0.5, 700, 530)
    a = (rng.random((grid.height, grid.width, 3)) * 300).astype(dtype)
    yy, xx = np.mgrid[:grid.height, :grid.width]
    valid = (xx - 350) ** 2 + (yy - 260) ** 2 < 300 ** 2
    if nodata is not None:
        a[~valid] = nodata
        a[10:12, 300:303] = nodata  # valid pixels equal to nodata: nudged in both
    tiles = list(_tiles(a, valid, 128 if aligned else 70))
    kw = dict(count=3, dtype=dtype, nodata=nodata, block=128, tags={"SOURCE": "test <&>"})
    from concurrent.futures import ThreadPoolExecutor

    mem = write_geotiff(tmp_path / "mem.tif", grid, "EPSG:32633", iter(tiles), **kw)
    disk = write_geotiff(tmp_path / "disk.tif", grid, "EPSG:32633", iter(tiles), in_memory_bytes=0, **kw)
    with ThreadPoolExecutor(2) as ex:  # as write_orthophotos writes: two at once in worker threads
        threaded = list(ex.map(lambda k: write_geotiff(tmp_path / f"t{k}.tif", grid, "EPSG:32633", iter(tiles),
                                                       **kw), range(2)))
    (lm, meta_m), (ld, meta_d) = _levels(mem), _levels(disk)
    assert str(meta_m) == str(meta_d) and meta_m[-3] == "COG" and meta_m[6]["SOURCE"] == "test <&>"
    if dtype in ("uint8", "uint16"):
        assert [c.name for c in meta_m[-1]] == ["red", "green", "blue"]
    assert len(lm) == len(ld) >= 3
    for other in [ld] + [_levels(t)[0] for t in threaded]:
        for x, y in zip(lm, other):
            assert np.array_equal(x, y, equal_nan=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["disk.tif", "mem.tif", "t0.tif", "t1.tif"]  # no tmp
    # the bound counts the overviews: a raster whose pixels alone fit in it goes through the file
    nbytes = grid.width * grid.height * 3 * np.dtype(dtype).itemsize
    import pipeline.rasters as rasters

    made = []
    real = rasters._canvas
    rasters._canvas = lambda *a: made.append(a) or real(*a)
    try:
        write_geotiff(tmp_path / "b1.tif", grid, "EPSG:32633", iter(tiles), in_memory_bytes=nbytes, **kw)
        n_without = len(made)
        write_geotiff(tmp_path / "b2.tif", grid, "EPSG:32633", iter(tiles), in_memory_bytes=nbytes * 4 // 3 + 1, **kw)
    finally:
        rasters._canvas = real
    assert n_without == 0 and len(made) >= 2  # the base and its levels in memory only with room for both


def test_mem_datasets_open_by_name_during_the_copy_only(tmp_path):
    """GDAL refuses MEM dataset names by default (a user's VRT could read any memory with one); write_geotiff
    allows them for its own COG copy, not while the tiles (which may read user scans) are computed, in no
    thread, and not after."""
    from concurrent.futures import ThreadPoolExecutor

    probe = np.zeros((4, 4), np.uint8)
    name = f"MEM:::DATAPOINTER={probe.ctypes.data},PIXELS=4,LINES=4,BANDS=1,DATATYPE=Byte"

    def opens() -> bool:
        try:
            rasterio.open(name).close()
            return True
        except rasterio.errors.RasterioIOError:
            return False

    seen = []

    def tiles():
        with ThreadPoolExecutor(1) as ex:
            seen.append(ex.submit(opens).result())
        seen.append(opens())
        yield (0, 0, 30, 40), np.ones((30, 40), np.uint8)

    write_geotiff(tmp_path / "m.tif", Grid(0.0, 100.0, 1.0, 40, 30), None, tiles(), count=1, dtype="uint8",
                  nodata=0, block=128)
    assert seen == [False, False] and not opens()


def test_tiles_outside_the_raster_are_refused(tmp_path):
    grid = Grid(0.0, 100.0, 1.0, 40, 30)
    for in_memory in (0, 1 << 20):
        with pytest.raises(RasterError, match="outside the raster"):
            write_geotiff(tmp_path / "o.tif", grid, None, [((20, 0, 16, 40), np.ones((16, 40), np.uint8))],
                          count=1, dtype="uint8", nodata=0, block=128, in_memory_bytes=in_memory)
        assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("bands,top", [(1, 3), (3, 255), (4, 2)])
def test_integer_first_overview_level_equals_the_float_path(tmp_path, bands, top):
    """The 2x2 level of a partly valid uint8 tile in integers (_Overviews._first_level_uint8) writes the same
    pixels, and hands the same (mean, weight) to the next level, as the float path (_reduce); small values give
    many rounding ties."""
    import cv2

    from pipeline.rasters import _bumped, _Overviews

    rng = np.random.default_rng(bands)
    grid = Grid(0.0, 0.0, 1.0, 512, 512)
    a = rng.integers(0, top + 1, (512, 512, bands)).astype(np.uint8)
    valid = rng.random((512, 512)) < 0.6
    valid[:64] = True
    valid[448:] = False
    a = _bumped(a, valid, 0, np.dtype(np.uint8))
    out = {}
    for mode in ("integer", "float"):
        ov = _Overviews(tmp_path / mode, grid, [2, 4], bands, np.uint8, 0, None, 512)
        if mode == "integer":
            v, w = ov._first_level_uint8(0, 0, a, valid)
            ov._reduce(1, 0, 0, v, w)
        else:
            v = cv2.copyTo(a, valid.view(np.uint8)).reshape(a.shape).astype(np.float32)
            v, w = ov._reduce(0, 0, 0, v, valid.astype(np.float32))
            ov._reduce(1, 0, 0, v, w)
        ov.close()
        out[mode] = [rasterio.open(p).read() for p, _ in ov.files]
        ov.remove()
    for k in range(2):
        assert np.array_equal(out["integer"][k], out["float"][k]), k


def test_tiles_of_any_memory_layout_are_written(tmp_path):
    """A band-first array seen pixel-interleaved (np.moveaxis, not C-contiguous) is a valid tile."""
    grid = Grid(0.0, 100.0, 1.0, 40, 30)
    bands = np.random.default_rng(2).integers(0, 256, (3, 30, 40)).astype(np.uint8)
    a = np.moveaxis(bands, 0, -1)
    valid = np.ones((30, 40), bool)
    valid[:, :5] = False
    path = write_geotiff(tmp_path / "m.tif", grid, "EPSG:32633", [((0, 0, 30, 40), a, valid)], count=3,
                         dtype="uint8", nodata=0, block=128)
    with rasterio.open(path) as ds:
        out = ds.read()
    assert np.array_equal(out[:, :, 5:], np.maximum(bands[:, :, 5:], 1))
    assert np.array_equal(out[:, :, :5], bands[:, :, :5])  # outside the valid mask: as given


def test_window_reader_and_surface_reader(tmp_path):
    grid = Grid(500.0, 800.0, 2.0, 40, 30)
    h = np.add.outer(np.arange(30.0), np.arange(40.0)).astype(np.float32)
    h[3, 4] = np.nan
    fused = FusedDsm(Surface(h, grid), np.ones((30, 40), np.uint16), h)
    files = write_dsm(tmp_path, "dsm", fused, "EPSG:32633")
    s, crs = read_surface(files["dsm"], (520.0, 760.0, 540.0, 780.0))
    assert crs.to_epsg() == 32633
    assert s.grid.cell_m == 2.0 and s.grid.width < 40 and s.grid.height < 30  # only the window asked for
    x, y = s.grid.centres()
    c, r = grid.colrow_of_xy(x, y)
    assert np.allclose(s.heights_m, (c + r).astype(np.float32)) or np.isnan(s.heights_m).sum() == 1
    rd = RasterWindowReader(files["count"])
    assert rd(2, 3, 4, 5).shape == (4, 5) and rd.size_px == (40, 30)
    with pytest.raises(RasterError, match="outside"):
        rd(0, 38, 1, 5)
    with pytest.raises(RasterError, match="cover"):
        read_surface(files["dsm"], (0.0, 0.0, 10.0, 10.0))
    with pytest.raises(RasterError, match="open"):
        RasterWindowReader(tmp_path / "missing.tif")


def test_dem_in_another_crs_is_warped_to_the_project_crs(tmp_path):
    from pyproj import Transformer

    # a DEM in geographic coordinates whose height is a known function of UTM easting/northing
    lon0, lat0, d = 9.0, 48.0, 0.0005
    n = 80
    t = Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True)
    lon, lat = np.meshgrid(lon0 + d * (np.arange(n) + 0.5), lat0 + n * d - d * (np.arange(n) + 0.5))
    e, nn = t.transform(lon, lat)
    h = (100 + 0.01 * (e - e.mean()) + 0.02 * (nn - nn.mean())).astype(np.float32)
    path = tmp_path / "dem_geo.tif"
    with rasterio.open(path, "w", driver="GTiff", width=n, height=n, count=1, dtype="float32", crs="EPSG:4326",
                       transform=rasterio.Affine(d, 0, lon0, 0, -d, lat0 + n * d), nodata=np.nan) as ds:
        ds.write(h, 1)
    bounds = (float(e.mean()) - 500, float(nn.mean()) - 500, float(e.mean()) + 500, float(nn.mean()) + 500)
    s, crs = read_surface(path, bounds, crs="EPSG:32632")
    assert crs == "EPSG:32632" and 30 < s.grid.cell_m < 45
    x, y = s.grid.centres()
    x, y = np.broadcast_arrays(x, y)
    inner = (x > bounds[0]) & (x < bounds[2]) & (y > bounds[1]) & (y < bounds[3])
    expect = 100 + 0.01 * (x - e.mean()) + 0.02 * (y - nn.mean())
    assert np.abs(s.heights_m[inner] - expect[inner]).max() < 0.05  # a plane survives bilinear warping
    with pytest.raises(RasterError, match="bounds"):
        read_surface(path, None, crs="EPSG:32632")
