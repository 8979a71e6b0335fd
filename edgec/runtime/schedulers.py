"""Schedulers: which chunk actions run at which step.

A chunk is stamped with the step of the observation it was predicted from; its action
``j`` is meant for step ``stamp + j``. A scheduler keeps the actions of the chunks it
accepted in a ring buffer of ``k`` slots (one per future step, never ACT's T x (T+k)
table), drops the actions whose step has already passed, and folds the actions for the
same step together with a pluggable :class:`Aggregation`.

The control loop asks each step: should a prediction start now (``wants_prediction``),
must the loop wait for it (``blocking``), and what is the action for this step
(``action``).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import ClassVar, Protocol

import numpy as np

from edgec.errors import RuntimeConfigError

from .policy import PolicyOutputError

__all__ = [
    "Aggregation",
    "Chunk",
    "ChunkBuffer",
    "ExpWeighted",
    "Latest",
    "NaiveAsync",
    "Receipt",
    "Scheduler",
    "StepAction",
    "Synchronous",
    "TEDA",
    "TemporalEnsemble",
    "delay_from_rates",
]


@dataclass(frozen=True)
class Chunk:
    """Actions ``[k, action_dim]`` predicted from the observation taken at step ``stamp``."""

    stamp: int
    actions: np.ndarray
    warmup: bool = False  # the first prediction, awaited before step 0


@dataclass(frozen=True)
class Receipt:
    """What a scheduler did with an arriving chunk."""

    accepted: int  # actions that joined the buffer
    dropped: int  # actions for steps already passed (or inside the fixed delay D)
    reason: str = ""  # "" when used; "stale" or "out_of_order" when dropped whole


@dataclass(frozen=True)
class StepAction:
    """The action for one step and where it came from."""

    action: np.ndarray
    ensemble_size: int  # how many chunks' actions were folded into it
    newest_stamp: int  # stamp of the newest chunk that contributed


class Aggregation(Protocol):
    """Folds one more action into the running totals of the steps it covers.

    ``counts[i]`` is how many actions slot ``i`` already holds (the new one has rank
    ``counts[i]``, rank 0 being the oldest chunk); the result for a slot is
    ``totals / weights``. Returns the new ``(totals, weights)``. An aggregation whose
    result is only the newest action sets ``replaces = True``.
    """

    def fold(
        self, totals: np.ndarray, weights: np.ndarray, counts: np.ndarray, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class ExpWeighted:
    """ACT's temporal ensemble: weight ``exp(-m * i)``, ``i = 0`` the oldest chunk."""

    m: float = 0.01

    def fold(self, totals, weights, counts, actions):
        w = np.exp(-self.m * counts)
        return totals + w[:, None] * actions, weights + w


@dataclass(frozen=True)
class Latest:
    """The newest chunk wins (no averaging)."""

    replaces = True  # the buffer then counts one action per slot

    def fold(self, totals, weights, counts, actions):
        return actions.copy(), np.ones_like(weights)


class ChunkBuffer:
    """Ring buffer over the next ``capacity`` steps: running totals, weights, counts."""

    def __init__(self, capacity: int, action_dim: int, aggregation: Aggregation) -> None:
        self.capacity, self.action_dim, self.aggregation = capacity, action_dim, aggregation
        self.totals = np.zeros((capacity, action_dim))
        self.weights = np.zeros(capacity)
        self.counts = np.zeros(capacity, dtype=np.int64)
        self.newest = np.full(capacity, -1, dtype=np.int64)

    def add(self, stamp: int, actions: np.ndarray, from_step: int) -> int:
        """Fold the actions for steps ``from_step .. stamp+len-1``; return how many."""
        first = max(from_step - stamp, 0)
        if first >= len(actions):
            return 0
        slots = np.arange(stamp + first, stamp + len(actions)) % self.capacity
        self.totals[slots], self.weights[slots] = self.aggregation.fold(
            self.totals[slots], self.weights[slots], self.counts[slots], actions[first:]
        )
        if getattr(self.aggregation, "replaces", False):
            self.counts[slots] = 1
        else:
            self.counts[slots] += 1
        self.newest[slots] = stamp
        return len(actions) - first

    def get(self, step: int) -> StepAction | None:
        slot = step % self.capacity
        if self.counts[slot] == 0:
            return None
        action = self.totals[slot] / self.weights[slot]
        return StepAction(action, int(self.counts[slot]), int(self.newest[slot]))

    def release(self, step: int) -> None:
        """Forget the slot of a step that has been executed."""
        slot = step % self.capacity
        self.totals[slot] = 0.0
        self.weights[slot] = 0.0
        self.counts[slot] = 0
        self.newest[slot] = -1

    def leftover(self, step: int) -> np.ndarray:
        """The planned actions for ``step, step+1, ...`` up to the first gap."""
        out = []
        for s in range(step, step + self.capacity):
            a = self.get(s)
            if a is None:
                break
            out.append(a.action)
        return np.array(out).reshape(len(out), self.action_dim)


def delay_from_rates(action_hz: float, prediction_hz: float) -> int:
    """The paper's D = ceil(f_a / f_p): steps that pass while one prediction runs."""
    if action_hz <= 0 or prediction_hz <= 0:
        raise RuntimeConfigError(
            f"rates must be positive (action_hz={action_hz}, prediction_hz={prediction_hz})"
        )
    return max(1, math.ceil(action_hz / prediction_hz - 1e-9))


