"""docs/first_block.md followed literally, as a new user would: the project is built only from the page's
fenced blocks (no test helpers, not the generator's project files) and its commands are run in order.

The page marks its blocks in the fence's info string:

* ```` ```toml file=NAME ```` (or csv, text): the user writes this file;
* ```` ```toml append=NAME ````: the user appends these lines to the file;
* ```` ```toml expect=NAME ````: what the preceding command wrote (compared as parsed TOML);
* ```` ```sh run ````: commands run in the block's folder, `filmtri` being `<this python> -m pipeline` and `python`
  this interpreter; other ```` ```sh ```` blocks are shown only, but every `filmtri` line must parse.

The walk-through then has to reach the orthophoto with the figures the page's table states, every file written
from the page has to parse with the project's readers, and the page's POS, GCP and image-measurement values have
to be the practice block's (the generator is seeded). The fast tests check the page's links, the options it
names and its command lines against the code.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shlex
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "first_block.md"
FENCE = re.compile(r"^```([^\n]*)\n(.*?)^```[ \t]*$", re.M | re.S)
BASH_PREAMBLE = ('set -euo pipefail\n'
                 'filmtri() { "$FIRST_BLOCK_PYTHON" -m pipeline "$@"; }\n'
                 'python() { "$FIRST_BLOCK_PYTHON" "$@"; }\n')
STAGES = ("import", "inner_orientation", "matching", "adjustment", "dg", "orthophoto", "report")


@dataclass(frozen=True)
class Block:
    lang: str
    attrs: dict
    flags: frozenset
    body: str
    line: int  # line of the opening fence in the page

    def where(self) -> str:
        return f"docs/first_block.md:{self.line}"


def doc_blocks(text: str | None = None) -> list[Block]:
    """The fenced blocks of the page in order, with their info-string marks."""
    text = DOC.read_text(encoding="utf-8") if text is None else text
    out = []
    for m in FENCE.finditer(text):
        words = m.group(1).split()
        lang = words[0] if words else ""
        attrs = dict(w.split("=", 1) for w in words[1:] if "=" in w)
        flags = frozenset(w for w in words[1:] if "=" not in w)
        out.append(Block(lang, attrs, flags, m.group(2), text.count("\n", 0, m.start()) + 1))
    return out


def written_files() -> dict[str, Block]:
    return {b.attrs["file"]: b for b in doc_blocks() if "file" in b.attrs}


def github_slug(heading: str) -> str:
    """The anchor GitHub gives a Markdown heading."""
    s = heading.strip().lower()
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def headings(path: Path) -> set[str]:
    text = FENCE.sub("", path.read_text(encoding="utf-8"))  # a '#' line inside a code block is no heading
    return {github_slug(m.group(1)) for m in re.finditer(r"^#{1,6} +(.+?) *$", text, re.M)}


def read_lines(path: Path) -> list[str]:
    return path.read_text(encoding="utf-8").splitlines()


def csv_rows(path: Path) -> list[list[str]]:
    lines = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip() and not ln.startswith("#")]
    return list(csv.reader(lines))


# ------------------------------------------------------------------------------------------- the page alone


def test_the_page_has_every_file_and_command_of_the_walk_through():
    blocks = doc_blocks()
    files = written_files()
    for name in ("practice.toml", "calibration_report.txt", "pos.csv", "gcps.csv", "gcp_image_px.csv",
                 "project.toml"):
        assert name in files, f"docs/first_block.md has no ```... file={name}``` block"
    assert any(b.attrs.get("append") == "camera.toml" for b in blocks), "no block appends to camera.toml"
    runs = "\n".join(b.body for b in blocks if b.lang == "sh" and "run" in b.flags)
    for needed in ("python -m sample_data.generate", "filmtri camera calibration_report.txt",
                   "filmtri run project.toml --until", "filmtri run project.toml\n", "filmtri status"):
        assert needed in runs, f"the page's run blocks lack {needed!r}"
    text = DOC.read_text(encoding="utf-8")
    for option in ("--until", "--only"):
        assert option in text


def test_every_filmtri_command_on_the_page_is_one_the_cli_accepts(capsys):
    from pipeline.cli import build_parser

    n = 0
    for b in doc_blocks():
        if b.lang != "sh":
            continue
        for k, line in enumerate(b.body.splitlines(), 1):
            argv = shlex.split(line, comments=True)
            if not argv or argv[0] != "filmtri":
                continue
            try:
                build_parser().parse_args(argv[1:])
            except SystemExit:
                pytest.fail(f"{b.where()} + {k}: `{line.strip()}` is not a valid command: "
                            f"{capsys.readouterr().err.strip()}")
            n += 1
    assert n >= 8


def test_the_page_links_resolve_to_files_and_headings():
    text = FENCE.sub("", DOC.read_text(encoding="utf-8"))
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    assert len(links) > 10
    for link in links:
        if re.match(r"[a-z]+://", link):
            continue
        target, _, anchor = link.partition("#")
        path = (DOC.parent / target).resolve() if target else DOC
        assert path.is_file(), f"docs/first_block.md links {link!r}: {path} does not exist"
        if anchor:
            assert anchor in headings(path), f"docs/first_block.md links {link!r}: {path.name} has no such heading"


def test_the_options_the_page_names_exist():
    from pipeline.cli import option_tables
    from pipeline.config import describe_config

    known = {name: {k for k, _, _ in describe_config(t)} if isinstance(t, type) else set(t)
             for name, t in option_tables().items()}
    camera_tables = {"camera", "distortion", "fiducials", "sensor"}  # camera.toml, checked by its reader
    text = DOC.read_text(encoding="utf-8")
    mentions = re.findall(r"`\[(\w+)\] (\w+)", text)
    assert len(mentions) > 10
    for table, key in mentions:
        if table in camera_tables:
            continue
        assert table in known, f"docs/first_block.md names `[{table}] {key}`: no table [{table}] in project.toml"
        assert key in known[table], f"docs/first_block.md names `[{table}] {key}`: no such option"


def test_the_readme_links_the_page():
    assert "(docs/first_block.md)" in (ROOT / "README.md").read_text(encoding="utf-8")


def expected_figures() -> list[tuple[str, str, str]]:
    """(stage, key, condition) rows of the page's expected-figures table."""
    text = DOC.read_text(encoding="utf-8")
    start = text.index("<!-- first-block: expected figures")
    rows = []
    for line in text[start:].splitlines()[1:]:
        if not line.startswith("|"):
            if rows:
                break
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells[0] in ("figure", "") or set(cells[0]) <= set("-"):
            continue
        rows.append((cells[1].strip("`"), cells[2].strip("`"), cells[3]))
    assert len(rows) >= 8 and {s for s, _, _ in rows} <= set(STAGES), rows
    return rows


