"""How many threads the simulator's integer kernels use: stated and settable.

The integer kernels are float64 matrix products in the BLAS numpy links (OpenBLAS in the
numpy wheels). Its thread count is set at run time through the library's own
``openblas_set_num_threads`` (found among the libraries numpy loaded); the count comes from
``EDGEC_THREADS`` when set (``edgec run --threads N`` sets it), otherwise the library's
default (one per core). onnxruntime sessions the executable builds for CPU segments get
the same count.
"""

from __future__ import annotations

import ctypes
import glob
import os
from functools import cache

from edgec.errors import OptionError

__all__ = ["THREADS_ENV", "blas_threads", "default_blas_threads", "requested_threads", "set_blas_threads"]

THREADS_ENV = "EDGEC_THREADS"


def requested_threads() -> int | None:
    """``EDGEC_THREADS`` as a positive count, or None (the libraries' defaults)."""
    value = os.environ.get(THREADS_ENV, "").strip()
    if not value:
        return None
    try:
        count = int(value)
    except ValueError:
        count = 0
    if count < 1:
        raise OptionError(f"{THREADS_ENV}={value!r}: give a positive number of threads")
    return count


@cache
def _openblas() -> tuple[ctypes.CDLL, str] | None:
    """numpy's OpenBLAS and its symbol prefix, or None (another BLAS: its own default applies)."""
    import numpy as np

    base = os.path.dirname(os.path.dirname(np.__file__))
    candidates = glob.glob(os.path.join(base, "numpy.libs", "*openblas*.so*"))
    candidates += glob.glob(os.path.join(os.path.dirname(np.__file__), ".dylibs", "*openblas*"))
    for path in candidates:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for prefix in ("scipy_openblas", "openblas"):
            for suffix in ("64_", ""):
                name = f"{prefix}_get_num_threads{suffix}"
                if hasattr(lib, name) and hasattr(lib, f"{prefix}_set_num_threads{suffix}"):
                    return lib, f"{prefix}_%s_num_threads{suffix}"
    return None


def blas_threads() -> int | None:
    """The threads numpy's BLAS uses now (None where it cannot be read)."""
    found = _openblas()
    if found is None:
        return None
    lib, pattern = found
    return int(getattr(lib, pattern % "get")())


@cache
def default_blas_threads() -> int | None:
    """The BLAS's own thread count, read before edgec first sets it."""
    return blas_threads()


def set_blas_threads(count: int | None) -> int | None:
    """Set numpy's BLAS to ``count`` threads (None: its default); return the count in use."""
    found = _openblas()
    default = default_blas_threads()
    count = default if count is None else count
    if count is not None and found is not None:
        lib, pattern = found
        getattr(lib, pattern % "set")(ctypes.c_int(int(count)))
    return blas_threads()