@dataclass
class Scheduler:
    """Base of the schedulers; subclasses set the policy of launching and blocking."""

    aggregation: Aggregation = field(default_factory=ExpWeighted)
    #: wait at each step for the prediction launched at that step
    blocking: ClassVar[bool] = False
    #: wait for the first chunk before step 0
    needs_first_chunk: ClassVar[bool] = True

    def __post_init__(self) -> None:
        self.buffer: ChunkBuffer | None = None
        self.newest_stamp = -1

    @property
    def name(self) -> str:
        return type(self).__name__

    @property
    def delay_steps(self) -> int | None:
        """The fixed D, when the configuration gives one."""
        return None

    def reset(self) -> None:
        self.buffer, self.newest_stamp = None, -1

    def check(self, chunk_size: int, delay_steps: int | None) -> None:
        """Refuse a configuration that cannot work (called before step 0)."""

    def wants_prediction(self, step: int) -> bool:
        return True

    def on_chunk(self, chunk: Chunk, step: int) -> Receipt:
        """Take a chunk arriving at the start of ``step``; drop what is stale."""
        actions = np.asarray(chunk.actions, dtype=np.float64)
        if self.buffer is None:
            self.buffer = ChunkBuffer(len(actions), actions.shape[1], self.aggregation)
        if actions.shape[1] != self.buffer.action_dim or len(actions) > self.buffer.capacity:
            raise PolicyOutputError(
                f"chunk of shape {actions.shape} after chunks of "
                f"[{self.buffer.capacity}, {self.buffer.action_dim}]"
            )
        if chunk.stamp <= self.newest_stamp:
            return Receipt(0, len(actions), "out_of_order")
        actions = self._usable(actions)
        from_step = step if chunk.warmup or self.delay_steps is None else max(
            step, chunk.stamp + self.delay_steps
        )
        accepted = self.buffer.add(chunk.stamp, actions, from_step)
        if accepted == 0:
            return Receipt(0, len(actions), "stale")
        self.newest_stamp = chunk.stamp
        return Receipt(accepted, len(actions) - accepted)

    def _usable(self, actions: np.ndarray) -> np.ndarray:
        return actions

    def action(self, step: int) -> StepAction | None:
        return None if self.buffer is None else self.buffer.get(step)

    def end_step(self, step: int) -> None:
        if self.buffer is not None:
            self.buffer.release(step)

    def leftover(self, step: int) -> np.ndarray | None:
        return None if self.buffer is None else self.buffer.leftover(step)


@dataclass
class TEDA(Scheduler):
    """Temporal Ensemble with Dropped Actions (the paper's Algorithm 1).

    A prediction starts as soon as the previous one finished; its chunk's actions for
    steps that passed meanwhile are dropped; every buffered action for the current step
    is averaged with weights ``exp(-m i)``, ``i = 0`` the oldest chunk. D is
    ``ceil(action_hz / prediction_hz)`` when both rates are given (then exactly D actions
    are dropped per chunk, as in Algorithm 1), else it is what each chunk measured.
    """

    m: float = 0.01
    action_hz: float | None = None
    prediction_hz: float | None = None
    aggregation: Aggregation | None = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.aggregation is None:
            self.aggregation = ExpWeighted(self.m)
        if (self.action_hz is None) != (self.prediction_hz is None):
            raise RuntimeConfigError("give both action_hz and prediction_hz, or neither")
        self._delay = (
            None if self.action_hz is None else delay_from_rates(self.action_hz, self.prediction_hz)
        )

    @property
    def delay_steps(self) -> int | None:
        return self._delay

    def check(self, chunk_size: int, delay_steps: int | None) -> None:
        d = self._delay if self._delay is not None else delay_steps
        if d is None:
            return
        if chunk_size <= d:
            raise RuntimeConfigError(
                f"{self.name} needs chunk size k > D: with k={chunk_size} and D={d} "
                f"(steps that pass during one prediction) every action of a chunk is stale "
                f"when it arrives, the limitation stated in the paper; use a chunk size of "
                f"at least {2 * d} (k > {d} keeps part of each chunk, k >= {2 * d} also "
                f"covers the steps until the next chunk arrives), or a faster policy"
            )
        if chunk_size < 2 * d:
            warnings.warn(
                f"{self.name}: chunk size {chunk_size} < 2D = {2 * d}: each chunk keeps "
                f"{chunk_size - d} actions but the next arrives {d} steps later, so "
                f"{2 * d - chunk_size} steps per prediction will underrun",
                RuntimeWarning,
                stacklevel=3,
            )


@dataclass
class NaiveAsync(TEDA):
    """TEDA without averaging: the latest chunk wins."""

    def __post_init__(self) -> None:
        if self.aggregation is None:
            self.aggregation = Latest()
        super().__post_init__()


@dataclass
class TemporalEnsemble(Scheduler):
    """ACT's temporal ensemble: infer every step (blocking), average all chunks."""

    m: float = 0.01
    aggregation: Aggregation | None = None  # type: ignore[assignment]
    blocking: ClassVar[bool] = True
    needs_first_chunk: ClassVar[bool] = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.aggregation is None:
            self.aggregation = ExpWeighted(self.m)


@dataclass
class Synchronous(Scheduler):
    """Infer, then execute ``actions_per_inference`` actions: the baseline."""

    actions_per_inference: int = 1
    blocking: ClassVar[bool] = True
    needs_first_chunk: ClassVar[bool] = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.actions_per_inference < 1:
            raise RuntimeConfigError(
                f"actions_per_inference must be >= 1, got {self.actions_per_inference}"
            )
        self.aggregation = Latest()

    def wants_prediction(self, step: int) -> bool:
        return self.action(step) is None

    def _usable(self, actions: np.ndarray) -> np.ndarray:
        return actions[: self.actions_per_inference]