def check_condition(value, condition: str) -> bool:
    m = re.fullmatch(r"(below|above) ([-\d.eE]+)", condition)
    if m:
        limit = float(m.group(2))
        return value < limit if m.group(1) == "below" else value > limit
    if condition == "empty":
        return value in ([], {}, None, "")
    if condition in ("true", "false"):
        return value is (condition == "true")
    return value == int(condition)


def test_the_expected_figures_table_reads():
    for _, _, cond in expected_figures():
        assert re.fullmatch(r"(below|above) [-\d.eE]+|empty|true|false|\d+", cond), cond


# ------------------------------------------------------------------------------------------- the walk-through


@pytest.fixture(scope="module")
def walked(tmp_path_factory) -> Path:
    """The folder of the block after every step of the page, in the page's order."""
    folder = tmp_path_factory.mktemp("user") / "first_block"
    folder.mkdir()
    env = {**os.environ, "FIRST_BLOCK_PYTHON": sys.executable, "OPENBLAS_NUM_THREADS": "1"}
    for b in doc_blocks():
        if "file" in b.attrs:
            (folder / b.attrs["file"]).write_text(b.body, encoding="utf-8")
        elif "append" in b.attrs:
            target = folder / b.attrs["append"]
            assert target.is_file(), f"{b.where()}: appends to {target.name}, which no earlier step wrote"
            text = target.read_text(encoding="utf-8")
            if target.name == "camera.toml":  # the page: "the file ends with the [fiducials] table"
                tables = re.findall(r"^\[(\w+)\]\s*$", text, re.M)
                assert tables[-1] == "fiducials", f"camera.toml now ends with [{tables[-1]}], not [fiducials]"
            target.write_text(text + ("" if text.endswith("\n") else "\n") + b.body, encoding="utf-8")
        elif "expect" in b.attrs:
            target = folder / b.attrs["expect"]
            assert tomllib.loads(target.read_text(encoding="utf-8")) == tomllib.loads(b.body), \
                f"{b.where()}: {target.name} as written by the command differs from the page's:\n" \
                f"{target.read_text(encoding='utf-8')}"
        elif b.lang == "sh" and "run" in b.flags:
            p = subprocess.run(["bash", "-c", BASH_PREAMBLE + b.body], cwd=folder, env=env, capture_output=True,
                               text=True, timeout=900)
            assert p.returncode == 0, f"{b.where()}: the commands\n{b.body}failed ({p.returncode}):\n" \
                                      f"{p.stdout[-2000:]}\n{p.stderr[-4000:]}"
    return folder


