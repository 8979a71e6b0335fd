"""ACT: ``predict_action_chunk`` as one graph, normalizers folded in.

Inputs are LeRobot's features as the policy receives them from a dataset or a robot:
``observation.state`` [1, state_dim], ``observation.images.<camera>`` [1, 3, H, W] floats in
[0, 1], ``observation.environment_state`` when the policy has one; the output ``action`` is
the unnormalized chunk [1, chunk_size, action_dim].
"""

from __future__ import annotations

from typing import Any

OBS_STATE, OBS_ENV, ACTION = "observation.state", "observation.environment_state", "action"


def act_input_names(policy: Any) -> list[str]:
    config = policy.config
    names = [OBS_STATE] if config.robot_state_feature else []
    names += list(config.image_features)
    if config.env_state_feature:
        names.append(OBS_ENV)
    return names


def act_module(policy: Any) -> Any:
    """A torch module ``(*inputs) -> action`` computing ``policy.predict_action_chunk``."""
    import torch

    from edgec.frontends.lerobot.normalize import normalize

    names = act_input_names(policy)
    images = list(policy.config.image_features)

    class ACTChunk(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.policy = policy

        def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
            batch = {n: normalize(self.policy.normalize_inputs, n, x) for n, x in zip(names, inputs)}
            if images:
                batch["observation.images"] = [batch[k] for k in images]
            actions = self.policy.model(batch)[0]
            return normalize(self.policy.unnormalize_outputs, ACTION, actions, inverse=True)

    return ACTChunk().eval()


def example_inputs(policy: Any, batch: int = 1, seed: int = 0) -> dict[str, Any]:
    """Plausible inputs: states N(0, 1), images uniform in [0, 1]."""
    import torch

    generator = torch.Generator().manual_seed(seed)
    inputs = {}
    for name in act_input_names(policy):
        shape = (batch, *policy.config.input_features[name].shape)
        if name in policy.config.image_features:
            inputs[name] = torch.rand(shape, generator=generator)
        else:
            inputs[name] = torch.randn(shape, generator=generator)
    return inputs
