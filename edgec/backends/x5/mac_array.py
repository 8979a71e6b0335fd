"""How a MAC op maps onto the BPU's MAC array: the fraction of its lanes the op keeps busy.

The array multiplies ``lanes`` reduction values by a ``lanes x lanes`` weight tile per
output pixel and cycle (16 int8 lanes: the 16-byte channel granule of the BPU's tensor
layout, docs/x5-cost-model.md). A dense conv reduces over input channels x kernel taps and
fills the output lanes with its output channels; what a channel count leaves of the last
tile is idle.

A conv with ``groups`` runs as that many independent convolutions on the same array, each
mapped the better of two ways:

- **one group per tile**: reduction over its input channels x taps, its output channels on
  the output lanes (a group of 64 -> 64 channels fills the array like a dense conv);
- **groups packed on the tile's block diagonal**: ``lanes // max(cin_g, cout_g)`` groups
  share one tile, taps accumulated over cycles; a group only reads its own channels, so
  the useful part of the tile is its diagonal blocks. A depthwise conv (one channel per
  group) fills 1/lanes of the array this way, a 4-channel group (ResNeXt-50 32x4d) 1/4.

Grouped and depthwise convs therefore cost what a dense conv at the same lane fill costs
(same efficiency, same rule): only the fill differs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import onnx_ir as ir

from edgec.analysis import static_shape
from edgec.backends.x5.opclass import CONV_OPS, conv_groups


@dataclass(frozen=True)
class MacShape:
    """What the array sees of a MAC op: per group, the reduction length (input channels x
    taps) and the output channels, and the groups; taps only for convs (1 otherwise)."""

    reduction: int
    outputs: int
    groups: int = 1
    taps: int = 1

    @property
    def input_channels(self) -> int:
        return self.reduction // self.taps if self.taps else self.reduction


def lane_fill(channels: int, lanes: int) -> float:
    """The fraction of ``ceil(channels / lanes)`` tiles of ``lanes`` that ``channels`` use."""
    if channels <= 0:
        return 1.0
    return channels / (math.ceil(channels / lanes) * lanes)


def mac_shape(node: ir.Node) -> MacShape | None:
    """The op's per-group reduction and output channels (None when its shapes are unknown)."""
    op = node.op_type
    if op in CONV_OPS:
        w = static_shape(node.inputs[3 if op == "QLinearConv" else 1])
        if w is None or len(w) < 2:
            return None
        groups = conv_groups(node)
        taps = math.prod(w[2:])
        if op == "ConvTranspose":  # weight [C_in, C_out / groups, k...]
            return MacShape(w[0] // groups * taps, w[1], groups, taps)
        return MacShape(w[1] * taps, w[0] // groups, groups, taps)  # weight [C_out, C_in / groups, k...]
    a = static_shape(node.inputs[0])
    out = static_shape(node.outputs[0])
    if a is None or out is None or not a or not out:
        return None
    if op == "Gemm":
        t = node.attributes.get("transA")
        k = a[0] if t is not None and t.as_int() else a[-1]
        return MacShape(k, out[-1])
    return MacShape(a[-1], out[-1])


def array_fill(shape: MacShape | None, lanes: int) -> float:
    """The fraction of the MAC array's lanes the op keeps busy (1.0 when unknown)."""
    if shape is None:
        return 1.0
    per_tile = lane_fill(shape.reduction, lanes) * lane_fill(shape.outputs, lanes)
    if shape.groups == 1:
        return per_tile
    widest = max(shape.input_channels, shape.outputs)
    packed = min(shape.groups, lanes // widest) if widest <= lanes else 0
    diagonal = packed * shape.input_channels * shape.outputs / lanes**2
    return max(per_tile, diagonal)


def node_fill(node: ir.Node, lanes: int) -> float:
    """:func:`array_fill` of a MAC node."""
    return array_fill(mac_shape(node), lanes)
