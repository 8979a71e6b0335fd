"""The simulator's thread count: EDGEC_THREADS sets it, the executable states it."""

from __future__ import annotations

import pytest

from edgec.backends.x5.threads import blas_threads, requested_threads, set_blas_threads
from edgec.errors import OptionError


def test_requested_threads(monkeypatch):
    monkeypatch.delenv("EDGEC_THREADS", raising=False)
    assert requested_threads() is None
    monkeypatch.setenv("EDGEC_THREADS", "3")
    assert requested_threads() == 3
    for bad in ("0", "-1", "many"):
        monkeypatch.setenv("EDGEC_THREADS", bad)
        with pytest.raises(OptionError, match="EDGEC_THREADS"):
            requested_threads()


def test_blas_threads_are_set_and_restored():
    if blas_threads() is None:
        pytest.skip("numpy's BLAS is not OpenBLAS: its thread count cannot be read")
    default = set_blas_threads(None)
    try:
        assert set_blas_threads(1) == 1
        assert blas_threads() == 1
    finally:
        assert set_blas_threads(None) == default
