"""Readers of the documented formats: camera files (Brown or a report's radial table, film or digital),
measurement tables, comment lines, and the errors they give."""

from __future__ import annotations

import numpy as np
import pytest

from adjustment.camera import distortion_mm
from pipeline.errors import InputError
from pipeline.readers import read_camera, read_film_points, read_gcps, read_image_points_px, read_pos

FILM = """[camera]
name = "RC30"
focal_length_mm = 153.84
ppa_mm = [0.01, -0.02]
ppbs_mm = [0.008, -0.011]
format_mm = [230, 230]

[distortion]
radius_mm = [{r}]
distortion_um = [{d}]

[fiducials]
ids = ["1", "2", "3", "4"]
xy_mm = [[-110, 110], [110, 110], [110, -110], [-110, -110]]
mark = {{ shape = "cross", diameter_mm = 1.0, line_mm = 0.1, polarity = "dark" }}
"""


def test_camera_radial_table_fit(tmp_path):
    k_true = (-2.0e-9, 1.0e-13, -1.0e-18)
    r = np.arange(10.0, 161.0, 10.0)
    dr_um = 1e3 * (k_true[0] * r**3 + k_true[1] * r**5 + k_true[2] * r**7)
    p = tmp_path / "camera.toml"
    p.write_text(FILM.format(r=", ".join(map(repr, r.tolist())), d=", ".join(map(repr, dr_um.tolist()))))
    cf = read_camera(p)
    cam = cf.camera
    assert cam.pp_mm == (0.008, -0.011) and cf.ppa_mm == (0.01, -0.02)  # ppbs is the model's centre
    # the fitted polynomial reproduces the table to 0.01 um
    xy = np.column_stack([r, np.zeros_like(r)])
    np.testing.assert_allclose(distortion_mm(xy, cam.radial_k, (0, 0))[:, 0] * 1e3, dr_um, atol=1e-2)
    assert cf.mark["shape"] == "cross" and cam.fiducial_ids == ("1", "2", "3", "4")


def test_digital_camera(tmp_path):
    p = tmp_path / "camera.toml"
    p.write_text('[camera]\nkind = "digital"\nfocal_length_mm = 120.0\nformat_mm = [79.72, 116.96]\n'
                 '[sensor]\nsize_px = [8858, 12996]\npixel_pitch_um = 9.0\n')
    cf = read_camera(p)
    assert cf.kind == "digital" and cf.camera.sensor_px == (8858, 12996) and cf.camera.pixel_pitch_um == 9.0
    assert len(cf.camera.fiducial_ids) == 0


def test_camera_errors(tmp_path):
    p = tmp_path / "camera.toml"
    p.write_text('[camera]\nfocal_length_mm = 150\nformat_mm = [230, 230]\nfocus = 1\n')
    with pytest.raises(InputError, match=r"camera.toml:4: \[camera\] unknown key 'focus'"):
        read_camera(p)
    # a film camera without [fiducials] reads (film-mm projects need none); scans then need them (the inner
    # orientation's validation, tests/test_bad_inputs.py)
    p.write_text('[camera]\nfocal_length_mm = 150\nformat_mm = [230, 230]\n')
    assert read_camera(p).camera.fiducial_ids == ()
    p.write_text('[camera]\nfocal_length_mm = 150\nformat_mm = [230, 230]\nfiducials = 3\n')
    with pytest.raises(InputError, match="unknown key 'fiducials'"):
        read_camera(p)


def test_tables_with_comments_and_defaults(tmp_path):
    p = tmp_path / "m.csv"
    p.write_text("# measured by hand\npoint,image,col_px,row_px\nA,img1,10.5,20.25\n\n# more\nB,img1,30,40\n")
    t = read_image_points_px(p, default_sigma_px=0.4)
    assert t.point_ids == ["A", "B"] and t.lines == [3, 6]
    np.testing.assert_allclose(t.sigma, 0.4)
    p.write_text("point,image,x_mm,y_mm,sigma_um\nA,img1,1.0,2.0,5\nA,img1,1.0,2.0,5\n")
    with pytest.raises(InputError, match=r"m.csv:3: duplicate measurement"):
        read_film_points(p)
    p.write_text("point,image,x_mm,y_mm,sigma_um\nA,img1,1.0,2.0,0\n")
    with pytest.raises(InputError, match=r"m.csv:2: sigma_um must be positive"):
        read_film_points(p)


