"""The held-out split of the calibration samples: the scales come from the first part, the
accuracy figures (output cosine/SQNR, the per-node table, ``method=auto``'s choice, the
sensitivity search) from the rest, which calibration never sees.

The rule: of ``n >= MIN_TOTAL`` samples, the last ``max(1, n // 4)`` are held out, at most
``cap`` (``quantize.accuracy_samples``). The tail rather than every k-th sample: recorded
episodes are sequences, and a frame next to a calibration frame is nearly the same input.
With fewer than ``MIN_TOTAL`` samples none is held out and the figures are in-sample.
Fewer than ``ROUGH_BELOW`` held-out samples (fewer than 16 given) make a rough estimate,
and the report says so with the per-sample spread: the SQNR of one input depends on
whether some tensor's range is exceeded on it (a clipped element costs tens of dB), an
event that two samples show or miss by chance.

The figures are those of ``quantized.onnx`` (the QDQ model: dequantize -> float op ->
quantize) under the artifact's own scales, whose arithmetic the executable's integer
BPU segments match to within one step: an estimate of what the executable gets on
new inputs, not of what scales from all ``n`` samples would get (the held-out samples
never calibrate).

The samples stream through: at most ``max(cap, MIN_TOTAL - 1)`` of them are held in
memory at a time, whatever ``n`` is, and a source whose length is not known ahead (a
generator) is split by the same rule once it ends.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator, Sequence
from typing import Any, Literal

import numpy as np

from edgec.quant.calibration.sources import InputSpec, calibration_samples, sample_total

__all__ = ["MIN_TOTAL", "ROUGH_BELOW", "RULE", "CalibrationPart", "held_out_count", "split_calibration"]

MIN_TOTAL = 4
ROUGH_BELOW = 4
RULE = f"the last max(1, n // 4) of n >= {MIN_TOTAL} --calib samples (at most quantize.accuracy_samples)"
Basis = Literal["held-out", "in-sample"]


def held_out_count(total: int, cap: int) -> int:
    """How many of ``total`` samples are held out (0: too few, or ``cap`` 0)."""
    if total < MIN_TOTAL or cap <= 0:
        return 0
    return min(cap, max(1, total // 4))


class CalibrationPart:
    """The calibration samples of ``source`` without the held-out tail, as an iterable for
    :func:`~edgec.quant.calibration.calibrate`. Once iterated, ``evaluation`` holds the
    samples the accuracy is measured on (the held-out tail, or with too few samples the
    samples themselves: ``basis`` says which) and ``total`` the number of samples read."""

    def __init__(self, source: Any, specs: Sequence[InputSpec], cap: int, random_samples: int) -> None:
        self.source, self.specs, self.cap, self.random_samples = source, specs, cap, random_samples
        self.evaluation: list[dict[str, np.ndarray]] = []
        self.total = 0
        self.basis: Basis = "in-sample"

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        # enough look-ahead for the tail (cap) and for a set too small to split (kept whole)
        window = max(self.cap, MIN_TOTAL - 1)
        buffer: deque[dict[str, np.ndarray]] = deque()
        total = 0
        for sample in calibration_samples(self.source, self.specs, random_samples=self.random_samples):
            total += 1
            buffer.append(sample)
            if len(buffer) > window:
                yield buffer.popleft()
        held = held_out_count(total, self.cap)
        self.total = total
        if held:
            while len(buffer) > held:
                yield buffer.popleft()
            self.evaluation, self.basis = list(buffer), "held-out"
            return
        self.evaluation, self.basis = list(buffer)[-self.cap :] if self.cap else [], "in-sample"
        yield from buffer


class _SizedCalibrationPart(CalibrationPart):
    """A :class:`CalibrationPart` whose length is known before reading (calibration progress)."""

    def __init__(self, source: Any, specs: Sequence[InputSpec], cap: int, random_samples: int, total: int) -> None:
        super().__init__(source, specs, cap, random_samples)
        self.expected = total - held_out_count(total, cap)

    def __len__(self) -> int:
        return self.expected


def split_calibration(source: Any, specs: Sequence[InputSpec], cap: int, random_samples: int) -> CalibrationPart:
    """The calibration part of ``source``; sized when ``source``'s length is known ahead."""
    total = sample_total(source, specs, random_samples)
    if total is None:
        return CalibrationPart(source, specs, cap, random_samples)
    return _SizedCalibrationPart(source, specs, cap, random_samples, total)
