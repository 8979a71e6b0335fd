"""Shared pieces of the runtime tests: stamp-keyed policies and the ensemble oracle."""

from __future__ import annotations

import threading
import time

import numpy as np

from edgec.runtime import Policy, Prediction


class StampPolicy(Policy):
    """Deterministic chunk per observation step: ``chunk(stamp)`` from a seeded RNG.

    ``fail`` holds call indices that raise; ``sleep`` maps call indices to seconds
    to sleep (for WallClock tests), ``base_sleep_s`` is slept on every call.
    """

    def __init__(self, k: int, dim: int = 2, seed: int = 0, fail=(), sleep=None, base_sleep_s=0.0):
        self.k, self.dim, self.seed = k, dim, seed
        self.fail, self.sleep, self.base_sleep_s = set(fail), dict(sleep or {}), base_sleep_s
        self.calls = 0
        self._lock = threading.Lock()

    def chunk(self, stamp: int) -> np.ndarray:
        return np.random.default_rng([self.seed, stamp]).normal(size=(self.k, self.dim))

    def predict(self, obs, context):
        with self._lock:
            index, self.calls = self.calls, self.calls + 1
        time.sleep(self.sleep.get(index, self.base_sleep_s))
        if index in self.fail:
            raise RuntimeError(f"injected failure in call {index}")
        return Prediction(self.chunk(context.stamp))


def expected_actions(report, m: float, fixed_delay: int | None = None) -> list:
    """The oracle: for each step, the weighted mean of exactly the chunks that cover it
    and had finished by the step's start (oldest first, weights exp(-m i)); None if none.

    Built from the recorded chunk stamps and finish times only, not the buffer.
    """
    out = []
    chunks = sorted(
        (p for p in report.predictions if p.actions is not None and p.finished_s is not None),
        key=lambda p: p.stamp,
    )
    for s in report.steps:
        t = s.step
        acts = []
        for p in chunks:
            first = p.stamp if (p.warmup or fixed_delay is None) else p.stamp + fixed_delay
            if p.finished_s <= s.start_s and first <= t < p.stamp + len(p.actions):
                acts.append(p.actions[t - p.stamp])
        if not acts:
            out.append(None)
            continue
        w = np.exp(-m * np.arange(len(acts)))
        out.append((w[:, None] * np.array(acts)).sum(0) / w.sum())
    return out
