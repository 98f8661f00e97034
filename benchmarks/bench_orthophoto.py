"""Orthophoto throughput (output megapixels per second), peak memory and agreement, side by side with `orthority`.

Inputs: the NGI aerial frames, orientations and DEM of ../shared/data/orthority-ngi-odm. Both tools
orthorectify every frame onto the same output grid (orthority's own choice at the given resolution), each in
a subprocess of its own so that the peak resident memory (VmHWM) is the tool's alone; runs alternate
between the tools and repeat, each into a new folder (replacing last run's files costs both tools a file
system flush: ext4 forces the data of a file written over another out at close or rename). orthority runs
in the gitignored venv .venv-orthority (``python -m venv .venv-orthority && .venv-orthority/bin/pip install
orthority``); it is a reference only, never a dependency of filmtri.

orthority keeps its defaults except where the settings must be equal: ``dem_interp="bilinear"`` (its default
is cubic; filmtri samples the DEM bilinearly), ``compress="deflate"`` and ``write_mask=False`` (its default for
uint8 is lossy JPEG with an internal mask; filmtri writes lossless with nodata 0), the same resolution, and
both drivers (its default GTiff, and COG as filmtri writes). Image resampling cubic (orthority's default),
512-pixel tiles, average overviews, no predictor (both COG defaults). A second setting, ZSTD level 1, is
given to both tools alike (orthority through creation options equal to its own COG profile).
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

from benchmarks.figures import record
from benchmarks.memory import peak_rss_mb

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
        dem_interp="bilinear", compress=spec["compress"], write_mask=False, build_ovw=True, overwrite=True,
        driver=spec["driver"], creation_options=spec["creation_options"])
    out.append(time.perf_counter() - t0)
ru = resource.getrusage(resource.RUSAGE_SELF)
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM:")]
print(json.dumps({"seconds": out, "total_seconds": time.perf_counter() - t_all,
                  "cpu_seconds": ru.ru_utime + ru.ru_stime - ru0.ru_utime - ru0.ru_stime,
                  "maxrss_mb": int(hwm[0].split()[1]) / 1024 if hwm else ru.ru_maxrss / 1024}))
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


def orthority_creation_options(driver: str, compress: str, level: int | None) -> dict | None:
    """None (orthority's own profile) at the default level, else its own COG/GTiff profile with the level."""
    if level is None:
        return None
    if driver == "cog":  # orthority's COG profile (common.create_profile) plus the level
        return {"compress": compress, "level": level, "blocksize": 512, "overviews": "force_use_existing",
                "bigtiff": "if_safer"}
    key = {"deflate": "zlevel", "zstd": "zstd_level"}[compress]
    return {"compress": compress, key: level, "tiled": True, "blockxsize": 512, "blockysize": 512,
            "bigtiff": "if_safer"}


def run_orthority(out_dir: Path, resolution: float, interp: str = "cubic", driver: str = "cog", data: Path = DATA,
                  compress: str = "deflate", level: int | None = None) -> dict:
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
            "interp": interp, "driver": driver, "focal_mm": NGI_FOCAL_MM, "sensor_mm": list(NGI_SENSOR_MM),
            "compress": compress, "creation_options": orthority_creation_options(driver, compress, level)}
    (out_dir / "spec.json").write_text(json.dumps(spec))
    (out_dir / "worker.py").write_text(_ORTHORITY_WORKER)
    t0 = time.perf_counter()
    p = subprocess.run([str(ORTHORITY_PYTHON), str(out_dir / "worker.py"), str(out_dir / "spec.json")],
                       capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"orthority failed: {p.stderr[-2000:]}")
    res = json.loads(p.stdout.strip().splitlines()[-1])
    res["outputs"] = [im["out"] for im in images]
    res["process_seconds"] = wall
    return res


def filmtri_orthos(out_dir: Path, grids: list, interp: str = "cubic", data: Path = DATA, workers: int = 2,
                   level: int | None = None, compress: str = "deflate") -> list[Path]:
    """Orthorectify every NGI frame with filmtri onto the given grids (one per frame), as COG files."""
    import rasterio

    from pipeline.rasters import read_surface, write_orthophotos

    crs = rasterio.crs.CRS.from_string(ngi_crs(data))
    b = np.array([g.bounds for g in grids])  # the DEM read once for the block, as the orthophoto stage does
    dem = read_surface(data / "ngi" / "dem.tif", (b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max()))[0]
    jobs = [(im, grid, dem, out_dir / f"{im.name}_filmtri.tif") for im, grid in zip(ngi_images(data), grids)]
    return write_orthophotos(jobs, crs, workers=workers, interp=interp, level=level, compress=compress)


