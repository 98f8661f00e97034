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


def make_executor(kind: str = "process", workers: int = 0, address: str = "") -> cf.Executor:
    """An executor of the given kind; workers 0 means one per CPU core."""
    n = workers or os.cpu_count() or 1
    if kind == "serial" or (kind == "process" and n == 1):
        return SerialExecutor()
    if kind == "thread":
        return cf.ThreadPoolExecutor(max_workers=n)
    if kind == "process":
        return cf.ProcessPoolExecutor(max_workers=n)
    if kind == "dask":
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise ConfigError("[executor] kind = 'dask' needs dask.distributed: pip install 'dask[distributed]'"
                              ) from None
        client = Client(address) if address else Client(LocalCluster(n_workers=n, threads_per_worker=1))
        return client.get_executor()
    raise ConfigError(f"[executor] unknown kind {kind!r}")


def map_with_progress(executor: cf.Executor, fn: Callable[..., Any], items: Iterable, desc: str,
                      quiet: bool = False) -> list:
    """`fn(item)` for every item through the executor, results in input order, with a progress bar."""
    items = list(items)
    futures = [executor.submit(fn, item) for item in items]
    results: list = [None] * len(items)
    index = {f: i for i, f in enumerate(futures)}
    with tqdm(total=len(items), desc=desc, unit="item", disable=quiet or not items, leave=False) as bar:
        for f in cf.as_completed(futures):
            results[index[f]] = f.result()
            bar.update(1)
    return results
