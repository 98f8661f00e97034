"""Orthophotos, mosaics, normalised pairs and DSMs of a rendered simulated block against its known truth.

The scene: a 2 x 3 image block at 1:8000 (sample_data.block), the ground texture with signalised targets at
the surveyed points (sample_data.texture), scans rendered at 200 um (sample_data.render). The simulated
tie points are measured to a third of a scan pixel (image_sigma_um = 200 / 3), the precision the DSM is
held to. The mosaic's check points use the EO of the bundle adjustment (adjustment.bundle.adjust, four corner
GCPs); the other tests use the true EO so that they test this package alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import rasterio

from adjustment.rotation import rotation_from_angles
from adjustment.stereo import (common_points, eo_from_block_pos, intersection_sigma_m, make_model, model_pairs,
                               space_intersection, strips_from_pos)
from orthophoto import (NO_IMAGE, Grid, GridError, Mosaic, OrientedImage, OrthoError, Surface, as_pixel_film,
                        fill_holes, local_ground_frame, median_fuse, orthophoto_grid, pixel_maps, rectified_tiles,
                        rectify_image, surface_from_points)
from orthophoto.dense import SgbmOptions, fuse_dsms, match_pair, model_dsm
from orthophoto.epipolar import epipolar_geometry, epipolar_image
from orthophoto.quality import chip_offsets, dsm_report, offset_report, true_orthophoto
from pipeline.rasters import RasterWindowReader, write_epipolar_pair, write_geotiff, write_mosaic
from sample_data.block import BlockParams, simulate_block
from sample_data.render import ScanParams, render_scan, scan_geometry
from sample_data.texture import make_texture

PIXEL_UM = 200.0
BLOCK = BlockParams(seed=7, n_strips=2, images_per_strip=3, photo_scale=8000.0, forward_overlap=0.6,
                    side_overlap=0.3, n_check=12, points_per_footprint=6, image_sigma_um=PIXEL_UM / 3)
FILM_BOUNDS_MM = (-110.0, -110.0, 110.0, 110.0)  # the picture, without the surround and the fiducial marks


@dataclass
class Scene:
    sim: object
    texture: object
    scans: list
    geometries: list
    gsd_m: float
    terrain: Surface
    grid: Grid
    reads: list  # (image, row0, col0, height, width) of every read_window call

    def images(self, centers, R) -> list[OrientedImage]:
        b = self.sim.block
        out = []
        for i, (scan, g) in enumerate(zip(self.scans, self.geometries)):
            def read(r0, c0, h, w, scan=scan, i=i):
                self.reads.append((i, r0, c0, h, w))
                return scan[r0:r0 + h, c0:c0 + w]
            out.append(OrientedImage(name=b.image_ids[i], read_window=read, size_px=(scan.shape[1], scan.shape[0]),
                                     pixel_film=g.film_from_pixel, camera=b.camera, center_m=centers[i], R=R[i],
                                     film_bounds_mm=FILM_BOUNDS_MM))
        return out

    def true_eo(self):
        return self.sim.truth.centers_m, rotation_from_angles(*self.sim.truth.angles_rad.T)


@pytest.fixture(scope="module")
def scene() -> Scene:
    sim = simulate_block(BLOCK)
    gsd = PIXEL_UM * 1e-6 * BLOCK.photo_scale
    b = sim.block
    tex = make_texture(sim.extent_m, texel_m=gsd / 2, targets_xy_m=sim.truth.points_m[b.ground.point_index, :2])
    sp = ScanParams(pixel_um=PIXEL_UM, noise_dn=1.0, n_dust=0)
    rng = np.random.default_rng(3)
    scans, geoms = [], []
    for i in range(len(b.image_ids)):
        g = scan_geometry(b.image_ids[i], rng, sp)
        scans.append(render_scan(sim, i, tex, g, rng, params=sp))
        geoms.append(g)
    tg = Grid.covering(sim.extent_m, 5.0)
    x, y = tg.centres()
    terrain = Surface(sim.terrain.height(*np.broadcast_arrays(x, y)).astype(np.float32), tg)
    s = Scene(sim, tex, scans, geoms, gsd, terrain, None, [])
    s.grid = orthophoto_grid(s.images(*s.true_eo()), terrain, cell_m=gsd)
    return s


def _mosaic(images, grid, surface, workers=2):
    pix = np.zeros((grid.height, grid.width), np.uint8)
    seam = np.full((grid.height, grid.width), NO_IMAGE, np.uint16)
    for (r0, c0, h, w), p, s in rectified_tiles(Mosaic(images, grid, surface), window_cells=512, workers=workers):
        pix[r0:r0 + h, c0:c0 + w] = p
        seam[r0:r0 + h, c0:c0 + w] = s
    return pix, seam


def _check_offsets_px(scene, pix, search=6):
    g = scene.sim.block.ground
    pts = scene.sim.truth.points_m[g.point_index[g.is_check]]
    c, r = scene.grid.colrow_of_xy(pts[:, 0], pts[:, 1])
    truth = true_orthophoto(scene.texture, scene.grid)
    off = chip_offsets(pix.astype(np.float32), truth, np.column_stack([c, r]), half=12, search=search)
    return off[np.all(np.isfinite(off), axis=1)]


def _adjusted_eo(scene):
    """EO from the POS-supported bundle adjustment of the scene's block (4 corner GCPs, lever arm known)."""
    from adjustment.bundle import adjust
    from adjustment.options import AdjustmentOptions

    t = scene.sim.truth
    res = adjust(scene.sim.block, AdjustmentOptions(control_plan="corners4", lever_arm_m=tuple(t.lever_arm_m)))
    assert res.converged
    return res.centers_m, rotation_from_angles(*res.angles_rad.T, conv=res.convention)


