"""Inner orientation of one full-size scan: seconds and peak resident memory of fiducial detection + fit.

A simulated 11,000 x 11,000 px (23 um) scan of an RC30-like frame (8 dot_ring marks, textured image area,
data strip, dark border, noise) is rendered in strips and written as a tiled GeoTIFF with rasterio in a
temporary folder. A child process (so that ru_maxrss is the detection's alone) reads it only through
rasterio windows (pipeline/rasters.py's RasterWindowReader) and runs matching.fiducials.inner_orientation.
Target: peak RSS < 1.5 GB (the scan itself is 121 MB as uint8, 484 MB as float32).
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import tempfile
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np

from benchmarks.figures import record
from benchmarks.memory import peak_rss
from sample_data.render import dot_ring_patches
import rasterio

ROWS = COLS = 11_000
PIXEL_UM = 23.0
TILE = 512
FIDUCIAL_IDS = ("1", "2", "3", "4", "5", "6", "7", "8")
FIDUCIALS_MM = np.array([[-112, 112], [112, 112], [112, -112], [-112, -112],
                         [0, 113.5], [113.5, 0], [0, -113.5], [-113.5, 0]], float)
STRIP_MM = (-121.0, -116.0, -60.0, 90.0)
TARGET_RSS_MB = 1536.0


def _truth() -> tuple[np.ndarray, np.ndarray]:
    """Scan px per film mm (turned 90 deg, 0.6 deg more, film deformed) and the centre, colrow = c + M xy."""
    a = math.radians(90.6)
    rs = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
    m = (1000.0 / PIXEL_UM) * rs @ np.diag([1.0, -1.0]) @ np.array([[1 + 3e-4, 1e-4], [0.0, 1 - 2e-4]])
    return m, np.array([(COLS - 1) / 2 + 61.7, (ROWS - 1) / 2 - 43.2])


def _canvas(res_mm: float = 0.05) -> np.ndarray:
    """Film grey values on a res_mm grid over +-126 mm: border, base, texture, data strip."""
    rng = np.random.default_rng(1)
    n = int(round(252 / res_mm))

    def idx(v):
        return int(np.clip(np.ceil((v + 126) / res_mm - 0.5), 0, n))

    img = np.full((n, n), 6.0, np.float32)
    img[idx(-122):idx(122), idx(-122):idx(122)] = 30.0
    field = cv2.GaussianBlur(cv2.resize(rng.random((96, 96)).astype(np.float32), (512, 512)), (0, 0), 1.5)
    field = cv2.resize(field, (n, n), interpolation=cv2.INTER_CUBIC)
    field = (field - field.min()) / (field.max() - field.min())
    a = slice(idx(-115), idx(115))
    img[a, a] = 60.0 + 150.0 * field[a, a]
    x0, x1, y0, y1 = STRIP_MM
    rows, cols = slice(idx(-y1), idx(-y0)), slice(idx(x0), idx(x1))
    h, w = img[rows, cols].shape
    pattern = (rng.random((30, 4)) > 0.5).astype(np.float32) * 160.0 + 40.0
    img[rows, cols] = cv2.resize(pattern, (w, h), interpolation=cv2.INTER_NEAREST)
    return img


def write_scan(path: Path, strip_rows: int = 1024) -> np.ndarray:
    """Render the scan strip by strip into a tiled uint8 GeoTIFF; returns the true mark positions (col, row)."""
    m, c = _truth()
    res = 0.05
    canvas = _canvas(res)
    x0 = -126 + res / 2
    base = np.hstack([m @ np.diag([res, -res]), (c + m @ np.array([x0, -x0]))[:, None]])
    patches = dot_ring_patches(m, c, FIDUCIALS_MM)
    profile = dict(driver="GTiff", width=COLS, height=ROWS, count=1, dtype="uint8", tiled=True,
                   blockxsize=TILE, blockysize=TILE, compress="deflate",
                   transform=rasterio.Affine(PIXEL_UM * 1e-6, 0, 0, 0, -PIXEL_UM * 1e-6, 0))  # film metres
    cv2.setRNGSeed(7)
    rng = np.random.default_rng(7)
    dust = np.column_stack([rng.integers(0, COLS, 4000), rng.integers(0, ROWS, 4000), rng.integers(1, 6, 4000),
                            rng.choice([0, 255], 4000)])
    with rasterio.open(path, "w", **profile) as ds:
        for r0 in range(0, ROWS, strip_rows):
            h = min(strip_rows, ROWS - r0)
            a = base.copy()
            a[1, 2] -= r0
            img = cv2.warpAffine(canvas, a, (COLS, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                 borderValue=6.0)
            for pr0, pc0, disc, ink in patches:
                lo, hi = max(pr0, r0), min(pr0 + disc.shape[0], r0 + h)
                if hi <= lo:
                    continue
                sl = (slice(lo - r0, hi - r0), slice(pc0, pc0 + disc.shape[1]))
                loc = slice(lo - pr0, hi - pr0)
                bg = img[sl] * (1 - disc[loc]) + 20.0 * disc[loc]
                img[sl] = bg * (1 - ink[loc]) + 230.0 * ink[loc]
            for x, y, rad, v in dust:
                if r0 - 6 <= y < r0 + h + 6:
                    cv2.circle(img, (int(x), int(y - r0)), int(rad), float(v), -1)
            noise = np.empty(img.shape, np.float32)
            cv2.randn(noise, 0.0, 3.0)
            img += noise
            np.maximum(img, 0, out=img)
            ds.write(cv2.convertScaleAbs(img), 1, window=rasterio.windows.Window(0, r0, COLS, h))
    return c + FIDUCIALS_MM @ m.T


def _detect(path: str, queue) -> None:
    """Child process: detection + fit through rasterio windows; reports time, memory and the result."""
    from adjustment.camera import Camera
    from matching.fiducials import DetectionOptions, DrawnMark, inner_orientation
    from pipeline.rasters import RasterWindowReader

    rss0, _ = peak_rss()
    cam = Camera(name="RC30 bench", focal_mm=153.84, format_mm=(230.0, 230.0), fiducial_ids=FIDUCIAL_IDS,
                 fiducials_mm=FIDUCIALS_MM)
    mark = DrawnMark(shape="dot_ring", diameter_mm=1.6, line_mm=0.15, polarity="bright", dot_mm=0.5)
    opts = DetectionOptions(data_strip_mm=STRIP_MM)
    reader = RasterWindowReader(path, bands=[1])
    t0, c0 = time.perf_counter(), time.process_time()
    res = inner_orientation(reader, (reader.height, reader.width), cam, PIXEL_UM, mark, image="bench",
                            options=opts)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    rss, how = peak_rss()
    tracemalloc.start()  # a second run for the peak of the Python/numpy heap alone
    inner_orientation(reader, (reader.height, reader.width), cam, PIXEL_UM, mark, image="bench", options=opts)
    heap = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    queue.put(json.dumps({
        "status": res.status, "seconds": wall, "cpu_seconds": cpu, "maxrss_mb": rss, "rss_after_imports_mb": rss0,
        "rss_source": how,
        "heap_peak_mb": heap, "orientation": str(res.detections.orientation) if res.detections else None,
        "colrow_px": res.detections.colrow_px.tolist() if res.detections else None,
        "rms_um": res.interior.rms_um if res.interior else None}))


def main() -> None:
    """Print seconds per scan and peak memory of inner orientation on an 11,000 x 11,000 px scan."""
    with tempfile.TemporaryDirectory(prefix="bench_interior_") as tmp:
        path = Path(tmp) / "scan.tif"
        t0 = time.perf_counter()
        truth = write_scan(path)
        print(f"scan: {ROWS} x {COLS} px at {PIXEL_UM} um, tiled {TILE} deflate GeoTIFF "
              f"{path.stat().st_size / 2**20:.0f} MB, written in {time.perf_counter() - t0:.1f} s", flush=True)
        ctx = mp.get_context("spawn")
        q = ctx.Queue()
        p = ctx.Process(target=_detect, args=(str(path), q))
        p.start()
        out = json.loads(q.get())
        p.join()
    err = np.linalg.norm(np.array(out["colrow_px"], float) - truth, axis=1)
    print(f"status: {out['status']}; orientation {out['orientation']} (truth rot90)")
    print(f"fiducials: max error {np.nanmax(err):.3f} px, RMS residual {out['rms_um']:.2f} um")
    print(f"seconds per scan: {out['seconds']:.2f} wall, {out['cpu_seconds']:.2f} CPU")
    record("seconds_per_scan", out["seconds"], "s", f"inner orientation of a {COLS} px scan (wall)")
    record("peak_rss_mb", out["maxrss_mb"], "MB", f"its peak memory (target < {TARGET_RSS_MB:.0f} MB)")
    record("fiducial_max_error_px", float(np.nanmax(err)), "px", "largest fiducial position error")
    ok = "OK" if out["maxrss_mb"] < TARGET_RSS_MB else "ABOVE TARGET"
    print(f"peak RSS ({out['rss_source']}): {out['maxrss_mb']:.0f} MB "
          f"(after imports {out['rss_after_imports_mb']:.0f} MB; "
          f"target < {TARGET_RSS_MB:.0f} MB: {ok}); numpy/Python heap peak {out['heap_peak_mb']:.0f} MB")


if __name__ == "__main__":
    main()
