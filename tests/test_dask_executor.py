"""Dask as the distributed engine (docs/scaling.md): a small rendered block through a dask LocalCluster of 2 worker
processes gives the same outputs as the process executor, its jobs carry paths and small arrays (the scans are read
by the workers; nothing large goes through the scheduler), the executor closes the cluster it started, and
`[executor] address` connects to a running scheduler and leaves it running."""

from __future__ import annotations

import json
import pickle
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

distributed = pytest.importorskip("distributed", reason="the dask extra (pip install -e '.[dask]') is not installed")

from pipeline.executor import DaskExecutor, make_executor, map_with_progress  # noqa: E402
from pipeline.project import load_project  # noqa: E402
from pipeline.stages import registered, stage_configs  # noqa: E402

# 2 strips x 3 film frames at 160 um (1594 x 1550 px scans), one turned and one mirrored: 12-20 s to the
# orthophoto with the process executor on 2 cores
TINY = """
[block]
seed = 1
n_strips = 2
images_per_strip = 3
forward_overlap = 0.60
side_overlap = 0.30
photo_scale = 6000.0
n_check = 4

[film]
mark_diameter_mm = 1.6
mark_line_mm = 0.15
data_strip_y_mm = [-100.0, 30.0]

[scan]
pixel_um = 160.0

[generate]
name = "tiny"
seed = 5
turned_deg = { 1 = 180 }
mirrored = [4]
"""
STAGES = ("import", "inner_orientation", "matching", "adjustment", "dg", "orthophoto")
TASK_LIMIT_BYTES = 1_000_000  # every task the scheduler holds: paths and small arrays, never scan pixels


def _children() -> set[int]:
    """This process's live descendants, less multiprocessing's resource tracker (it lives as long as this
    process)."""
    import psutil

    out = set()
    for p in psutil.Process().children(recursive=True):
        try:
            if p.status() != psutil.STATUS_ZOMBIE and "resource_tracker" not in " ".join(p.cmdline()):
                out.add(p.pid)
        except psutil.Error:  # ended meanwhile
            pass
    return out


def _variant(project: Path, kind: str, work_dir: Path, address: str = "") -> Path:
    """A copy of the project file beside it (same inputs) with its own work folder and executor."""
    text = project.read_text().replace('work_dir = "../work"', f'work_dir = "{work_dir.as_posix()}"')
    assert f'work_dir = "{work_dir.as_posix()}"' in text
    path = project.with_name(f"project_{kind}.toml")
    # the orthophoto's dense DSM (SGBM per stereo model) goes through the executor; the normalised pairs of the
    # dg stage would too, but add nothing the other jobs do not test
    path.write_text(f"{text}\n[executor]\nkind = \"{kind}\"\nworkers = 2\naddress = \"{address}\"\n\n"
                    f"[dg]\nepipolar_pairs = false\n")
    return path


def _run(project: Path, in_process: bool) -> float:
    """The pipeline up to the orthophoto, in this process or (the process executor) as `python -m pipeline`:
    a process pool forks, and a fork of a process that has already run OpenCV's thread pool (the generator
    here, other test files in this pytest worker) can hang in OpenCV; the dask workers are spawned."""
    from conftest import pipeline_cli

    from pipeline.runner import Runner

    t0 = time.perf_counter()
    if in_process:
        Runner(load_project(project, stage_configs()), registered(), quiet=True).run(until="orthophoto")
    else:
        pipeline_cli("-q", "run", str(project), "--until", "orthophoto")
    return time.perf_counter() - t0


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    from sample_data.generate import load_config, write_project

    root = tmp_path_factory.mktemp("dask")
    (root / "tiny.toml").write_text(TINY)
    write_project(root / "tiny", load_config(root / "tiny.toml"), work_dir=root / "work")
    return root / "tiny" / "project.toml"