@pytest.mark.slow
def test_adjusted_mosaic_check_points_within_one_ground_pixel(scene):
    pix, seam = _mosaic(scene.images(*_adjusted_eo(scene)), scene.grid, scene.terrain)
    off = _check_offsets_px(scene, pix)
    assert len(off) >= 0.75 * scene.sim.block.ground.is_check.sum()
    rmse = float(np.sqrt(np.mean(np.sum(off**2, axis=1))))
    rep = offset_report(off, scene.gsd_m)
    assert rep["n"] == len(off) and abs(rep["rmse_px"] - rmse) < 1e-12
    assert abs(rep["rmse_m"] - rmse * scene.gsd_m) < 1e-9
    # DG (POS alone, no calibration) beside it: boresight and lever arm shift the mosaic by pixels
    b = scene.sim.block
    pix_dg, _ = _mosaic(scene.images(*eo_from_block_pos(b)), scene.grid, scene.terrain)
    off_dg = _check_offsets_px(scene, pix_dg, search=12)
    rmse_dg = float(np.sqrt(np.mean(np.sum(off_dg**2, axis=1))))
    print(f"check-point offset RMSE: adjusted {rmse:.3f} px, DG {rmse_dg:.3f} px "
          f"(ground pixel {scene.gsd_m:.2f} m)")
    assert rmse < 1.0, rmse
    assert rmse_dg > 3 * rmse, (rmse, rmse_dg)
    # seams: each cell comes from the image whose nadir is nearest among those that see it
    assert (seam != NO_IMAGE).mean() > 0.9


def test_seamlines_take_the_nearest_nadir_that_sees_the_cell(scene):
    images = scene.images(*scene.true_eo())
    grid = scene.grid.window(600, 600, 300, 300)
    pix, seam = _mosaic(images, grid, scene.terrain, workers=1)
    x, y = grid.centres()
    x, y = np.broadcast_arrays(x, y)
    heights = scene.terrain.sample_grid(grid)
    d2 = np.full((len(images),) + x.shape, np.inf)
    for i, im in enumerate(images):
        _, _, valid = pixel_maps(im, grid, heights)
        d2[i][valid] = ((x - im.center_m[0]) ** 2 + (y - im.center_m[1]) ** 2)[valid]
    expect = np.where(np.isfinite(d2.min(axis=0)), d2.argmin(axis=0), NO_IMAGE)
    assert (seam == expect).mean() > 0.999


def test_windows_read_bounded_parts_of_the_scans(scene):
    scene.reads.clear()
    im = scene.images(*scene.true_eo())[0]
    n = sum(1 for _ in rectify_image(im, scene.grid, scene.terrain, window_cells=256))
    assert n > 4
    w, h = im.size_px
    for _, r0, c0, hh, ww in scene.reads:
        assert 0 <= r0 and 0 <= c0 and r0 + hh <= h and c0 + ww <= w
        assert hh * ww < 0.25 * w * h  # a 256-cell window needs ~260 x 260 scan pixels, never the scan


