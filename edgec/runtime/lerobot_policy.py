"""A LeRobot policy object (``ACTPolicy``, ``DiffusionPolicy``) as a chunking policy: the PC
baseline that a compiled deployment is compared with, run by the same loop.

Observations are dicts keyed by LeRobot's feature names (``observation.state``,
``observation.images.<camera>``), arrays without the batch axis; the chunk is the policy's
``predict_action_chunk`` (ACT: ``chunk_size`` actions; Diffusion Policy: ``n_action_steps``,
with the observation history kept as ``select_action`` keeps it).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from edgec.errors import RuntimeConfigError

from .policy import Policy, PredictContext, Prediction, to_chunk


def is_lerobot_policy(obj: Any) -> bool:
    return hasattr(obj, "predict_action_chunk") and hasattr(getattr(obj, "config", None), "input_features")


class LeRobotPolicy(Policy):
    def __init__(self, policy: Any) -> None:
        self.policy = policy.eval()
        self.policy.reset()
        self.names = list(policy.config.input_features)
        self.kind = getattr(policy, "name", "")
        self.chunk_size = getattr(policy.config, "chunk_size", None) or policy.config.n_action_steps

    def reset(self) -> None:
        self.policy.reset()

    def predict(self, obs: Any, context: PredictContext) -> Prediction:
        import torch

        if not isinstance(obs, Mapping):
            raise RuntimeConfigError(f"a LeRobot policy needs a dict observation with {self.names}")
        missing = [n for n in self.names if n not in obs]
        if missing:
            raise RuntimeConfigError(f"the observation lacks {missing} (it has {sorted(obs)})")
        batch = {n: torch.as_tensor(np.asarray(obs[n], dtype=np.float32))[None] for n in self.names}
        with torch.no_grad():
            if self.kind == "diffusion":
                actions = self._diffusion_chunk(batch)
            else:
                actions = self.policy.predict_action_chunk(batch)
        return Prediction(to_chunk(actions, f"LeRobot policy {type(self.policy).__name__}"))

    def _diffusion_chunk(self, batch: dict[str, Any]) -> Any:
        """What ``DiffusionPolicy.select_action`` does before its chunk: normalize, stack the
        cameras, append to the observation queues (LeRobot 0.3's ``_queues``), then predict."""
        import torch
        from lerobot.policies.utils import populate_queues

        policy = self.policy
        batch = policy.normalize_inputs(batch)
        if policy.config.image_features:
            batch = dict(batch)
            batch["observation.images"] = torch.stack([batch[k] for k in policy.config.image_features], dim=-4)
        policy._queues = populate_queues(policy._queues, batch)
        return policy.predict_action_chunk(batch)