def work(folder: Path) -> Path:
    return folder / "work" / "first_block"


def summary(folder: Path, stage: str) -> dict:
    return json.loads((work(folder) / stage / "summary.json").read_text())


def dig(d: dict, dotted: str):
    for k in dotted.split("."):
        d = d[k]
    return d


@pytest.mark.slow
def test_the_walk_through_reaches_the_orthophoto(walked):
    import rasterio

    project = tomllib.loads((walked / "project.toml").read_text())
    mosaic = work(walked) / "orthophoto" / "mosaic.tif"
    assert mosaic.is_file() and mosaic.stat().st_size > 0
    with rasterio.open(mosaic) as ds:  # the page: one grey band in the project CRS, no-data 0, cell_m cells
        assert ds.crs.to_string() == project["project"]["crs"]
        assert ds.res == (project["orthophoto"]["cell_m"],) * 2
        assert ds.count == 1 and ds.nodata == 0
        assert (ds.dataset_mask() > 0).mean() > 0.5
        assert ds.read(1).std() > 5  # a picture, not a constant
    assert (work(walked) / "report" / "report.html").is_file()
    p = subprocess.run([sys.executable, "-m", "pipeline", "--json", "status", "project.toml"], cwd=walked,
                       capture_output=True, text=True, timeout=300)
    states = {s["stage"]: s["state"] for s in json.loads(p.stdout)}
    assert states == {s: "fresh" for s in STAGES}, states  # the page: "status now says fresh for every stage"


@pytest.mark.slow
def test_the_figures_are_those_the_page_states(walked):
    for stage, key, cond in expected_figures():
        value = dig(summary(walked, stage), key)
        assert check_condition(value, cond), f"{stage} {key} = {value!r}; docs/first_block.md says {cond}"
    a = summary(walked, "adjustment")
    for k in ("xy", "z"):  # README: check RMSE about the theoretical; "look closer" at several times it
        assert a[f"check_rmse_{k}_m"] < 2.0 * a[f"check_theoretical_{k}_m"], a
    text = " ".join(DOC.read_text(encoding="utf-8").split())
    m = re.search(r"about ([\d.]+) m in planimetry and ([\d.]+) m in height, against theoretical figures of about "
                  r"([\d.]+) m and ([\d.]+) m", text)
    assert m, "the page no longer states the practice block's check-point figures"
    stated = [float(v) for v in m.groups()]
    got = [a["check_rmse_xy_m"], a["check_rmse_z_m"], a["check_theoretical_xy_m"], a["check_theoretical_z_m"]]
    for s, g in zip(stated, got):
        assert abs(g - s) <= 0.35 * s + 0.02, f"the page says about {stated}, the run gives {got}"
    io = {r["image"]: r for r in csv.DictReader(read_lines(work(walked) / "inner_orientation" / "images.csv"))}
    assert all(r["status"] == "ok" for r in io.values()), io
    assert "`rot180` for `s01_0002`" in text  # the page: the third scan was scanned turned by 180 deg
    assert io["s01_0002"]["orientation"] == "rot180", io["s01_0002"]
    params = {r["parameter"]: r for r in csv.DictReader(read_lines(work(walked) / "adjustment" / "parameters.csv"))}
    lever = tomllib.loads((walked / "project.toml").read_text())["adjustment"]["lever_arm_m"]
    for c, v in zip("uvw", lever):  # the page: the lever arm is `known`, the value given
        row = params[f"lever_arm_{c}_m"]
        assert row["status"] == "known" and float(row["value"]) == pytest.approx(v)
    shifts = [float(r["value"]) for n, r in params.items() if n.startswith("gnss_shift_z_m")]
    assert shifts and max(map(abs, shifts)) < 1.0, shifts  # the page: decimetres, not the geoid's metres


