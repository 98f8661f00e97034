"""Orthophoto throughput (output megapixels per second) and peak memory, side by side with `orthority`.

Inputs: the NGI aerial frames, orientations and DEM of ../shared/data/orthority-ngi-odm. Both tools
orthorectify every frame onto the same output grid (orthority's own choice at the given resolution), with
the same resampling (cubic image, bilinear DEM), deflate compression and overviews, each in a subprocess
of its own so that the peak resident memory (ru_maxrss) is the tool's alone. orthority runs in the
gitignored venv .venv-orthority (``python -m venv .venv-orthority && .venv-orthority/bin/pip install
orthority``); it is a reference only, never a dependency of filmtri.
"""

from __future__ import annotations

import csv
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "orthority-ngi-odm"
ORTHORITY_PYTHON = ROOT / ".venv-orthority" / "bin" / "python"

NGI_FOCAL_MM = 120.0
NGI_SENSOR_MM = (92.16, 165.888)  # io/ngi_int_param.yaml

_ORTHORITY_WORKER = r"""
import json, resource, sys, time, warnings
warnings.simplefilter("ignore")
from orthority.camera import FrameCamera
from orthority.ortho import Ortho
spec = json.load(open(sys.argv[1]))
out = []
t_all = time.perf_counter()
ru0 = resource.getrusage(resource.RUSAGE_SELF)
for im in spec["images"]:
    cam = FrameCamera(tuple(im["size_px"]), spec["focal_mm"], tuple(spec["sensor_mm"]), 0.0, 0.0,
                      xyz=tuple(im["xyz"]), opk=tuple(im["opk_rad"]))
    t0 = time.perf_counter()
    Ortho(im["src"], spec["dem"], cam, crs=spec["crs"]).process(
        im["out"], resolution=(spec["resolution"], spec["resolution"]), interp=spec["interp"],
        dem_interp="bilinear", compress="deflate", write_mask=False, build_ovw=True, overwrite=True,
        driver=spec["driver"])
    out.append(time.perf_counter() - t0)
ru = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"seconds": out, "total_seconds": time.perf_counter() - t_all,
                  "cpu_seconds": ru.ru_utime + ru.ru_stime - ru0.ru_utime - ru0.ru_stime,
                  "maxrss_mb": ru.ru_maxrss / 1024}))
"""


def ngi_table(data: Path = DATA) -> list[dict]:
    """The NGI frames: name, scan path, position (m) and omega/phi/kappa (rad) from io/ngi_xyz_opk.csv."""
    rows = []
    with open(data / "io" / "ngi_xyz_opk.csv", newline="") as f:
        for r in csv.DictReader(f):
            rows.append({"name": r["filename"], "src": str(data / "ngi" / f"{r['filename']}.tif"),
                         "xyz": [float(r["x"]), float(r["y"]), float(r["z"])],
                         "opk_rad": [math.radians(float(r[k])) for k in ("omega", "phi", "kappa")]})
    return rows


def ngi_crs(data: Path = DATA) -> str:
    """The NGI world CRS (proj string of io/ngi_xyz_opk.prj)."""
    return (data / "io" / "ngi_xyz_opk.prj").read_text().strip()


def ngi_images(data: Path = DATA):
    """OrientedImage per NGI frame: a window reader on the GeoTIFF, pixel->film affine and PATB omega-phi-kappa."""
    from adjustment.camera import Camera
    from adjustment.rotation import AngleConvention, rotation_from_angles
    from orthophoto import OrientedImage
    from pipeline.rasters import RasterWindowReader

    cam = Camera(name="Intergraph DMC", focal_mm=NGI_FOCAL_MM, format_mm=NGI_SENSOR_MM)
    out = []
    for r in ngi_table(data):
        reader = RasterWindowReader(r["src"])
        w, h = reader.size_px
        px = NGI_SENSOR_MM[0] / w  # square pixels of 0.144 mm; principal point at the image centre
        affine = np.array([[px, 0.0, -0.5 * (w - 1) * px], [0.0, -px, 0.5 * (h - 1) * px]])
        omega, phi, kappa = r["opk_rad"]
        R = rotation_from_angles(phi, omega, kappa, conv=AngleConvention.OMEGA_PHI_KAPPA)
        out.append(OrientedImage(name=r["name"], read_window=reader, size_px=(w, h), pixel_film=affine,
                                 camera=cam, center_m=np.array(r["xyz"]), R=R))
    return out


def run_orthority(out_dir: Path, resolution: float, interp: str = "cubic", driver: str = "cog", data: Path = DATA
                  ) -> dict:
    """Orthorectify every NGI frame with orthority (its venv, a subprocess); timings, peak memory, outputs."""
    if not ORTHORITY_PYTHON.exists():
        raise FileNotFoundError(f"{ORTHORITY_PYTHON} is absent; python -m venv .venv-orthority && "
                                ".venv-orthority/bin/pip install orthority")
    out_dir.mkdir(parents=True, exist_ok=True)
    images = ngi_table(data)
    import rasterio

    for im in images:
        with rasterio.open(im["src"]) as ds:
            im["size_px"] = [ds.width, ds.height]
        im["out"] = str(out_dir / f"{im['name']}_orthority.tif")
    spec = {"images": images, "dem": str(data / "ngi" / "dem.tif"), "crs": ngi_crs(data), "resolution": resolution,
            "interp": interp, "driver": driver, "focal_mm": NGI_FOCAL_MM, "sensor_mm": list(NGI_SENSOR_MM)}
    (out_dir / "spec.json").write_text(json.dumps(spec))
    (out_dir / "worker.py").write_text(_ORTHORITY_WORKER)
    p = subprocess.run([str(ORTHORITY_PYTHON), str(out_dir / "worker.py"), str(out_dir / "spec.json")],
                       capture_output=True, text=True, timeout=600)
    if p.returncode != 0:
        raise RuntimeError(f"orthority failed: {p.stderr[-2000:]}")
    res = json.loads(p.stdout.strip().splitlines()[-1])
    res["outputs"] = [im["out"] for im in images]
    return res