def test_pos_variants(tmp_path):
    p = tmp_path / "pos.csv"
    p.write_text("image,time_s,x_m,y_m,z_m,omega_gon,phi_gon,kappa_gon\na,0,1,2,3,100,0,0\n")
    t = read_pos(p)
    np.testing.assert_allclose(t.angles_rad[0], [0.0, np.pi / 2, 0.0])  # stored as (phi, omega, kappa)
    assert t.strip is None and t.sigma_xyz_m is None
    p.write_text("image,time_s,lat_deg,lon_deg,h_m,phi_deg,omega_deg,kappa_deg\na,0,7.7,148.5,1000,0,0,0\n")
    assert read_pos(p).position_kind == "geodetic"
    p.write_text("image,time_s,lat_deg,lon_deg,h_m,phi_deg,omega_deg,kappa_deg\na,0,148.5,7.7,1000,0,0,0\n")
    with pytest.raises(InputError, match=r"pos.csv:2: lat_deg 148.5 is beyond \+/-90: are lat_deg and lon_deg swapped"):
        read_pos(p)
    p.write_text("image,time_s,x_m,y_m,z_m,phi_deg,omega_deg\na,0,1,2,3,0,0\n")
    with pytest.raises(InputError, match="missing kappa"):
        read_pos(p)


def test_gcp_fixed_and_roles(tmp_path):
    p = tmp_path / "g.csv"
    p.write_text("id,x_m,y_m,z_m,role\nA,1,2,3,control\nB,4,5,6,check\n")
    g = read_gcps(p)
    np.testing.assert_array_equal(g.sigma_xyz_m, 0.0)
    assert g.is_check.tolist() == [False, True]


def test_probe_scan_finds_truncated_jpeg_and_png_from_their_end_marker(tmp_path):
    """JPEG and PNG decode sequentially, so the import checks their end marker instead of decoding them."""
    import cv2

    from pipeline.scans import probe_scan

    img = (np.random.default_rng(1).random((300, 400)) * 255).astype(np.uint8)
    for suffix in (".jpg", ".png"):
        good = tmp_path / f"good{suffix}"
        cv2.imwrite(str(good), img)
        info = probe_scan(good)
        assert info["status"] == "ok" and (info["width"], info["height"]) == (400, 300)
        cut = tmp_path / f"cut{suffix}"
        cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
        assert probe_scan(cut)["status"].startswith("unreadable: truncated (no end-of-image marker")


def test_window_reader_decodes_a_jpeg_once_and_cuts_the_same_windows(tmp_path):
    """A JPEG has no random access: the reader decodes it on the first window and serves the windows from
    memory, equal to rasterio's own (boundless) window reads; a tiled TIFF stays window by window."""
    import cv2
    import rasterio
    from rasterio.windows import Window

    from pipeline.scans import WindowReader

    img = (np.random.default_rng(2).random((1500, 1200)) * 255).astype(np.uint8)
    path = tmp_path / "frame.jpg"
    cv2.imwrite(str(path), img)
    with WindowReader(path) as r, rasterio.open(path) as ds:
        assert r.sequential
        for row0, col0, h, w in [(0, 0, 64, 64), (700, 300, 33, 47), (1480, 1190, 40, 40), (-5, -7, 20, 30)]:
            ref = ds.read(1, window=Window(col0, row0, w, h), boundless=True, fill_value=0)
            np.testing.assert_array_equal(r(row0, col0, h, w), ref)
    tif = tmp_path / "tiled.tif"
    with rasterio.open(tif, "w", driver="GTiff", width=1200, height=1500, count=1, dtype="uint8", tiled=True,
                       blockxsize=256, blockysize=256, compress="deflate") as ds:
        ds.write(img, 1)
    with WindowReader(tif) as r:
        assert not r.sequential
        np.testing.assert_array_equal(r(700, 300, 33, 47), img[700:733, 300:347])
