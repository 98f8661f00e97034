"""The DBAT SXB block (../shared/data/dbat-sxb) as a filmtri project written from the data set's documented files
only (SOURCE.md): a digital camera.toml with a [sensor] table, gcps.csv (check points 351 and 410, as DBAT's
set-up), the manual marks as gcp_image_px.csv, the five JPEG frames as scans; used by tests/test_sxb_cli.py and
benchmarks/bench_realframes.py."""

from __future__ import annotations

from pathlib import Path

SXB = Path(__file__).resolve().parents[2] / "shared" / "data" / "dbat-sxb"
CHECK_IDS = {"351", "410"}
DBAT_CHECK_RMS_M = 0.421  # script/sxb/result/report.txt
PIXEL_MM = 0.006
SENSOR_PX = (8858, 12996)


def _rows(path: Path) -> list[list[str]]:
    return [[c.strip() for c in ln.split(",")] for ln in path.read_text().splitlines()
            if ln.strip() and not ln.lstrip().startswith("#")]


def write_sxb_project(folder: Path) -> Path:
    """Write the SXB project into folder (created); returns its project.toml."""
    base = SXB / "script" / "sxb"
    images = SXB / "prague2016" / "sxb" / "images"
    folder.mkdir(parents=True)
    (folder / "scans").symlink_to(images, target_is_directory=True)
    # SOURCE.md: sensor 53.148 x 77.976 mm of 6 um pixels, c = 123.9392 mm, principal point (26.5770, 38.8110) mm
    # from the upper-left corner (x right, y down there), no distortion; ours: from the centre, y up
    x0, y0 = 26.5770 - 53.148 / 2, 77.976 / 2 - 38.8110
    (folder / "camera.toml").write_text(f"""[camera]
name = "SXB (DBAT sxb.xml)"
kind = "digital"
focal_length_mm = 123.9392
ppbs_mm = [{x0:.4f}, {y0:.4f}]

[sensor]
size_px = [8858, 12996]
pixel_pitch_um = 6.0
""")
    lines = ["id,x_m,y_m,z_m,sigma_x_m,sigma_y_m,sigma_z_m,role"]
    for r in _rows(base / "reference" / "sxb-control.txt"):
        lines.append(",".join([r[0], *r[2:8], "check" if r[0] in CHECK_IDS else "control"]))
    (folder / "gcps.csv").write_text("\n".join(lines) + "\n")
    names = {r[0]: Path(r[1]).stem for r in _rows(base / "images" / "images.txt")}
    # DBAT's pixel coordinates start at the upper-left corner of the image; ours at the first pixel's centre
    lines = ["point,image,col_px,row_px,sigma_px"]
    for r in _rows(base / "measurements" / "markpts.txt"):
        lines.append(f"{r[0]},{names[r[1]]},{float(r[2]) - 0.5!r},{float(r[3]) - 0.5!r},0.5")
    (folder / "gcp_image_px.csv").write_text("\n".join(lines) + "\n")
    (folder / "project.toml").write_text("""[project]
name = "sxb"
crs = "EPSG:27561"   # NTF (Paris) / Lambert Nord France, as SOURCE.md suggests (unverified: no POS depends on it)
work_dir = "work"

[inputs]
camera = "camera.toml"
scans = "scans"
gcps = "gcps.csv"
image_points = "gcp_image_px.csv"

[import]
local_frame = "projected"
gcp_heights = "ellipsoidal"

[matching]
level = 2                      # 8858 x 12996 px frames: features at a quarter of the resolution
tile_px = 1024
contrast_threshold = 0.02
lsm_resolution = "measured"    # heavily compressed JPEGs (docs/options.md)
lsm_max_iterations = 50
lsm_tolerance_px = 0.02
lsm_max_shift_px = 8.0
grid = [8, 8]                  # five large frames: more tie points per image than the default 5 x 5 x 4
per_region = 6

[adjustment]
angle_convention = "omega_phi_kappa"
check_rays = "tie"             # DBAT's set-up: the check points' rays are tie observations
vce = false                    # DBAT's weights
""")
    return folder / "project.toml"
