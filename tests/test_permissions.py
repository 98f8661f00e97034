"""Permissions (issue 17, item 6): an unreadable scan, a read-only project folder and a read-only work folder
end in one line naming the path and the fix (exit 2), with nothing written and nothing lost.

The pipeline runs in a subprocess; as root it runs without the capabilities that bypass file permissions
(setpriv drops CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH), so the permissions apply as to any user."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DROP = ["setpriv", "--inh-caps=-dac_override,-dac_read_search", "--bounding-set=-dac_override,-dac_read_search"]


def _prefix() -> list[str]:
    if os.geteuid() != 0:
        return []
    if shutil.which("setpriv") is None:
        pytest.skip("running as root without setpriv: file permissions cannot be made to apply")
    probe = subprocess.run(DROP + ["true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"setpriv cannot drop capabilities here: {probe.stderr.decode().strip()}")
    return DROP


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(_prefix() + [sys.executable, "-m", "pipeline", "-q", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _local_work_dir(project: Path) -> None:
    text = project.read_text()
    project.write_text(re.sub(r"^work_dir = .*$", 'work_dir = "work"', text, count=1, flags=re.M))


def test_an_unreadable_scan_is_named_and_nothing_is_written(sample_project, tmp_path):
    d = tmp_path / "s"
    shutil.copytree(sample_project.parent, d, ignore=shutil.ignore_patterns("truth"))
    _local_work_dir(d / "project.toml")
    scan = d / "scans" / "s01_0002.tif"
    scan.chmod(0)
    try:
        r = _cli("run", str(d / "project.toml"), "--only", "import")
    finally:
        scan.chmod(0o644)
    line = _one_error_line(r.stderr)
    assert r.returncode == 2 and str(scan) in line and "cannot be read (permission denied)" in line, line
    assert not (d / "work").exists()


def test_a_read_only_project_folder_names_the_work_dir_option(sim_project):
    d = sim_project.parent
    _local_work_dir(sim_project)
    d.chmod(0o555)
    try:
        r = _cli("run", str(sim_project))
    finally:
        d.chmod(0o755)
    line = _one_error_line(r.stderr)
    assert r.returncode == 2 and "permission denied" in line and "set [project] work_dir" in line, line
    assert not (d / "work").exists()


def test_a_read_only_work_folder_loses_nothing(sim_project):
    d = sim_project.parent
    _local_work_dir(sim_project)
    assert _cli("run", str(sim_project)).returncode == 0
    wd = d / "work"
    before = {p: p.read_bytes() for p in wd.rglob("*") if p.is_file()}
    (d / "gcps.csv").write_text((d / "gcps.csv").read_text() + "\n")  # the import becomes stale
    for p in [wd, *wd.rglob("*"), d]:  # (the lock file beside it stays writable: the run gets to the stages)
        p.chmod(p.stat().st_mode & ~0o222)
    try:
        st = _cli("status", str(sim_project))
        assert st.returncode == 0 and "stale" in st.stdout, st.stdout + st.stderr
        r = _cli("run", str(sim_project))
    finally:
        for p in [d, wd, *wd.rglob("*")]:
            p.chmod(p.stat().st_mode | 0o200)
    line = _one_error_line(r.stderr)
    assert r.returncode == 2 and "permission denied" in line and "work_dir" in line, line
    after = {p: p.read_bytes() for p in wd.rglob("*") if p.is_file()}
    assert after == before, "a failed run on a read-only work folder must leave it as it was"
    assert _cli("run", str(sim_project)).returncode == 0
