"""The host's input conversion: nodes that only turn a graph input into the float tensor
the accelerator reads.

The host converts every input an accelerator segment reads (a float input is quantized
into the BPU's layout: an I/O conversion, paid on every inference whatever the
placement). An integer input (a diffusion model's int64 timestep) that the graph casts
to float, possibly after data-free reshapes, is the same conversion with one more step:
the Cast and the reshapes run on the host as part of converting that input, and the
float tensor they make enters the accelerator as the input would. They are not CPU ops
of the model, and the tensor they hand over is an I/O conversion, not a transfer.

The rule: a node the accelerator refuses (placed on the CPU) is part of an input's
conversion when it is a Cast from an integer or boolean type to a float type, or a
data-free reshape (Reshape, Squeeze, Unsqueeze, Flatten, Identity) on the way from the
input to such a Cast, reading nothing else than that input's chain and constants; and
every tensor leaving the conversion is a Cast's float output read by the accelerator
only (what the host quantizes for it).
"""

from __future__ import annotations

from collections.abc import Mapping

import onnx_ir as ir

from edgec.placement.graph import GraphView
from edgec.placement.result import Unit

__all__ = ["RESHAPE_OPS", "input_conversions"]

#: Ops that move no data: a reshape of its input's elements in their order.
RESHAPE_OPS = frozenset({"Reshape", "Squeeze", "Unsqueeze", "Flatten", "Identity"})


def _is_integer(dtype: ir.DataType | None) -> bool:
    return dtype is not None and (dtype.is_integer() or dtype == ir.DataType.BOOL)


def _is_cast_to_float(node: ir.Node) -> bool:
    """A Cast from an integer (or bool) tensor to a float one."""
    if node.op_type != "Cast" or node.domain not in ("", "ai.onnx") or not node.inputs or node.inputs[0] is None:
        return False
    out = node.outputs[0].dtype
    return _is_integer(node.inputs[0].dtype) and out is not None and out.is_floating_point()


def _is_reshape(node: ir.Node) -> bool:
    return node.op_type in RESHAPE_OPS and node.domain in ("", "ai.onnx") and len(node.outputs) == 1


def input_conversions(view: GraphView, graph: ir.Graph, placement: Mapping[str, Unit]) -> dict[str, str]:
    """The CPU-placed nodes that are part of the host's conversion of a graph input: node
    name -> the graph input it converts (see the module's rule)."""
    raw: dict[int, str] = {id(v): v.name for v in graph.inputs if not v.is_initializer()}
    members: dict[str, str] = {}
    chain: list[ir.Node] = []
    for node in sorted(view.nodes, key=lambda n: view.order[id(n)]):
        reads = view.reads.get(id(node), [])
        if placement.get(node.name) != "cpu" or len(reads) != 1 or id(reads[0]) not in raw:
            continue
        if _is_reshape(node):
            raw[id(node.outputs[0])] = raw[id(reads[0])]
        elif _is_cast_to_float(node):
            readers = view.consumers.get(id(node.outputs[0]), ())
            if (
                readers
                and all(placement.get(r.name) == "bpu" for r in readers)
                and node.outputs[0] not in graph.outputs
            ):
                members[node.name] = raw[id(reads[0])]
            continue
        else:
            continue
        chain.append(node)
    # The reshapes on the way to a member Cast (latest first: a reshape's readers are
    # decided before it); one whose tensor goes anywhere else converts nothing.
    outputs = {id(v) for v in graph.outputs}
    for node in reversed(chain):
        key = id(node.outputs[0])
        readers = view.consumers.get(key, ())
        if readers and key not in outputs and all(r.name in members for r in readers):
            members[node.name] = raw[key]
    return members
