"""The work folder's integrity (issue 17, first part; the relocation test sits in test_sample_end_to_end.py): an
output edited to the same size is seen, by its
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
    """Change one digit of a CSV's first data row (same size), optionally restoring the mtime."""
    st = path.stat()
    lines = path.read_text().splitlines(keepends=True)
    n = next(i for i, ln in enumerate(lines) if not ln.startswith("#")) + 1  # (after comments and the header)
    row = lines[n]
    k = next(i for i in range(len(row) - 1, 0, -1) if row[i].isdigit())
    lines[n] = row[:k] + str((int(row[k]) + 1) % 10) + row[k + 1:]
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


# ------------------------------------------------------------------------------------------ lock, clean, workers


def test_a_second_command_on_the_same_work_folder_waits_or_names_the_holder(sim_project):
    from pipeline.errors import PipelineError
    from pipeline.runner import ProjectLock

    project = load_project(sim_project, stage_configs())
    with ProjectLock(project.work_dir, "run"):
        runner = Runner(project, registered(), quiet=True, wait_for_lock=False)
        try:
            runner.run()
        except PipelineError as e:
            assert f"pid {os.getpid()} (run" in str(e) and "in use by" in str(e)
        else:
            raise AssertionError("a second run went ahead while the first held the lock")
    # the lock is free again: the run goes ahead
    assert Runner(project, registered(), quiet=True, wait_for_lock=False).run()


def test_a_killed_holder_frees_the_lock(sim_project):
    """A process that holds the lock and is SIGKILLed leaves the lock free (the kernel drops it)."""
    import signal
    import time

    project = load_project(sim_project, stage_configs())
    code = ("import sys, time; from pathlib import Path; from pipeline.runner import ProjectLock\n"
            f"l = ProjectLock(Path({str(project.work_dir)!r}), 'run').__enter__(); print('held', flush=True); "
            "time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=10)
    t0 = time.time()
    assert Runner(project, registered(), quiet=True, wait_for_lock=False).run()
    assert time.time() - t0 < 60


def test_an_interrupted_clean_leaves_a_usable_work_folder(sim_project):
    """A clean killed after deleting the marker leaves only the hash cache: the next run adopts the folder."""
    assert main(["-q", "run", str(sim_project)]) == 0
    wd = load_project(sim_project, stage_configs()).work_dir
    import shutil

    for p in wd.iterdir():
        if p.name != ".file-hashes.json":
            (shutil.rmtree if p.is_dir() else os.remove)(p)
    assert [p.name for p in wd.iterdir()] == [".file-hashes.json"]
    assert main(["-q", "run", str(sim_project)]) == 0
    assert main(["-q", "clean", str(sim_project)]) == 0 and not wd.exists()
    # a folder holding anything else is still refused
    wd.mkdir(parents=True)
    (wd / "holiday.jpg").write_text("x")
    assert main(["-q", "run", str(sim_project)]) == 2


def _pdeathsig() -> int:
    import ctypes

    v = ctypes.c_int(0)
    ctypes.CDLL("libc.so.6").prctl(2, ctypes.byref(v), 0, 0, 0)  # PR_GET_PDEATHSIG
    return v.value


def test_process_workers_die_with_the_pipeline():
    import signal

    import pytest

    if not sys.platform.startswith("linux"):
        pytest.skip("prctl is Linux's")
    from pipeline.executor import make_executor

    ex = make_executor("process", 2)
    try:
        assert ex.submit(_pdeathsig).result(timeout=60) == int(signal.SIGTERM)
    finally:
        ex.shutdown()


def test_a_kill_between_the_renames_of_the_swap_keeps_the_finished_result(sim_project):
    """The swap renames the old stage folder away, then the finished staging folder into place. Killed between
    the two, the finished result (its manifest is written last) is adopted by the next run, not recomputed."""
    import shutil

    project = load_project(sim_project, stage_configs())
    runner = Runner(project, registered(), quiet=True)
    runner.run()
    wd = project.work_dir
    final = project.stage_dir("adjustment")
    before = {p.relative_to(final): p.read_bytes() for p in final.rglob("*") if p.is_file()}
    # the state of a kill after the first rename: the previous result retired, the new one still staged
    shutil.copytree(final, project.retired_dir("adjustment", "0dead"))
    os.replace(final, project.staging_dir("adjustment", "0dead"))
    records = {r["stage"]: r for r in Runner(project, registered(), quiet=True).run()}
    assert records["adjustment"]["ran"] is False and not records["dg"]["ran"], records
    after = {p.relative_to(final): p.read_bytes() for p in final.rglob("*") if p.is_file()}
    assert after == before
    assert not [p for p in wd.iterdir() if ".partial-" in p.name or ".old-" in p.name]
    # killed before the staging folder was finished (no manifest): the previous result is restored
    staging = project.staging_dir("adjustment", "1dead")
    staging.mkdir()
    (staging / "orientations.csv").write_text("half written")
    os.replace(final, project.retired_dir("adjustment", "1dead"))
    records = {r["stage"]: r for r in Runner(project, registered(), quiet=True).run()}
    assert records["adjustment"]["ran"] is False, records
    assert {p.relative_to(final): p.read_bytes() for p in final.rglob("*") if p.is_file()} == before
