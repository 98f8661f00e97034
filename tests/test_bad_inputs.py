"""Bad inputs found before anything is written (issue 17, items 5 and 6): one line naming the file and line,
exit code 2, no traceback, and no work folder."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.project import load_project
from pipeline.stages import stage_configs


def _sub(path: Path, pattern: str, repl: str) -> None:
    text = path.read_text()
    new = re.sub(pattern, repl, text, count=1, flags=re.M)
    assert new != text, pattern
    path.write_text(new)


def _csv_cell(path: Path, line: int, column: str, value: str) -> None:
    rows = path.read_text().splitlines()
    header = rows[0].split(",")
    cells = rows[line - 1].split(",")
    cells[header.index(column)] = value
    rows[line - 1] = ",".join(cells)
    path.write_text("\n".join(rows) + "\n")


def _drop_column(path: Path, column: str, comment: str = "") -> None:
    rows = [r.split(",") for r in path.read_text().splitlines()]
    k = rows[0].index(column)
    out = [",".join(c for j, c in enumerate(r) if j != k) for r in rows]
    path.write_text("\n".join(([comment] if comment else []) + out) + "\n")


def _swap_cells(path: Path, a: int, b: int, column: str) -> None:
    rows = [r.split(",") for r in path.read_text().splitlines()]
    k = rows[0].index(column)
    rows[a - 1][k], rows[b - 1][k] = rows[b - 1][k], rows[a - 1][k]
    path.write_text("\n".join(",".join(r) for r in rows) + "\n")


def _bytes(path: Path, old: bytes, new: bytes) -> None:
    data = path.read_bytes()
    assert old in data
    path.write_bytes(data.replace(old, new, 1))


CASES = {
    "latin1 project": (lambda d: _bytes(d / "project.toml", b'name = "simtest"', b'name = "sim\xe9test"'),
                       "project.toml:2:", "not UTF-8"),
    "latin1 camera": (lambda d: _bytes(d / "camera.toml", b'name = "', b'name = "\xe9'), "camera.toml:2:",
                      "not UTF-8"),
    "radial_k string": (lambda d: _sub(d / "camera.toml", r"^radial_k = .*$", 'radial_k = ["a"]'), "camera.toml:",
                        "radial_k must be a list of 1 to 3 finite numbers"),
    "focal inf": (lambda d: _sub(d / "camera.toml", r"^focal_length_mm = .*$", "focal_length_mm = inf"),
                  "camera.toml:4:", "focal_length_mm must be a positive number"),
    "format zero": (lambda d: _sub(d / "camera.toml", r"^format_mm = .*$", "format_mm = [0.0, 0.0]"),
                    "camera.toml:", "format_mm must be two positive lengths"),
    "CSV line too long": (lambda d: (d / "gcps.csv").write_text((d / "gcps.csv").read_text() + "x" * 200_000 + "\n"),
                          "gcps.csv:", "characters"),
    "attitude 400 deg": (lambda d: _csv_cell(d / "pos.csv", 2, "phi_deg", "400"), "pos.csv:2:",
                         "exceeds a full turn"),
    "tilt 45 deg": (lambda d: _csv_cell(d / "pos.csv", 3, "omega_deg", "45"), "pos.csv:3:", "not a vertical frame"),
    "film point off the format": (lambda d: _csv_cell(d / "observations_film.csv", 2, "x_mm", "1e12"),
                                  "observations_film.csv:2:", "outside the 230 x 230 mm format"),
    "missing DEM": (lambda d: (d / "project.toml").write_text((d / "project.toml").read_text()
                                                              + '\n[orthophoto]\nsurface = "dem"\ndem = "none.tif"\n'),
                    "project.toml", "[orthophoto] dem 'none.tif' not found"),
    "DEM not a raster": (lambda d: ((d / "dem.tif").write_text("not a raster"),
                                    (d / "project.toml").write_text((d / "project.toml").read_text()
                                                                    + '\n[orthophoto]\nsurface = "dem"\n'
                                                                      'dem = "dem.tif"\n')),
                         "dem.tif", "cannot be opened as a raster"),
    "calibration with strings": (lambda d: ((d / "cal.toml").write_text('lever_arm_m = ["a", 0, 0]\n'),
                                            (d / "project.toml").write_text((d / "project.toml").read_text()
                                                                            + '\n[adjustment]\npos_mode = '
                                                                              '"calibrated"\ncalibration = '
                                                                              '"cal.toml"\n')),
                                 "cal.toml", "lever_arm_m"),
    "calibration with too few strip rows": (lambda d: ((d / "cal.toml").write_text(
        'grouping = "strip"\n' + "".join(f"{k} = [[0, 0, 0], [0, 0, 0]]\n" for k in (
            "gnss_shift_m", "gnss_drift_m_s", "imu_shift_deg", "imu_drift_deg_s"))),
        (d / "project.toml").write_text((d / "project.toml").read_text() + '\n[adjustment]\npos_mode = "calibrated"\n'
                                        'calibration = "cal.toml"\n')),
        "cal.toml", "the calibration has 2 strip rows but pos.csv has 3 strips"),
    "camera is a folder": (lambda d: ((d / "camdir").mkdir(),
                                      _sub(d / "project.toml", r'^camera = "camera.toml"$', 'camera = "camdir"')),
                           "camdir", "is a folder, not a file"),
    "camera 1000 m below sea level": (lambda d: _csv_cell(d / "pos.csv", 2, "z_m", "-1000"), "pos.csv:2:",
                                      "below every place on earth"),
    "camera below the ground": (lambda d: _csv_cell(d / "pos.csv", 4, "z_m", "-100"), "pos.csv:4:",
                                "is not above the lowest surveyed point"),
    "one height row wrong": (lambda d: _csv_cell(d / "pos.csv", 5, "z_m", "4000"), "pos.csv:5:",
                             "more than the strip's flying height"),
    "all times equal": (lambda d: [_csv_cell(d / "pos.csv", k, "time_s", "5") for k in range(2, 20)], "pos.csv:3:",
                        "have the same time_s 5"),
    "two times exchanged in a strip": (lambda d: _swap_cells(d / "pos.csv", 3, 5, "time_s"), "pos.csv:",
                                       "although it was exposed later"),
    "ppbs nan": (lambda d: _sub(d / "camera.toml", r"^ppa_mm = (.*)$", r"ppa_mm = \1\nppbs_mm = [nan, 0.0]"),
                 "camera.toml:6:", "ppbs_mm must be two finite numbers"),
    "identical fiducials": (lambda d: _sub(d / "camera.toml", r"^xy_mm = .*$",
                                           "xy_mm = [" + ", ".join(["[1.0, 1.0]"] * 8) + "]"),
                            "camera.toml:", "the same position"),
    "fiducials on a line": (lambda d: _sub(d / "camera.toml", r"^xy_mm = .*$",
                                           "xy_mm = [" + ", ".join(f"[{k}.0, {k}.0]" for k in range(8)) + "]"),
                            "camera.toml:", "lie on one line"),
    "negative mark diameter": (lambda d: _sub(d / "camera.toml", r"diameter_mm = 1.6", "diameter_mm = -1.6"),
                               "camera.toml:", "must be positive"),
    "unknown mark shape": (lambda d: _sub(d / "camera.toml", r'shape = "dot_ring"', 'shape = "triangle"'),
                           "camera.toml:", "'triangle' is not a valid"),
    "radial_k 1e10": (lambda d: _sub(d / "camera.toml", r"^radial_k = .*$", "radial_k = [1e10]"), "camera.toml:",
                      "not a lens's distortion"),
    "data strip of booleans": (lambda d: _sub(d / "camera.toml", r"^(mark = .*)$",
                                              r"\1\ndata_strip_mm = [true, false, 1, 2]"),
                               "camera.toml:", "data_strip_mm must be [x_min, x_max, y_min, y_max]"),
    "data strip upside down": (lambda d: _sub(d / "camera.toml", r"^(mark = .*)$",
                                              r"\1\ndata_strip_mm = [-110.0, -120.0, -100.0, 30.0]"),
                               "camera.toml:", "is not a rectangle"),
    "POS header below a comment": (lambda d: _drop_column(d / "pos.csv", "z_m", comment="# exported by the POS"),
                                   "pos.csv:2:", "no position columns"),
    "negative orthophoto cell": (lambda d: (d / "project.toml").write_text((d / "project.toml").read_text()
                                                                           + "\n[orthophoto]\ncell_m = -2\n"),
                                 "project.toml", "cell_m must be >= 0"),
}


def _import_outputs(project: Path) -> dict[str, bytes]:
    """The import stage's outputs (its manifest, which holds times and input stamps, left out)."""
    folder = load_project(project, stage_configs()).stage_dir("import")
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != "manifest.json"}


