"""Bad inputs found before anything is written (issue 17, items 5 and 6): one line naming the file and line,
exit code 2, no traceback, and no work folder."""

from __future__ import annotations

import re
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
    "camera is a folder": (lambda d: ((d / "camdir").mkdir(),
                                      _sub(d / "project.toml", r'^camera = "camera.toml"$', 'camera = "camdir"')),
                           "camdir", "is a folder, not a file"),
    "negative orthophoto cell": (lambda d: (d / "project.toml").write_text((d / "project.toml").read_text()
                                                                           + "\n[orthophoto]\ncell_m = -2\n"),
                                 "project.toml", "cell_m must be >= 0"),
}


@pytest.mark.parametrize("name", list(CASES))
def test_a_bad_input_is_one_line_exit_2_and_writes_nothing(sim_project, capsys, name):
    edit, where, says = CASES[name]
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
