"""The work folder's integrity (issue 17, first part): an output edited to the same size is seen, by its
changed mtime or, with the mtime restored, by `status --verify`; export refuses an edited adjustment; an
input edited in place with its mtime restored is seen through its change time."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from pipeline.cli import main
from pipeline.project import load_project
from pipeline.runner import Runner
from pipeline.stages import registered, stage_configs

ROOT = Path(__file__).resolve().parents[1]


def _states(project: Path, verify: bool = False) -> dict:
    runner = Runner(load_project(project, stage_configs()), registered(), quiet=True)
    return {s.name: s for s in runner.status(verify=verify)}


def _edit_one_digit(path: Path, keep_mtime: bool) -> None:
    """Change one digit of a CSV's second line (same size), optionally restoring the mtime."""
    st = path.stat()
    lines = path.read_text().splitlines(keepends=True)
    row = lines[1]
    k = next(i for i in range(len(row) - 1, 0, -1) if row[i].isdigit())
    lines[1] = row[:k] + str((int(row[k]) + 1) % 10) + row[k + 1:]
    path.write_text("".join(lines))
    assert path.stat().st_size == st.st_size
    if keep_mtime:
        os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))


def test_an_output_edited_to_the_same_size_is_seen(sim_project, capsys):
    assert main(["-q", "run", str(sim_project)]) == 0
    wd = load_project(sim_project, stage_configs()).work_dir
    orient = wd / "adjustment" / "orientations.csv"
    _edit_one_digit(orient, keep_mtime=False)
    s = _states(sim_project)
    assert s["adjustment"].state == "stale" and "output orientations.csv was modified" in s["adjustment"].reasons
    assert s["dg"].state == "stale"  # downstream of it
    # rerun: recomputed, fresh again
    assert main(["-q", "run", str(sim_project)]) == 0
    assert _states(sim_project)["adjustment"].state == "fresh"
    # the mtime restored as well: the cheap check cannot see it, --verify does, and export refuses it
    _edit_one_digit(orient, keep_mtime=True)
    assert _states(sim_project)["adjustment"].state == "fresh"
    v = _states(sim_project, verify=True)
    assert v["adjustment"].state == "stale" and "output orientations.csv was modified" in v["adjustment"].reasons
    p = subprocess.run([sys.executable, "-m", "pipeline", "status", "--verify", str(sim_project)], cwd=ROOT,
                       capture_output=True, text=True)
    assert "adjustment" in p.stdout and "orientations.csv was modified" in p.stdout
    assert main(["-q", "export", str(sim_project), "--format", "patb"]) == 1
    err = capsys.readouterr().err
    assert "orientations.csv was modified" in err and "run --from adjustment" in err


def test_a_copied_work_folder_stays_fresh_by_content(sim_project, tmp_path):
    """A copy changes every file's inode and mtime: the outputs are then compared by content, and pass."""
    import shutil

    assert main(["-q", "run", str(sim_project)]) == 0
    wd = load_project(sim_project, stage_configs()).work_dir
    moved = wd.with_name("work_copy")
    shutil.copytree(wd, moved)
    shutil.rmtree(wd)
    moved.rename(wd)
    states = _states(sim_project)
    assert all(s.state == "fresh" for s in states.values()), {n: s.reasons for n, s in states.items()}


def test_an_input_edited_with_its_mtime_restored_is_seen(sim_project):
    assert main(["-q", "run", str(sim_project)]) == 0
    assert _states(sim_project)["import"].state == "fresh"
    _edit_one_digit(sim_project.parent / "gcps.csv", keep_mtime=True)
    s = _states(sim_project)
    assert s["import"].state == "stale" and "input gcps changed" in s["import"].reasons