@pytest.fixture(scope="module")
def baseline_import(tmp_path_factory, small_sim) -> dict[str, bytes]:
    from conftest import write_project

    project = write_project(tmp_path_factory.mktemp("baseline") / "proj", small_sim)
    assert main(["-q", "run", str(project), "--only", "import"]) == 0
    return _import_outputs(project)


@pytest.mark.parametrize("name", list(CASES))
def test_a_bad_input_is_one_line_exit_2_and_writes_nothing(sim_project, capsys, name, baseline_import):
    edit, where, says = CASES[name]
    pristine = {p: p.read_bytes() for p in sim_project.parent.iterdir() if p.is_file()}
    edit(sim_project.parent)
    assert main(["-q", "run", str(sim_project)]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert where in lines[0] and says in lines[0], lines[0]
    try:
        wd = load_project(sim_project, stage_configs()).work_dir
    except Exception:  # the project file itself is the bad input
        wd = sim_project.parent / "work"
    assert not wd.exists(), "a rejected project must write nothing"
    # the inputs put right, a run reproduces the baseline
    for p in sim_project.parent.iterdir():
        if p.is_file() and p not in pristine:
            p.unlink()
    for p, data in pristine.items():
        p.write_bytes(data)
    assert main(["-q", "run", str(sim_project), "--only", "import"]) == 0
    assert _import_outputs(sim_project) == baseline_import


def _copy_sample(sample_project: Path, dest: Path) -> Path:
    shutil.copytree(sample_project.parent, dest, ignore=shutil.ignore_patterns("truth"))
    _sub(dest / "project.toml", r"^work_dir = .*$", 'work_dir = "work"')
    return dest / "project.toml"


SCAN_CASES = {
    "untagged scans without scan_pixel_um": (lambda d: _sub(d / "project.toml", r"^scan_pixel_um = .*$", ""),
                                             "scans/s01_0000.tif", "give [inner_orientation] scan_pixel_um"),
    "unknown mark shape": (lambda d: _sub(d / "camera.toml", r'shape = "dot_ring"', 'shape = "triangle"'),
                           "camera.toml:", "'triangle' is not a valid"),
    "scans with a film camera without fiducials": (lambda d: (d / "camera.toml").write_text(
        (d / "camera.toml").read_text().split("[fiducials]")[0]), "camera.toml", "needs a [fiducials] table"),
    "data strip in pixels": (lambda d: _sub(d / "camera.toml", r"^data_strip_mm = .*$",
                                            "data_strip_mm = [0, 300, 1000, 2500]"),
                             "camera.toml:", "lies beyond the film"),
}


@pytest.mark.parametrize("name", list(SCAN_CASES))
def test_a_bad_input_of_a_scanned_block_is_found_before_the_import_writes(sample_project, tmp_path, capsys, name):
    """The checks of the later stages (inner orientation, orthophoto) run before the import writes, also with
    --only import."""
    project = _copy_sample(sample_project, tmp_path / "s")
    edit, where, says = SCAN_CASES[name]
    edit(project.parent)
    assert main(["-q", "run", str(project), "--only", "import"]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert where in lines[0] and says in lines[0], lines[0]
    assert not (project.parent / "work").exists()
