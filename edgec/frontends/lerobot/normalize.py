"""LeRobot's ``Normalize``/``Unnormalize`` arithmetic on the policy's own statistics, as plain
tensor ops: what the graph computes is the same, but without the data-dependent
``assert not torch.isinf(...).any()`` checks that stop ``torch.export`` (the statistics are
checked once, when the checkpoint loads). The statistics become constants of the graph,
which edgec's simplify pass folds into the neighbouring ops."""

from __future__ import annotations

from typing import Any


def normalize(module: Any, key: str, value: Any, inverse: bool = False) -> Any:
    """``value`` of feature ``key`` through ``module`` (a LeRobot Normalize, or with ``inverse``
    an Unnormalize): the same formulas, epsilons included."""
    from lerobot.configs.types import NormalizationMode

    feature = module.features.get(key)
    if feature is None:
        return value
    mode = module.norm_map.get(feature.type, NormalizationMode.IDENTITY)
    if mode is NormalizationMode.IDENTITY:
        return value
    stats = getattr(module, "buffer_" + key.replace(".", "_"))
    if mode is NormalizationMode.MEAN_STD:
        mean, std = stats["mean"], stats["std"]
        return value * std + mean if inverse else (value - mean) / (std + 1e-8)
    if mode is NormalizationMode.MIN_MAX:
        low, high = stats["min"], stats["max"]
        if inverse:
            return (value + 1) / 2 * (high - low) + low
        return (value - low) / (high - low + 1e-8) * 2 - 1
    raise ValueError(f"normalization mode {mode} of {key} is not supported")


def statistics(module: Any, key: str) -> dict[str, list[float]]:
    """The statistics ``module`` keeps for ``key`` (for the runtime's CPU side), with the mode."""
    from lerobot.configs.types import NormalizationMode

    feature = module.features[key]
    mode = module.norm_map.get(feature.type, NormalizationMode.IDENTITY)
    if mode is NormalizationMode.IDENTITY:
        return {"mode": "identity"}
    stats = getattr(module, "buffer_" + key.replace(".", "_"))
    return {"mode": mode.value.lower(), **{k: stats[k].detach().reshape(-1).tolist() for k in stats}}
