"""Shared fixtures: small seeded simulated blocks, and a project written from one in the documented formats
(an independent writer, so the readers are tested against docs/formats.md rather than against the generator)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sample_data.block import BlockParams, SimBlock, simulate_block

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
ORIGIN = np.array([400000.0, 5380000.0, 0.0])

SMALL = BlockParams(seed=7, n_strips=3, images_per_strip=6, photo_scale=8000.0, forward_overlap=0.6,
                    side_overlap=0.3, n_check=12, points_per_footprint=6)


# `make test` runs a test file per pytest-xdist worker (--dist loadfile --no-loadscope-reorder): the files are
# handed out in collection order, so the longest go first and the short ones fill in behind them (longest
# processing time first; measured on 2 cores). Otherwise the sample's file (a third of the suite) could start
# last and run alone at the end.
LONGEST_FIRST = ("test_sample_end_to_end.py", "test_pipeline.py", "test_quality.py", "test_work_folder.py",
                 "test_toledo_cli.py", "test_bad_inputs.py", "test_pipeline_layer.py", "test_gross_errors.py",
                 "test_dask_executor.py", "test_inner_orientation_stage.py", "test_first_block.py",
                 "test_experiment.py", "test_foreign_import.py", "test_sxb_cli.py", "test_matching_realdata.py",
                 "test_bundle_montecarlo.py", "test_bundle_seed.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a file's own order is kept


def shared_data(*parts: str) -> Path:
    """A path in ../shared/data; skips the test when it is absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"{p} is absent")
    return p


@pytest.fixture(scope="session")
def small_sim() -> SimBlock:
    """A 3 x 6 image block with known truth."""
    return simulate_block(SMALL)


def write_project(folder: Path, sim: SimBlock, work_dir: Path | None = None, extra: str = "") -> Path:
    """Write a film-mm project (no scans) from a simulated block; returns the project file path."""
    folder.mkdir(parents=True, exist_ok=True)
    b = sim.block
    cam = b.camera
    fid = ", ".join(f"[{float(x)!r}, {float(y)!r}]" for x, y in cam.fiducials_mm)
    (folder / "camera.toml").write_text(f"""[camera]
name = "{cam.name}"
kind = "film"
focal_length_mm = {float(cam.focal_mm)!r}
ppa_mm = [{float(cam.pp_mm[0])!r}, {float(cam.pp_mm[1])!r}]
format_mm = [{float(cam.format_mm[0])!r}, {float(cam.format_mm[1])!r}]

[distortion]
radial_k = [{", ".join(repr(float(k)) for k in cam.radial_k)}]
decentering_p = [0.0, 0.0]

[fiducials]
ids = [{", ".join(f'"{i}"' for i in cam.fiducial_ids)}]
xy_mm = [{fid}]
mark = {{ shape = "dot_ring", diameter_mm = 1.6, line_mm = 0.15, polarity = "bright" }}
""")
    pos = b.pos
    lines = ["image,time_s,x_m,y_m,z_m,phi_deg,omega_deg,kappa_deg,strip,sigma_xyz_m,sigma_angle_deg"]
    for i, im in enumerate(b.image_ids):
        xyz = (pos.antenna_xyz_m[i] + ORIGIN).tolist()
        a = np.rad2deg(pos.angles_rad[i]).tolist()
        lines.append(f"{im},{float(pos.time_s[i])!r},{xyz[0]!r},{xyz[1]!r},{xyz[2]!r},{a[0]!r},{a[1]!r},{a[2]!r},"
                     f"{pos.strip[i] + 1},{float(pos.sigma_xyz_m[i, 0])!r},"
                     f"{float(np.rad2deg(pos.sigma_angles_rad[i, 0]))!r}")
    (folder / "pos.csv").write_text("\n".join(lines) + "\n")
    g = b.ground
    lines = ["id,x_m,y_m,z_m,sigma_x_m,sigma_y_m,sigma_z_m,role"]
    for k, pi in enumerate(g.point_index):
        xyz = (g.xyz_m[k] + ORIGIN).tolist()
        s = g.sigma_xyz_m[k].tolist()
        lines.append(f"{b.point_ids[pi]},{xyz[0]!r},{xyz[1]!r},{xyz[2]!r},{s[0]!r},{s[1]!r},{s[2]!r},"
                     f"{'check' if g.is_check[k] else 'control'}")
    (folder / "gcps.csv").write_text("\n".join(lines) + "\n")
    o = b.observations
    lines = ["point,image,x_mm,y_mm,sigma_um"]
    for k in range(len(o)):
        lines.append(f"{b.point_ids[o.point_index[k]]},{b.image_ids[o.image_index[k]]},{float(o.xy_film_mm[k, 0])!r},"
                     f"{float(o.xy_film_mm[k, 1])!r},{float(o.sigma_mm[k]) * 1e3!r}")
    (folder / "observations_film.csv").write_text("\n".join(lines) + "\n")
    wd = work_dir if work_dir is not None else folder / "work"
    (folder / "project.toml").write_text(f"""[project]
name = "simtest"
crs = "EPSG:32632"
work_dir = "{wd.as_posix()}"

[inputs]
camera = "camera.toml"
pos = "pos.csv"
gcps = "gcps.csv"
film_points = "observations_film.csv"

[executor]
kind = "serial"
{extra}
[import]
# simulated in a flat map plane: the naive frame is the exact one for this block
local_frame = "projected"
gcp_heights = "ellipsoidal"
""")
    return folder / "project.toml"


