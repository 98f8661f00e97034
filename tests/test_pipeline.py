"""The project file, readers, cached stage runner and CLI: bad input fails with file:line and exit 2 and
writes nothing; reruns reuse; option changes rerun; a killed run leaves nothing that looks complete."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.artifacts.imported import block_from_film_points, load_normalized
from pipeline.project import load_project
from pipeline.runner import Runner
from pipeline.stages import registered, stage_configs

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args: str) -> tuple[int, str, str]:
    """Run the CLI in a subprocess (as a user would); returns exit code, stdout, stderr."""
    p = subprocess.run([sys.executable, "-m", "pipeline", *args], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    return p.returncode, p.stdout, p.stderr


def work_dir(project: Path) -> Path:
    return load_project(project, stage_configs()).work_dir


def stage_outputs(project: Path) -> dict[str, dict]:
    """sha256 of every output of every stage, from the manifests (timings excluded)."""
    wd = work_dir(project)
    out = {}
    for s in registered():
        files = json.loads((wd / s.name / "manifest.json").read_text())["outputs"]
        out[s.name] = {k: (v["size"], v["sha256"]) for k, v in files.items()}  # (mtime and inode differ per run)
    return out


def error_line(stderr: str) -> str:
    lines = [ln for ln in stderr.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, stderr
    return lines[0]


# ---------------------------------------------------------------------------------------------- happy path


def test_run_reuse_and_normalised_block(sim_project, small_sim):
    assert main(["-q", "run", str(sim_project)]) == 0
    wd = work_dir(sim_project)
    for s in registered():
        assert (wd / s.name / "manifest.json").is_file()
    first = stage_outputs(sim_project)
    runner = Runner(load_project(sim_project, stage_configs()), registered(), quiet=True)
    records = runner.run()
    assert all(not r["ran"] for r in records)
    assert stage_outputs(sim_project) == first
    # the normalised block equals the simulated one (film mm exact to the CSV's full precision)
    block = block_from_film_points(load_normalized(wd / "import"))
    sim = small_sim.block
    assert block.image_ids == sim.image_ids
    assert len(block.observations) == len(sim.observations)
    np.testing.assert_allclose(block.observations.xy_film_mm, sim.observations.xy_film_mm, atol=1e-12)
    np.testing.assert_allclose(block.pos.angles_rad, sim.pos.angles_rad, atol=1e-12)
    origin = np.array(load_normalized(wd / "import").frame["origin_m"])
    from conftest import ORIGIN
    np.testing.assert_allclose(block.pos.antenna_xyz_m + origin - ORIGIN, sim.pos.antenna_xyz_m, atol=1e-6)
    np.testing.assert_array_equal(block.pos.strip, sim.pos.strip + 1)


@pytest.mark.slow
def test_option_change_reruns_and_status_says_why(sim_project):
    assert main(["-q", "run", str(sim_project)]) == 0
    code, out, _ = run_cli("status", str(sim_project))
    assert code == 0 and "import" in out and "fresh" in out
    text = sim_project.read_text() + "default_sigma_px = 0.7\n"
    sim_project.write_text(text)
    code, out, _ = run_cli("status", str(sim_project))
    assert "stale" in out and "default_sigma_px: 0.5 -> 0.7" in out
    runner = Runner(load_project(sim_project, stage_configs()), registered(), quiet=True)
    assert [r["ran"] for r in runner.run()][0] is True
    # an input file change is named too
    pos = sim_project.parent / "pos.csv"
    pos.write_text(pos.read_text().replace(",0.05,", ",0.06,", 1))
    code, out, _ = run_cli("status", str(sim_project))
    assert "input pos changed" in out


@pytest.mark.slow
def test_clean_and_force(sim_project):
    assert main(["-q", "run", str(sim_project)]) == 0
    assert main(["-q", "clean", str(sim_project), "import"]) == 0
    code, out, _ = run_cli("status", str(sim_project))
    assert "missing" in out
    assert main(["-q", "run", str(sim_project)]) == 0
    runner = Runner(load_project(sim_project, stage_configs()), registered(), quiet=True)
    assert all(r["ran"] for r in runner.run(force=True))
    assert main(["-q", "clean", str(sim_project)]) == 0
    assert not work_dir(sim_project).exists()


@pytest.mark.slow
def test_sigkill_mid_stage_then_run_gives_same_outputs(tmp_path, small_sim):
    from conftest import write_project

    ref = write_project(tmp_path / "ref", small_sim)
    assert main(["-q", "run", str(ref)]) == 0
    reference = stage_outputs(ref)

    proj = write_project(tmp_path / "killed", small_sim)
    env = dict(os.environ, FILMTRI_DEBUG_SLOW_COMMIT_S="30")
    p = subprocess.Popen([sys.executable, "-m", "pipeline", "-q", "run", str(proj)], cwd=ROOT, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wd = work_dir(proj)
    deadline = time.time() + 60
    # wait until the stage has written its outputs into the staging folder, then kill it
    while time.time() < deadline:
        partial = list(wd.glob(".import.partial-*")) if wd.exists() else []
        if partial and (partial[0] / "summary.json").exists():
            break
        time.sleep(0.05)
    else:
        p.kill()
        pytest.fail("the stage never reached its outputs")
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert not (wd / "import" / "manifest.json").exists()  # nothing looks complete
    code, out, _ = run_cli("status", str(proj))
    assert "missing" in out
    assert main(["-q", "run", str(proj)]) == 0
    # the report embeds the project path and the stage timings, so it is compared by its stage summaries
    outputs = stage_outputs(proj)
    ref_report, new_report = reference.pop("report"), outputs.pop("report")
    assert outputs == reference
    assert set(ref_report) == set(new_report)
    a = json.loads((work_dir(ref) / "report" / "summary.json").read_text())["stages"]
    b = json.loads((wd / "report" / "summary.json").read_text())["stages"]
    assert a == b
    assert not list(wd.glob(".import.*"))  # leftovers cleaned


# ---------------------------------------------------------------------------------------------- bad input


def _assert_fails(project: Path, *fragments: str) -> None:
    code, out, err = run_cli("run", str(project))
    assert code == 2, (code, out, err)
    line = error_line(err)
    for f in fragments:
        assert f in line, (f, line)
    assert not (project.parent / "work").exists(), "a failed validation must write nothing"


def test_unknown_key_in_project(sim_project):
    text = sim_project.read_text().replace('camera = "camera.toml"', 'camera = "camera.toml"\ncamra = "x"')
    sim_project.write_text(text)
    lineno = text.splitlines().index('camra = "x"') + 1
    _assert_fails(sim_project, f"project.toml:{lineno}:", "unknown key 'camra'", "camera")


def test_unknown_stage_option(sim_project):
    sim_project.write_text(sim_project.read_text() + "default_sigma_pix = 1.0\n")
    _assert_fails(sim_project, "unknown option 'default_sigma_pix'", "default_sigma_px")


@pytest.mark.parametrize("option, fragment", [("lsm_tolerance_px = 0.0", "must be positive"),
                                              ("lsm_min_correlation = 1.5", "lsm_min_correlation must be in (0, 1]")])
def test_bad_matching_lsm_option(sim_project, option, fragment):
    sim_project.write_text(sim_project.read_text() + f"\n[matching]\n{option}\n")
    _assert_fails(sim_project, "project.toml", "[matching]", fragment)


def test_unknown_table(sim_project):
    sim_project.write_text(sim_project.read_text() + "\n[imprt]\nx = 1\n")
    _assert_fails(sim_project, "unknown table [imprt]", "import")


def test_missing_file(sim_project):
    sim_project.write_text(sim_project.read_text().replace('pos = "pos.csv"', 'pos = "nopos.csv"'))
    _assert_fails(sim_project, "project.toml:", "nopos.csv", "not found")


def test_bad_crs(sim_project):
    sim_project.write_text(sim_project.read_text().replace('"EPSG:32632"', '"EPSG:999999"'))
    _assert_fails(sim_project, "project.toml:3:", "EPSG:999999")


@pytest.mark.parametrize("edit, fragments", [
    (lambda lines: lines.__setitem__(3, lines[3].replace(lines[3].split(",")[2], "nan", 1)),
     ["pos.csv:4:", "not a finite number"]),
    (lambda lines: lines.__setitem__(0, lines[0].replace("x_m", "x")), ["pos.csv:1:", "no position columns"]),
    (lambda lines: lines.__setitem__(5, lines[4]), ["pos.csv:6:", "duplicate image", "line 5"]),
    (lambda lines: lines.__setitem__(0, lines[0].replace("kappa_deg", "kappa")),
     ["pos.csv:1:", "attitude columns incomplete", "kappa"]),
    (lambda lines: lines.__setitem__(2, lines[2].replace("0.05", "abc", 1)), ["pos.csv:3:", "'abc' is not a number"]),
])
@pytest.mark.slow
def test_bad_pos_rows(sim_project, edit, fragments):
    # (a pos.csv may lack time_s, the attitudes or rows: tests/test_positions_only.py)
    pos = sim_project.parent / "pos.csv"
    lines = pos.read_text().splitlines()
    edit(lines)
    pos.write_text("\n".join(lines) + "\n")
    _assert_fails(sim_project, *fragments)


def test_degrees_declared_as_radians(sim_project):
    pos = sim_project.parent / "pos.csv"
    pos.write_text(pos.read_text().replace("phi_deg,omega_deg,kappa_deg", "phi_rad,omega_rad,kappa_rad"))
    # kappa of the return strips is ~180 (deg): far beyond 2 pi when read as radians
    _assert_fails(sim_project, "pos.csv:", "radians", "_deg")


def test_unknown_image_in_measurements(sim_project):
    obs = sim_project.parent / "observations_film.csv"
    lines = obs.read_text().splitlines()
    parts = lines[10].split(",")
    parts[1] = "s99_9999"
    lines[10] = ",".join(parts)
    obs.write_text("\n".join(lines) + "\n")
    # without scans, every image with POS or measurements is in the block; an image with a single measurement
    # and no POS row cannot be oriented (a typo in the image column, most likely)
    _assert_fails(sim_project, "s99_9999", "no POS row and only 1 measurement")


def test_bad_gcp_rows(sim_project):
    g = sim_project.parent / "gcps.csv"
    lines = g.read_text().splitlines()
    lines[2] = lines[2].rsplit(",", 1)[0] + ",checkpoint"
    g.write_text("\n".join(lines) + "\n")
    _assert_fails(sim_project, "gcps.csv:3:", "role")


def test_bad_camera(sim_project):
    cam = sim_project.parent / "camera.toml"
    text = cam.read_text().replace("focal_length_mm = ", "focal_length_mm = -")
    cam.write_text(text)
    lineno = [i for i, ln in enumerate(text.splitlines(), 1) if ln.startswith("focal_length_mm")][0]
    _assert_fails(sim_project, f"camera.toml:{lineno}:", "focal_length_mm")


def test_empty_and_wrong_row_length(sim_project):
    obs = sim_project.parent / "observations_film.csv"
    lines = obs.read_text().splitlines()
    lines[4] = lines[4] + ",extra"
    obs.write_text("\n".join(lines) + "\n")
    _assert_fails(sim_project, "observations_film.csv:5:", "6 values but the header has 5")


def test_run_until_a_stage_runs_it_and_its_predecessors_only(sim_project, capsys):
    from pipeline.cli import main

    assert main(["--json", "run", str(sim_project), "--until", "adjustment"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [r["stage"] for r in out["stages"]] == ["import", "inner_orientation", "matching", "adjustment"]
    assert all(r["ran"] for r in out["stages"])
    assert main(["--json", "run", str(sim_project), "--from", "matching", "--until", "matching"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [(r["stage"], r["ran"]) for r in out["stages"]] == [("matching", True)]


def test_a_dem_inside_the_scans_folder_is_not_taken_for_a_scan(tmp_path):
    """Issue 18: a scans folder that also holds the [orthophoto] dem lists the scans only."""
    from pipeline.project import load_project
    from pipeline.stages import stage_configs

    scans = tmp_path / "scans"
    scans.mkdir()
    for name in ("a.tif", "b.tif", "dem.tif"):
        (scans / name).write_bytes(b"II*\x00")
    (tmp_path / "camera.toml").write_text("")
    (tmp_path / "project.toml").write_text('[project]\nname = "t"\ncrs = "EPSG:32632"\n\n[inputs]\n'
                                           'camera = "camera.toml"\nscans = "scans"\n\n[orthophoto]\n'
                                           'surface = "dem"\ndem = "scans/dem.tif"\n')
    project = load_project(tmp_path / "project.toml", stage_configs())
    assert [p.name for p in project.inputs.scans] == ["a.tif", "b.tif"]


def test_a_film_mm_project_needs_no_fiducials(sim_project):
    """Issue 19: with film-mm measurements only, the camera file needs no placeholder [fiducials] or mark."""
    from pipeline.cli import main

    cam = sim_project.parent / "camera.toml"
    text = cam.read_text()
    cam.write_text(text[:text.index("[fiducials]")])
    assert main(["-q", "run", str(sim_project), "--until", "adjustment"]) == 0


def test_only_a_stage_whose_upstream_is_missing_names_until(sim_project, capsys):
    """Issue 19: `--only adjustment` on a fresh project says how to run it with what it needs."""
    from pipeline.cli import main

    assert main(["-q", "run", str(sim_project), "--only", "adjustment"]) == 1
    err = capsys.readouterr().err
    assert "needs 'import', which is missing" in err and "run --until adjustment" in err, err
