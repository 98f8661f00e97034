"""`make bench`: every benchmark module that exists, one after the other, printing its figures; the figures
each one records (benchmarks/figures.py) go to benchmarks/figures.json and the README's table."""

from __future__ import annotations

import importlib
import pkgutil
import sys
import time
from pathlib import Path

from . import figures, readme


def main() -> int:
    """Run benchmarks/bench_*.py (all, or those named on the command line)."""
    here = Path(__file__).parent
    names = sorted(m.name for m in pkgutil.iter_modules([str(here)]) if m.name.startswith("bench_"))
    wanted = sys.argv[1:] or names
    for name in names:
        if name not in wanted and name.removeprefix("bench_") not in wanted:
            continue
        print(f"\n=== {name} ===", flush=True)
        t0 = time.time()
        figures.take()
        importlib.import_module(f"benchmarks.{name}").main()
        figures.write(name, figures.take())
        print(f"--- {name}: {time.time() - t0:.1f} s", flush=True)
    readme.main()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
