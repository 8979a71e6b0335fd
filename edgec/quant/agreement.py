"""Agreement of a quantized model with the float one: streaming cosine / SQNR, per output
and per requantized tensor."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import onnx
from onnx import helper

from edgec import ir as eir
from edgec.quant.params import QuantParams
from edgec.quant.qdq import build_qdq
from edgec.quant.result import NodeAccuracy

__all__ = ["Agreement", "float_reference", "output_agreement", "per_node_accuracy", "table_rows"]


class Agreement:
    """Streaming cosine / SQNR between a reference and a candidate tensor.

    Keeps sums of ``r^2``, ``c^2`` and ``(r - c)^2``; the cosine comes from the
    identity ``1 - cos = (|r - c|^2 - (|r| - |c|)^2) / (2 |r| |c|)``, which stays
    accurate near 1 with float32 sums.
    """

    __slots__ = ("cand2", "err2", "ref2")

    def __init__(self) -> None:
        self.ref2 = self.cand2 = self.err2 = 0.0

    def update(self, ref: np.ndarray, cand: np.ndarray) -> None:
        r = np.asarray(ref, np.float32).ravel()
        c = np.asarray(cand, np.float32).ravel()
        d = r - c
        self.ref2 += float(np.dot(r, r))
        self.cand2 += float(np.dot(c, c))
        self.err2 += float(np.dot(d, d))

    @property
    def cosine(self) -> float:
        if self.err2 == 0.0:
            return 1.0
        nr, nc = math.sqrt(self.ref2), math.sqrt(self.cand2)
        if nr == 0.0 or nc == 0.0:
            return 0.0
        return float(np.clip(1.0 - (self.err2 - (nr - nc) ** 2) / (2.0 * nr * nc), -1.0, 1.0))

    @property
    def sqnr_db(self) -> float:
        if self.err2 == 0.0:
            return math.inf
        if self.ref2 == 0.0:
            return -math.inf
        return 10.0 * math.log10(self.ref2 / self.err2)


def output_agreement(
    float_outputs: Sequence[Mapping[str, np.ndarray]], qdq: onnx.ModelProto, samples: Sequence[Mapping[str, np.ndarray]]
) -> tuple[float, float]:
    """(min cosine over outputs, min SQNR dB over outputs) of the QDQ model vs float."""
    session = eir.oracle_session(qdq)
    names = [o.name for o in session.get_outputs()]
    stats = {n: Agreement() for n in names}
    for ref, sample in zip(float_outputs, samples, strict=True):
        for n, value in zip(names, session.run(names, dict(sample)), strict=True):
            stats[n].update(ref[n], value)
    return min(s.cosine for s in stats.values()), min(s.sqnr_db for s in stats.values())


def per_node_accuracy(
    proto: onnx.ModelProto,
    params: QuantParams,
    samples: Sequence[Mapping[str, np.ndarray]],
    *,
    qdq: tuple[onnx.ModelProto, Mapping[str, str]] | None = None,
    float_outputs: Sequence[Mapping[str, np.ndarray]] | None = None,
    per_sample: list[float] | None = None,
    **qdq_args: Any,
) -> tuple[list[NodeAccuracy], float, float]:
    """Float vs QDQ at every requantized tensor and at the outputs, over ``samples``; with
    no samples, the rows of the table with NaN figures (nothing is run).

    ``qdq`` is ``build_qdq``'s result when the caller has it (else it is built). The
    tensors compared become outputs of it and of ``proto`` only while the two sessions are
    built: neither model is copied, and one run per sample and model gives the table and
    the output figures. ``float_outputs`` (the plain float model's outputs per sample,
    :func:`float_reference`) are what the outputs are compared to when given: the float
    session of the table, with every tensor an output, is optimized less. ``per_sample``
    receives each sample's own min output SQNR (the figures are over all samples together)."""
    model, dq = qdq if qdq is not None else build_qdq(proto, params, **qdq_args)
    if not samples:
        return table_rows(params, dq), math.nan, math.nan
    with _extra_outputs(proto, list(dq)):
        f_session = eir.session(proto)
    with _extra_outputs(model, list(dq.values())):
        q_session = eir.oracle_session(model)
    outputs = [o.name for o in proto.graph.output]
    tensors = list(dq)
    f_names = tensors + [o for o in outputs if o not in dq]
    q_names = [dq[t] for t in tensors] + [o for o in outputs if o not in dq]
    stats = {t: Agreement() for t in f_names}
    out_stats = {o: Agreement() for o in outputs} if float_outputs is not None else stats
    for k, sample in enumerate(samples):
        f_vals = f_session.run(f_names, dict(sample))
        q_vals = q_session.run(q_names, dict(sample))
        for t, a, b in zip(f_names, f_vals, q_vals, strict=True):
            stats[t].update(a, b)
        own = {o: Agreement() for o in outputs}
        for o, a, b in zip(f_names, f_vals, q_vals, strict=True):
            if o in own:
                ref = float_outputs[k][o] if float_outputs is not None else a
                own[o].update(ref, b)
                if float_outputs is not None:
                    out_stats[o].update(ref, b)
        if per_sample is not None:
            per_sample.append(min(s.sqnr_db for s in own.values()))
    producer = _producers(params)
    rows = []
    for t in tensors:
        node, op, d = producer(t)
        rows.append(NodeAccuracy(node, op, t, d, stats[t].cosine, stats[t].sqnr_db))
    out_cos = min(out_stats[o].cosine for o in outputs)
    out_sqnr = min(out_stats[o].sqnr_db for o in outputs)
    return rows, out_cos, out_sqnr


def table_rows(params: QuantParams, dq: Mapping[str, str]) -> list[NodeAccuracy]:
    """The rows of the per-node table, figures NaN (nothing measured)."""
    producer = _producers(params)
    return [NodeAccuracy(*producer(t), t, math.nan, math.nan) for t in dq]


@contextlib.contextmanager
def _extra_outputs(model: onnx.ModelProto, names: Sequence[str]) -> Iterator[None]:
    """``names`` as outputs of ``model`` (those it does not have yet) inside the ``with``."""
    graph = model.graph
    count = len(graph.output)
    existing = {o.name for o in graph.output}
    try:
        for name in names:
            if name not in existing:
                graph.output.append(helper.make_empty_tensor_value_info(name))
                existing.add(name)
        yield
    finally:
        del graph.output[count:]


def _producers(params: QuantParams) -> Callable[[str], tuple[str, str, str]]:
    """tensor -> (node, op, dtype) of the node that requantizes it (a graph input: its Quantize)."""
    made = {o: (name, nq.op, nq.dtype) for name, nq in params.nodes.items() for o in nq.outputs}
    return lambda t: made.get(t, (f"input {t}", "Quantize", params.tensors[t]["dtype"]))


def float_reference(proto: onnx.ModelProto, samples: Sequence[Mapping[str, np.ndarray]]) -> list[dict[str, np.ndarray]]:
    """The float model's outputs on each of ``samples`` (the reference agreement is measured to)."""
    session = eir.session(proto)
    names = [o.name for o in session.get_outputs()]
    return [dict(zip(names, session.run(names, dict(s)), strict=True)) for s in samples]