def _outputs(work_dir: Path, stage: str) -> dict[str, str]:
    return {k: v["sha256"] for k, v in json.loads((work_dir / stage / "manifest.json").read_text())["outputs"].items()}


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")
def test_dask_cluster_gives_the_process_executors_outputs(tiny, monkeypatch, capsys):
    """The block to the orthophoto with the process executor and on a LocalCluster of 2 worker processes (one
    cluster for the run, at `[executor] address`: a cluster per stage would spend ~6 s a stage starting and
    importing, test_dask_local_cluster_closes_... covers that path): equal outputs, small tasks."""
    import rasterio
    from distributed.cfexecutor import ClientExecutor

    import pipeline.runner as runner
    from pipeline.artifacts.tiepoints import read_tie_points
    from pipeline.executor import local_cluster

    wp, wd = tiny.parent.parent / "work_process", tiny.parent.parent / "work_dask"
    t_process = _run(_variant(tiny, "process", wp), in_process=False)

    # every task as the scheduler gets it (after DaskExecutor swapped large parts for scattered futures)
    sizes: dict[str, list[int]] = defaultdict(list)
    submit = ClientExecutor.submit

    def recording_submit(self, fn, *args, **kwargs):
        sizes[getattr(args[0], "__name__", "?")].append(len(pickle.dumps((fn, args), protocol=5)))
        return submit(self, fn, *args, **kwargs)

    executors: list = []

    def recording_make_executor(*a):
        ex = make_executor(*a)
        executors.append(ex)
        return ex

    monkeypatch.setattr(ClientExecutor, "submit", recording_submit)
    monkeypatch.setattr(runner, "make_executor", recording_make_executor)
    before = _children()
    t0 = time.perf_counter()
    with local_cluster(2) as cluster:
        t_start = time.perf_counter() - t0
        t_dask = _run(_variant(tiny, "dask", wd, cluster.scheduler_address), in_process=True)
        ran = {k: sum(v.state_counts.values()) for k, v in cluster.scheduler.task_prefixes.items()}
    time.sleep(0.5)  # (the closed cluster's processes are reaped by then)
    assert _children() <= before, "the cluster left worker processes behind"
    assert executors and all(isinstance(e, DaskExecutor) and e.client is None for e in executors)  # all closed

    # the per-image and per-pair jobs of the three stages ran on the cluster, every task small
    jobs = {"process", "features", "match", "references", "refine", "dense_job"}
    assert jobs <= {k.strip("_") for k in sizes} and jobs <= set(ran), (sorted(sizes), ran)
    largest = max((max(v), k) for k, v in sizes.items())
    assert largest[0] < TASK_LIMIT_BYTES, largest
    scattered = sum(e.scattered_bytes for e in executors)  # the features of the images, sent once each
    with capsys.disabled():
        print(f"\ndask: process executor {t_process:.1f} s; LocalCluster started in {t_start:.1f} s, run "
              f"{t_dask:.1f} s; {sum(map(len, sizes.values()))} tasks, the largest {largest[0] / 1e3:.1f} kB "
              f"({largest[1]}), {scattered / 1e6:.2f} MB scattered")

    # the same outputs: inner orientation, tie points, the mosaic pixel for pixel, and every other file
    for name in ("transforms.json", "images.csv", "fiducials.csv"):
        assert (wd / "inner_orientation" / name).read_text() == (wp / "inner_orientation" / name).read_text(), name
    tp, td = read_tie_points(wp / "matching"), read_tie_points(wd / "matching")
    assert list(tp.point) == list(td.point) and list(tp.image) == list(td.image) and len(tp.point) > 100
    assert np.allclose(td.colrow_px, tp.colrow_px, rtol=0, atol=1e-9)
    assert np.allclose(td.xy_film_mm, tp.xy_film_mm, rtol=0, atol=1e-12)
    with rasterio.open(wp / "orthophoto" / "mosaic.tif") as a, rasterio.open(wd / "orthophoto" / "mosaic.tif") as b:
        assert a.transform == b.transform and a.shape == b.shape
        pa, pb = a.read(), b.read()
    assert pa.any() and np.array_equal(pa, pb)
    for stage in STAGES:
        p, d = _outputs(wp, stage), _outputs(wd, stage)
        assert p == d, f"{stage}: {sorted(k for k in p.keys() | d.keys() if p.get(k) != d.get(k))} differ"


def _square(x):
    return x * x


def _inverse(x):
    return 1 / x if not isinstance(x, str) else x


def _total(args):
    big, k = args
    return float(big.sum()) + k


def _environ(_=None) -> dict:
    import os

    return {k: os.environ.get(k) for k in ("MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                           "PYTHONHASHSEED")}


def test_dask_local_cluster_closes_and_scatters_large_parts_once():
    before, env = _children(), _environ()
    ex = make_executor("dask", workers=2)
    try:
        assert isinstance(ex, DaskExecutor) and len(ex.client.scheduler_info()["workers"]) == 2
        assert _environ() == env  # what dask's nanny wrote into this process's environment is put back
        worker = ex.submit(_environ).result()  # BLAS at 1 thread, glibc's adaptive malloc left alone
        assert worker["OMP_NUM_THREADS"] == worker["OPENBLAS_NUM_THREADS"] == "1"
        assert worker["MALLOC_TRIM_THRESHOLD_"] == env["MALLOC_TRIM_THRESHOLD_"]
        assert map_with_progress(ex, _square, range(10), "test", quiet=True) == [i * i for i in range(10)]
        big = np.ones(100_000)  # 800 kB: scattered once, the tasks carry its future
        assert map_with_progress(ex, _total, [(big, k) for k in range(4)], "test", quiet=True) == \
            [1e5 + k for k in range(4)]
        assert 800_000 <= ex.scattered_bytes < 900_000
        with pytest.raises(ZeroDivisionError) as e:  # the job's own exception, named as the runner names jobs
            map_with_progress(ex, _inverse, [2.0, 4.0, "c.tif", 0], "test", quiet=True)
        assert hasattr(e.value, "filmtri_item")
    finally:
        ex.shutdown()
    time.sleep(0.5)
    assert _children() <= before and _environ() == env
    ex.shutdown()  # a second shutdown is a no-op


def test_dask_address_connects_to_a_running_scheduler_and_leaves_it_running():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        ex = make_executor("dask", workers=5, address=cluster.scheduler_address)  # workers: the cluster's own
        try:
            assert ex.cluster is None and ex.address == cluster.scheduler_address
            assert map_with_progress(ex, _square, range(5), "test", quiet=True) == [0, 1, 4, 9, 16]
        finally:
            ex.shutdown()
        with Client(cluster, set_as_default=False) as c:  # still there for the next one
            assert c.submit(_square, 3).result() == 9


def test_dask_address_errors_name_the_option():
    import dask

    from pipeline.errors import ConfigError

    with pytest.raises(ConfigError, match=r"\[executor\] address 'nonsense://x' is not a dask scheduler address"):
        make_executor("dask", address="nonsense://x")
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        with pytest.raises(ConfigError, match=r"cannot reach the dask scheduler"):
            make_executor("dask", address="tcp://127.0.0.1:1")


def test_scaling_doc_gives_a_valid_executor_table():
    import re
    import tomllib

    from pipeline.config import parse_config
    from pipeline.project import ExecutorConf

    doc = Path(__file__).resolve().parents[1] / "docs" / "scaling.md"
    text = doc.read_text()
    (block,) = re.findall(r"```toml\n(.*?)```", text, re.S)
    conf = parse_config(ExecutorConf, tomllib.loads(block)["executor"], doc, "executor", block)
    assert conf.kind == "dask" and conf.address.startswith("tcp://")
