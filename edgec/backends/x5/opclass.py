"""The cost classes of ONNX ops on the X5: which rate of the cost model an op is charged at.

MAC ops (``conv``: a dense Conv, or a Gemm / MatMul with a weight, which the BPU runs as a
1x1 conv; ``grouped`` and ``depthwise`` convs; ``matmul``: activation x activation) are
costed on the MAC array (:mod:`edgec.backends.x5.mac_array`); the other classes on the
vector unit at their own elements per cycle; views and constants are free.
"""

from __future__ import annotations

import onnx_ir as ir

from edgec import ir as eir
from edgec.analysis import static_shape

FREE_OPS = frozenset(
    {
        "Reshape",
        "Flatten",
        "Squeeze",
        "Unsqueeze",
        "Identity",
        "Constant",
        "Shape",
        "Dropout",
        "Size",
        "ConstantOfShape",
        "Cast",
        "CastLike",
    }
)
ACTIVATION_OPS = frozenset(
    {
        "Relu",
        "LeakyRelu",
        "PRelu",
        "Clip",
        "Sigmoid",
        "HardSigmoid",
        "HardSwish",
        "Tanh",
        "Elu",
        "Selu",
        "Gelu",
        "Softplus",
        "Mish",
        "Swish",
    }
)
ELEMENTWISE_OPS = ACTIVATION_OPS | frozenset(
    {
        "Add",
        "Sub",
        "Mul",
        "Div",
        "Pow",
        "Sqrt",
        "Reciprocal",
        "Exp",
        "Log",
        "Abs",
        "Neg",
        "Max",
        "Min",
        "Sum",
        "Mean",
        "Erf",
        "Where",
        "Equal",
        "Less",
        "Greater",
        "Not",
        "And",
        "Or",
        "Sin",
        "Cos",
        "Floor",
        "Ceil",
        "Round",
        "Sign",
        "BatchNormalization",
        "InstanceNormalization",
    }
)
NORMALIZE_OPS = frozenset(
    {
        "Softmax",
        "LogSoftmax",
        "LayerNormalization",
        "GroupNormalization",
        "ReduceMean",
        "ReduceSum",
        "ReduceMax",
        "ReduceMin",
        "ReduceL2",
        "ReduceProd",
        "ArgMax",
        "ArgMin",
        "TopK",
        "LpNormalization",
        "SimplifiedLayerNormalization",
    }
)
POOL_OPS = frozenset({"MaxPool", "AveragePool", "GlobalAveragePool", "GlobalMaxPool", "LpPool"})
DATA_OPS = frozenset(
    {
        "Concat",
        "Split",
        "Slice",
        "Transpose",
        "Gather",
        "GatherElements",
        "GatherND",
        "Resize",
        "Upsample",
        "Pad",
        "Tile",
        "Expand",
        "DepthToSpace",
        "SpaceToDepth",
        "ScatterND",
        "ScatterElements",
        "Range",
        "NonZero",
        "Trilu",
    }
)
# On the BPU a Concat is its producers writing into slices of one buffer and a Split its
# consumers reading slices of it: no data moves, only the op's fixed overhead remains.
ALIAS_OPS = frozenset({"Concat", "Split"})
MAC_CLASSES = ("conv", "grouped", "depthwise", "matmul")
CONV_OPS = frozenset({"Conv", "ConvTranspose", "ConvInteger", "QLinearConv"})


def conv_groups(node: ir.Node) -> int:
    group = node.attributes.get("group")
    return group.as_int() if group is not None else 1


def input_channels_per_group(node: ir.Node) -> int | None:
    """Input channels each group of a conv reads (None when the weight's shape is unknown)."""
    w = static_shape(node.inputs[3 if node.op_type == "QLinearConv" else 1])
    if w is None or len(w) < 2:
        return None
    return w[0] // conv_groups(node) if node.op_type == "ConvTranspose" else w[1]


def op_class(node: ir.Node) -> str:
    """The cost class of a node: conv, grouped (1 < groups, several input channels per group),
    depthwise (one input channel per group), matmul, elementwise, normalize, pool, data,
    alias (Concat/Split), free (views, constants), or other."""
    op = node.op_type
    if op in CONV_OPS:
        if conv_groups(node) == 1:
            return "conv"
        return "depthwise" if input_channels_per_group(node) == 1 else "grouped"
    if op in ("Gemm", "MatMul", "MatMulInteger", "QLinearMatMul", "Einsum", "LSTM", "GRU", "RNN"):
        weights = [v for v in node.inputs[:2] if v is not None]
        if op in ("MatMul", "Einsum") and not any(eir.is_constant(v) for v in weights):
            return "matmul"  # activation x activation (attention): no resident weights
        return "conv"  # a Gemm / MatMul with a weight is a 1x1 conv on the BPU
    if op in FREE_OPS:
        return "free"
    if op in ALIAS_OPS:
        return "alias"
    if op in ELEMENTWISE_OPS:
        return "elementwise"
    if op in NORMALIZE_OPS:
        return "normalize"
    if op in POOL_OPS:
        return "pool"
    if op in DATA_OPS:
        return "data"
    return "other"
