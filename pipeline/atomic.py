"""Atomic writes: a temporary file in the same folder, flushed, then renamed over the target."""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


_UMASK = os.umask(0)
os.umask(_UMASK)


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that readers see either the old file or the complete new one."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; outputs are ordinary files
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text_atomic(path: Path, text: str) -> None:
    """Text version of write_bytes_atomic (UTF-8)."""
    write_bytes_atomic(path, text.encode("utf-8"))


def _strict(v):
    """NaN and infinities as null (strict JSON), numpy scalars as Python numbers."""
    if isinstance(v, dict):
        return {k: _strict(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_strict(x) for x in v]
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):  # numpy arrays and scalars
        v = v.tolist()
        if isinstance(v, list):
            return _strict(v)
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def write_json_atomic(path: Path, value) -> None:
    """JSON (indented, sorted keys; NaN written as null) written atomically."""
    write_text_atomic(path, json.dumps(_strict(value), indent=2, sort_keys=True, allow_nan=False) + "\n")


def swap_folder(staging: Path, final: Path, retired: Path) -> None:
    """Put a finished folder in place: the previous `final` renamed to `retired`, `staging` renamed to `final`,
    then the retired one removed. Readers see the old folder or the new one; a kill between the renames leaves
    the finished `staging` (the runner adopts a stage's, pipeline.runner.Runner._cleanup_leftovers)."""
    if final.exists():
        os.replace(final, retired)
    os.replace(staging, final)
    shutil.rmtree(retired, ignore_errors=True)


@contextmanager
def staged_folder(final: Path) -> Iterator[Path]:
    """A folder to fill beside `final` (`.<name>.partial-<pid>-<random>`): swapped into place when the block
    ends, removed when it raises, so `final` is never half-written."""
    final = Path(final)
    token = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
    staging = final.parent / f".{final.name}.partial-{token}"
    staging.mkdir(parents=True)
    try:
        yield staging
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    swap_folder(staging, final, final.parent / f".{final.name}.old-{token}")