def filmtri_orthos(out_dir: Path, grids: list, interp: str = "cubic", data: Path = DATA, workers: int = 2,
                   level: int | None = None) -> list[Path]:
    """Orthorectify every NGI frame with filmtri onto the given grids (one per frame), as COG files."""
    import rasterio

    from pipeline.rasters import read_surface, write_orthophotos

    crs = rasterio.crs.CRS.from_string(ngi_crs(data))
    jobs = [(im, grid, read_surface(data / "ngi" / "dem.tif", grid.bounds)[0], out_dir / f"{im.name}_filmtri.tif")
            for im, grid in zip(ngi_images(data), grids)]
    return write_orthophotos(jobs, crs, workers=workers, interp=interp, level=level)


def _filmtri_worker(spec_path: str) -> None:
    """Subprocess entry: orthorectify with filmtri onto the grids in a spec file; print timing and memory."""
    from orthophoto import Grid

    spec = json.loads(Path(spec_path).read_text())
    grids = [Grid(*g) for g in spec["grids"]]
    t0 = time.perf_counter()
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    filmtri_orthos(Path(spec["out_dir"]), grids, spec["interp"], Path(spec["data"]), level=spec["level"])
    ru = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"total_seconds": time.perf_counter() - t0,
                      "cpu_seconds": ru.ru_utime + ru.ru_stime - ru0.ru_utime - ru0.ru_stime,
                      "maxrss_mb": ru.ru_maxrss / 1024}))


def grids_of(paths) -> list:
    """The output grids of existing orthophoto files."""
    import rasterio

    from orthophoto import Grid

    out = []
    for p in paths:
        with rasterio.open(p) as ds:
            out.append(Grid.from_transform(ds.transform, ds.width, ds.height))
    return out


def run_filmtri(out_dir: Path, grids: list, interp: str = "cubic", data: Path = DATA, level: int | None = None
                ) -> dict:
    """filmtri in a subprocess onto the given grids: timing and peak memory."""
    out_dir.mkdir(parents=True, exist_ok=True)
    spec = {"grids": [[g.x0_m, g.y0_m, g.cell_m, g.width, g.height] for g in grids], "out_dir": str(out_dir),
            "interp": interp, "data": str(data), "level": level}
    (out_dir / "filmtri_spec.json").write_text(json.dumps(spec))
    p = subprocess.run([sys.executable, "-m", "benchmarks.bench_orthophoto", "--worker",
                        str(out_dir / "filmtri_spec.json")], capture_output=True, text=True, timeout=600, cwd=ROOT)
    if p.returncode != 0:
        raise RuntimeError(f"filmtri worker failed: {p.stderr[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main() -> None:
    """Print throughput (output MP/s) and peak memory of filmtri and orthority on the NGI frames."""
    if not DATA.exists():
        print(f"skipped: {DATA} is absent")
        return
    if not ORTHORITY_PYTHON.exists():
        print(f"skipped: {ORTHORITY_PYTHON} is absent (python -m venv .venv-orthority && "
              ".venv-orthority/bin/pip install orthority)")
        return
    gsd = 5.64  # the frames' ground pixel (m), as orthority's auto resolution finds it
    print("same inputs, same output grids and settings (cubic image, bilinear DEM, deflate, overviews); "
          "best wall time of 3 runs; CPU = user + system seconds of the run; 'fast' = filmtri with bilinear "
          "resampling and deflate level 1 (other settings than orthority's, for reference)")
    print(f"{'res m':>6} {'tool':>17} {'MP':>6} {'wall s':>7} {'MP/s':>6} {'CPU s':>6} {'MP/CPU s':>8} "
          f"{'peak MB':>7}")
    for res in (gsd, gsd / 4):
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            rows = {}
            for driver in ("gtiff", "cog"):
                runs = [run_orthority(tmp / f"orthority_{driver}", res, driver=driver) for _ in range(3)]
                rows[f"orthority {driver}"] = min(runs, key=lambda r: r["total_seconds"])
            grids = grids_of(rows["orthority cog"]["outputs"])
            mp = sum(g.width * g.height for g in grids) / 1e6
            rows["filmtri cog"] = min((run_filmtri(tmp / "filmtri", grids) for _ in range(3)),
                                      key=lambda r: r["total_seconds"])
            rows["filmtri cog fast"] = min((run_filmtri(tmp / "filmtri_fast", grids, "bilinear", level=1)
                                            for _ in range(3)), key=lambda r: r["total_seconds"])
            for name, r in rows.items():
                print(f"{res:6.2f} {name:>17} {mp:6.2f} {r['total_seconds']:7.2f} {mp / r['total_seconds']:6.2f} "
                      f"{r['cpu_seconds']:6.2f} {mp / r['cpu_seconds']:8.2f} {r['maxrss_mb']:7.0f}")
            for ref in ("orthority gtiff", "orthority cog"):
                for mine in ("filmtri cog", "filmtri cog fast"):
                    o, f = rows[ref], rows[mine]
                    print(f"{'':6} {mine} over {ref}: {o['total_seconds'] / f['total_seconds']:.2f} x wall, "
                          f"{o['cpu_seconds'] / f['cpu_seconds']:.2f} x CPU")

if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        _filmtri_worker(sys.argv[2])
    else:
        main()
