"""The options of quantization (the ``quantize`` pass's ``--set quantize.OPTION=VALUE``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from edgec.errors import OptionError

__all__ = ["QuantizeOptions"]


@dataclass(frozen=True)
class QuantizeOptions:
    """How to quantize: dtype, calibration method, mixed precision, bias overflow, progress."""

    dtype: Literal["int16", "int8"] = "int16"
    method: Literal["max", "percentile", "kl", "mse", "auto"] = "max"
    percentile: float = 99.99
    bins: int = 2048
    dtype_override: tuple[str, ...] = ()  # NODE=DTYPE
    sensitivity: bool = False  # lower nodes to int8 while the output cosine stays >= sensitivity_min_cosine
    sensitivity_min_cosine: float = 0.999
    sensitivity_workers: int = 1  # processes that score the nodes one by one (edgec.sweep's local executor)
    accuracy_samples: int = 4  # at most this many samples for the per-node table, auto and sensitivity
    holdout: bool = True  # measure them on samples held out of calibration (edgec.quant.holdout)
    random_samples: int = 8  # samples of calibration "random"
    bias_overflow: Literal["shift", "raise_weight_scale", "error"] = "shift"
    progress: bool = True  # report calibration progress (through the pass context)

    def __post_init__(self) -> None:
        """Values the types admit but quantization does not: refused when the options are built,
        so a bad value fails before any pass runs."""
        if self.accuracy_samples < 0 or self.random_samples < 1 or self.bins < 64 or self.bins & (self.bins - 1):
            raise OptionError("quantize: accuracy_samples >= 0, random_samples >= 1 and bins a power of two >= 64")
        if not 0.0 < self.percentile <= 100.0:
            raise OptionError(f"quantize.percentile: {self.percentile} is not in (0, 100]")
        if self.sensitivity_workers < 1:
            raise OptionError(f"quantize.sensitivity_workers: {self.sensitivity_workers} is not >= 1")
        if not 0.0 < self.sensitivity_min_cosine <= 1.0:
            raise OptionError(f"quantize.sensitivity_min_cosine: {self.sensitivity_min_cosine} is not in (0, 1]")