@pytest.mark.slow
def test_every_file_written_from_the_page_parses_with_the_project_readers(walked):
    from adjustment.camera import distortion_mm
    from pipeline.calibration_report import read_usgs_report_text
    from pipeline.project import load_project
    from pipeline.readers import read_camera, read_gcps, read_image_points_px, read_pos
    from pipeline.stages import stage_configs
    from sample_data.generate import load_config

    cfg = load_config(walked / "practice.toml")
    assert (cfg.block.n_strips, cfg.block.images_per_strip) == (2, 4)
    report = read_usgs_report_text(walked / "calibration_report.txt")
    project = load_project(walked / "project.toml", stage_configs())
    assert project.inputs.camera == walked / "camera.toml" and project.inputs.pos == walked / "pos.csv"
    assert all(p.parent == walked / "scans" for p in project.inputs.scans)  # the user's scans, not practice/
    cam = read_camera(walked / "camera.toml")
    pos = read_pos(walked / "pos.csv")
    gcps = read_gcps(walked / "gcps.csv")
    px = read_image_points_px(walked / "gcp_image_px.csv")
    assert cam.kind == "film" and cam.mark["shape"] == "dot_ring" and cam.data_strip_mm is not None
    assert list(cam.camera.fiducial_ids) == report["fiducials"]["ids"]
    assert pos.angle_kind == "phi_omega_kappa" and len(pos.image_ids) == 8
    assert sorted(pos.image_ids) == sorted(p.stem for p in project.inputs.scans)  # image id = scan file stem
    assert int(gcps.is_check.sum()) == 6 and len(gcps.ids) == 11
    assert set(px.point_ids) <= set(gcps.ids) and set(px.image_ids) <= set(pos.image_ids)

    # the report's camera is the practice camera (the generator's own camera.toml)
    truth = read_camera(walked / "practice" / "camera.toml")
    c, t = cam.camera, truth.camera
    assert c.focal_mm == t.focal_mm and tuple(c.pp_mm) == tuple(t.pp_mm) and tuple(c.format_mm) == tuple(t.format_mm)
    assert np.array_equal(c.fiducials_mm, t.fiducials_mm) and tuple(c.fiducial_ids) == tuple(t.fiducial_ids)
    assert cam.mark == truth.mark and cam.data_strip_mm == truth.data_strip_mm
    r = np.linspace(0.0, 150.0, 31)
    xy = np.column_stack([r, np.zeros_like(r)])
    dr = distortion_mm(xy, c.radial_k, c.decentering_p) - distortion_mm(xy, t.radial_k, t.decentering_p)
    assert np.abs(dr).max() < 0.1e-3, dr  # the report's table within 0.1 um of the simulated lens


@pytest.mark.slow
def test_the_page_values_are_the_practice_block(walked):
    """The POS, GCP and measurement values pasted into the page are the generator's (seeded) ones; the GCP
    heights orthometric with the project's undulation (h = H + N)."""
    gen = walked / "practice"
    assert csv_rows(walked / "pos.csv") == csv_rows(gen / "pos.csv"), "pos.csv on the page is not the practice POS"
    assert csv_rows(walked / "gcp_image_px.csv") == csv_rows(gen / "gcp_image_px.csv"), \
        "gcp_image_px.csv on the page is not the practice block's measurements"
    imp = tomllib.loads((walked / "project.toml").read_text())["import"]
    assert imp.get("gcp_heights", "orthometric") == "orthometric"
    n = imp["geoid_undulation_m"]
    mine, theirs = csv_rows(walked / "gcps.csv"), csv_rows(gen / "gcps.csv")
    assert mine[0] == theirs[0] and len(mine) == len(theirs)
    z = mine[0].index("z_m")
    for a, b in zip(mine[1:], theirs[1:]):
        assert a[:z] + a[z + 1:] == b[:z] + b[z + 1:], (a, b)
        assert float(a[z]) + n == pytest.approx(float(b[z]), abs=1e-4), (a, b, n)
