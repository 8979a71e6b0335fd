"""Thread counts for sweep workers, so that N workers on a machine do not run N x cores threads.

Each worker gets ``cores // workers`` threads (at least one) for everything that spawns
its own pool: OpenMP (torch), the BLAS numpy links, edgec's integer kernels and the
onnxruntime sessions the X5 executable opens (``EDGEC_THREADS``) and Mesa's software
rasterizer (llvmpipe, one thread per core by default), and MuJoCo renders offscreen
through EGL unless ``MUJOCO_GL`` says otherwise. The variables are set before
a worker imports anything (the process pool's children inherit them, a Ray worker gets
them from its runtime environment); :func:`apply_worker_threads` also sets torch's
count in a worker that imported torch already.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator, Mapping
from contextlib import contextmanager

__all__ = ["THREAD_VARIABLES", "apply_worker_threads", "patched_environ", "threads_per_worker", "worker_env"]

THREAD_VARIABLES = (
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "EDGEC_THREADS",  # edgec.backends.x5.threads: the integer kernels and the executable's sessions
    "LP_NUM_THREADS",  # Mesa llvmpipe: the threads that render MuJoCo's frames without a GPU
)


def threads_per_worker(workers: int, cores: int | None = None) -> int:
    """``cores // workers``, at least 1 (``cores``: this machine's, by default)."""
    cores = cores or os.cpu_count() or 1
    return max(1, cores // max(1, workers))


def worker_env(threads: int) -> dict[str, str]:
    """The environment of a worker that may use ``threads`` threads."""
    env = {name: str(threads) for name in THREAD_VARIABLES}
    env["MUJOCO_GL"] = os.environ.get("MUJOCO_GL", "egl")
    return env


def apply_worker_threads(threads: int) -> None:
    """In a worker: the variables of :func:`worker_env`, and torch's thread count if loaded."""
    os.environ.update(worker_env(threads))
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(threads)


@contextmanager
def patched_environ(values: Mapping[str, str]) -> Iterator[None]:
    """``os.environ`` with ``values`` while the block runs (processes started in it inherit them)."""
    saved = {name: os.environ.get(name) for name in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for name, old in saved.items():
            if old is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = old
