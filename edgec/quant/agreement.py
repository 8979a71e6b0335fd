"""Agreement of a quantized model with the float one: streaming cosine / SQNR, per output
and per requantized tensor."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import onnx
from onnx import helper

from edgec import ir as eir
from edgec.quant.params import QuantParams
from edgec.quant.qdq import build_qdq
from edgec.quant.result import NodeAccuracy

__all__ = ["Agreement", "float_reference", "output_agreement", "per_node_accuracy"]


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
    float_outputs: Sequence[Mapping[str, np.ndarray]],
    qdq: onnx.ModelProto,
    samples: Sequence[Mapping[str, np.ndarray]],
    per_sample: list[float] | None = None,
) -> tuple[float, float]:
    """(min cosine over outputs, min SQNR dB over outputs) of the QDQ model vs float, over all
    ``samples`` together; ``per_sample`` receives each sample's own min SQNR over outputs."""
    session = eir.oracle_session(qdq)
    names = [o.name for o in session.get_outputs()]
    stats = {n: Agreement() for n in names}
    for ref, sample in zip(float_outputs, samples, strict=True):
        own = {n: Agreement() for n in names}
        for n, value in zip(names, session.run(names, dict(sample)), strict=True):
            stats[n].update(ref[n], value)
            own[n].update(ref[n], value)
        if per_sample is not None:
            per_sample.append(min(a.sqnr_db for a in own.values()))
    return min(s.cosine for s in stats.values()), min(s.sqnr_db for s in stats.values())


def per_node_accuracy(
    proto: onnx.ModelProto, params: QuantParams, samples: Sequence[Mapping[str, np.ndarray]], **qdq_args: Any
) -> tuple[list[NodeAccuracy], float, float]:
    """Float vs QDQ at every requantized tensor and at the outputs, over ``samples``; with
    no samples, the rows of the table with NaN figures (nothing is run)."""
    qdq, dq = build_qdq(proto, params, extra_outputs=True, **qdq_args)
    if not samples:
        producer = _producers(params)
        return [NodeAccuracy(*producer(t), t, math.nan, math.nan) for t in dq], math.nan, math.nan
    float_model = onnx.ModelProto()
    float_model.CopyFrom(proto)
    existing = {o.name for o in float_model.graph.output}
    for t in dq:
        if t not in existing:
            float_model.graph.output.append(helper.make_empty_tensor_value_info(t))
    f_session = eir.session(float_model)
    del float_model
    q_session = eir.oracle_session(qdq)
    outputs = [o.name for o in proto.graph.output]
    tensors = list(dq)
    f_names = tensors + [o for o in outputs if o not in dq]
    q_names = [dq[t] for t in tensors] + [o for o in outputs if o not in dq]
    stats = {t: Agreement() for t in f_names}
    for sample in samples:
        f_vals = f_session.run(f_names, dict(sample))
        q_vals = q_session.run(q_names, dict(sample))
        for t, a, b in zip(f_names, f_vals, q_vals, strict=True):
            stats[t].update(a, b)
    producer = _producers(params)
    rows = []
    for t in tensors:
        node, op, d = producer(t)
        rows.append(NodeAccuracy(node, op, t, d, stats[t].cosine, stats[t].sqnr_db))
    out_cos = min(stats[o].cosine for o in outputs)
    out_sqnr = min(stats[o].sqnr_db for o in outputs)
    return rows, out_cos, out_sqnr


def _producers(params: QuantParams) -> Callable[[str], tuple[str, str, str]]:
    """tensor -> (node, op, dtype) of the node that requantizes it (a graph input: its Quantize)."""
    made = {o: (name, nq.op, nq.dtype) for name, nq in params.nodes.items() for o in nq.outputs}
    return lambda t: made.get(t, (f"input {t}", "Quantize", params.tensors[t]["dtype"]))


def float_reference(proto: onnx.ModelProto, samples: Sequence[Mapping[str, np.ndarray]]) -> list[dict[str, np.ndarray]]:
    """The float model's outputs on each of ``samples`` (the reference agreement is measured to)."""
    session = eir.session(proto)
    names = [o.name for o in session.get_outputs()]
    return [dict(zip(names, session.run(names, dict(s)), strict=True)) for s in samples]
