"""The benchmarks' figures as data: each benchmark records its headline figures here while it prints them;
`make bench` writes them to benchmarks/figures.json (per benchmark, with the date and the machine), and the
README's figure table is rendered from that file (`python -m benchmarks.readme`), never typed by hand."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

FIGURES_JSON = Path(__file__).with_name("figures.json")
_current: dict[str, dict] = {}


def record(key: str, value, unit: str = "", what: str = "") -> None:
    """One figure of the running benchmark: a value (number or short text), its unit and what it is."""
    if isinstance(value, float):
        value = float(f"{value:.4g}")
    _current[key] = {"value": value, "unit": unit, "what": what}


def take() -> dict[str, dict]:
    """The figures recorded since the last call (and forget them)."""
    out = dict(_current)
    _current.clear()
    return out


def load(path: Path = FIGURES_JSON) -> dict:
    """benchmarks/figures.json ({} when there is none)."""
    return json.loads(path.read_text()) if path.is_file() else {}


def write(bench: str, figures: dict[str, dict], path: Path = FIGURES_JSON) -> None:
    """Merge one benchmark's figures into figures.json (atomically; other benchmarks' entries are kept)."""
    if not figures:
        return
    data = load(path)
    data[bench] = {"measured": time.strftime("%Y-%m-%d"), "machine": f"{os.cpu_count()} cores, "
                   f"{platform.machine()}, Python {platform.python_version()}", "figures": figures}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)
