"""Limit the BLAS threads while the adjustment runs.

The adjustment's dense work is many small and medium BLAS/LAPACK calls (3 x 3 to a few hundred square,
band solves, SuperLU supernodes). On a shared machine OpenBLAS's worker threads then spin against each
other: measured here on 2 busy cores, the Test 1 adjustments of the test suite took 7 x longer with the
default threads than with one. `blas_threads(n)` sets every OpenBLAS bundled with numpy and scipy to n
threads and restores the previous counts on exit; where no OpenBLAS is found it does nothing.
"""

from __future__ import annotations

import ctypes
import glob
import os


def _openblas_libraries() -> list[tuple[str, object, object]]:
    import numpy
    import scipy

    found = []
    for pkg in (numpy, scipy):
        libdir = os.path.join(os.path.dirname(os.path.dirname(pkg.__file__)), f"{pkg.__name__}.libs")
        for path in sorted(glob.glob(os.path.join(libdir, "*openblas*.so*"))):
            try:
                lib = ctypes.CDLL(path)
            except OSError:
                continue
            for suffix in ("64_", ""):
                set_ = getattr(lib, f"scipy_openblas_set_num_threads{suffix}", None)
                get_ = getattr(lib, f"scipy_openblas_get_num_threads{suffix}", None)
                if set_ is not None and get_ is not None:
                    found.append((os.path.basename(path), set_, get_))
                    break
    return found


_LIBS: list | None = None


class blas_threads:
    """Context manager: OpenBLAS (numpy's and scipy's) uses ``n`` threads inside; None leaves it alone."""

    def __init__(self, n: int | None = 1):
        self.n = n
        self.saved: list[tuple[object, int]] = []

    def __enter__(self):
        global _LIBS
        if self.n is None:
            return self
        if _LIBS is None:
            _LIBS = _openblas_libraries()
        for _, set_, get_ in _LIBS:
            self.saved.append((set_, int(get_())))
            set_(ctypes.c_int(int(self.n)))
        return self

    @property
    def libraries(self) -> list[str]:
        """Names of the OpenBLAS libraries this context controls."""
        return [name for name, _, _ in (_LIBS or [])]

    def __exit__(self, *exc) -> bool:
        for set_, n in self.saved:
            set_(ctypes.c_int(n))
        self.saved = []
        return False
