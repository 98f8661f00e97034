"""One executor with the `concurrent.futures` interface for all per-image and per-pair work.

Local processes by default; `thread` and `serial` for debugging; `dask` hands the same calls to a
dask.distributed cluster (`Client.get_executor()`), so big blocks scale out without touching the stages.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import os
from collections.abc import Callable, Iterable
from typing import Any

from tqdm import tqdm

from .errors import ConfigError

log = logging.getLogger(__name__)


class SerialExecutor(cf.Executor):
    """Runs each call at submit time in this process: the reference behaviour, and the debugger's friend."""

    def submit(self, fn, /, *args, **kwargs):
        future: cf.Future = cf.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as e:  # handed to the caller through the future, as a pool would
            future.set_exception(e)
        return future


PR_SET_PDEATHSIG = 1  # prctl(2) option: the signal a process gets when its parent dies (Linux)


def die_with_parent() -> None:
    """Worker initializer: on Linux the kernel sends SIGTERM to the worker when the pipeline process dies (a
    SIGKILLed run leaves no workers behind); elsewhere nothing."""
    import ctypes
    import signal
    import sys

    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except OSError:  # no glibc (e.g. musl under another name): the workers then end with the pool's pipe
            pass


def make_executor(kind: str = "process", workers: int = 0, address: str = "") -> cf.Executor:
    """An executor of the given kind; workers 0 means one per CPU core."""
    n = workers or os.cpu_count() or 1
    if kind == "serial" or (kind == "process" and n == 1):
        return SerialExecutor()
    if kind == "thread":
        return cf.ThreadPoolExecutor(max_workers=n)
    if kind == "process":
        return cf.ProcessPoolExecutor(max_workers=n, initializer=die_with_parent)
    if kind == "dask":
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise ConfigError("[executor] kind = 'dask' needs dask.distributed: pip install 'dask[distributed]'"
                              ) from None
        client = Client(address) if address else Client(LocalCluster(n_workers=n, threads_per_worker=1))
        return client.get_executor()
    raise ConfigError(f"[executor] unknown kind {kind!r}")


def describe_item(item) -> str | None:
    """How an error names a job: 'image X', 'pair X-Y', 'model X__Y' (None when the job says nothing)."""
    image = getattr(item, "image", None) or getattr(item, "image_id", None)
    if isinstance(image, str):
        return f"image {image}"
    name = getattr(item, "name", None)
    if isinstance(name, str):
        return f"model {name}" if "__" in name else f"image {name}"
    if isinstance(item, tuple):
        names = [n for x in item if isinstance(n := getattr(x, "image", None) or getattr(x, "image_id", None)
                                               or getattr(x, "name", None), str)]
        if len(names) >= 2:
            return f"pair {names[0]}-{names[1]}"
        if names:
            return f"image {names[0]}"
        paths = [x for x in item if isinstance(x, str)]
        if paths:
            return f"scan {os.path.basename(paths[0])}"
    if isinstance(item, str):
        return f"scan {os.path.basename(item)}"
    return None


def map_with_progress(executor: cf.Executor, fn: Callable[..., Any], items: Iterable, desc: str,
                      quiet: bool = False) -> list:
    """`fn(item)` for every item through the executor, results in input order, with a progress bar.

    The first failing job stops the map (pending jobs are cancelled); its exception is raised with the job's
    name (`describe_item`) attached as `filmtri_item`, for the runner's one-line message."""
    items = list(items)
    futures = [executor.submit(fn, item) for item in items]
    results: list = [None] * len(items)
    index = {f: i for i, f in enumerate(futures)}
    with tqdm(total=len(items), desc=desc, unit="item", disable=quiet or not items, leave=False) as bar:
        for f in cf.as_completed(futures):
            try:
                results[index[f]] = f.result()
            except Exception as e:
                for other in futures:
                    other.cancel()
                try:
                    if getattr(e, "filmtri_item", None) is None:
                        e.filmtri_item = describe_item(items[index[f]])
                except AttributeError:  # exceptions without a __dict__
                    pass
                raise
            bar.update(1)
    return results