@pytest.mark.slow
def test_dsm_from_dense_matching_within_twice_the_tie_point_height_accuracy(scene):
    b = scene.sim.block
    centers, R = scene.true_eo()
    images = scene.images(centers, R)
    dgrid = Grid.covering(scene.grid.bounds, 2 * scene.gsd_m)
    z_ref = float(np.mean(scene.terrain.heights_m))
    heights, sig_z = [], []
    pairs = model_pairs(strips_from_pos(b))
    for left, right in pairs:
        m = make_model(left, right, centers, R, b.image_ids)
        geo = epipolar_geometry(m, images[left], images[right], z_ref)
        lft, vl = epipolar_image(geo, images[left], "left")
        rgt, vr = epipolar_image(geo, images[right], "right")
        heights.append(model_dsm(geo, match_pair(lft, rgt, vl, vr, SgbmOptions(disparity_range_px=64)), dgrid))
        pts = common_points(b, left, right)[0]
        sig_z.append(intersection_sigma_m(scene.sim.truth.points_m[pts], centers[[left, right]], R[[left, right]],
                                          b.camera, BLOCK.image_sigma_um * 1e-3)[:, 2])
    fused = fuse_dsms(heights, dgrid)
    x, y = dgrid.centres()
    truth = scene.sim.terrain.height(*np.broadcast_arrays(x, y))
    seen = fused.count > 0
    rmse = float(np.sqrt(np.mean((fused.median_m[seen] - truth[seen]) ** 2)))
    rep = dsm_report(fused, truth)
    assert abs(rep["rmse_m"] - rmse) < 1e-6 and rep["max_models"] == fused.count.max()
    sigma_tie = float(np.sqrt(np.mean(np.concatenate(sig_z) ** 2)))
    print(f"DSM RMSE {rmse:.3f} m over {seen.sum()} cells; tie-point height sigma {sigma_tie:.3f} m")
    assert rmse < 2 * sigma_tie, (rmse, sigma_tie)
    assert fused.count.max() <= len(pairs) and (fused.count >= 2).any()
    assert np.all(np.isfinite(fused.surface.heights_m))  # holes filled
    # the filled DSM serves the orthophoto: check points still within a ground pixel
    pix, _ = _mosaic(images, scene.grid, fused.surface)
    off = _check_offsets_px(scene, pix)
    assert np.sqrt(np.mean(np.sum(off**2, axis=1))) < 1.0


def test_tie_point_surface_serves_the_orthophoto(scene):
    b = scene.sim.block
    centers, R = scene.true_eo()
    xyz, n = space_intersection(b, centers, R)
    surf = surface_from_points(xyz[n >= 2], Grid.covering(scene.grid.bounds, 10.0))
    x, y = surf.grid.centres()
    err = surf.heights_m - scene.sim.terrain.height(*np.broadcast_arrays(x, y))
    print(f"tie-point surface RMSE {np.sqrt(np.mean(err**2)):.2f} m")
    pix, _ = _mosaic(scene.images(centers, R), scene.grid, surf)
    off = _check_offsets_px(scene, pix)
    assert np.sqrt(np.mean(np.sum(off**2, axis=1))) < 1.0


@pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")
def test_normalised_pair_has_no_y_parallax_and_is_written_with_its_geometry(scene, tmp_path):
    b = scene.sim.block
    centers, R = scene.true_eo()
    images = scene.images(centers, R)
    m = make_model(0, 1, centers, R, b.image_ids)
    geo = epipolar_geometry(m, images[0], images[1], float(np.mean(scene.terrain.heights_m)))
    lft, vl = epipolar_image(geo, images[0], "left")
    rgt, vr = epipolar_image(geo, images[1], "right")
    # the targets of the surveyed points in both normalised images: same row, to a small fraction of a pixel
    g = b.ground
    pts = scene.sim.truth.points_m[g.point_index]
    rows = []
    for c, x0 in ((m.center_left_m, geo.x0_left_mm), (m.center_right_m, geo.x0_right_mm)):
        v = (pts - c) @ m.R_normal
        xn, yn = -geo.focal_mm * v[:, 0] / v[:, 2], -geo.focal_mm * v[:, 1] / v[:, 2]
        rows.append(((geo.y0_mm - yn) / geo.pixel_mm, (xn - x0) / geo.pixel_mm))
    (rl, cl), (rr, cr) = rows
    inside = (cl > 20) & (cl < geo.width - 20) & (cr > 20) & (cr < geo.width - 20) & (rl > 20) & \
             (rl < geo.height - 20)
    assert inside.sum() >= 2
    off = chip_offsets(lft.astype(np.float32), rgt.astype(np.float32), np.column_stack([cl, rl])[inside],
                       half=8, search=int(np.abs(cl - cr)[inside].max()) + 4)
    ok = np.all(np.isfinite(off), axis=1)
    assert ok.sum() >= 2
    assert np.abs(off[ok, 1]).max() < 0.3  # y-parallax of the normalised pair, px
    assert np.abs(off[ok, 0] - (cr - cl)[inside][ok]).max() < 0.5  # x-parallax as the geometry predicts
    small = epipolar_geometry(m, images[0], images[1], float(np.mean(scene.terrain.heights_m)),
                              max_pixels=geo.width * geo.height // 3)
    assert small.pixel_mm == 2 * geo.pixel_mm and small.width * small.height <= geo.width * geo.height // 3
    files = write_epipolar_pair(tmp_path, m.name, lft, rgt, geo.to_dict(b.image_ids))
    import json

    meta = json.loads(files["json"].read_text())
    assert meta["left"] == b.image_ids[0] and meta["width_px"] == geo.width
    assert np.allclose(meta["R_normal_to_object"], m.R_normal)
    with rasterio.open(files["left"]) as ds:
        assert np.array_equal(ds.read(1), lft)


def test_mosaic_written_as_cloud_optimized_geotiff(scene, tmp_path):
    images = scene.images(*scene.true_eo())
    grid = scene.grid
    path = write_geotiff(tmp_path / "mosaic.tif", grid, "EPSG:32632",
                         ((w, p, s != NO_IMAGE) for w, p, s in rectified_tiles(Mosaic(images, grid, scene.terrain))),
                         count=1, dtype="uint8", nodata=0)
    with rasterio.open(path) as ds:
        assert ds.tags(ns="IMAGE_STRUCTURE").get("LAYOUT") == "COG"
        assert ds.crs.to_epsg() == 32632 and ds.nodata == 0
        assert ds.block_shapes[0] == (512, 512) and ds.compression.name.lower() == "deflate"
        assert len(ds.overviews(1)) >= 1
        assert Grid.from_transform(ds.transform, ds.width, ds.height) == grid
        a = ds.read(1)
    pix, seam = _mosaic(images, grid, scene.terrain)
    seen = seam != NO_IMAGE
    assert np.array_equal(a[seen], np.maximum(pix[seen], 1)) and np.all(a[~seen] == 0)
    # the same through write_mosaic, with the seam raster from the same pass
    files = write_mosaic(tmp_path / "m2.tif", Mosaic(images, grid, scene.terrain), "EPSG:32632",
                         seams_path=tmp_path / "seams.tif")
    with rasterio.open(files["mosaic"]) as ds, rasterio.open(files["seams"]) as ss:
        assert np.array_equal(ds.read(1), a) and np.array_equal(ss.read(1), seam) and ss.nodata == NO_IMAGE
    # windowed reading of what was written
    rd = RasterWindowReader(path)
    assert np.array_equal(rd(100, 200, 30, 40), a[100:130, 200:240])
    with pytest.raises(ValueError, match="outside"):
        rd(grid.height - 5, 0, 10, 10)


def test_local_ground_frame_maps_equal_direct_projection():
    from adjustment.camera import Camera, project
    from adjustment.frames import LocalFrame

    frame = LocalFrame.from_projected_block("EPSG:32632", [500000.0, 503000.0], [5400000.0, 5403000.0])
    cam = Camera(focal_mm=153.0)
    center = np.array([300.0, -200.0, 1500.0])
    R = rotation_from_angles(0.01, -0.02, 0.3)
    affine = np.array([[0.02, 0.0, -115.0], [0.0, -0.02, 115.0]])
    im = OrientedImage(name="t", read_window=lambda *a: None, size_px=(11500, 11500), pixel_film=affine, camera=cam,
                       center_m=center, R=R)
    from adjustment.frames import Geoid

    undulation = 31.5
    gf = local_ground_frame(frame, Geoid.constant(undulation))  # surface heights orthometric
    e0, n0, _ = frame.projected_from_local(np.array([[300.0, -200.0, 0.0]]))
    grid = Grid.covering((e0[0] - 400, n0[0] - 300, e0[0] + 400, n0[0] + 300), 2.0)
    x, y = grid.centres()
    x, y = np.broadcast_arrays(x, y)
    h = (40.0 + 10 * np.sin(x / 50.0) * np.cos(y / 70.0)).astype(np.float32)
    col, row, valid = pixel_maps(im, grid, h, gf)
    xyz = frame.local_from_projected(x.ravel(), y.ravel(), h.ravel().astype(float) + undulation)
    cr = as_pixel_film(affine).pixel_from_film(project(xyz, center, R, cam)).reshape(x.shape + (2,))
    assert valid.all()
    assert np.abs(col - cr[..., 0]).max() < 0.02 and np.abs(row - cr[..., 1]).max() < 0.02
    # and back: the grid position of an object point
    g = gf.to_grid(xyz[:3])
    assert np.allclose(g[:, 0], x.ravel()[:3], atol=1e-6) and np.allclose(g[:, 2], h.ravel()[:3], atol=1e-4)


def test_callable_pixel_film_equals_affine_path():
    from adjustment.camera import Camera

    affine = np.array([[0.0201, 0.0003, -114.0], [0.0002, -0.0199, 116.0]])
    exact = as_pixel_film(affine)
    curve = 1e-13  # a bilinear term too small to matter (< 0.001 px), large enough to leave the affine path

    def f(cr):
        cr = np.asarray(cr, float)
        return exact.film_from_pixel(cr) + curve * (cr[..., :1] * cr[..., 1:2])

    def g(xy):  # the inverse by fixed-point iteration
        xy = np.asarray(xy, float)
        cr = exact.pixel_from_film(xy)
        for _ in range(4):
            cr = exact.pixel_from_film(xy - curve * (cr[..., :1] * cr[..., 1:2]))
        return cr

    pf = as_pixel_film((f, g), (11400, 11600))
    assert pf.affine is None and exact.affine is not None
    cam = Camera(focal_mm=153.0, radial_k=(-2e-9, 1e-13, 0.0))
    kw = dict(name="t", read_window=lambda *a: None, size_px=(11400, 11600), camera=cam,
              center_m=np.array([0.0, 0.0, 1500.0]), R=rotation_from_angles(0.01, 0.02, 0.1))
    grid = Grid.covering((-500, -500, 500, 500), 5.0)
    h = np.full((grid.height, grid.width), 20.0, np.float32)
    a = pixel_maps(OrientedImage(pixel_film=affine, **kw), grid, h)
    b = pixel_maps(OrientedImage(pixel_film=(f, g), **kw), grid, h)
    assert np.abs(a[0] - b[0]).max() < 0.01 and np.abs(a[1] - b[1]).max() < 0.01


@pytest.mark.parametrize("translated", [False, True])
def test_projective_maps_equal_the_collinearity_in_double_precision(translated):
    """The ratio-of-linear-forms maps (affine pixel<->film, no distortion) against collinearity in float64;
    the general path (film mm, then pixels; forced by a distortion too small to matter, k1 r^3 < 1e-20 mm)
    agrees on validity. Tolerance: float32 rounding of 11,000-pixel coordinates, a sixth of the 1/32 pixel
    to which cv2.remap quantises the maps anyway."""
    from adjustment.camera import Camera, project

    from orthophoto import GroundFrame

    affine = np.array([[0.0201, 0.0003, -114.0], [0.0002, -0.0199, 116.0]])
    kw = dict(name="t", read_window=lambda *a: None, size_px=(11400, 11600), pixel_film=affine,
              center_m=np.array([1200.0, -800.0, 2300.0]), R=rotation_from_angles(0.04, -0.03, 2.1),
              film_bounds_mm=(-105.0, -108.0, 110.0, 104.0))
    cam = Camera(focal_mm=153.0, pp_mm=(0.012, -0.021))
    fast = OrientedImage(camera=cam, **kw)
    general = OrientedImage(camera=Camera(focal_mm=153.0, pp_mm=(0.012, -0.021), radial_k=(1e-30, 0.0, 0.0)),
                            **kw)
    grid = Grid.covering((-500, -2200, 2900, 600), 4.0)
    x, y = np.broadcast_arrays(*grid.centres())
    h = (150.0 + 60 * np.sin(x / 300.0) * np.cos(y / 410.0)).astype(np.float32)
    h[100:120, 200:260] = np.nan  # a hole in the surface
    off = np.array([300.0, -200.0, 10.0]) if translated else np.zeros(3)
    frame = GroundFrame()
    if translated:  # a ground frame that is not the identity takes the full-array branch
        frame = GroundFrame(object_from_grid=lambda x, y, z: np.stack(np.broadcast_arrays(
            np.asarray(x, float) - off[0], np.asarray(y, float) - off[1], np.asarray(z, float) - off[2]), axis=-1),
            grid_from_object=lambda xyz: np.asarray(xyz, float) + off)
    a = pixel_maps(fast, grid, h, frame)
    b = pixel_maps(general, grid, h, frame)
    xyz = np.stack([x.ravel(), y.ravel(), h.ravel().astype(float)], axis=-1) - off
    cr = as_pixel_film(affine).pixel_from_film(project(xyz, kw["center_m"], kw["R"], cam)).reshape(x.shape + (2,))
    assert (a[2] != b[2]).sum() <= 10 and a[2].sum() > 0.3 * a[2].size and not a[2][100:120, 200:260].any()
    assert not a[2].all()  # the film bounds and the scan's edges cut the grid
    v = a[2]
    assert np.abs(a[0] - cr[..., 0])[v].max() < 5e-3 and np.abs(a[1] - cr[..., 1])[v].max() < 5e-3


def test_grid_surface_and_fusion_helpers():
    g = Grid.covering((10.2, 20.0, 30.0, 41.0), 2.0)
    assert (g.x0_m, g.y0_m, g.width, g.height) == (10.0, 42.0, 10, 11)
    c, r = g.colrow_of_xy(g.x_of_col(3), g.y_of_row(5))
    assert abs(c - 3) < 1e-12 and abs(r - 5) < 1e-12
    s = Surface(np.arange(110, dtype=np.float32).reshape(11, 10), g)
    assert abs(float(s.sample_xy(g.x_of_col(2.5), g.y_of_row(4))) - (4 * 10 + 2.5)) < 1e-4
    holes = s.heights_m.copy()
    holes[3:6, 2:5] = np.nan
    filled = fill_holes(holes)
    assert np.all(np.isfinite(filled)) and np.array_equal(filled[~np.isnan(holes)], holes[~np.isnan(holes)])
    assert np.abs(filled[3:6, 2:5] - s.heights_m[3:6, 2:5]).max() < 15  # smooth, from the surroundings
    med, count = median_fuse([np.array([[1.0, np.nan]]), np.array([[3.0, np.nan]]), np.array([[2.0, 5.0]])])
    assert med[0, 0] == 2.0 and med[0, 1] == 5.0 and count.tolist() == [[3, 1]]
    with pytest.raises(GridError, match="empty"):
        Grid.covering((0, 0, 0, 1), 1.0)
    with pytest.raises(GridError, match="north-up"):
        Grid.from_transform((1.0, 0.2, 0.0, 0.0, -1.0, 0.0), 5, 5)
    with pytest.raises(OrthoError, match="rotation"):
        from adjustment.camera import Camera

        OrientedImage(name="bad", read_window=lambda *a: None, size_px=(10, 10), pixel_film=np.eye(2, 3),
                      camera=Camera(focal_mm=100.0), center_m=np.zeros(3), R=2 * np.eye(3))


def test_a_scan_held_in_memory_resamples_as_its_windows_do(scene):
    """sample_scan over a scan held whole in memory (pipeline.rasters._WholeScan: no source window, the maps
    used as they are) gives the pixels the windowed read gives, at scan borders and for partly valid maps
    (one and three bands), and both give OpenCV's remap of every cell, masked."""
    import dataclasses

    import cv2

    from orthophoto.rectify import sample_scan
    from pipeline.rasters import _WholeScan

    class Counted(_WholeScan):
        calls = 0

        def __call__(self, *window):
            Counted.calls += 1
            return super().__call__(*window)

    im = scene.images(*scene.true_eo())[0]
    w, h = im.size_px
    grey = np.asarray(im.read_window(0, 0, h, w))
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[0:200, 0:80].astype(np.float32)
    flag = {"cubic": cv2.INTER_CUBIC, "bilinear": cv2.INTER_LINEAR, "nearest": cv2.INTER_NEAREST}
    for pixels in (grey, np.dstack([grey, grey[::-1], grey[:, ::-1]])):
        whole = dataclasses.replace(im, read_window=Counted(pixels))
        windowed = dataclasses.replace(im, read_window=lambda r0, c0, hh, ww: pixels[r0:r0 + hh, c0:c0 + ww])
        # cubic taps past the scan's edges; then exact halves at an odd window origin (OpenCV's nearest rounds
        # halves to even: the same pixel only if the origin is even)
        far = (w - 0.55 - 0.9 * 79 - 0.2 * 199, h - 0.6 - 0.8 * 199, 0.9, 0.8)
        for c0, r0, sx, sy in ((-0.45, -0.3, 0.9, 0.8), far, (10.5, 20.5, 1.0, 1.0)):
            shear = 0.2 if sx != 1.0 else 0.0
            col = np.float32(c0) + np.float32(sx) * xx + np.float32(shear) * yy
            row = np.float32(r0) + np.float32(sy) * yy - np.float32(shear / 2) * xx
            row = np.maximum(row, np.float32(-0.5))
            # random holes, a footprint edge (diagonal) and strips of rows with no valid cell
            valid = ((rng.random(xx.shape) > 0.3) | (xx < 2)) & (xx < 90 - 0.4 * yy)
            valid[70:140] = False
            col[~valid & (rng.random(xx.shape) > 0.5)] = np.nan
            given = col.copy(), row.copy()
            for interp in ("cubic", "bilinear", "nearest"):
                for v in (valid, np.ones_like(valid)):
                    c = col if v is valid else np.nan_to_num(col)
                    a = sample_scan(whole, c, row, v, interp)
                    b = sample_scan(windowed, c, row, v, interp)
                    assert a.shape == b.shape and np.array_equal(a, b), interp
                    ref = cv2.remap(pixels, np.where(v, c, -10).astype(np.float32),
                                    np.where(v, row, -10).astype(np.float32), flag[interp],
                                    borderMode=cv2.BORDER_REPLICATE).reshape(a.shape)
                    assert np.array_equal(a, np.where(v.reshape(v.shape + (1,) * (a.ndim - 2)), ref, 0)), interp
            assert np.array_equal(col, given[0], equal_nan=True) and np.array_equal(row, given[1])  # maps kept
    assert Counted.calls == 0  # every call resampled the whole scan (no window read)


def test_coarse_orthophoto_is_averaged_and_split_reads_are_identical(scene):
    from orthophoto.rectify import sample_scan

    im = scene.images(*scene.true_eo())[0]
    k = 4
    cx, cy = im.center_m[:2]
    coarse = Grid.covering((cx - 300, cy - 300, cx + 300, cy + 300), k * scene.gsd_m)
    heights = scene.terrain.sample_grid(coarse)
    col, row, valid = pixel_maps(im, coarse, heights)
    assert valid.all()
    a = sample_scan(im, col, row, valid, "bilinear")
    b = sample_scan(im, col, row, valid, "bilinear", max_source_px=64 * 64)  # many small reads
    assert np.array_equal(a, b)
    # against the true ground averaged over each coarse cell: averaging beats point sampling (aliasing)
    fine = Grid(coarse.x0_m, coarse.y0_m, coarse.cell_m / k, coarse.width * k, coarse.height * k)
    truth = true_orthophoto(scene.texture, fine).reshape(coarse.height, k, coarse.width, k).mean(axis=(1, 3))
    import cv2

    src = np.asarray(im.read_window(0, 0, im.size_px[1], im.size_px[0]))
    point = cv2.remap(src, col, row, cv2.INTER_LINEAR)  # what a point-sampling rectifier gives

    def misfit(x):  # residual RMS after the film's tone curve (a linear fit) is taken out
        A = np.column_stack([x.ravel().astype(float), np.ones(x.size)])
        coef, *_ = np.linalg.lstsq(A, truth.ravel(), rcond=None)
        return float(np.sqrt(np.mean((A @ coef - truth.ravel()) ** 2)))

    print(f"coarse orthophoto misfit: averaged {misfit(a):.2f} DN, point-sampled {misfit(point):.2f} DN")
    assert misfit(a) < 0.8 * misfit(point)


@pytest.mark.parametrize("model", ["affine", "projective"])
def test_inner_orientation_objects_rectify_like_the_exact_scan_affine(scene, model):
    from adjustment.interior import fit_interior

    b = scene.sim.block
    g = scene.geometries[0]
    cam = b.camera
    # the fiducials where the scan's exact affine puts them: the fit recovers that affine
    colrow = g.pixel_from_film_xy(cam.fiducials_mm)
    io = fit_interior(colrow, cam.fiducials_mm, model=model, fiducial_ids=cam.fiducial_ids, image=b.image_ids[0])
    centers, R = scene.true_eo()
    exact = scene.images(centers, R)[0]
    fitted = OrientedImage(name=exact.name, read_window=exact.read_window, size_px=exact.size_px, pixel_film=io,
                           camera=cam, center_m=centers[0], R=R[0], film_bounds_mm=FILM_BOUNDS_MM)
    if model == "affine":  # fitted to an exact affine, the projective one is affine too (and may take that path)
        assert fitted.pf.affine is not None
    win = Grid.covering((centers[0, 0] - 200, centers[0, 1] - 200, centers[0, 0] + 200, centers[0, 1] + 200),
                        scene.gsd_m)
    h = scene.terrain.sample_grid(win)
    a, b_ = pixel_maps(exact, win, h), pixel_maps(fitted, win, h)
    assert np.array_equal(a[2], b_[2])
    assert np.abs(a[0] - b_[0]).max() < 1e-3 and np.abs(a[1] - b_[1]).max() < 1e-3


def test_write_orthophotos_concurrently_equals_one_by_one(scene, tmp_path):
    from pipeline.rasters import write_orthophotos

    images = scene.images(*scene.true_eo())[:3]
    jobs = []
    for im in images:
        cx, cy = im.center_m[:2]
        g = Grid.covering((cx - 400, cy - 300, cx + 400, cy + 300), scene.gsd_m)
        jobs.append((im, g, scene.terrain, tmp_path / f"{im.name}.tif"))
    par = write_orthophotos(jobs, "EPSG:32632", workers=2)
    seq = write_orthophotos([(i, g, s, p.with_name("seq_" + p.name)) for i, g, s, p in jobs], "EPSG:32632",
                            workers=1)
    for a, b in zip(par, seq):
        with rasterio.open(a) as da, rasterio.open(b) as db:
            assert da.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG"
            x = da.read(1)
            assert np.array_equal(x, db.read(1)) and (x > 0).mean() > 0.9


def test_mosaic_in_a_translated_ground_frame_equals_the_identity_mosaic(scene):
    from orthophoto import GroundFrame

    off = np.array([400000.0, 5300000.0, -20.0])  # grid = object + off (a projected CRS over a local frame)
    gf = GroundFrame(object_from_grid=lambda x, y, h: np.stack(np.broadcast_arrays(
                         np.asarray(x, float) - off[0], np.asarray(y, float) - off[1], np.asarray(h, float) - off[2]),
                         axis=-1),
                     grid_from_object=lambda xyz: np.asarray(xyz, float) + off)
    images = scene.images(*scene.true_eo())
    base = scene.grid.window(500, 500, 700, 900)
    shifted = Grid(base.x0_m + off[0], base.y0_m + off[1], base.cell_m, base.width, base.height)
    t = scene.terrain
    surf = Surface(t.heights_m + np.float32(off[2]),
                   Grid(t.grid.x0_m + off[0], t.grid.y0_m + off[1], t.grid.cell_m, t.grid.width, t.grid.height))
    a, sa = _mosaic(images, base, t)
    pix = np.zeros_like(a)
    seam = np.full_like(sa, NO_IMAGE)
    for (r0, c0, h, w), p, s in rectified_tiles(Mosaic(images, shifted, surf, frame=gf), window_cells=256):
        pix[r0:r0 + h, c0:c0 + w] = p
        seam[r0:r0 + h, c0:c0 + w] = s
    assert (seam == sa).mean() > 0.999
    same = (seam == sa) & (sa != NO_IMAGE)
    d = np.abs(pix[same].astype(int) - a[same].astype(int))  # float32 maps of other magnitudes: rounding only
    assert d.mean() < 0.05 and np.percentile(d, 99.9) <= 1