@pytest.fixture()
def sim_project(tmp_path, small_sim) -> Path:
    """A fresh film-mm project of the small simulated block in tmp_path."""
    return write_project(tmp_path / "proj", small_sim)


@pytest.fixture(scope="session")
def sample_project(tmp_path_factory) -> Path:
    """The sample project with rendered scans (sample_data/sample.toml), generated once per test session."""
    from sample_data.generate import load_config, write_project as generate

    root = tmp_path_factory.mktemp("sample")
    cfg = load_config(Path(__file__).resolve().parents[1] / "sample_data" / "sample.toml")
    generate(root / "sample", cfg, work_dir=root / "work")
    return root / "sample" / "project.toml"


def write_calibration(path: Path, truth) -> Path:
    """A known-POS-calibration TOML holding a simulation's true lever arm, boresight, shifts and drifts."""
    deg = np.degrees

    def rows(a):
        return "[" + ", ".join("[" + ", ".join(repr(float(v)) for v in r) + "]" for r in a) + "]"

    path.write_text(f"lever_arm_m = [{', '.join(repr(float(v)) for v in truth.lever_arm_m)}]\n"
                    f"boresight_deg = [{', '.join(repr(float(v)) for v in deg(truth.boresight_rad))}]\n"
                    f"grouping = \"strip\"\ngnss_shift_m = {rows(truth.gnss_shift_m)}\n"
                    f"gnss_drift_m_s = {rows(truth.gnss_drift_m_s)}\nimu_shift_deg = {rows(deg(truth.imu_shift_rad))}\n"
                    f"imu_drift_deg_s = {rows(deg(truth.imu_drift_rad_s))}\n")
    return path


def array_reader(img: np.ndarray):
    """A `read_window(row0, col0, height, width)` over an in-memory image, zero-padded outside it."""

    from adjustment.imaging import window_of_array

    def read_window(row0, col0, height, width):
        return window_of_array(img, row0, col0, height, width)

    return read_window


def pipeline_cli(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    """`python -m pipeline ARGS` from the project root, as a user runs it; asserts exit code 0."""
    p = subprocess.run([sys.executable, "-m", "pipeline", *args], cwd=Path(__file__).resolve().parents[1],
                       capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, p.stderr[-3000:]
    return p
