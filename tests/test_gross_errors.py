"""Gross errors named (issue 17, item 7): the screening before the adjustment names a GCP 100 m off, swapped
POS rows, a heading 180 deg off and a wrong position, and a 10 % focal error gives a camera hint; clean blocks
give no finding."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from adjustment.screening import screen_block
from pipeline.cli import main
from sample_data.block import TEST1, TEST2, simulate_block


def _rows(path: Path) -> tuple[list[str], list[list[str]]]:
    lines = path.read_text().splitlines()
    return lines[0].split(","), [r.split(",") for r in lines[1:]]


def _write(path: Path, header: list[str], rows: list[list[str]]) -> None:
    path.write_text("\n".join([",".join(header)] + [",".join(r) for r in rows]) + "\n")


def _shift(path: Path, row: int, column: str, by: float) -> str:
    """Add `by` to a cell of data row `row` (0-based); returns the row's first cell (its id)."""
    h, rows = _rows(path)
    rows[row][h.index(column)] = repr(float(rows[row][h.index(column)]) + by)
    _write(path, h, rows)
    return rows[row][0]


def _swap(path: Path, a: int, b: int) -> tuple[str, str]:
    """Exchange data rows a and b but for their image names: two exposures given each other's names (the time
    and strip go with the row, so the time order along the strips stays right)."""
    h, rows = _rows(path)
    for c in h:
        if c == "image":
            continue
        k = h.index(c)
        rows[a][k], rows[b][k] = rows[b][k], rows[a][k]
    _write(path, h, rows)
    return rows[a][0], rows[b][0]


def _first_control(path: Path) -> int:
    h, rows = _rows(path)
    return next(i for i, r in enumerate(rows) if r[h.index("role")] == "control")


def _run(project: Path, capsys) -> tuple[int, str]:
    code = main(["-q", "run", str(project)])
    return code, capsys.readouterr().err


def _error_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_a_gcp_100_m_off_is_named(sim_project, capsys):
    d = sim_project.parent
    gcp = _shift(d / "gcps.csv", _first_control(d / "gcps.csv"), "x_m", 100.0)
    code, err = _run(sim_project, capsys)
    line = _error_line(err)
    assert code == 2 and "gcps.csv" in line
    assert f"surveyed point {gcp!r} lies" in line and "m from where the POS-oriented images put it" in line, line


@pytest.mark.parametrize("rows", [(1, 2), (1, 8)], ids=["in a strip", "across strips"])
def test_swapped_pos_rows_are_named(sim_project, capsys, rows):
    a, b = _swap(sim_project.parent / "pos.csv", *rows)
    code, err = _run(sim_project, capsys)
    line = _error_line(err)
    assert code == 2 and "pos.csv" in line
    assert re.search(rf"POS rows of images '({a}|{b})' and '({a}|{b})' look swapped", line), line


def test_a_heading_180_deg_off_is_named(sim_project, capsys):
    image = _shift(sim_project.parent / "pos.csv", 3, "kappa_deg", 180.0)
    code, err = _run(sim_project, capsys)
    line = _error_line(err)
    assert code == 2 and f"image {image!r}: its POS does not fit its tie points" in line
    assert re.search(r"attitude differs from the POS by -?1(79|80)\.\d deg in kappa", line), line


def test_a_wrong_position_is_rejected_by_the_adjustment_and_stops_with_screening_stop(sim_project, capsys):
    d = sim_project.parent
    image = _shift(d / "pos.csv", 4, "y_m", 300.0)
    code, err = _run(sim_project, capsys)  # warn: the data snooping rejects the GNSS row, the finding is kept
    assert code == 0, err
    summary = json.loads((d / "work" / "adjustment" / "summary.json").read_text())
    found = summary["screening"]["findings"]
    assert [f["names"] for f in found] == [[image]] and found[0]["kind"] == "pos"
    assert abs(found[0]["magnitude_m"] - 300.0) < 15.0, found  # the resection puts it 300 m from its POS
    rejected = (d / "work" / "adjustment" / "rejected.csv").read_text()
    assert re.search(rf"^gnss,{image},", rejected, re.M), rejected
    text = (d / "project.toml").read_text() + '\n[adjustment]\nscreening = "stop"\n'
    (d / "project.toml").write_text(text)
    code, err = _run(sim_project, capsys)
    line = _error_line(err)
    assert code == 2 and "pos.csv" in line and f"image {image!r}" in line and "300 m from its POS" in line, line


def test_a_focal_length_10_percent_off_gives_a_camera_hint(sim_project, capsys):
    d = sim_project.parent
    text = (d / "camera.toml").read_text()
    f = float(re.search(r"^focal_length_mm = (.*)$", text, re.M).group(1))
    (d / "camera.toml").write_text(re.sub(r"^focal_length_mm = .*$", f"focal_length_mm = {f * 1.1!r}", text,
                                          flags=re.M))
    code, err = _run(sim_project, capsys)
    assert code == 0, err
    summary = json.loads((d / "work" / "adjustment" / "summary.json").read_text())
    hints = [x for x in summary["screening"]["findings"] if x["kind"] == "camera"]
    assert len(hints) == 1 and "a focal length about 10 % too long" in hints[0]["message"], summary["screening"]
    assert 'additional_parameters = ["interior"]' in hints[0]["message"]
    assert all(x["kind"] == "camera" for x in summary["screening"]["findings"])


def test_images_without_pos_are_resected_on_the_ground_control_and_the_tie_points(sim_project, capsys):
    d = sim_project.parent
    (d / "project.toml").write_text((d / "project.toml").read_text().replace('pos = "pos.csv"\n', ""))
    code, err = _run(sim_project, capsys)
    assert code == 0, err
    summary = json.loads((d / "work" / "adjustment" / "summary.json").read_text())
    src = summary["approximations"]["sources"]
    assert src.get("surveyed-point resection", 0) > 0 and src.get("tie-point resection", 0) > 0, src
    assert sum(src.values()) == summary["n_images"] and summary["converged"]


def test_an_image_without_any_approximate_orientation_names_what_a_project_can_give(sim_project, capsys):
    d = sim_project.parent
    text = (d / "project.toml").read_text().replace('pos = "pos.csv"\n', "").replace('gcps = "gcps.csv"\n', "")
    (d / "project.toml").write_text(text)
    code, err = _run(sim_project, capsys)
    line = _error_line(err)
    assert code == 2 and "has no approximate orientation" in line and "[inputs] pos" in line, line
    assert "Block." not in line


@pytest.mark.parametrize("params", [TEST1, TEST2], ids=["Test 1", "Test 2"])
def test_clean_blocks_give_no_finding(params):
    sim = simulate_block(params)
    s = screen_block(sim.block, conv=sim.block.convention)
    assert s.n_pairs > 1000 and not s.findings, [f.message for f in s.findings]
    assert max(s.image_score.values()) < 0.7  # the tolerance is 1


def test_the_clean_sim_project_gives_no_finding(sim_project, capsys):
    code, err = _run(sim_project, capsys)
    assert code == 0, err
    summary = json.loads((sim_project.parent / "work" / "adjustment" / "summary.json").read_text())
    assert summary["screening"]["findings"] == [] and summary["screening"]["n_pairs"] > 50
