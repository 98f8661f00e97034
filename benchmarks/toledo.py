"""The ODM Toledo drone block (../shared/data/odm-toledo-dji) as a filmtri project written from the data set's
documented facts only (SOURCE.md): 16 DJI FC350 frames of 2400 x 1800 px with EXIF GPS, FocalLength 3.61 mm,
a 1/2.3" sensor (6.17 mm wide, 4000 x 3000 px; the frames are a scaled copy), no POS file, no ground control
(the data set's GCPs are not ground truth). Used by tests/test_toledo_cli.py and benchmarks/bench_realframes.py."""

from __future__ import annotations

from pathlib import Path

TOLEDO = Path(__file__).resolve().parents[2] / "shared" / "data" / "odm-toledo-dji"
SENSOR_PX = (4000, 3000)
PIXEL_UM = 6.17 / 4000 * 1e3  # 1/2.3" sensor, 6.17 mm wide


def write_toledo_project(folder: Path, extra: str = "") -> Path:
    """Write the Toledo project into folder (created); returns its project.toml. `extra` is appended to it."""
    folder.mkdir(parents=True)
    (folder / "scans").symlink_to(TOLEDO / "images", target_is_directory=True)
    (folder / "camera.toml").write_text(f"""[camera]
name = "DJI FC350 (Inspire 1), nominal"
kind = "digital"
focal_length_mm = 3.61

[sensor]
size_px = [{SENSOR_PX[0]}, {SENSOR_PX[1]}]
pixel_pitch_um = {PIXEL_UM:.4f}
""")
    (folder / "project.toml").write_text(f"""[project]
name = "toledo"
crs = "EPSG:32617"   # WGS 84 / UTM 17N (SOURCE.md)
work_dir = "work"

[inputs]
camera = "camera.toml"
scans = "scans"      # no pos file: the EXIF GPS positions are the POS ([import] exif_gps = "auto")

[adjustment]
# a consumer lens: self-calibrate its radial distortion; without ground control the interior orientation
# (f, x0, y0), decentering, affinity and shear are hardly told apart from the tilts and the block shape
additional_parameters = ["radial"]
{extra}""")
    return folder / "project.toml"
