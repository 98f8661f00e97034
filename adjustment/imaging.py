"""The read-window protocol shared by the packages that read scans (matching, orthophoto).

A scan enters the maths only as a callable ``read_window(row0, col0, height, width) -> ndarray`` of one band
(uint8, uint16 or float; zero-padded outside the scan), or ``(height, width, bands)`` with 1-4 bands last
(grey, grey + alpha, RGB, RGBA: read as grey). The pipeline opens the files; the maths never do."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

ReadWindow = Callable[[int, int, int, int], np.ndarray]
