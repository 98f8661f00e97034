"""Scan files: probing their size and reading windows with rasterio (window by window; only a file without
random access, a JPEG or PNG, is decoded whole, once per reader)."""

from __future__ import annotations

import logging
import os
import warnings
from pathlib import Path

import numpy as np

from adjustment.imaging import window_of_array

log = logging.getLogger("pipeline.scans")

END_MARKERS = {".jpg": b"\xff\xd9", ".jpeg": b"\xff\xd9", ".png": b"IEND"}


def probe_scan(path: Path) -> dict:
    """Size, type and readability of a scan from its header; status 'ok' or the reason it cannot be used."""
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning, RasterioIOError

    info = {"path": Path(path), "width": 0, "height": 0, "bands": 0, "dtype": "", "status": "ok"}
    size = Path(path).stat().st_size if Path(path).exists() else 0
    if size == 0:
        info["status"] = "unreadable: the file is empty (0 bytes); copy or export the scan again"
        return info
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            with rasterio.open(path) as ds:
                info.update(width=ds.width, height=ds.height, bands=ds.count, dtype=ds.dtypes[0])
    except (RasterioIOError, OSError, ValueError) as e:
        info["status"] = f"unreadable: not an image GDAL can open ({str(e).splitlines()[0][:160]})"
        return info
    end_marker = END_MARKERS.get(Path(path).suffix.lower())
    if end_marker is not None:
        # JPEG and PNG decode sequentially (a corner read decodes the whole image): their end marker says
        # whether the file is complete, at the cost of reading its last kilobyte
        with open(path, "rb") as f:
            f.seek(max(0, size - 1024))
            tail = f.read()
        if end_marker not in tail:
            info["status"] = (f"unreadable: truncated (no end-of-image marker; {size:,} bytes); copy or export the "
                              f"scan again")
        return info
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            with rasterio.open(path) as ds:
                # read one small window at the far corner: a truncated file fails here, not later
                w = min(16, ds.width)
                h = min(16, ds.height)
                ds.read(1, window=((ds.height - h, ds.height), (ds.width - w, ds.width)))
    except (RasterioIOError, OSError, ValueError):
        info["status"] = (f"unreadable: truncated or damaged (its {info['width']} x {info['height']} px header is "
                          f"readable, the pixels at the far corner are not; {size:,} bytes); copy or export the scan "
                          f"again")
    return info


