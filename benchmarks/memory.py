"""Peak memory of a benchmark process."""

from __future__ import annotations

import resource
from pathlib import Path


def peak_rss() -> tuple[float, str]:
    """This process's peak resident memory (MB) and how it was read: VmHWM, which starts afresh at exec, where
    /proc has it (ru_maxrss keeps the high-water mark of the parent that spawned the process); else ru_maxrss."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0, "VmHWM"
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, "ru_maxrss"


def peak_rss_mb() -> float:
    """This process's peak resident memory, MB (see peak_rss)."""
    return peak_rss()[0]
