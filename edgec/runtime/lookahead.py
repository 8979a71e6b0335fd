"""Give a policy the state its chunk will start from, not the state it was observed in.

When a prediction takes D control steps, the chunk predicted from the state at step
``s`` is first executed at ``s + D``. For a position-controlled arm the commands for
``s .. s + D`` are already planned when the prediction starts (the scheduler's
leftover), so the state at ``s + D`` can be estimated before the prediction runs:
``state(s) + plan(s + D) - plan(s)`` (``mode="delta"``: the measured state moved by the
planned motion, which keeps the servos' tracking error the policy was trained with) or
``plan(s + D)`` (``mode="target"``: the commanded targets). :class:`StateLookahead`
replaces the observation's state with that estimate; the scheduler then reads the
chunk as planned from ``s + D`` (``lookahead=D`` of
:class:`~edgec.runtime.blending.AgeEnsemble` / :class:`~edgec.runtime.blending.CrossFade`),
so none of its actions is stale on arrival. The image (or other inputs) stays as
observed at ``s``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from edgec.errors import RuntimeConfigError

from .policy import Policy, PredictContext, Prediction, as_policy

__all__ = ["StateLookahead", "lookahead_state"]


def lookahead_state(state: np.ndarray, plan: np.ndarray | None, delay: int | None, mode: str = "delta") -> np.ndarray:
    """The state expected ``delay`` steps ahead from ``plan`` (rows: commands for now, now+1, ...).

    Returns ``state`` unchanged when the plan does not reach ``delay`` steps (the first
    prediction, a gap) or ``delay`` is 0 / unknown.
    """
    state = np.asarray(state)
    if not delay or plan is None or len(plan) <= delay:
        return state
    plan = np.asarray(plan, dtype=np.float64)
    if plan.shape[1] != state.shape[-1]:
        raise RuntimeConfigError(f"plan of {plan.shape[1]} commands for a state of {state.shape[-1]}")
    if mode == "delta":
        ahead = state.astype(np.float64) + (plan[delay] - plan[0])
    elif mode == "target":
        ahead = np.broadcast_to(plan[delay], state.shape)
    else:
        raise RuntimeConfigError(f"mode must be 'delta' or 'target', got {mode!r}")
    return ahead.astype(state.dtype if state.dtype.kind == "f" else np.float64)


class StateLookahead(Policy):
    """``policy`` fed the state expected when its chunk starts (observation key ``key``)."""

    wants_context = True

    def __init__(self, policy: Any, key: str = "qpos", mode: str = "delta") -> None:
        if mode not in ("delta", "target"):
            raise RuntimeConfigError(f"mode must be 'delta' or 'target', got {mode!r}")
        self.policy = as_policy(policy)
        self.key, self.mode = key, mode
        self.chunk_size = self.policy.chunk_size

    def predict(self, obs: Any, context: PredictContext) -> Prediction:
        if not isinstance(obs, Mapping) or self.key not in obs:
            raise RuntimeConfigError(f"StateLookahead needs an observation dict with {self.key!r}")
        obs = dict(obs)
        obs[self.key] = lookahead_state(obs[self.key], context.leftover, context.delay, self.mode)
        return self.policy.predict(obs, context)