class WindowReader:
    """`reader(row0, col0, height, width)` -> band-1 array of that window (zero-padded outside the scan).

    Tiled (or strip-wise) scans are read window by window. A file without random access -- a JPEG or PNG, or a
    TIFF stored as one compressed strip -- would be decoded from its start for every window (0.2 s per window
    on an 8858 x 12996 px JPEG): it is decoded once, on the first window, and the windows are cut from memory.
    """

    def __init__(self, path: Path, cache_dir: Path | None = None):
        import rasterio

        self.path = Path(path)
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self._ds = rasterio.open(self.path)
        self.shape = (self._ds.height, self._ds.width)
        self._full: np.ndarray | None = None
        self.sequential = _sequential(self._ds)
        self._flush_metadata_error()

    def _flush_metadata_error(self) -> None:
        """GDAL reports an EXIF directory it cannot parse (seen in a Photoshop-saved JPEG) as an error of the next
        read, although the pixels read fine: take that first read here, warn, and go on."""
        try:
            self._ds.read(1, window=((0, 1), (0, 1)))
        except Exception as e:  # rasterio's CPLE_* classes
            if "EXIF" not in str(e):
                raise
            log.warning("%s: its EXIF metadata cannot be read (%s); ignored, the pixels are used", self.path.name,
                        str(e).splitlines()[0][:120])

    def __call__(self, row0: int, col0: int, height: int, width: int) -> np.ndarray:
        from rasterio.windows import Window

        if not self.sequential:
            return self._ds.read(1, window=Window(col0, row0, width, height), boundless=True, fill_value=0)
        if self._full is None:
            self._full = self._decoded()
        return window_of_array(self._full, row0, col0, height, width)

    def _decoded(self) -> np.ndarray:
        """The whole band, decoded once: with a cache folder, once per stage (the first reader decodes and
        writes it as a .npy file, the later ones, in any worker process that sees the folder, map it)."""
        if self.cache_dir is None:
            return self._ds.read(1)
        import hashlib

        st = self.path.stat()
        key = hashlib.sha1(f"{self.path.resolve()}|{st.st_size}|{st.st_mtime_ns}".encode()).hexdigest()[:20]
        cached = self.cache_dir / f"{key}.npy"
        if cached.is_file():
            try:
                return np.load(cached, mmap_mode="r")
            except (OSError, ValueError):
                pass  # half-written by a worker that died: decode again
        band = self._ds.read(1)
        try:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
            tmp = cached.with_name(f"{cached.stem}.{os.getpid()}.tmp.npy")
            np.save(tmp, band)
            os.replace(tmp, cached)
        except OSError as e:  # a full or read-only disk: no cache, the pixels are still right
            log.warning("%s: cannot cache the decoded scan in %s (%s)", self.path.name, self.cache_dir, e)
        return band

    def overview(self, factor: int) -> np.ndarray:
        """The scan decimated by an integer factor (rasterio resamples while reading: bounded memory)."""
        from rasterio.enums import Resampling

        h, w = self.shape
        return self._ds.read(1, out_shape=(max(1, h // factor), max(1, w // factor)), resampling=Resampling.average)

    def close(self) -> None:
        """Close the file (and drop a decoded copy)."""
        self._full = None
        self._ds.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _sequential(ds) -> bool:
    """Whether windows of this dataset cost a decode from the file's start: JPEG, PNG, or a TIFF whose first band
    is one strip (a block as tall as the image) that is compressed."""
    if ds.driver in ("JPEG", "PNG"):
        return True
    try:
        block_h, _ = ds.block_shapes[0]
    except (IndexError, ValueError):
        return False
    compressed = ds.compression is not None
    return ds.driver == "GTiff" and block_h >= ds.height and compressed and ds.height > 1024


# ---------------------------------------------------------------------------------------------------- EXIF GPS


def _exif_numbers(text: str) -> list[float]:
    """GDAL writes EXIF rationals as '(41) (32) (55.5343)'."""
    return [float(v) for v in text.replace("(", " ").replace(")", " ").split()]


def exif_gps(path: Path) -> dict:
    """The GPS position an image's EXIF holds: {"lat_deg", "lon_deg", "h_m", "time"} (time: DateTimeOriginal as
    written, "" when absent), or {"missing": reason} when there is none or it cannot be read."""
    import rasterio

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with rasterio.open(path) as ds:
                tags = ds.tags()
    except Exception as e:  # an EXIF directory GDAL cannot parse, or no image at all: no position
        return {"missing": f"EXIF unreadable ({str(e).splitlines()[0][:100]})"}
    if "EXIF_GPSLatitude" not in tags or "EXIF_GPSLongitude" not in tags:
        return {"missing": "no EXIF GPS position"}
    try:
        out = {}
        for key, name, negative in (("lat_deg", "Latitude", "S"), ("lon_deg", "Longitude", "W")):
            dms = _exif_numbers(tags[f"EXIF_GPS{name}"])
            value = sum(v / 60.0**k for k, v in enumerate(dms[:3]))
            ref = tags.get(f"EXIF_GPS{name}Ref", "").strip().upper()
            out[key] = -value if ref.startswith(negative) else value
        if "EXIF_GPSAltitude" not in tags:
            return {"missing": "EXIF GPS has no altitude"}
        h = _exif_numbers(tags["EXIF_GPSAltitude"])[0]
        below = tags.get("EXIF_GPSAltitudeRef", "0").strip().lower() in ("1", "0x01")
        out["h_m"] = -h if below else h
    except (ValueError, IndexError):
        return {"missing": "EXIF GPS tags are not numbers"}
    if not (np.isfinite(out["lat_deg"]) and np.isfinite(out["lon_deg"]) and abs(out["lat_deg"]) <= 90
            and abs(out["lon_deg"]) <= 180) or (out["lat_deg"] == 0 and out["lon_deg"] == 0):
        return {"missing": "EXIF GPS position is empty (0, 0) or out of range"}
    out["time"] = (tags.get("EXIF_DateTimeOriginal") or tags.get("EXIF_DateTime") or "").strip() + \
        (("." + tags["EXIF_SubSecTimeOriginal"].strip()) if tags.get("EXIF_SubSecTimeOriginal", "").strip() else "")
    return out