def _filmtri_worker(spec_path: str) -> None:
    """Subprocess entry: orthorectify with filmtri onto the grids in a spec file; print timing and memory."""
    import pipeline.rasters  # noqa: F401  (imported before the timer starts, as orthority's worker does)
    from orthophoto import Grid

    spec = json.loads(Path(spec_path).read_text())
    grids = [Grid(*g) for g in spec["grids"]]
    t0 = time.perf_counter()
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    paths = filmtri_orthos(Path(spec["out_dir"]), grids, spec["interp"], Path(spec["data"]), level=spec["level"],
                           compress=spec["compress"])
    ru = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"total_seconds": time.perf_counter() - t0,
                      "cpu_seconds": ru.ru_utime + ru.ru_stime - ru0.ru_utime - ru0.ru_stime,
                      "maxrss_mb": peak_rss_mb(), "outputs": [str(p) for p in paths]}))


def grids_of(paths) -> list:
    """The output grids of existing orthophoto files."""
    import rasterio

    from orthophoto import Grid

    out = []
    for p in paths:
        with rasterio.open(p) as ds:
            out.append(Grid.from_transform(ds.transform, ds.width, ds.height))
    return out


def run_filmtri(out_dir: Path, grids: list, interp: str = "cubic", data: Path = DATA, level: int | None = None,
                compress: str = "deflate") -> dict:
    """filmtri in a subprocess onto the given grids: timing and peak memory."""
    out_dir.mkdir(parents=True, exist_ok=True)
    spec = {"grids": [[g.x0_m, g.y0_m, g.cell_m, g.width, g.height] for g in grids], "out_dir": str(out_dir),
            "interp": interp, "data": str(data), "level": level, "compress": compress}
    (out_dir / "filmtri_spec.json").write_text(json.dumps(spec))
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "benchmarks.bench_orthophoto", "--worker",
                        str(out_dir / "filmtri_spec.json")], capture_output=True, text=True, timeout=600, cwd=ROOT)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"filmtri worker failed: {p.stderr[-2000:]}")
    res = json.loads(p.stdout.strip().splitlines()[-1])
    res["process_seconds"] = wall
    return res


def _grey(path):
    """Mean of the bands (float32) and where every band is non-zero (the nodata of both tools is 0)."""
    import rasterio

    with rasterio.open(path) as ds:
        a = ds.read().astype(np.float32)
    return a.mean(axis=0), np.all(a > 0, axis=0)


def agreement(theirs: list, ours: list) -> dict:
    """Offsets of our orthophotos against orthority's (ground pixels, chip matching on a lattice as in
    tests/test_orthophoto_ngi.py), the mean absolute grey difference (DN) and the footprint overlap."""
    from orthophoto.quality import lattice_offsets

    offs, diffs, cover = [], [], []
    for t, o in zip(theirs, ours):
        b, vb = _grey(t)
        a, va = _grey(o)
        both = va & vb
        offs.append(lattice_offsets(b, a, both, step=40))
        diffs.append(float(np.abs(a - b)[both].mean()))
        cover.append(float(both.sum() / max(vb.sum(), 1)))
    d = np.hypot(*np.vstack(offs).T)
    return {"n": int(d.size), "mean_px": float(d.mean()), "rms_px": float(np.sqrt(np.mean(d**2))),
            "max_px": float(d.max()), "grey_dn": float(np.mean(diffs)), "overlap": float(min(cover))}


REPEATS = 3
TARGET = 2.0  # issue 8: at least 2 x orthority's throughput at equal accuracy


def _row(name: str, mp: float, runs: list[dict]) -> dict:
    best = min(runs, key=lambda r: r["total_seconds"])
    med = float(np.median([r["total_seconds"] for r in runs]))
    cpu = min(r["cpu_seconds"] for r in runs)
    peak = max(r["maxrss_mb"] for r in runs)
    proc = min(r["process_seconds"] for r in runs)
    print(f"{name:>24} {mp:6.2f} {best['total_seconds']:7.2f} {med:7.2f} {mp / best['total_seconds']:6.2f} "
          f"{proc:7.2f} {cpu:6.2f} {mp / cpu:8.2f} {peak:7.0f}")
    return {"wall": best["total_seconds"], "median": med, "cpu": cpu, "peak": peak, "outputs": best["outputs"]}


