"""Asynchronous schedulers that blend chunks by observation age, or cross-fade at arrivals.

Both run like :class:`~edgec.runtime.schedulers.TEDA` (a prediction starts as soon as
the previous one finished, the loop never waits, the actions for steps that passed are
dropped) and differ in how the chunks covering a step are combined:

- :class:`AgeEnsemble`: ACT's weights ``exp(-m * age)`` with the age counted in control
  steps between the chunks' observations, not in arrival order, so one ``m`` means the
  same at any delay D (TEDA's ``exp(-m i)`` per chunk decays D times slower per step of
  age when a chunk comes every D steps); each chunk's weight also ramps down over its
  last ``fade_out`` actions, so a chunk running out does not step the command, and
  ``smooth`` averages the plan over a window centred on the step;
- :class:`CrossFade`: the newest chunk takes over, linearly over ``window`` steps from
  its first usable action (``window = 1``: at once, as :class:`NaiveAsync`).

``lookahead = L`` reads a chunk stamped ``s`` (observation at step ``s``) as planned from
step ``s + L``: its action ``j`` serves step ``s + L + j``, and none is dropped when it
arrives ``L`` steps later. Pair it with :class:`~edgec.runtime.lookahead.StateLookahead`,
which gives the policy the state it will be in at ``s + L`` instead of the one at ``s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edgec.errors import RuntimeConfigError

from .policy import PolicyOutputError
from .schedulers import Chunk, Receipt, Scheduler, StepAction

__all__ = ["AgeEnsemble", "CrossFade"]


@dataclass
class _Live:
    stamp: int  # the step its action 0 serves (observation step + lookahead)
    first: int  # first step it serves (after the dropped actions)
    actions: np.ndarray  # [k, dim], action j for step stamp + j
    observed: int  # the step of its observation

    @property
    def last(self) -> int:
        return self.stamp + len(self.actions) - 1


@dataclass
class _Async(Scheduler):
    """What both schedulers share: chunk bookkeeping, drops, lookahead, the plan."""

    lookahead: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.lookahead < 0:
            raise RuntimeConfigError(f"lookahead must be >= 0, got {self.lookahead}")
        self._chunks: list[_Live] = []
        self._shape: tuple[int, int] | None = None

    @property
    def delay_steps(self) -> int | None:
        return self.lookahead or None

    def reset(self) -> None:
        super().reset()
        self._chunks, self._shape = [], None

    def check(self, chunk_size: int, delay_steps: int | None) -> None:
        d = self.lookahead or delay_steps
        if d is not None and chunk_size <= d:
            raise RuntimeConfigError(
                f"{self.name} needs chunk size k > D: with k={chunk_size} and D={d} every action of a chunk is "
                f"stale when it arrives; use a chunk size of at least {2 * d}, or a faster policy"
            )

    def on_chunk(self, chunk: Chunk, step: int) -> Receipt:
        actions = np.asarray(chunk.actions, dtype=np.float64)
        if self._shape is None:
            self._shape = actions.shape
        if actions.ndim != 2 or actions.shape[1] != self._shape[1] or len(actions) > self._shape[0]:
            raise PolicyOutputError(f"chunk of shape {actions.shape} after chunks of {list(self._shape)}")
        if chunk.stamp <= self.newest_stamp:
            return Receipt(0, len(actions), "out_of_order")
        stamp = chunk.stamp if chunk.warmup else chunk.stamp + self.lookahead
        first = max(step, stamp)
        accepted = stamp + len(actions) - first
        if accepted <= 0:
            return Receipt(0, len(actions), "stale")
        self.newest_stamp = chunk.stamp
        self._add(_Live(stamp, first, actions, chunk.stamp), step)
        return Receipt(accepted, len(actions) - accepted)

    def _add(self, live: _Live, step: int) -> None:
        self._chunks.append(live)

    def _covering(self, step: int) -> list[_Live]:
        return [c for c in self._chunks if c.first <= step <= c.last]

    def end_step(self, step: int) -> None:
        self._chunks = [c for c in self._chunks if c.last > step]

    def leftover(self, step: int) -> np.ndarray | None:
        if self._shape is None:
            return None
        out = []
        for s in range(step, step + self._shape[0]):
            a = self.action(s)
            if a is None:
                break
            out.append(a.action)
        return np.array(out).reshape(len(out), self._shape[1])


@dataclass
class AgeEnsemble(_Async):
    """Weighted mean of the chunks covering a step, weight ``exp(-m * age)`` times a fade-out.

    ``age`` is how many steps older a chunk's observation is than the newest covering the
    step; ``m > 0`` favours older chunks (ACT's sign), ``m = 0`` is a plain mean, ``m < 0``
    favours newer ones. A chunk's last ``fade_out`` actions get weights ``f/(fade_out+1)``
    for ``f = fade_out .. 1``, so its share falls to zero before it ends. ``smooth = h``
    executes the mean of that weighted mean over steps ``t - h .. t + h`` (the past as it
    was computed at each step, the future as planned now): a box filter centred on the
    step, so a change in the plan (a chunk running out) becomes a ramp over ``2h + 1``
    steps without delaying the motion.
    """

    m: float = 0.1
    fade_out: int = 0
    smooth: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.fade_out < 0 or self.smooth < 0:
            raise RuntimeConfigError(f"fade_out and smooth must be >= 0, got {self.fade_out}, {self.smooth}")
        if not math.isfinite(self.m):
            raise RuntimeConfigError(f"m must be finite, got {self.m}")
        self._history: dict[int, np.ndarray] = {}

    def reset(self) -> None:
        super().reset()
        self._history = {}

    def _mean(self, step: int) -> StepAction | None:
        live = self._covering(step)
        if not live:
            return None
        stamps = np.array([c.stamp for c in live], dtype=np.float64)
        log_w = -self.m * (stamps - stamps.max())
        log_w -= log_w.max()
        w = np.exp(log_w)
        if self.fade_out:
            w *= np.minimum(1.0, np.array([c.last - step + 1 for c in live]) / (self.fade_out + 1))
        rows = np.array([c.actions[step - c.stamp] for c in live])
        mean = (w[:, None] * rows).sum(axis=0) / w.sum()
        mean = np.clip(mean, rows.min(axis=0), rows.max(axis=0))  # a convex mean, rounding aside
        return StepAction(mean, len(live), max(c.observed for c in live))

    def action(self, step: int) -> StepAction | None:
        here = self._mean(step)
        if here is None or not self.smooth:
            return here
        values = []
        for s in range(step - self.smooth, step + self.smooth + 1):
            if s in self._history:
                values.append(self._history[s])
            elif s >= step:
                a = here if s == step else self._mean(s)
                if a is not None:
                    values.append(a.action)
        return StepAction(np.mean(values, axis=0), here.ensemble_size, here.newest_stamp)

    def end_step(self, step: int) -> None:
        if self.smooth:
            here = self._mean(step)
            if here is not None:
                self._history[step] = here.action
            self._history.pop(step - self.smooth, None)
        super().end_step(step)


@dataclass
class CrossFade(_Async):
    """The newest chunk replaces the plan, blended in linearly over ``window`` steps.

    At the ``i``-th step it serves (``i = 1 .. window``) the command is
    ``(1 - i/window) * plan + (i/window) * new``, ``plan`` what would have been executed
    without it (itself possibly mid-fade); from then on, the new chunk alone.
    """

    window: int = 4

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.window < 1:
            raise RuntimeConfigError(f"window must be >= 1, got {self.window}")
        self._plan: dict[int, np.ndarray] = {}
        self._source: dict[int, tuple[int, int]] = {}  # step -> (blended chunks, newest stamp)

    def reset(self) -> None:
        super().reset()
        self._plan, self._source = {}, {}

    def _add(self, live: _Live, step: int) -> None:
        for s in range(live.first, live.last + 1):
            new = live.actions[s - live.stamp]
            alpha = min(1.0, (s - live.first + 1) / self.window)
            old = self._plan.get(s)
            if old is None or alpha >= 1.0:
                self._plan[s], self._source[s] = new.copy(), (1, live.observed)
            else:
                self._plan[s] = (1.0 - alpha) * old + alpha * new
                self._source[s] = (self._source[s][0] + 1, live.observed)
        self._chunks = [live]

    def action(self, step: int) -> StepAction | None:
        plan = self._plan.get(step)
        if plan is None:
            return None
        size, stamp = self._source[step]
        return StepAction(plan.copy(), size, stamp)

    def end_step(self, step: int) -> None:
        self._plan.pop(step, None)
        self._source.pop(step, None)
        for s in [s for s in self._plan if s < step]:
            del self._plan[s], self._source[s]
