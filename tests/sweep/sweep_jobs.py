"""Job functions for the sweep tests: module-level, so workers import them by name."""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from edgec.sweep import Job


def draw(x: int, seed: int = 0) -> dict:
    """Deterministic: a few numbers from ``seed`` and ``x``."""
    values = np.random.default_rng([seed, x]).standard_normal(4)
    return {"x": x, "seed": seed, "values": values.tolist(), "sum": float(values.sum() * x)}


def slow_draw(x: int, delay: float, seed: int = 0) -> dict:
    time.sleep(delay)
    return draw(x, seed)


def fail_on(x: int, bad: int, seed: int = 0) -> dict:
    if x == bad:
        raise ValueError(f"x = {x} is the bad one")
    return draw(x, seed)


def die_once(x: int, markers: str, kill: list[int], seed: int = 0) -> dict:
    """Kills its own worker process the first time it runs for an ``x`` in ``kill`` (a marker
    file says it did), then, run again, returns :func:`draw`."""
    marker = Path(markers) / f"killed-{x}"
    if x in kill and not marker.exists():
        marker.write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return draw(x, seed)


def die_always(x: int, seed: int = 0) -> dict:
    os.kill(os.getpid(), signal.SIGKILL)
    return {}


def environment(x: int, seed: int = 0) -> dict:
    names = ("OMP_NUM_THREADS", "EDGEC_THREADS", "OPENBLAS_NUM_THREADS", "LP_NUM_THREADS", "MUJOCO_GL")
    return {"x": x, "pid": os.getpid(), **{n: os.environ.get(n) for n in names}}


def jobs(fn, n: int, **params) -> list[Job]:
    return [Job(fn, {"x": x, **params}, seed=100 + x) for x in range(n)]


if __name__ == "__main__":  # the interrupted sweep of test_interrupted_sweep_resumes
    from edgec.sweep import run_sweep

    run_sweep(jobs(slow_draw, int(sys.argv[2]), delay=float(sys.argv[3])), sys.argv[1], progress=False)
