"""The calibration run: one pass of the observer model over the samples.

The observer model (:mod:`edgec.quant.calibration.observer_model`) is the float model
with each observed tensor's max and min gathered into a few outputs (or, with
histograms, the tensor itself); onnxruntime runs it on ``workers`` samples at a time and
the observers of :mod:`edgec.quant.calibration.observers` take the results.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import onnx_ir as ir

from edgec.errors import CalibrationError
from edgec.quant.calibration.observer_model import ObserverOutputs, observer_model, proto_of
from edgec.quant.calibration.observers import AbsMaxObserver, HistogramObserver
from edgec.quant.calibration.sources import (
    calibration_samples,
    input_specs,
    sample_total,
)

__all__ = ["CalibrationStats", "Progress", "calibrate"]

#: ``progress(done, total)`` after each sample; ``total`` is None when unknown.
Progress = Callable[[int, int | None], None]


@dataclass
class CalibrationStats:
    """What one pass over the samples found, per observed tensor."""

    samples: int
    absmax: dict[str, AbsMaxObserver]
    histograms: dict[str, HistogramObserver] = field(default_factory=dict)
    kept: list[dict[str, np.ndarray]] = field(default_factory=list)
    seconds: float = 0.0
    setup_seconds: float = 0.0  # of ``seconds``: the observer model and its session (the rest runs samples)

    def threshold(self, tensor: str, method: str, qmax: int, percentile: float = 99.99) -> float:
        if method == "max" or tensor not in self.histograms:
            return self.absmax[tensor].threshold()
        return self.histograms[tensor].threshold(method, qmax, percentile)


class _Runner:
    """Runs the observer session on a stream of samples, ``workers`` at a time, yielding
    ``(sample, outputs)`` in sample order; at most ``workers`` samples are in flight, so
    memory does not grow with their number."""

    def __init__(self, session: Any, outputs: list[str], workers: int) -> None:
        self.session, self.outputs, self.workers = session, outputs, workers
        self.pool = None

    def __enter__(self) -> _Runner:
        if self.session is not None and self.workers > 1:
            from concurrent.futures import ThreadPoolExecutor

            self.pool = ThreadPoolExecutor(self.workers, thread_name_prefix="edgec-calib")
        return self

    def __exit__(self, *exc: object) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)

    def map(self, samples: Iterable[dict[str, np.ndarray]]) -> Iterator[tuple[dict[str, np.ndarray], Any]]:
        if self.session is None:
            for sample in samples:
                yield sample, None
            return
        if self.pool is None:
            for sample in samples:
                yield sample, self.session.run(self.outputs, sample)
            return
        from collections import deque

        pending: deque = deque()
        for sample in samples:  # onnxruntime releases the GIL during run
            pending.append((sample, self.pool.submit(self.session.run, self.outputs, sample)))
            if len(pending) >= self.workers:
                first, future = pending.popleft()
                yield first, future.result()
        while pending:
            first, future = pending.popleft()
            yield first, future.result()


def calibrate(
    model: ir.Model,
    tensors: Sequence[str],
    source: Any,
    *,
    histograms: bool = False,
    bins: int = 2048,
    keep: int = 4,
    random_samples: int = 8,
    seed: int = 0,
    threads: int | None = None,
    progress: Progress | None = None,
    proto: Any = None,
) -> CalibrationStats:
    """One pass over the calibration samples; observe every tensor in ``tensors``.

    Graph inputs among ``tensors`` are observed from the samples themselves. The first
    ``keep`` samples are kept (a fixed number, for the accuracy checks that follow).
    ``proto``, the model as a ModelProto when the caller has it, saves serializing it.
    ``progress(done, total)`` is called after each sample (``total`` None when the
    source's length is not known before reading it).
    """
    import time

    from edgec import ir as eir

    start = time.perf_counter()
    specs = input_specs(model)
    input_names = {s.name for s in specs}
    inner = [t for t in tensors if t not in input_names]
    absmax = {t: AbsMaxObserver() for t in tensors}
    hists = {t: HistogramObserver(bins) for t in tensors} if histograms else {}
    session = None
    layout = ObserverOutputs()
    workers = 1
    if inner:
        # Samples are independent: ``workers`` single-threaded runs in flight use the cores
        # better than one run split across them; an explicit ``threads`` keeps one run.
        if threads is None:
            workers = max(1, min(2, os.cpu_count() or 1))
            threads = max(1, (os.cpu_count() or 1) // workers)
        types = {v.name: v.dtype.value for n in model.graph for v in n.outputs if v.dtype is not None}
        source_proto = proto_of(proto if proto is not None else model)
        with observer_model(source_proto, inner, histograms, types) as (observer, layout):
            # no memory pattern: its first run grows with the number of small tensors (the observers')
            session = eir.session(
                observer, threads=threads, label="the calibration model", error=CalibrationError, mem_pattern=False
            )
    setup = time.perf_counter() - start
    total = sample_total(source, specs, random_samples)
    kept: list[dict[str, np.ndarray]] = []
    count = 0

    def observe(sample: dict[str, np.ndarray], results: list[np.ndarray] | None) -> None:
        for name in input_names & set(tensors):
            value = sample[name]
            if value.dtype.kind == "f":
                absmax[name].update(value)
                if histograms:
                    hists[name].update(value)
        if results is None:
            return
        if histograms:
            for name, value in zip(inner, results, strict=True):
                absmax[name].update(value)
                hists[name].update(value)
        else:
            for name, high, low, size in layout.ranges(results):
                absmax[name].update_amax(max(high, -low), size)

    samples = calibration_samples(source, specs, random_samples=random_samples, seed=seed)
    if progress is not None:
        progress(0, total)
    with _Runner(session, layout.names, workers) as runner:
        for sample, results in runner.map(samples):
            observe(sample, results)
            del results
            if len(kept) < keep:
                kept.append(sample)
            count += 1
            if progress is not None:
                progress(count, total)
    for name, obs in absmax.items():
        if not math.isfinite(obs.amax):
            raise CalibrationError(f"tensor '{name}' reached a non-finite value during calibration")
    return CalibrationStats(count, absmax, hists, kept, time.perf_counter() - start, setup)
