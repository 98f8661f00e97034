"""Real data: NGI aerial frames with orientations and a DEM (../shared/data/orthority-ngi-odm) orthorectified by
filmtri, compared with the `orthority` package (a reference in the gitignored venv .venv-orthority) and
checked for consistency between overlapping frames."""

from __future__ import annotations

import numpy as np
import pytest
import rasterio

from conftest import shared_data

from benchmarks.bench_orthophoto import (ORTHORITY_PYTHON, filmtri_orthos, grids_of, ngi_crs, ngi_images,
                                         run_orthority)
from orthophoto import NO_IMAGE, Mosaic, orthophoto_grid, rectified_tiles, rectify_image
from orthophoto.quality import lattice_offsets
from pipeline.rasters import read_surface, write_geotiff

GSD_M = 5.64  # the frames' ground pixel


@pytest.fixture(scope="module")
def ngi():
    return shared_data("orthority-ngi-odm")


def _grey(path):
    with rasterio.open(path) as ds:
        a = ds.read().astype(np.float32)
    return a.mean(axis=0), np.all(a > 0, axis=0)


def test_ngi_orthos_agree_with_orthority_within_half_a_ground_pixel(ngi, tmp_path):
    if not ORTHORITY_PYTHON.exists():
        pytest.skip(f"{ORTHORITY_PYTHON} is absent (python -m venv .venv-orthority && "
                    ".venv-orthority/bin/pip install orthority)")
    ref = run_orthority(tmp_path / "orthority", GSD_M, data=ngi)
    grids = grids_of(ref["outputs"])
    ours = filmtri_orthos(tmp_path / "filmtri", grids, data=ngi)
    for theirs, mine in zip(ref["outputs"], ours):
        b, vb = _grey(theirs)
        a, va = _grey(mine)
        both = va & vb
        assert both.sum() > 0.95 * vb.sum()  # the same footprint
        off = lattice_offsets(b, a, both, step=40)
        assert len(off) > 100
        rms = float(np.sqrt(np.mean(np.sum(off**2, axis=1))))
        print(f"{mine.name}: offset to orthority RMS {rms:.3f} px over {len(off)} chips, "
              f"mean |grey difference| {np.abs(a - b)[both].mean():.2f} DN")
        assert rms < 0.5, rms
        assert np.abs(a - b)[both].mean() < 2.0


def test_ngi_overlapping_frames_agree(ngi):
    images = ngi_images(ngi)
    dem, _ = read_surface(ngi / "ngi" / "dem.tif")
    grid = orthophoto_grid(images, dem, cell_m=2 * GSD_M)
    orthos = []
    for im in images:
        a = np.zeros((grid.height, grid.width), np.float32)
        v = np.zeros(a.shape, bool)
        for (r0, c0, h, w), p, val in rectify_image(im, grid, dem, workers=2):
            a[r0:r0 + h, c0:c0 + w] = p.mean(axis=-1)
            v[r0:r0 + h, c0:c0 + w] = val
        orthos.append((a, v))
    # same strip (05_0182/05_0184, 06_0251/06_0253) and across strips
    for i, j in ((0, 1), (2, 3), (0, 3), (1, 2)):
        off = lattice_offsets(orthos[i][0], orthos[j][0], orthos[i][1] & orthos[j][1], step=24, search=6)
        assert len(off) >= 30, (images[i].name, images[j].name)
        rms = float(np.sqrt(np.mean(np.sum(off**2, axis=1))))
        assert rms < 0.5, (images[i].name, images[j].name, rms)


