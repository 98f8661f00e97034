"""One executor with the `concurrent.futures` interface for all per-image and per-pair work.

Local processes by default; `thread` and `serial` for debugging; `dask` hands the same calls to a
dask.distributed cluster (`DaskExecutor`), so big blocks scale out without touching the stages: a local cluster
of worker processes, or the scheduler at `[executor] address` (docs/scaling.md). The jobs carry paths, not
pixels: a worker opens the scans itself, so nothing large goes through the scheduler.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import logging
import os
import pickle
import uuid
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
        return DaskExecutor(address, n)
    raise ConfigError(f"[executor] unknown kind {kind!r}")


_WORKER_READY = False


def _in_worker(fn, /, *args, **kwargs):
    """fn(*args, **kwargs) in a dask worker, after what the CLI sets up in its own process (dask workers are
    spawned or started elsewhere and inherit none of it): today the one warning filter, scans carry no
    georeference. Once per worker process."""
    global _WORKER_READY
    if not _WORKER_READY:
        import warnings

        from rasterio.errors import NotGeoreferencedWarning

        warnings.filterwarnings("ignore", category=NotGeoreferencedWarning)
        _WORKER_READY = True
    return fn(*args, **kwargs)


def local_cluster(workers: int):
    """A dask LocalCluster on this machine, as `kind = "dask"` without an address starts one: `workers` processes
    of one thread each, no dashboard (the scheduler's bare HTTP server, health and metrics, on a free loopback
    port, so that clusters side by side do not fight over 8787), quiet logs. The caller closes it.

    The workers get dask's environment (OMP, MKL and OpenBLAS at 1 thread) less its MALLOC_TRIM_THRESHOLD_:
    a fixed trim threshold turns off glibc's adaptive mmap threshold, and every large temporary array is then
    mapped and faulted in anew (the dense matching ran 2x slower). The variables dask's nanny writes into this
    process's environment to pass them on are put back afterwards (they would leak into any later subprocess:
    PYTHONHASHSEED among them)."""
    import dask
    from dask.distributed import LocalCluster

    with _environ_kept(), dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                            silence_logs=logging.ERROR,
                            scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"})


@contextlib.contextmanager
def _environ_kept():
    """The environment variables dask's nanny sets in this process (its pre-spawn-environ, PYTHONHASHSEED) as
    they were before, on exit."""
    import dask

    keys = {*dask.config.get("distributed.nanny.pre-spawn-environ", {}), "PYTHONHASHSEED"}
    saved = {k: os.environ.get(k) for k in keys}
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _check_address(address: str) -> None:
    """A scheduler address dask can parse ('tcp://host:8786', 'host:8786', 'tls://...'), checked before a Client
    is made (a Client that fails on a malformed address is left half-open and stalls the exit)."""
    from distributed.comm import registry
    from distributed.comm.addressing import parse_address, parse_host_port

    try:
        scheme, loc = parse_address(address)
        if scheme not in registry.backends:
            raise ValueError(f"unknown scheme {scheme!r} (known: {', '.join(sorted(registry.backends))})")
        if scheme in ("tcp", "tls"):
            parse_host_port(loc, 8786)
    except ValueError as e:
        raise ConfigError(f"[executor] address {address!r} is not a dask scheduler address ({e}); give "
                          f"'tcp://host:8786'") from None


class DaskExecutor(cf.Executor):
    """`concurrent.futures` over a dask.distributed client: the scheduler at `address`, or (address empty) a
    local cluster of `workers` processes with one thread each and no dashboard, started here.

    Tasks are submitted impure (every job runs; a job reads files that may change between runs). `shutdown`
    closes the client and the local cluster it started (its worker processes end); a cluster at `address` is
    left running. Worker processes of a local cluster also end when this process dies (dask's nanny pipe).
    A job's large part (over SCATTER_BYTES pickled: the features of an image) is scattered to a worker once and
    the tasks carry its future (`_part`)."""

    SCATTER_BYTES = 256 * 1024

    def __init__(self, address: str = "", workers: int = 1):
        try:
            from dask.distributed import Client
        except ImportError:
            raise ConfigError("[executor] kind = 'dask' needs dask.distributed: pip install 'filmtri[dask]' "
                              "(or 'dask[distributed]')") from None
        if logging.getLogger().getEffectiveLevel() > logging.DEBUG:  # the cluster's chatter only with --debug
            dlog = logging.getLogger("distributed")
            dlog.setLevel(max(dlog.getEffectiveLevel(), logging.WARNING))
        self.cluster = None
        if address:
            _check_address(address)
            try:
                self.client = Client(address, set_as_default=False)
            except (OSError, TimeoutError) as e:
                raise ConfigError(f"[executor] address {address!r}: cannot reach the dask scheduler ({e}); start "
                                  f"it (`dask scheduler`) or fix the address (docs/scaling.md)") from None
        else:
            self.cluster = local_cluster(workers)
            try:
                self.client = Client(self.cluster, set_as_default=False)
            except BaseException:
                self.cluster.close()
                raise
        self._executor = self.client.get_executor(pure=False)
        self._scattered: dict[int, tuple[Any, Any]] = {}
        self.scattered_bytes = 0  # pickled size of the values scattered (once each)

    @property
    def address(self) -> str:
        """The scheduler's address."""
        return self.client.scheduler.address

    def submit(self, fn, /, *args, **kwargs):
        key = f"{getattr(fn, '__name__', 'job').strip('_')}-{uuid.uuid4().hex}"  # its name on the dashboard
        args = tuple(type(a)(map(self._part, a)) if type(a) in (tuple, list) else self._part(a) for a in args)
        return self._executor.submit(_in_worker, fn, *args, key=key, **kwargs)

    def _part(self, value):
        """A job's argument (or an element of a tuple or list argument) as the task carries it: itself when it
        pickles to less than SCATTER_BYTES, else a future of it, scattered to a worker once for all the jobs
        that share it (the features of an image, in every pair it is in). The scheduler then holds small tasks,
        and a large value travels once, not once per job."""
        if value is None or isinstance(value, (bool, int, float, complex, str)):
            return value
        known = self._scattered.get(id(value))
        if known is not None and known[0] is value:
            return known[1]
        try:
            n = len(pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL))
        except Exception:  # not picklable by pickle (a lambda, say): dask's cloudpickle sends it inline
            return value
        if n < self.SCATTER_BYTES:
            return value
        future = self.client.scatter([value], hash=False)[0]  # (a list: a tuple value is one value)
        self._scattered[id(value)] = (value, future)  # (the value is kept: its id stays its own)
        self.scattered_bytes += n
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Wait for (or cancel) the submitted jobs, then close the client and the local cluster."""
        if self.client is None:
            return
        try:
            self._executor.shutdown(wait=wait and not cancel_futures)
        finally:
            client, cluster, self.client, self.cluster = self.client, self.cluster, None, None
            self._scattered.clear()
            try:
                client.close()
            finally:
                if cluster is not None:
                    with _environ_kept():  # (a worker restarted by its nanny wrote them again)
                        cluster.close()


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
