"""Content hashes of files and JSON values, with a cache keyed by path, size, modification and change times
and inode, so that large scans are read once, not on every `status`, and an edit is seen even when its
mtime was restored (the change time cannot be set back)."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from .atomic import write_text_atomic


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def sha256_json(value) -> str:
    """SHA-256 of a JSON value in canonical form (sorted keys, no spaces)."""
    return hashlib.sha256(json.dumps(value, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


class FileHasher:
    """sha256 of input files, remembered by (path, size, mtime_ns, ctime_ns, inode) in a JSON cache file."""

    def __init__(self, cache_path: Path | None):
        self.cache_path = cache_path
        self.cache: dict[str, list] = {}
        self.dirty = False
        if cache_path is not None and cache_path.is_file():
            try:
                self.cache = json.loads(cache_path.read_text())
            except (json.JSONDecodeError, OSError):
                self.cache = {}

    def __call__(self, path: Path) -> str:
        """The content hash of `path`, from the cache when size and mtime are unchanged."""
        st = os.stat(path)
        key = str(Path(path).resolve())
        hit = self.cache.get(key)
        stamp = [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino]
        if hit and len(hit) == 5 and hit[:4] == stamp:
            return hit[4]
        try:
            digest = sha256_file(path)
        except PermissionError:
            from .errors import InputError

            raise InputError("cannot be read (permission denied); make it readable for this user (e.g. chmod a+r) "
                             "or remove it from the project", path) from None
        self.cache[key] = [*stamp, digest]
        self.dirty = True
        return digest

    def save(self) -> None:
        """Write the cache back (atomically) if it changed and its folder exists."""
        if self.dirty and self.cache_path is not None and self.cache_path.parent.is_dir() and \
                (self.cache_path.parent / ".filmtri-work").exists():  # never into a folder being cleaned
            try:
                write_text_atomic(self.cache_path, json.dumps(self.cache, indent=0, sort_keys=True))
            except OSError:  # a read-only work folder: the cache is only a cache
                return
            self.dirty = False