def test_ngi_mosaic_as_cog_in_the_project_crs(ngi, tmp_path):
    images = ngi_images(ngi)
    dem, dem_crs = read_surface(ngi / "ngi" / "dem.tif")
    grid = orthophoto_grid(images, dem, cell_m=4 * GSD_M)
    crs = rasterio.crs.CRS.from_string(ngi_crs(ngi))
    seams = np.full((grid.height, grid.width), NO_IMAGE, np.uint16)

    def tiles():
        for (r0, c0, h, w), pix, seam in rectified_tiles(Mosaic(images, grid, dem), window_cells=256, workers=2):
            seams[r0:r0 + h, c0:c0 + w] = seam
            yield (r0, c0, h, w), pix, seam != NO_IMAGE

    path = write_geotiff(tmp_path / "ngi_mosaic.tif", grid, crs, tiles(), count=3, dtype="uint8", nodata=0,
                         block=256)
    assert set(np.unique(seams)) == {0, 1, 2, 3, NO_IMAGE}
    with rasterio.open(path) as ds:
        assert ds.tags(ns="IMAGE_STRUCTURE").get("LAYOUT") == "COG"
        assert ds.crs == crs and dem_crs is not None
        assert ds.count == 3 and ds.nodata == 0 and ds.overviews(1)
        a = ds.read()
    covered = np.all(a > 0, axis=0)
    assert np.array_equal(covered, seams != NO_IMAGE)


def _ngi_project(ngi, folder):
    """A project of the NGI frames from their documented inputs: a digital camera (io/ngi_int_param.yaml: 120 mm,
    92.16 x 165.888 mm sensor; the frames are 640 x 1152 px exports of its 7680 x 13824 px of 12 um), the four
    GeoTIFFs as scans, the DEM and the CRS of io/ngi_xyz_opk.prj."""
    folder.mkdir(parents=True)
    (folder / "camera.toml").write_text('[camera]\nname = "Intergraph DMC"\nkind = "digital"\nfocal_length_mm = 120.0\n'
                                        '\n[sensor]\nsize_px = [7680, 13824]\npixel_pitch_um = 12.0\n')
    scans = sorted(str(p) for p in (ngi / "ngi").glob("3324c_*_RGB.tif"))
    (folder / "project.toml").write_text(
        f'[project]\nname = "ngi"\ncrs = "{ngi_crs(ngi)}"\nwork_dir = "work"\n\n[inputs]\ncamera = "camera.toml"\n'
        f'scans = {scans!r}\n\n[orthophoto]\ndem = "{ngi / "ngi" / "dem.tif"}"\ncell_m = {GSD_M}\n'.replace("'", '"'))
    return folder / "project.toml"


def test_ngi_orthorectify_in_one_command_agrees_with_orthority(ngi, tmp_path):
    """Issue 18: `pipeline orthorectify` from given orientations (orthority's io/ngi_xyz_opk.csv) and the DEM, no
    matching or adjustment: each orthophoto within 0.1 ground pixel of orthority's (ours resampled onto their
    grid for the comparison)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from rasterio.warp import Resampling, reproject

    if not ORTHORITY_PYTHON.exists():
        pytest.skip(f"{ORTHORITY_PYTHON} is absent (make bench installs it)")
    project = _ngi_project(ngi, tmp_path / "p")
    root = Path(__file__).resolve().parents[1]
    p = subprocess.run([sys.executable, "-m", "pipeline", "--json", "orthorectify", str(project), "--orientations",
                        str(ngi / "io" / "ngi_xyz_opk.csv")], cwd=root, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    out = json.loads(p.stdout)
    folder = Path(out["folder"])
    assert out["n_images"] == 4 and (folder / "mosaic.tif").is_file()
    ref = run_orthority(tmp_path / "orthority", GSD_M, data=ngi)
    for theirs in ref["outputs"]:
        name = Path(theirs).name.removesuffix("_orthority.tif")
        mine = folder / f"{name}.tif"
        with rasterio.open(theirs) as t, rasterio.open(mine) as m:
            b = t.read().astype(np.float32)
            a = np.zeros_like(b)
            for k in range(b.shape[0]):
                reproject(m.read(k + 1).astype(np.float32), a[k], src_transform=m.transform, src_crs=m.crs,
                          dst_transform=t.transform, dst_crs=t.crs, resampling=Resampling.cubic, src_nodata=0,
                          dst_nodata=0)
        vb, va = np.all(b > 0, axis=0), np.all(a > 0, axis=0)
        both = va & vb
        assert both.sum() > 0.9 * vb.sum()
        off = lattice_offsets(b.mean(axis=0), a.mean(axis=0), both, step=40)
        rms = float(np.sqrt(np.mean(np.sum(off**2, axis=1))))
        print(f"{name}: orthorectify vs orthority RMS {rms:.3f} px over {len(off)} chips")
        assert len(off) > 100 and rms < 0.1, rms