def main() -> None:
    """Print throughput (output MP/s), peak memory and agreement of filmtri and orthority on the NGI frames."""
    if not DATA.exists():
        print(f"skipped: {DATA} is absent")
        return
    if not ORTHORITY_PYTHON.exists():
        print(f"skipped: {ORTHORITY_PYTHON} is absent (python -m venv .venv-orthority && "
              ".venv-orthority/bin/pip install orthority)")
        return
    gsd = 5.64  # the frames' ground pixel (m), as orthority's auto resolution finds it
    print(f"same inputs, grids and settings (cubic image, bilinear DEM, 512 tiles, average overviews, nodata 0); "
          f"{REPEATS} runs per tool, alternating; wall = the tool's own timer (best and median), proc = the whole "
          "subprocess (start-up and imports too), CPU = user + system s (best); peak = the process's peak RSS "
          "(VmHWM, max of the runs)")
    print("orthority: its defaults (cubic image resampling, GDAL's threads on every CPU) except where they must equal "
          "filmtri's: dem_interp=bilinear, lossless compression (deflate, or ZSTD level 1 through creation options "
          "equal to its own COG profile) instead of JPEG, write_mask=False (nodata 0), the resolution, driver GTiff "
          "(its default) and COG; it reads the DEM once per frame (its API), filmtri once for the block (as its "
          "orthophoto stage does)")
    print(f"{'tool':>24} {'MP':>6} {'wall s':>7} {'median':>7} {'MP/s':>6} {'proc s':>7} {'CPU s':>6} "
          f"{'MP/CPU s':>8} {'peak MB':>7}")
    verdicts = []
    for res in (gsd, gsd / 4):
        for compress, level, drivers in (("deflate", None, ("gtiff", "cog")), ("zstd", 1, ("cog",))):
            setting = f"{compress} {'GDAL default level' if level is None else f'level {level}'}"
            print(f"--- {res:.2f} m, {setting}")
            with tempfile.TemporaryDirectory() as tmp:
                tmp = Path(tmp)
                runs: dict[str, list] = {f"orthority {d}": [] for d in drivers}
                runs["filmtri cog"] = []
                grids = None
                for rep in range(REPEATS):  # every run writes into a new folder: no file is replaced
                    for d in drivers:
                        r = run_orthority(tmp / f"orthority_{d}_{rep}", res, driver=d, compress=compress,
                                          level=level)
                        runs[f"orthority {d}"].append(r)
                        grids = grids or grids_of(r["outputs"])
                    runs["filmtri cog"].append(run_filmtri(tmp / f"filmtri_{rep}", grids, level=level,
                                                           compress=compress))
                mp = sum(g.width * g.height for g in grids) / 1e6
                rows = {name: _row(name, mp, r) for name, r in runs.items()}
                agree = agreement(rows["orthority cog"]["outputs"], rows["filmtri cog"]["outputs"])
            mine = rows["filmtri cog"]
            ref_name = min((n for n in rows if n.startswith("orthority")), key=lambda n: rows[n]["wall"])
            ref = rows[ref_name]
            x_wall, x_cpu = ref["wall"] / mine["wall"], ref["cpu"] / mine["cpu"]
            x_med = ref["median"] / mine["median"]
            print(f"{'':>24} filmtri over the faster {ref_name}: {x_wall:.2f} x throughput (best wall), "
                  f"{x_med:.2f} x (median), {x_cpu:.2f} x per CPU second; peak {mine['peak']:.0f} vs "
                  f"{ref['peak']:.0f} MB")
            print(f"{'':>24} agreement with orthority cog: offsets over {agree['n']} chips mean "
                  f"{agree['mean_px']:.3f}, RMS {agree['rms_px']:.3f}, max {agree['max_px']:.3f} ground px; "
                  f"mean |grey difference| {agree['grey_dn']:.2f} DN; footprint overlap {agree['overlap']:.3f}")
            verdicts.append((res, setting, x_wall, x_cpu, agree))
            record(f"throughput_vs_orthority_{res:.2f}m_{setting.split(' ')[0]}", x_wall, "x",
                   f"orthophotos at {res:.2f} m, {setting}: our throughput / the faster orthority's (best wall)")
            record(f"agreement_rms_px_{res:.2f}m_{setting.split(' ')[0]}", agree["rms_px"], "ground px",
                   f"orthophotos at {res:.2f} m, {setting}: RMS offset from orthority's")
    print(f"target (issue 8): at least {TARGET:g} x orthority's throughput at equal accuracy (< 0.5 ground px)")
    for res, setting, x_wall, x_cpu, agree in verdicts:
        ok = x_wall >= TARGET and agree["rms_px"] < 0.5
        print(f"  {res:5.2f} m, {setting:26}: {x_wall:.2f} x wall, {x_cpu:.2f} x CPU -> "
              f"{'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        _filmtri_worker(sys.argv[2])
    else:
        main()
