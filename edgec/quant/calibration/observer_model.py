"""The observer model: the float model with each observed tensor's range as outputs.

Per tensor, ``ReduceMax`` and ``ReduceMin`` of its flattened view (a Reshape to ``[-1]``,
which onnxruntime runs as an alias: no copy) give two ``[1]`` values; Concat trees of at
most :data:`FAN_IN` inputs gather them into one vector of maxima and one of minima per
element type. So a run hands back a handful of outputs, whatever the number of tensors,
and the session's cost grows with the nodes only (thousands of graph outputs make
onnxruntime's session setup and every run's output conversion grow with them). A
tensor's element count comes from its static shape; only a tensor without one gets a
``Size`` output. With histograms the tensors themselves are the outputs.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, helper

__all__ = ["FAN_IN", "ObserverOutputs", "observer_model"]

#: Inputs per Concat of the trees that gather the per-tensor values.
FAN_IN = 64
_PREFIX = "__edgec_obs"


@dataclass
class ObserverOutputs:
    """The observer model's output names and how to read a run's results back per tensor."""

    names: list[str] = field(default_factory=list)
    tensors: list[str] = field(default_factory=list)
    # (max output, min output, positions of the tensors in them) per element type
    groups: list[tuple[int, int, list[int]]] = field(default_factory=list)
    sizes: dict[int, int] = field(default_factory=dict)  # tensor index -> static element count
    size_outputs: dict[int, int] = field(default_factory=dict)  # tensor index -> output index of its Size
    raw: bool = False  # histograms: output i is tensor i itself

    def ranges(self, results: Sequence[np.ndarray]) -> Iterator[tuple[str, float, float, int]]:
        """``(tensor, max, min, elements)`` per observed tensor of one run's ``results``."""
        highs: dict[int, float] = {}
        lows: dict[int, float] = {}
        for high_at, low_at, members in self.groups:
            for value, at in ((results[high_at], highs), (results[low_at], lows)):
                at.update(zip(members, np.asarray(value, np.float64).reshape(-1).tolist(), strict=True))
        for i, name in enumerate(self.tensors):
            size = self.sizes[i] if i in self.sizes else int(results[self.size_outputs[i]])
            yield name, highs[i], lows[i], size


def _static_size(info: onnx.ValueInfoProto | None) -> int | None:
    if info is None or not info.type.HasField("tensor_type") or not info.type.tensor_type.HasField("shape"):
        return None
    dims = info.type.tensor_type.shape.dim
    if not all(d.HasField("dim_value") and d.dim_value >= 0 for d in dims):
        return None
    return math.prod(d.dim_value for d in dims)


@contextlib.contextmanager
def observer_model(
    proto: onnx.ModelProto, tensors: Sequence[str], histograms: bool, types: Mapping[str, int] | None = None
) -> Iterator[tuple[onnx.ModelProto, ObserverOutputs]]:
    """``proto`` with the observers of ``tensors`` added for the duration of the ``with``.

    The nodes and outputs are removed after it, so the weights are never copied:
    ``edgec.ir.session`` hands the large ones to onnxruntime from memory. ``types`` (name
    -> ONNX element type) groups the values by type; a tensor of unknown type is read
    through outputs of its own.
    """
    graph = proto.graph
    node_count, output_count = len(graph.node), len(graph.output)
    outputs = ObserverOutputs(tensors=list(tensors), raw=histograms)
    try:
        if histograms:
            existing = {o.name for o in graph.output}
            for name in tensors:
                if name not in existing:
                    graph.output.append(helper.make_empty_tensor_value_info(name))
                    existing.add(name)
                outputs.names.append(name)
            yield proto, outputs
            return
        infos = {v.name: v for v in [*graph.input, *graph.value_info, *graph.output]}
        types = dict(types or {})
        for name, info in infos.items():
            if info.type.HasField("tensor_type") and info.type.tensor_type.elem_type:
                types.setdefault(name, info.type.tensor_type.elem_type)
        flat = f"{_PREFIX}_flat_shape"
        graph.node.append(
            helper.make_node(
                "Constant", [], [flat], name=flat, value=helper.make_tensor(flat, TensorProto.INT64, [1], [-1])
            )
        )
        by_type: dict[int, list[int]] = {}
        for i, name in enumerate(tensors):
            size = _static_size(infos.get(name))
            if size is not None:
                outputs.sizes[i] = size
            else:
                out = f"{_PREFIX}_size_{i}"
                graph.node.append(helper.make_node("Size", [name], [out], name=out))
                outputs.size_outputs[i] = _add_output(graph, outputs, out)
            by_type.setdefault(types.get(name, 0), []).append(i)
        for elem_type, members in by_type.items():
            highs, lows = [], []
            for i in members:
                view = f"{_PREFIX}_view_{i}"
                graph.node.append(helper.make_node("Reshape", [tensors[i], flat], [view], name=view))
                for op, into in (("ReduceMax", highs), ("ReduceMin", lows)):
                    out = f"{_PREFIX}_{op.lower()}_{i}"
                    graph.node.append(helper.make_node(op, [view], [out], name=out, keepdims=1))
                    into.append(out)
            if not elem_type:  # unknown type: no Concat across tensors that may differ
                for i, high, low in zip(members, highs, lows, strict=True):
                    outputs.groups.append((_add_output(graph, outputs, high), _add_output(graph, outputs, low), [i]))
                continue
            high = _concat_tree(graph, highs, f"{_PREFIX}_max_t{elem_type}")
            low = _concat_tree(graph, lows, f"{_PREFIX}_min_t{elem_type}")
            outputs.groups.append((_add_output(graph, outputs, high), _add_output(graph, outputs, low), members))
        yield proto, outputs
    finally:
        del graph.node[node_count:]
        del graph.output[output_count:]


def _add_output(graph: onnx.GraphProto, outputs: ObserverOutputs, name: str) -> int:
    graph.output.append(helper.make_empty_tensor_value_info(name))
    outputs.names.append(name)
    return len(outputs.names) - 1


def _concat_tree(graph: onnx.GraphProto, names: list[str], tag: str) -> str:
    """One value concatenating ``names`` (``[1]`` each) in order, by Concats of at most FAN_IN inputs."""
    level = 0
    while len(names) > 1:
        joined = []
        for j in range(0, len(names), FAN_IN):
            out = f"{tag}_{level}_{j // FAN_IN}"
            graph.node.append(helper.make_node("Concat", names[j : j + FAN_IN], [out], name=out, axis=0))
            joined.append(out)
        names, level = joined, level + 1
    return names[0]


def proto_of(source: Any) -> onnx.ModelProto:
    """``source`` as a ModelProto (an IR model is serialized)."""
    from edgec import ir as eir

    return source if isinstance(source, onnx.ModelProto) else eir.model_to_proto(source)
