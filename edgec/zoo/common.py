"""Pieces shared by the zoo's models: torchvision's conv-norm-activation block, channel
rounding, parameter counting, and batch-norm statistics for randomly initialised nets."""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch
from torch import nn

__all__ = ["ConvNormActivation", "make_divisible", "count_params", "settle_batchnorm"]


def make_divisible(v: float, divisor: int = 8, min_value: int | None = None) -> int:
    """torchvision's ``_make_divisible``: round channels to a multiple of ``divisor``."""
    min_value = divisor if min_value is None else min_value
    new_v = max(min_value, int(v + divisor / 2) // divisor * divisor)
    if new_v < 0.9 * v:
        new_v += divisor
    return new_v


class ConvNormActivation(nn.Sequential):
    """Conv2d (no bias) + BatchNorm2d + activation, as ``torchvision.ops.Conv2dNormActivation``."""

    def __init__(
        self,
        cin: int,
        cout: int,
        kernel_size: int = 3,
        stride: int = 1,
        groups: int = 1,
        activation: Callable[..., nn.Module] | None = nn.ReLU,
        bn_eps: float = 1e-5,
    ) -> None:
        layers: list[nn.Module] = [
            nn.Conv2d(cin, cout, kernel_size, stride, (kernel_size - 1) // 2, groups=groups, bias=False),
            nn.BatchNorm2d(cout, eps=bn_eps),
        ]
        if activation is not None:
            layers.append(activation(inplace=True))
        super().__init__(*layers)
        self.out_channels = cout


def count_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@torch.no_grad()
def settle_batchnorm(module: nn.Module, batches: Iterable[tuple[torch.Tensor, ...]]) -> nn.Module:
    """Set every BatchNorm's running statistics from forward passes over ``batches``.

    A randomly initialised network with mean-0/var-1 running statistics has activations
    that grow or vanish with depth; estimating the statistics on some inputs (all other
    modules in eval mode, dropout off) gives activations of the scale a trained network
    has, which is what quantization and numeric comparisons downstream want. Returns the
    module in eval mode.
    """
    module.eval()
    bns = [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if not bns:
        return module
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None  # cumulative average over the batches
        bn.train()
    for args in batches:
        module(*args)
    for bn in bns:
        bn.momentum = 0.1
        bn.eval()
    return module
