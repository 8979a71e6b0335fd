"""isu: Input Shape Unification — rewrite the graph so every tensor is 4D (NCHW).

The X5 BPU runs only ops whose inputs and outputs are 4D; a 3D LayerNorm or a 2D Gemm
falls to the CPU and every CPU/BPU boundary costs a transfer. ISU (the paper's "Model
Compression" step) gives each value a 4D *layout*: its static shape reshaped to four
axes without moving data (size-1 axes inserted, or adjacent axes merged for rank > 4),
e.g. a joint vector 1xD is 1x1x1xD, tokens [1, T, C] are [1, 1, T, C] and a Conv1d
activation [N, C, L] is [N, C, 1, L]. Every op is then rewritten to act on the layouts
(axes, perms, Reshape targets, Gemm as a 4D MatMul, Conv1d as Conv2d, ...). Because a
layout is only a reshape of the original tensor, converting between layouts is a
Reshape, which the backend folds away: graph inputs get one right after them and
graph outputs one right before them, so the model keeps its interface. An op with no
4D form is left as it was, fed its original shapes, with a diagnostic saying why.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
import onnx_ir as ir

from edgec.pipeline import Diagnostic, Pass, PassContext, PassResult

__all__ = ["ISU", "ISUOptions", "Layout", "count_non4d", "default_layout", "layout_for_dims"]

RANK = 4
Dims = tuple[int, ...]

# Ops that only relabel a tensor's shape or compute shapes: not compute ops, so the
# tensors only they touch are not counted as non-4D (the backend folds them away).
LAYOUT_OPS = frozenset(
    {"Reshape", "Flatten", "Squeeze", "Unsqueeze", "Identity", "Shape", "Size", "Constant", "ConstantOfShape"}
)
# Ops whose result is not a function of the inputs alone: never constant-folded.
_NONDETERMINISTIC = frozenset({"RandomNormal", "RandomUniform", "RandomNormalLike", "RandomUniformLike", "Multinomial", "Bernoulli"})


# --------------------------------------------------------------------------- layouts


@dataclass(frozen=True)
class Layout:
    """A tensor of static ``shape`` held as a 4D tensor without moving data.

    ``groups[i]`` is the 4D axis that original axis ``i`` goes to; it never decreases,
    so the 4D tensor (``dims``: the product of each group's sizes, 1 for an empty
    group) is a plain row-major reshape of the original.
    """

    shape: Dims
    groups: Dims

    @property
    def dims(self) -> Dims:
        dims = [1] * RANK
        for size, group in zip(self.shape, self.groups, strict=True):
            dims[group] *= size
        return tuple(dims)

    def axis(self, axis: int) -> int | None:
        """The 4D axis holding original ``axis`` alone (its group mates are size 1), or None."""
        group = self.groups[axis]
        for other, (size, g) in enumerate(zip(self.shape, self.groups, strict=True)):
            if other != axis and g == group and size != 1:
                return None
        return group

    @property
    def merged(self) -> bool:
        """True when some 4D axis holds two original axes of size > 1."""
        seen = [g for size, g in zip(self.shape, self.groups, strict=True) if size != 1]
        return len(seen) != len(set(seen))

    def drop(self, axes: Iterable[int]) -> Layout:
        """The layout left when ``axes`` (made size 1 in 4D) are removed from the shape."""
        gone = set(axes)
        keep = [i for i in range(len(self.shape)) if i not in gone]
        return Layout(tuple(self.shape[i] for i in keep), tuple(self.groups[i] for i in keep))


def default_layout(shape: Sequence[int]) -> Layout:
    """The layout ISU gives a value of ``shape`` when nothing asks for another.

    Rank <= 4: leading 1s (the paper's 1xD -> 1x1x1xD; NumPy broadcasting pads the same
    way, so elementwise ops keep their meaning). Rank > 4: size-1 axes are dropped, then
    the outermost axes merge until four remain.
    """
    shape = tuple(int(d) for d in shape)
    rank = len(shape)
    if rank <= RANK:
        return Layout(shape, tuple(range(RANK - rank, RANK)))
    big = [i for i, d in enumerate(shape) if d != 1]
    extra = max(0, len(big) - RANK)
    first = RANK - min(len(big), RANK)
    group_of = {axis: first + max(0, k - extra) for k, axis in enumerate(big)}
    groups = [0] * rank
    current = RANK - 1
    for axis in reversed(range(rank)):  # a size-1 axis joins the next larger axis's group
        current = group_of.get(axis, current)
        groups[axis] = current
    return Layout(shape, tuple(groups))


def layout_for_dims(shape: Sequence[int], dims: Sequence[int]) -> Layout | None:
    """The layout of ``shape`` whose 4D dims are ``dims``, if one exists (no axis split)."""
    shape, dims = tuple(int(d) for d in shape), tuple(int(d) for d in dims)
    if len(dims) != RANK or math.prod(shape) != math.prod(dims):
        return None
    remaining, group, groups = list(dims), 0, []
    for size in shape:
        if size != 1:
            while group < RANK and remaining[group] == 1:
                group += 1
            if group == RANK or remaining[group] % size:
                return None
            remaining[group] //= size
        groups.append(min(group, RANK - 1))
    if any(r != 1 for r in remaining):
        return None
    # size-1 axes may sit in any group between their neighbours': put them where the
    # default layout would, so later ops see the familiar axes
    preferred = default_layout(shape).groups
    low = 0
    for axis, size in enumerate(shape):
        if size == 1:
            high = next((groups[b] for b in range(axis + 1, len(shape)) if shape[b] != 1), RANK - 1)
            groups[axis] = min(max(preferred[axis], low), high)
        low = groups[axis]
    return Layout(shape, tuple(groups))


def _static_shape(value: ir.Value | None) -> Dims | None:
    if value is None or value.shape is None:
        return None
    dims = value.shape.dims
    if not all(isinstance(d, int) and d >= 0 for d in dims):
        return None
    return tuple(int(d) for d in dims)


def _is_tensor(value: ir.Value) -> bool:
    return value.type is None or isinstance(value.type, ir.TensorType)


# --------------------------------------------------------------------------- counting


def _constant_values(graph: ir.Graph) -> set[ir.Value]:
    """Values known before the model runs: initializers, Constant outputs and what is
    computed from them alone (the backend folds those)."""
    constant = set(graph.initializers.values())
    for node in graph:
        if node.op_type in _NONDETERMINISTIC or any(
            a.type in (ir.AttributeType.GRAPH, ir.AttributeType.GRAPHS) for a in node.attributes.values()
        ):
            continue
        if node.op_type == "Constant" or all(v is None or v in constant for v in node.inputs):
            constant.update(node.outputs)
    return constant


def count_non4d(model: ir.Model) -> list[tuple[str, Dims | None, str | None]]:
    """Non-4D tensors that compute ops read or write: ``(value, shape, producer node)``.

    Constants (initializers and what folds from them) are not counted, nor tensors that
    only shape-only ops (Reshape, Squeeze, Flatten, ...) touch: the Reshapes ISU puts at
    the graph's inputs and outputs are not BPU ops. A tensor of unknown shape counts,
    with shape None.
    """
    graph = model.graph
    constant = _constant_values(graph)
    found: dict[ir.Value, tuple[str, Dims | None, str | None]] = {}
    for node in graph:
        if node.op_type in LAYOUT_OPS and node.domain in ("", "ai.onnx"):
            continue
        for value in (*node.inputs, *node.outputs):
            if value is None or value in constant or value in found or not _is_tensor(value):
                continue
            shape = _static_shape(value)
            if value.shape is not None and len(value.shape) == RANK:
                continue
            producer = value.producer()
            found[value] = (value.name or "", shape, producer.name if producer is not None else None)
    return list(found.values())


# --------------------------------------------------------------------------- the pass


@dataclass(frozen=True)
class ISUOptions:
    """``presimplify``: when shapes are not all static, run shape inference first and, if
    that is not enough, take them from one onnxruntime run (ISU needs static shapes). ``fold_reshapes``: merge
    Reshape chains and drop Reshapes that change nothing, after the rewrite.
    ``linear``: a fully connected layer on one row (Gemm [1, K] x [K, N], a joint
    vector's projection) as a 4D MatMul [1, 1, 1, K] x [1, 1, K, N] (``matmul``) or as
    a 1x1 Conv on [1, K, 1, 1] (``conv``, the form the X5 BPU maps Gemm to).
    ``decompose_norms``: InstanceNormalization (what torch exports GroupNorm as) becomes
    4D ReduceMean / Sub / Mul / Sqrt / Div arithmetic, which the BPU runs."""

    presimplify: bool = True
    fold_reshapes: bool = True
    linear: Literal["matmul", "conv"] = "matmul"
    decompose_norms: bool = True


class ISU(Pass):
    """Rewrite every op to act on 4D (NCHW) tensors, reshaping at the graph boundary.

    Stats: ``non4d_before`` / ``non4d_after`` (non-4D tensors touched by compute ops,
    see :func:`count_non4d`), ``non4d_remaining`` (``[{value, shape, node, reason}]``),
    ``rewritten`` and ``kept`` (node counts per op type). The same dict goes into
    ``ctx.analyses["isu"]`` for the backend's report.
    """

    name: ClassVar[str] = "isu"
    kind: ClassVar[str] = "transform"
    Options: ClassVar[type] = ISUOptions

    def run(self, model: ir.Model, ctx: PassContext) -> PassResult:
        options: ISUOptions = ctx.options_for(self)
        diagnostics: list[Diagnostic] = []
        if options.presimplify and _missing_shapes(model.graph):
            from edgec import ir as eir

            model = eir.infer_shapes(model)
            if _missing_shapes(model.graph):
                try:
                    _shapes_from_onnxruntime(model)
                except Exception as exc:  # noqa: BLE001 - then the ops without shapes stay as they are
                    message = f"shapes are not all static and onnxruntime could not run the model to find them: {exc}"
                    diagnostics.append(Diagnostic("warning", message, self.name))
        before = count_non4d(model)
        opset = model.opset_imports.get("", model.opset_imports.get("ai.onnx", 1))
        if opset < 5:  # Reshape took its shape as an attribute
            stats = _stats(before, count_non4d(model), {}, Counter(), Counter())
            diagnostics.append(Diagnostic("warning", f"opset {opset} is older than 5: ISU left the model as it was", self.name))
            ctx.analyses[self.name] = stats
            return PassResult(model, False, stats, diagnostics)
        rewriter = _Rewriter(model.graph, opset, options.linear, options.decompose_norms)
        rewriter.run()
        if options.fold_reshapes:
            _fold_reshapes(model.graph)
        _remove_unused_initializers(model.graph)
        after = count_non4d(model)
        for node_name, reason in rewriter.reasons.items():
            diagnostics.append(Diagnostic("warning", f"left as it was: {reason}", self.name, node_name))
        stats = _stats(before, after, rewriter.reasons, rewriter.rewritten, rewriter.kept, rewriter.reason_by_value)
        ctx.analyses[self.name] = stats
        return PassResult(model, bool(rewriter.rewritten) or rewriter.boundary, stats, diagnostics)


def _stats(
    before: list, after: list, reasons: dict[str, str], rewritten: Counter, kept: Counter,
    reason_by_value: dict[str, str] | None = None,
) -> dict[str, Any]:
    reason_by_value = reason_by_value or {}
    remaining = []
    for value, shape, producer in after:
        reason = reason_by_value.get(value) or reasons.get(producer or "", "")
        remaining.append({
            "value": value,
            "shape": list(shape) if shape is not None else None,
            "node": producer,
            "reason": reason or "produced outside ISU's reach (graph input or unrewritten op)",
        })
    return {
        "non4d_before": len(before),
        "non4d_after": len(after),
        "non4d_remaining": remaining,
        "rewritten": dict(sorted(rewritten.items())),
        "kept": dict(sorted(kept.items())),
    }


def _shapes_from_onnxruntime(model: ir.Model) -> None:
    """Give every computed tensor the shape it has in one onnxruntime run on random
    inputs (exact for the static-shape, batch-1 models ISU is for)."""
    import onnx

    from edgec import ir as eir

    missing = {
        v.name: v for node in model.graph for v in node.outputs
        if v.name and isinstance(v.type, ir.TensorType) and _static_shape(v) is None and not v.is_graph_output()
    }
    if not missing:
        return
    proto = ir.to_proto(model)
    for name, value in missing.items():
        proto.graph.output.append(onnx.helper.make_tensor_value_info(name, int(value.dtype), None))
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.log_severity_level = 3
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    session = ort.InferenceSession(proto.SerializeToString(), options, providers=["CPUExecutionProvider"])
    outputs = eir.run_model(session, eir.random_inputs(session))
    for name, value in missing.items():
        if name in outputs:
            value.shape = ir.Shape(np.asarray(outputs[name]).shape)


def _missing_shapes(graph: ir.Graph) -> bool:
    """True when a tensor some node computes lacks a static shape."""
    for node in graph:
        for value in node.outputs:
            if _is_tensor(value) and _static_shape(value) is None:
                return True
    return False


# --------------------------------------------------------------------------- rewriter


class _Unsupported(Exception):
    """A rewrite rule does not apply to a node; the message says why."""


ELEMENTWISE = frozenset({
    "Add", "Sub", "Mul", "Div", "Pow", "Max", "Min", "Sum", "Mean", "Mod", "PRelu", "BitShift",
    "Equal", "Less", "Greater", "LessOrEqual", "GreaterOrEqual", "And", "Or", "Xor", "Where",
    "BitwiseAnd", "BitwiseOr", "BitwiseXor",
    "Relu", "Sigmoid", "Tanh", "Exp", "Log", "Sqrt", "Abs", "Neg", "Erf", "Gelu", "Elu",
    "LeakyRelu", "Selu", "HardSigmoid", "HardSwish", "Softplus", "Softsign", "Mish", "Sin",
    "Cos", "Tan", "Asin", "Acos", "Atan", "Sinh", "Cosh", "Asinh", "Acosh", "Atanh",
    "Reciprocal", "Floor", "Ceil", "Round", "Sign", "Not", "Cast", "CastLike", "IsNaN", "IsInf",
    "Celu", "ThresholdedRelu", "Shrink", "Clip", "Dropout", "BitwiseNot",
})
# Elementwise ops whose other inputs are scalars or parameters, not broadcast data.
_FIRST_INPUT_ONLY = frozenset({"Clip", "Dropout", "CastLike"})
REDUCE = frozenset({
    "ReduceMean", "ReduceSum", "ReduceMax", "ReduceMin", "ReduceProd", "ReduceL1", "ReduceL2",
    "ReduceLogSum", "ReduceLogSumExp", "ReduceSumSquare",
})
# Ops with N, C, spatial... inputs: a 3D input [N, C, L] runs as 2D on [N, C, 1, L].
CHANNEL_FIRST = frozenset({
    "Conv", "ConvTranspose", "MaxPool", "AveragePool", "LpPool", "GlobalAveragePool",
    "GlobalMaxPool", "GlobalLpPool", "BatchNormalization", "InstanceNormalization", "LRN",
    "GroupNormalization",
})


class _Rewriter:
    """Walks the graph in order, giving each op's outputs 4D layouts.

    ``four[v]`` is the 4D value holding ``v`` and its layout, for every ``v`` whose
    producer was rewritten; rewritten nodes stay in the graph (their outputs still
    feeding the ops left as they were) until :meth:`finish` reshapes what they fed
    back to the original shapes and removes them.
    """

    def __init__(self, graph: ir.Graph, opset: int, linear: str = "matmul", decompose_norms: bool = True) -> None:
        self.graph = graph
        self.opset = opset
        self.linear = linear
        self.decompose = {"InstanceNormalization"} if decompose_norms else set()
        self.four: dict[ir.Value, tuple[ir.Value, Layout]] = {}
        self.cache: dict[tuple[ir.Value, Dims], ir.Value] = {}
        self.shape_consts: dict[Dims, ir.Value] = {}
        self.constant = _constant_values(graph)
        self.names = {v.name for v in graph.initializers.values()} | {
            v.name for n in graph for v in n.outputs
        } | {v.name for v in graph.inputs}
        self.replaced: list[ir.Node] = []
        self.created: set[ir.Node] = set()
        self.anchor: ir.Node | None = None
        self.rule_name = ""
        self.rewritten: Counter = Counter()
        self.kept: Counter = Counter()
        self.reasons: dict[str, str] = {}
        self.reason_by_value: dict[str, str] = {}
        self.boundary = False
        self.shape_outputs: set[ir.Value] = set()
        self.successor: dict[ir.Node, ir.Node] = {}
        self.rules: dict[str, Callable[[ir.Node], None]] = {op: self._elementwise for op in ELEMENTWISE}
        self.rules.update({op: self._reduce for op in REDUCE})
        self.rules.update({op: self._channel_first for op in CHANNEL_FIRST})
        self.rules.update({
            "MatMul": self._matmul, "Gemm": self._gemm,
            "Softmax": self._softmax, "LogSoftmax": self._softmax, "Hardmax": self._softmax,
            "LayerNormalization": self._layernorm, "Transpose": self._transpose,
            "Reshape": self._reshape, "Flatten": self._reshape, "Squeeze": self._reshape,
            "Unsqueeze": self._reshape, "Identity": self._identity,
            "Concat": self._concat, "Split": self._split, "Slice": self._slice,
            "Gather": self._gather, "ArgMax": self._argmax, "ArgMin": self._argmax,
            "Shape": self._shape, "Size": self._shape, "Pad": self._pad, "Expand": self._expand,
            "Tile": self._tile, "CumSum": self._cumsum,
        })
        if decompose_norms:
            self.rules["InstanceNormalization"] = self._instance_norm

    # ------------------------------------------------------------------ driver

    def run(self) -> None:
        self.graph.sort()
        self.prefer = self._preferences()
        for node in list(self.graph):
            self.anchor = node
            self.rule_name = node.op_type
            if node.outputs and all(o in self.constant for o in node.outputs):
                continue  # folds to a constant: the backend never runs it
            if node.op_type not in _NONDETERMINISTIC and node.inputs and all(
                v is None or v in self.constant for v in node.inputs
            ) and not any(a.type in (ir.AttributeType.GRAPH, ir.AttributeType.GRAPHS) for a in node.attributes.values()):
                self.constant.update(node.outputs)  # fed by a folded Shape
                continue
            if self._already_4d(node):
                continue
            rule = self.rules.get(node.op_type) if node.domain in ("", "ai.onnx") else None
            if rule is None:
                self._keep(node, f"ISU has no 4D rewrite for {node.domain + '::' if node.domain else ''}{node.op_type}")
                continue
            try:
                self._check_static(node)
                rule(node)
            except _Unsupported as why:
                self._keep(node, str(why))
                continue
            self.replaced.append(node)
            self.rewritten[node.op_type] += 1
        self.finish()

    def _already_4d(self, node: ir.Node) -> bool:
        """A node whose tensors are all 4D and held as they are stays itself (its name
        too), only reading the 4D values of rewritten producers."""
        if node.op_type in ("Reshape", "Flatten", "Squeeze", "Unsqueeze", "Identity", "Shape", "Size"):
            return False
        if node.op_type in self.decompose:
            return False
        values = [v for v in (*node.inputs, *node.outputs) if v is not None]
        if any(not _is_tensor(v) or v.shape is None or len(v.shape) != RANK for v in values if v not in self.constant):
            return False
        for v in node.outputs:
            if v in self.prefer:
                return False
        for v in node.inputs:
            if v is not None and v in self.four and self.four[v][1].groups != tuple(range(RANK)):
                return False
        for i, v in enumerate(node.inputs):
            if v is not None and v in self.four:
                node.replace_input_with(i, self.four[v][0])
        return True

    def _preferences(self) -> dict[ir.Value, Layout]:
        """Layouts the consumers of a value want, where that is not the default: a 1D
        conv's [N, C, L] input as [N, C, 1, L], and through elementwise ops and Concat
        back to the values they are computed from, so no Reshape goes between them."""
        prefer: dict[ir.Value, Layout] = {}

        def want(value: ir.Value | None, groups: Sequence[int]) -> None:
            shape = _static_shape(value)
            if value is None or shape is None or value in prefer or value in self.constant:
                return
            if len(groups) == len(shape) and Layout(shape, tuple(groups)).dims != default_layout(shape).dims:
                prefer[value] = Layout(shape, tuple(groups))

        for node in reversed(list(self.graph)):
            op = node.op_type
            if not node.inputs or node.domain not in ("", "ai.onnx"):
                continue
            x, out = node.inputs[0], node.outputs[0] if node.outputs else None
            rank = len(_static_shape(x) or ())
            if op in CHANNEL_FIRST and rank == 3:
                want(x, (0, 1, 3))
            elif op == "BatchNormalization" and rank == 2:
                want(x, (0, 1))
            elif out in prefer and op in ELEMENTWISE:
                out_layout = prefer[out]
                data = [0] if op in _FIRST_INPUT_ONLY else range(len(node.inputs))
                for i in data:
                    value = node.inputs[i]
                    shape = _static_shape(value)
                    if shape is None or len(shape) > len(out_layout.shape):
                        continue
                    groups = out_layout.groups[len(out_layout.shape) - len(shape):]
                    layout = Layout(shape, groups)
                    if all(d in (1, full) for d, full in zip(layout.dims, out_layout.dims)):
                        want(value, groups)
            elif out in prefer and op in ("Concat", "Identity"):
                for value in node.inputs:
                    if value is not None and len(_static_shape(value) or ()) == len(prefer[out].shape):
                        want(value, prefer[out].groups)
        return prefer

    def preferred(self, value: ir.Value) -> Layout:
        """The layout ``value``'s consumers want (its default one unless they say)."""
        return self.prefer.get(value) or default_layout(self.shape(value))

    def _check_static(self, node: ir.Node) -> None:
        used = [o for o in node.outputs if o.uses() or o.is_graph_output()]
        for value in (*node.inputs, *used):
            if value is not None and _is_tensor(value) and value.type is not None and _static_shape(value) is None:
                raise _Unsupported(f"the shape of '{value.name}' is not static")
            if value is not None and not _is_tensor(value):
                raise _Unsupported(f"'{value.name}' is not a tensor")

    def _keep(self, node: ir.Node, reason: str) -> None:
        """Leave ``node`` as it was; say why only if it touches a non-4D tensor."""
        non4d = [
            v for v in (*node.inputs, *node.outputs)
            if v is not None and v not in self.constant and _is_tensor(v)
            and (v.shape is None or len(v.shape) != RANK)
        ]
        if non4d:
            self.kept[node.op_type] += 1
            self.reasons[node.name or node.op_type] = reason
            for v in node.outputs:
                if v in non4d and v.name:
                    self.reason_by_value[v.name] = reason
            for v in node.inputs:
                if v in non4d and v.name and v.name not in self.reason_by_value:
                    self.reason_by_value[v.name] = f"read by {node.op_type} '{node.name}', left as it was: {reason}"

    def finish(self) -> None:
        """Feed the ops left as they were (and the graph outputs) original shapes, then
        drop the rewritten nodes."""
        for node in self.replaced:
            for out in node.outputs:
                if not (out.uses() or out.is_graph_output()):
                    continue
                value4, layout = self.four[out]
                name, is_output = out.name, out.is_graph_output()
                if out in self.shape_outputs:
                    ir.convenience.replace_all_uses_with(out, value4, replace_graph_outputs=True)
                    if is_output:
                        out.name = self._fresh(f"{name}_isu_old")
                        value4.name = name
                    continue
                same = tuple(value4.shape.dims) == layout.shape
                if same and (not is_output or (value4.producer() in self.created and not value4.is_graph_output())):
                    restored = value4
                else:
                    self.anchor = node
                    self.rule_name = "restore"
                    if tuple(value4.shape.dims) == layout.shape:
                        (restored,) = self._emit("Identity", [value4], {}, [layout.shape], [out.dtype], after=True)
                    else:
                        (restored,) = self._emit(
                            "Reshape", [value4, self._shape_const(layout.shape)], {}, [layout.shape], [out.dtype], after=True
                        )
                    self.boundary = True
                ir.convenience.replace_all_uses_with(out, restored, replace_graph_outputs=True)
                if restored is not value4 and name in self.reason_by_value:
                    self.reason_by_value[restored.name] = self.reason_by_value[name]
                if is_output:
                    out.name = self._fresh(f"{name}_isu_old")
                    restored.name = name
        for node in reversed(self.replaced):
            self.graph.remove(node, safe=True)
        for original, new in self.successor.items():  # the main new node takes the old name
            if original.name and new.graph is self.graph:
                new.name = original.name
        for node in reversed(list(self.graph)):  # relayouts a failed rule left behind
            if node in self.created and not any(o.uses() or o.is_graph_output() for o in node.outputs):
                self.graph.remove(node, safe=True)

    # ------------------------------------------------------------------ values

    def _fresh(self, base: str) -> str:
        name, k = base, 1
        while name in self.names:
            name, k = f"{base}_{k}", k + 1
        self.names.add(name)
        return name

    def shape(self, value: ir.Value) -> Dims:
        shape = _static_shape(value)
        if shape is None:
            raise _Unsupported(f"the shape of '{value.name}' is not static")
        return shape

    def layout(self, value: ir.Value) -> Layout:
        """The layout ``value`` is held in now (its default one if nothing rewrote it)."""
        if value in self.four:
            return self.four[value][1]
        return default_layout(self.shape(value))

    def const_array(self, value: ir.Value | None) -> np.ndarray | None:
        if value is None:
            return None
        tensor = ir.convenience.get_const_tensor(value)
        return None if tensor is None else tensor.numpy()

    def const_ints(self, value: ir.Value | None, what: str) -> list[int] | None:
        if value is None:
            return None
        array = self.const_array(value)
        if array is None:
            raise _Unsupported(f"{what} is not a constant")
        return [int(x) for x in np.asarray(array).reshape(-1)]

    def _initializer(self, array: np.ndarray, base: str) -> ir.Value:
        value = ir.Value(name=self._fresh(base), const_value=ir.tensor(np.ascontiguousarray(array)))
        value.shape = ir.Shape(array.shape)
        value.type = ir.TensorType(ir.DataType.from_numpy(array.dtype))
        self.graph.register_initializer(value)
        return value

    def _shape_const(self, dims: Sequence[int]) -> ir.Value:
        dims = tuple(int(d) for d in dims)
        if dims not in self.shape_consts:
            self.shape_consts[dims] = self._initializer(np.array(dims, dtype=np.int64), "isu_shape_" + "x".join(map(str, dims)))
        return self.shape_consts[dims]

    def const_value(self, value: ir.Value, array: np.ndarray) -> ir.Value:
        """An initializer beside ``value`` holding ``array``."""
        return self._initializer(array, f"{value.name or 'const'}_4d")

    def as4d(self, value: ir.Value, dims: Sequence[int]) -> ir.Value:
        """``value`` held in the 4D shape ``dims`` (a reshape of it): a new initializer for
        a constant, else a Reshape, cached; the value itself when it is already so held."""
        dims = tuple(int(d) for d in dims)
        holder = self.four[value][0] if value in self.four else value
        if holder.shape is not None and tuple(holder.shape.dims) == dims:
            return holder
        key = (value, dims)
        if key not in self.cache:
            array = self.const_array(value)
            if array is not None:
                self.cache[key] = self.const_value(value, array.reshape(dims))
            else:
                if value.is_graph_input():
                    self.boundary = True
                (self.cache[key],) = self._emit(
                    "Reshape", [holder, self._shape_const(dims)], {}, [dims], [value.dtype], rule="relayout"
                )
        return self.cache[key]

    def set_out(self, out: ir.Value, value4: ir.Value, layout: Layout) -> None:
        assert tuple(value4.shape.dims) == layout.dims, (value4.shape, layout)
        assert layout.shape == self.shape(out), (layout, out.shape)
        self.four[out] = (value4, layout)

    def _emit(
        self,
        op: str,
        inputs: Sequence[ir.Value | None],
        attributes: dict[str, Any] | Iterable[ir.Attr],
        shapes: Sequence[Sequence[int]],
        dtypes: Sequence[ir.DataType | None],
        *,
        rule: str | None = None,
        after: bool = False,
        domain: str = "",
    ) -> list[ir.Value]:
        assert self.anchor is not None
        if isinstance(attributes, dict):
            attrs = [ir.convenience.convert_attribute(k, v) for k, v in attributes.items()]
        else:
            attrs = [ir.Attr(a.name, a.type, a.value) for a in attributes]
        base = f"isu/{rule or self.rule_name}/{self.anchor.name or self.anchor.op_type}"
        outputs = [
            ir.Value(
                name=self._fresh(f"{base}_out{i}" if len(shapes) > 1 else f"{base}_out"),
                shape=ir.Shape(tuple(int(d) for d in s)),
                type=ir.TensorType(t) if t is not None else None,
            )
            for i, (s, t) in enumerate(zip(shapes, dtypes, strict=True))
        ]
        node = ir.Node(domain, op, inputs, attrs, outputs=outputs, name=self._fresh(base))
        if after:
            self.graph.insert_after(self.anchor, node)
        else:
            self.graph.insert_before(self.anchor, node)
        self.created.add(node)
        return outputs

    def _emit_like(
        self,
        node: ir.Node,
        inputs: Sequence[ir.Value | None],
        shapes: Sequence[Sequence[int]],
        *,
        override: dict[str, Any] | None = None,
        drop: Iterable[str] = (),
        op: str | None = None,
    ) -> list[ir.Value]:
        """Re-emit ``node`` on new inputs with some attributes changed."""
        override, drop = override or {}, set(drop)
        attrs = [a for a in node.attributes.values() if a.name not in override and a.name not in drop]
        attrs = [ir.Attr(a.name, a.type, a.value) for a in attrs]
        attrs += [ir.convenience.convert_attribute(k, v) for k, v in override.items()]
        dtypes = [o.dtype for o in node.outputs[: len(shapes)]]
        outputs = self._emit(op or node.op_type, inputs, attrs, shapes, dtypes, domain=node.domain)
        self.successor[node] = outputs[0].producer()
        return outputs

    def _only_first_outputs(self, node: ir.Node, count: int) -> None:
        for out in node.outputs[count:]:
            if out.uses() or out.is_graph_output():
                raise _Unsupported(f"its output '{out.name}' is used (only the first {count} can be rewritten)")

    def _attr(self, node: ir.Node, name: str, default: Any = None) -> Any:
        attr = node.attributes.get(name)
        return default if attr is None else attr.value

    def _data_layout(self, value: ir.Value, ok: Callable[[Layout], bool]) -> Layout:
        """The layout of ``value`` now if ``ok`` accepts it, else its default one."""
        current = self.layout(value)
        if ok(current):
            return current
        fallback = default_layout(self.shape(value))
        if ok(fallback):
            return fallback
        raise _Unsupported(f"no 4D layout of '{value.name}' {list(self.shape(value))} fits {self.rule_name}")

    # ------------------------------------------------------------------ rules

    def _shape(self, node: ir.Node) -> None:
        """Shape and Size of a static shape are constants: nothing of them runs."""
        (out,) = node.outputs
        shape = np.array(self.shape(node.inputs[0]), dtype=np.int64)
        if node.op_type == "Size":
            value = np.array(shape.prod(), dtype=np.int64)
        else:
            end = self._attr(node, "end", None)  # Python slicing clamps as ONNX does
            value = shape[int(self._attr(node, "start", 0)) : None if end is None else int(end)]
        constant = self._initializer(value, f"{out.name or 'shape'}_value")
        self.constant.add(constant)
        self.constant.add(out)
        self.four[out] = (constant, Layout(value.shape, ()))  # restored as itself by finish()
        self.shape_outputs.add(out)

    def _identity(self, node: ir.Node) -> None:
        (x,), (out,) = node.inputs, node.outputs
        layout = self.layout(x)
        self.set_out(out, self.as4d(x, layout.dims), layout)

    def _elementwise(self, node: ir.Node) -> None:
        self._only_first_outputs(node, 1)
        out = node.outputs[0]
        out_shape = self.shape(out)
        data = [0] if node.op_type in _FIRST_INPUT_ONLY else range(len(node.inputs))
        data = [i for i in data if node.inputs[i] is not None]
        if self.opset < 7 and any(self.shape(node.inputs[i]) != out_shape for i in data):
            raise _Unsupported("opset < 7 broadcasting (the broadcast/axis attributes) has no 4D form here")
        candidates = [self.prefer[out]] if out in self.prefer else []
        candidates += [
            self.four[node.inputs[i]][1] for i in data
            if node.inputs[i] in self.four and self.shape(node.inputs[i]) == out_shape
        ] + [default_layout(out_shape)]
        reason = ""
        for out_layout in candidates:
            try:
                plan = [(i, self._broadcast_layout(node.inputs[i], out_layout)) for i in data]
            except _Unsupported as why:
                reason = str(why)
                continue
            inputs = list(node.inputs)
            for i, layout in plan:
                inputs[i] = self.as4d(node.inputs[i], layout.dims)
            (value4,) = self._emit_like(node, inputs, [out_layout.dims])
            self.set_out(out, value4, out_layout)
            return
        raise _Unsupported(reason)

    def _broadcast_layout(self, value: ir.Value, out_layout: Layout) -> Layout:
        """The layout of broadcast input ``value`` that lines up with ``out_layout``."""
        shape = self.shape(value)
        rank, out_rank = len(shape), len(out_layout.shape)
        if rank > out_rank:
            raise _Unsupported(f"input '{value.name}' has a higher rank than the output")
        layout = Layout(shape, out_layout.groups[out_rank - rank :])
        for d, full in zip(layout.dims, out_layout.dims, strict=True):
            if d not in (1, full):
                raise _Unsupported(
                    f"input '{value.name}' {list(shape)} does not broadcast against the 4D layout {list(out_layout.dims)}"
                )
        return layout

    def _linear_as_conv(self, node: ir.Node, a: ir.Value, weight: np.ndarray, bias: np.ndarray | None) -> bool:
        """``linear="conv"``: one row times a constant [K, N] weight as a 1x1 Conv on
        [1, K, 1, 1], the BPU's own form of a fully connected layer. False if it does not apply."""
        out = node.outputs[0]
        if self.linear != "conv" or math.prod(self.shape(a)) != weight.shape[0]:
            return False
        k, n = weight.shape
        out_layout = layout_for_dims(self.shape(out), (1, n, 1, 1))
        if out_layout is None:
            return False
        w4 = self.const_value(node.inputs[1], np.ascontiguousarray(weight.T.reshape(n, k, 1, 1)))
        inputs = [self.as4d(a, (1, k, 1, 1)), w4]
        if bias is not None:
            inputs.append(self.const_value(node.inputs[2], np.ascontiguousarray(bias.reshape(n))))
        (value4,) = self._emit("Conv", inputs, {"kernel_shape": [1, 1]}, [(1, n, 1, 1)], [out.dtype], rule=f"{node.op_type}_as_conv")
        self.successor[node] = value4.producer()
        self.set_out(out, value4, out_layout)
        return True

    def _matmul(self, node: ir.Node) -> None:
        a, b = node.inputs
        (out,) = node.outputs
        sa, sb, so = self.shape(a), self.shape(b), self.shape(out)
        weight = self.const_array(b)
        if weight is not None and weight.ndim == 2 and self._linear_as_conv(node, a, weight, None):
            return
        if max(len(sa), len(sb)) > RANK:
            raise _Unsupported(f"MatMul of rank {max(len(sa), len(sb))} (batch axes beyond two)")
        la = default_layout(sa) if len(sa) >= 2 else Layout(sa, (3,))
        lb = default_layout(sb) if len(sb) >= 2 else Layout(sb, (2,))
        da, db = la.dims, lb.dims
        batch = tuple(np.broadcast_shapes(da[:2], db[:2]))
        out_layout = layout_for_dims(so, (*batch, da[2], db[3]))
        if out_layout is None:
            raise _Unsupported(f"no 4D layout of the output {list(so)}")
        (value4,) = self._emit_like(node, [self.as4d(a, da), self.as4d(b, db)], [out_layout.dims])
        self.set_out(out, value4, out_layout)

    def _gemm(self, node: ir.Node) -> None:
        a, b = node.inputs[0], node.inputs[1]
        c = node.inputs[2] if len(node.inputs) > 2 else None
        (out,) = node.outputs
        sa, sb, so = self.shape(a), self.shape(b), self.shape(out)
        if len(sa) != 2 or len(sb) != 2:
            raise _Unsupported("Gemm inputs are not 2D")
        if self.opset < 7:
            raise _Unsupported("opset < 7: its 4D form needs Add with NumPy broadcasting")
        alpha, beta = float(self._attr(node, "alpha", 1.0)), float(self._attr(node, "beta", 1.0))
        trans_a, trans_b = int(self._attr(node, "transA", 0)), int(self._attr(node, "transB", 0))
        m, k = (sa[1], sa[0]) if trans_a else sa
        n = sb[0] if trans_b else sb[1]
        dtype = out.dtype
        weight, bias = self.const_array(b), self.const_array(c)
        if m == 1 and weight is not None and (c is None or bias is not None):
            scaled = (weight.T if trans_b else weight) * np.asarray(alpha, weight.dtype)
            if bias is not None:
                bias = np.broadcast_to(bias * np.asarray(beta, bias.dtype), (1, n))
            if self._linear_as_conv(node, a, scaled, bias):
                return
        a4 = self.as4d(a, (1, 1, *sa))
        if trans_a:
            (a4,) = self._emit("Transpose", [a4], {"perm": [0, 1, 3, 2]}, [(1, 1, m, k)], [dtype])
        weight = self.const_array(b)
        if weight is not None:
            weight = weight.T if trans_b else weight
            if alpha != 1.0:
                weight = (weight * alpha).astype(weight.dtype)
            b4 = self.const_value(b, weight.reshape(1, 1, k, n))
        else:
            b4 = self.as4d(b, (1, 1, *sb))
            if trans_b:
                (b4,) = self._emit("Transpose", [b4], {"perm": [0, 1, 3, 2]}, [(1, 1, k, n)], [dtype])
        (y,) = self._emit("MatMul", [a4, b4], {}, [(1, 1, m, n)], [dtype])
        self.successor[node] = y.producer()
        if weight is None and alpha != 1.0:
            scale = self._initializer(np.array(alpha, dtype=dtype.numpy()).reshape(1, 1, 1, 1), "isu_alpha")
            (y,) = self._emit("Mul", [y, scale], {}, [(1, 1, m, n)], [dtype])
        if c is not None and beta != 0.0:
            bias = self.const_array(c)
            layout = default_layout(self.shape(c))
            if bias is not None:
                if beta != 1.0:
                    bias = (bias * beta).astype(bias.dtype)
                c4 = self.const_value(c, bias.reshape(layout.dims))
            else:
                c4 = self.as4d(c, layout.dims)
                if beta != 1.0:
                    scale = self._initializer(np.array(beta, dtype=dtype.numpy()).reshape(1, 1, 1, 1), "isu_beta")
                    (c4,) = self._emit("Mul", [c4, scale], {}, [layout.dims], [dtype])
            (y,) = self._emit("Add", [y, c4], {}, [(1, 1, m, n)], [dtype])
        self.set_out(out, y, default_layout(so))

    def _softmax(self, node: ir.Node) -> None:
        (x,), (out,) = node.inputs, node.outputs
        rank = len(self.shape(x))
        if rank == 0:
            raise _Unsupported("scalar input")
        axis = int(self._attr(node, "axis", -1 if self.opset >= 13 else 1)) % rank

        def new_axis(layout: Layout) -> int | None:
            if self.opset >= 13:
                return layout.axis(axis)
            return _split_axis(layout, axis)  # opset < 13: softmax over the flattened axes >= axis

        layout = self._data_layout(x, lambda lay: new_axis(lay) is not None)
        (value4,) = self._emit_like(node, [self.as4d(x, layout.dims)], [layout.dims], override={"axis": new_axis(layout)})
        self.set_out(out, value4, layout)

    def _layernorm(self, node: ir.Node) -> None:
        self._only_first_outputs(node, 1)
        x = node.inputs[0]
        out = node.outputs[0]
        shape = self.shape(x)
        rank = len(shape)
        axis = int(self._attr(node, "axis", -1)) % rank
        params = [v for v in node.inputs[1:] if v is not None]
        if any(len(self.shape(p)) > rank - axis for p in params):
            raise _Unsupported("scale or bias has more axes than the normalized shape")

        constant = all(self.const_array(p) is not None for p in params)

        def new_axis(layout: Layout) -> int | None:
            """The 4D axis from which the normalized axes run; with the trailing axes
            unmerged the parameters broadcast as they are, else they must be constants
            (reshaped to the 4D normalized shape)."""
            q = RANK - (rank - axis)
            if q >= 0 and math.prod(layout.dims[:q]) == math.prod(shape[:axis]):
                if layout.groups[axis:] == tuple(range(q, RANK)):
                    return q
            q = _split_axis(layout, axis)
            return q if constant and q is not None else None

        layout = self._data_layout(x, lambda lay: new_axis(lay) is not None)
        q = new_axis(layout)
        inputs = [self.as4d(x, layout.dims), *node.inputs[1:]]
        if q != RANK - (rank - axis):  # parameters as constants of the 4D normalized shape
            normalized = shape[axis:]
            for i, p in enumerate(node.inputs[1:], start=1):
                if p is not None:
                    array = np.broadcast_to(self.const_array(p), normalized).reshape(layout.dims[q:])
                    inputs[i] = self.const_value(p, np.ascontiguousarray(array))
        (value4,) = self._emit_like(node, inputs, [layout.dims], override={"axis": q})
        self.set_out(out, value4, layout)

    def _transpose(self, node: ir.Node) -> None:
        (x,), (out,) = node.inputs, node.outputs
        shape, out_shape = self.shape(x), self.shape(out)
        perm = self._attr(node, "perm", None)
        perm = list(perm) if perm is not None else list(reversed(range(len(shape))))
        best: tuple[tuple[int, int, int], Layout, Dims, Layout] | None = None
        for in_layout in (self.layout(x), default_layout(shape)):
            for perm4, out_layout in _transposes_in_4d(in_layout, perm, out_shape):
                key = (
                    0 if in_layout == self.layout(x) else 1,
                    0 if out_layout.dims == self.preferred(out).dims else 1,
                    0 if perm4 == tuple(range(RANK)) else 1,
                )
                if best is None or key < best[0]:
                    best = (key, in_layout, perm4, out_layout)
        if best is None:
            raise _Unsupported(f"perm {perm} on {list(shape)} has no 4D equivalent (it splits a merged axis)")
        _, in_layout, perm4, out_layout = best
        x4 = self.as4d(x, in_layout.dims)
        if perm4 == tuple(range(RANK)):
            value4 = x4  # only size-1 axes move: a relabelling of the same data
        else:
            (value4,) = self._emit_like(node, [x4], [out_layout.dims], override={"perm": list(perm4)})
        self.set_out(out, value4, out_layout)

    def _reshape(self, node: ir.Node) -> None:
        x, out = node.inputs[0], node.outputs[0]
        out_shape = self.shape(out)
        in_dims = self.layout(x).dims
        same = layout_for_dims(out_shape, in_dims)
        preferred = self.preferred(out)
        if out in self.prefer:
            layout = preferred
        else:
            layout = same if same is not None and (not same.merged or preferred.merged) else preferred
        self.set_out(out, self.as4d(x, layout.dims), layout)

    def _axis_ops_layout(self, values: Sequence[ir.Value], axes: Sequence[int], prefer: ir.Value) -> tuple[int, ...]:
        """Groups usable by every value in ``values`` (same rank) with each of ``axes`` alone
        in its 4D axis: what the last of ``values`` (the output) is wanted in, else
        ``prefer``'s current layout, else the default one."""
        wanted = [self.prefer[values[-1]]] if values[-1] in self.prefer else []
        for candidate in (*wanted, self.layout(prefer), default_layout(self.shape(prefer))):
            layouts = [Layout(self.shape(v), candidate.groups) for v in values]
            if all(lay.axis(a) is not None for lay in layouts for a in axes):
                return candidate.groups
        raise _Unsupported(f"axes {list(axes)} share a 4D axis with other axes in every layout")

    def _concat(self, node: ir.Node) -> None:
        (out,) = node.outputs
        rank = len(self.shape(out))
        axis = int(self._attr(node, "axis", 0)) % rank
        data = [v for v in node.inputs if v is not None]
        if any(len(self.shape(v)) != rank for v in data):
            raise _Unsupported("inputs of different ranks")
        prefer = next((v for v in data if v in self.four), data[0])
        groups = self._axis_ops_layout([*data, out], [axis], prefer)
        inputs = [self.as4d(v, Layout(self.shape(v), groups).dims) for v in data]
        out_layout = Layout(self.shape(out), groups)
        (value4,) = self._emit_like(node, inputs, [out_layout.dims], override={"axis": groups[axis]})
        self.set_out(out, value4, out_layout)

    def _split(self, node: ir.Node) -> None:
        x = node.inputs[0]
        rank = len(self.shape(x))
        axis = int(self._attr(node, "axis", 0)) % rank
        groups = self._axis_ops_layout([x, *node.outputs], [axis], x)
        layouts = [Layout(self.shape(o), groups) for o in node.outputs]
        inputs = [self.as4d(x, Layout(self.shape(x), groups).dims), *node.inputs[1:]]
        values = self._emit_like(node, inputs, [lay.dims for lay in layouts], override={"axis": groups[axis]})
        for out, value4, layout in zip(node.outputs, values, layouts, strict=True):
            self.set_out(out, value4, layout)

    def _slice(self, node: ir.Node) -> None:
        x, out = node.inputs[0], node.outputs[0]
        rank = len(self.shape(x))
        if self.opset < 10:
            axes = self._attr(node, "axes", None)
            count = len(self._attr(node, "starts", []))
        else:
            axes = self.const_ints(node.inputs[3] if len(node.inputs) > 3 else None, "Slice axes")
            count = self.shape(node.inputs[1])[0]
        axes = [int(a) % rank for a in (axes if axes is not None else range(count))]
        groups = self._axis_ops_layout([x, out], axes, x)
        new_axes = [groups[a] for a in axes]
        x4 = self.as4d(x, Layout(self.shape(x), groups).dims)
        out_layout = Layout(self.shape(out), groups)
        if self.opset < 10:
            (value4,) = self._emit_like(node, [x4], [out_layout.dims], override={"axes": new_axes})
        else:
            inputs = [x4, node.inputs[1], node.inputs[2], self._initializer(np.array(new_axes, np.int64), "isu_axes")]
            if len(node.inputs) > 4 and node.inputs[4] is not None:
                inputs.append(node.inputs[4])
            (value4,) = self._emit_like(node, inputs, [out_layout.dims])
        self.set_out(out, value4, out_layout)

    def _gather(self, node: ir.Node) -> None:
        data, indices = node.inputs
        (out,) = node.outputs
        shape, idx_shape = self.shape(data), self.shape(indices)
        rank = len(shape)
        axis = int(self._attr(node, "axis", 0)) % rank
        if len(idx_shape) == 0:  # a scalar index drops the axis: a one-wide Slice, then relabel
            index = self.const_ints(indices, "a scalar Gather index")[0] % shape[axis]
            groups = self._axis_ops_layout([data], [axis], data)
            layout = Layout(shape, groups)
            out_dims = tuple(1 if q == groups[axis] else d for q, d in enumerate(layout.dims))
            x4 = self.as4d(data, layout.dims)
            if self.opset < 10:
                attrs = {"starts": [index], "ends": [index + 1], "axes": [groups[axis]]}
                (value4,) = self._emit("Slice", [x4], attrs, [out_dims], [out.dtype])
            else:
                consts = [self._initializer(np.array([v], np.int64), "isu_slice") for v in (index, index + 1, groups[axis])]
                (value4,) = self._emit("Slice", [x4, *consts], {}, [out_dims], [out.dtype])
            self.set_out(out, value4, layout.drop([axis]))
            return
        if len(idx_shape) == 1:
            groups = self._axis_ops_layout([data, out], [axis], data)
            out_layout = Layout(self.shape(out), groups)
            x4 = self.as4d(data, Layout(shape, groups).dims)
            (value4,) = self._emit_like(node, [x4, indices], [out_layout.dims], override={"axis": groups[axis]})
            self.set_out(out, value4, out_layout)
            return
        table = self.const_array(data)
        if table is not None and rank == 2 and axis == 0 and len(idx_shape) <= 3:
            # an embedding lookup: table [V, D] as [1, 1, V, D], indices flattened
            count = math.prod(idx_shape)
            out_layout = layout_for_dims(self.shape(out), (1, 1, count, shape[1]))
            if out_layout is None:
                raise _Unsupported(f"no 4D layout of the lookup's output {list(self.shape(out))}")
            idx_array = self.const_array(indices)
            if idx_array is not None:
                flat = self.const_value(indices, idx_array.reshape(count))
            else:
                (flat,) = self._emit("Reshape", [indices, self._shape_const((count,))], {}, [(count,)], [indices.dtype])
                self.reason_by_value[flat.name] = "Gather takes its indices 1D to give a 4D output"
            table4 = self.as4d(data, (1, 1, *shape))
            (value4,) = self._emit_like(node, [table4, flat], [out_layout.dims], override={"axis": 2})
            self.set_out(out, value4, out_layout)
            return
        raise _Unsupported(f"Gather with {len(idx_shape)}D indices")

    def _reduce(self, node: ir.Node) -> None:
        x, out = node.inputs[0], node.outputs[0]
        shape = self.shape(x)
        rank = len(shape)
        keepdims = int(self._attr(node, "keepdims", 1))
        axes_as_input = self.opset >= 18 or (node.op_type == "ReduceSum" and self.opset >= 13)
        if axes_as_input:
            axes = self.const_ints(node.inputs[1] if len(node.inputs) > 1 else None, f"{node.op_type} axes")
        else:
            axes = self._attr(node, "axes", None)
        if not axes:
            if int(self._attr(node, "noop_with_empty_axes", 0)):
                raise _Unsupported("noop_with_empty_axes without axes")
            axes = list(range(rank))
        axes = sorted({int(a) % rank for a in axes})

        def groups_reduced(layout: Layout) -> list[int] | None:
            touched = sorted({layout.groups[a] for a in axes if shape[a] != 1})
            for q in touched:  # a 4D axis may be reduced only whole
                if any(layout.groups[b] == q and shape[b] != 1 and b not in axes for b in range(rank)):
                    return None
            return touched

        layout = self._data_layout(x, lambda lay: groups_reduced(lay) is not None)
        axes4 = groups_reduced(layout)
        out_layout = Layout(self.shape(out), layout.groups) if keepdims else layout.drop(axes)
        if not axes4:  # only size-1 axes reduced: reduce over a 4D axis of size 1 instead
            ones = [q for q, d in enumerate(layout.dims) if d == 1]
            if not ones:
                raise _Unsupported("only size-1 axes are reduced and every 4D axis is larger")
            axes4 = ones[:1]
        x4 = self.as4d(x, layout.dims)
        if axes_as_input:
            inputs = [x4, self._initializer(np.array(axes4, np.int64), "isu_axes")]
            (value4,) = self._emit_like(node, inputs, [out_layout.dims], override={"keepdims": 1})
        else:
            (value4,) = self._emit_like(node, [x4], [out_layout.dims], override={"keepdims": 1, "axes": axes4})
        self.set_out(out, value4, out_layout)

    def _argmax(self, node: ir.Node) -> None:
        x, out = node.inputs[0], node.outputs[0]
        rank = len(self.shape(x))
        axis = int(self._attr(node, "axis", 0)) % rank
        keepdims = int(self._attr(node, "keepdims", 1))
        layout = self._data_layout(x, lambda lay: lay.axis(axis) is not None)
        out_layout = Layout(self.shape(out), layout.groups) if keepdims else layout.drop([axis])
        (value4,) = self._emit_like(
            node, [self.as4d(x, layout.dims)], [out_layout.dims], override={"axis": layout.axis(axis), "keepdims": 1}
        )
        self.set_out(out, value4, out_layout)

    def _instance_norm(self, node: ir.Node) -> None:
        """``decompose_norms``: InstanceNormalization (torch's GroupNorm export) as 4D
        ReduceMean arithmetic, ops the BPU has: (x - mean) / sqrt(var + eps) * scale + bias
        with mean and var over H and W of [N, C, H, W] ([N, C, 1, L] for a 1D input)."""
        x, scale, bias = node.inputs
        (out,) = node.outputs
        shape = self.shape(x)
        if self.opset < 7:  # no broadcasting Sub/Mul/Add: keep the op, in 4D
            if len(shape) == 3:
                return self._channel_first(node)
            raise _Unsupported("opset < 7: its decomposition needs broadcasting arithmetic")
        if len(shape) not in (3, 4):
            raise _Unsupported(f"{len(shape)}D input")
        layout = Layout(shape, (0, 1, 3) if len(shape) == 3 else (0, 1, 2, 3))
        dims, dtype = layout.dims, out.dtype
        stat = (dims[0], dims[1], 1, 1)
        eps = self._initializer(np.array(self._attr(node, "epsilon", 1e-5), dtype.numpy()).reshape(1, 1, 1, 1), "isu_eps")
        channel = [
            self.as4d(p, (1, dims[1], 1, 1)) if self.const_array(p) is None
            else self.const_value(p, np.ascontiguousarray(self.const_array(p).reshape(1, dims[1], 1, 1)))
            for p in (scale, bias)
        ]

        def mean(v: ir.Value) -> ir.Value:
            if self.opset >= 18:
                axes = self._initializer(np.array([2, 3], np.int64), "isu_axes")
                return self._emit("ReduceMean", [v, axes], {"keepdims": 1}, [stat], [dtype])[0]
            return self._emit("ReduceMean", [v], {"axes": [2, 3], "keepdims": 1}, [stat], [dtype])[0]

        x4 = self.as4d(x, dims)
        (centred,) = self._emit("Sub", [x4, mean(x4)], {}, [dims], [dtype])
        (square,) = self._emit("Mul", [centred, centred], {}, [dims], [dtype])
        (var_eps,) = self._emit("Add", [mean(square), eps], {}, [stat], [dtype])
        (std,) = self._emit("Sqrt", [var_eps], {}, [stat], [dtype])
        (value4,) = self._emit("Div", [centred, std], {}, [dims], [dtype])
        if not _constant_equal(self.const_array(scale), 1.0):  # torch's GroupNorm: ones and zeros
            (value4,) = self._emit("Mul", [value4, channel[0]], {}, [dims], [dtype])
        if not _constant_equal(self.const_array(bias), 0.0):
            (value4,) = self._emit("Add", [value4, channel[1]], {}, [dims], [dtype])
        self.set_out(out, value4, Layout(self.shape(out), layout.groups))

    def _channel_first(self, node: ir.Node) -> None:
        x = node.inputs[0]
        shape = self.shape(x)
        rank = len(shape)
        self._only_first_outputs(node, 1)
        if rank == 4:
            raise _Unsupported("already 4D")  # kept as it is: nothing to rewrite
        if rank == 2 and node.op_type == "BatchNormalization":
            groups = (0, 1)
        elif rank == 3:
            groups = (0, 1, 3)
        else:
            raise _Unsupported(f"{rank}D input (only 1D spatial inputs have a 2D form)")
        layout = Layout(shape, groups)
        override: dict[str, Any] = {}
        for name, pad in (("kernel_shape", 1), ("strides", 1), ("dilations", 1), ("output_padding", 0), ("output_shape", 1)):
            value = self._attr(node, name, None)
            if value is not None and rank == 3:
                override[name] = [pad, *value]
        pads = self._attr(node, "pads", None)
        if pads is not None and rank == 3:
            override["pads"] = [0, pads[0], 0, pads[1]]
        inputs = [self.as4d(x, layout.dims), *node.inputs[1:]]
        if node.op_type in ("Conv", "ConvTranspose") and rank == 3:
            w = node.inputs[1]
            w_shape = self.shape(w)
            inputs[1] = self.as4d(w, (w_shape[0], w_shape[1], 1, w_shape[2]))
        out = node.outputs[0]
        out_layout = Layout(self.shape(out), groups)
        (value4,) = self._emit_like(node, inputs, [out_layout.dims], override=override)
        self.set_out(out, value4, out_layout)

    def _pad(self, node: ir.Node) -> None:
        x, out = node.inputs[0], node.outputs[0]
        rank = len(self.shape(x))
        if self.opset >= 11:
            if len(node.inputs) > 3 and node.inputs[3] is not None:
                raise _Unsupported("Pad with axes")
            pads = self.const_ints(node.inputs[1], "Pad pads")
        else:
            pads = list(self._attr(node, "pads"))
        padded = [a for a in range(rank) if pads[a] or pads[a + rank]]
        groups = self._axis_ops_layout([x, out], padded, x)
        layout, out_layout = Layout(self.shape(x), groups), Layout(self.shape(out), groups)
        pads4 = [0] * (2 * RANK)
        for a in padded:
            pads4[groups[a]], pads4[RANK + groups[a]] = pads[a], pads[a + rank]
        x4 = self.as4d(x, layout.dims)
        if self.opset >= 11:
            inputs = [x4, self._initializer(np.array(pads4, np.int64), "isu_pads"), *node.inputs[2:3]]
            (value4,) = self._emit_like(node, inputs, [out_layout.dims])
        else:
            (value4,) = self._emit_like(node, [x4], [out_layout.dims], override={"pads": pads4})
        self.set_out(out, value4, out_layout)

    def _expand(self, node: ir.Node) -> None:
        x, out = node.inputs[0], node.outputs[0]
        out_layout = default_layout(self.shape(out))
        layout = self._broadcast_layout(x, out_layout)
        inputs = [self.as4d(x, layout.dims), self._shape_const(out_layout.dims)]
        (value4,) = self._emit_like(node, inputs, [out_layout.dims])
        self.set_out(out, value4, out_layout)

    def _tile(self, node: ir.Node) -> None:
        x, out = node.inputs[0], node.outputs[0]
        repeats = self.const_ints(node.inputs[1], "Tile repeats")
        tiled = [a for a, r in enumerate(repeats) if r != 1]
        groups = self._axis_ops_layout([x, out], tiled, x)
        repeats4 = [1] * RANK
        for a in tiled:
            repeats4[groups[a]] = repeats[a]
        inputs = [self.as4d(x, Layout(self.shape(x), groups).dims), self._initializer(np.array(repeats4, np.int64), "isu_repeats")]
        out_layout = Layout(self.shape(out), groups)
        (value4,) = self._emit_like(node, inputs, [out_layout.dims])
        self.set_out(out, value4, out_layout)

    def _cumsum(self, node: ir.Node) -> None:
        x, axis_value = node.inputs
        out = node.outputs[0]
        rank = len(self.shape(x))
        axis = self.const_ints(axis_value, "CumSum axis")[0] % rank
        layout = self._data_layout(x, lambda lay: lay.axis(axis) is not None)
        axis4 = self._initializer(np.array(layout.axis(axis), dtype=self.const_array(axis_value).dtype), "isu_axis")
        (value4,) = self._emit_like(node, [self.as4d(x, layout.dims), axis4], [layout.dims])
        self.set_out(out, value4, layout)


def _constant_equal(array: np.ndarray | None, value: float) -> bool:
    return array is not None and bool(np.all(array == value))


def _split_axis(layout: Layout, axis: int) -> int | None:
    """A 4D axis q splitting the 4D tensor where ``axis`` splits the original (the
    flattening of opset-12 Softmax): prod(dims[:q]) == prod(shape[:axis]); prefer axis's group."""
    rows = math.prod(layout.shape[:axis])
    for q in (layout.groups[axis], *range(RANK)):
        if math.prod(layout.dims[:q]) == rows:
            return q
    return None


def _transposes_in_4d(layout: Layout, perm: Sequence[int], out_shape: Dims) -> list[tuple[Dims, Layout]]:
    """Every 4D perm of ``layout``'s tensor that equals ``perm`` on the original, with the
    output layout it gives. Checked by moving the indices of a tensor with each axis of
    size 2 (or 1): the same axis structure as the real one, at most 2^rank elements."""
    small = tuple(1 if d == 1 else 2 for d in layout.shape)
    reference = np.arange(math.prod(small)).reshape(small).transpose(list(perm)).reshape(-1)
    small4 = np.arange(math.prod(small)).reshape(Layout(small, layout.groups).dims)
    found = []
    for perm4 in itertools.permutations(range(RANK)):
        out_layout = layout_for_dims(out_shape, tuple(layout.dims[i] for i in perm4))
        if out_layout is None:
            continue
        if np.array_equal(small4.transpose(perm4).reshape(-1), reference):
            found.append((perm4, out_layout))
    return found


# --------------------------------------------------------------------------- cleanup


def _fold_reshapes(graph: ir.Graph) -> None:
    """Reshape(Reshape(x)) -> Reshape(x); a Reshape to the shape it already has -> x."""
    for node in list(graph):
        if node.op_type != "Reshape" or node.graph is None:
            continue
        x, out = node.inputs[0], node.outputs[0]
        target = _static_shape(out)
        if target is None or _static_shape(x) is None:
            continue
        producer = x.producer()
        while producer is not None and producer.op_type == "Reshape" and _static_shape(producer.inputs[0]) is not None:
            node.replace_input_with(0, producer.inputs[0])
            if not producer.outputs[0].uses() and not producer.outputs[0].is_graph_output():
                graph.remove(producer, safe=True)
            x = node.inputs[0]
            producer = x.producer()
        if _static_shape(x) == target and not out.is_graph_output():
            ir.convenience.replace_all_uses_with(out, x)
            graph.remove(node, safe=True)


def _remove_unused_initializers(graph: ir.Graph) -> None:
    for name, value in list(graph.initializers.items()):
        if not value.uses() and not value.is_graph_output() and not value.is_graph_input():
            del graph.initializers[name]
    for node in reversed(list(graph)):
        if node.op_type == "Constant" and not any(o.uses() or o.is_graph_output() for o in node.outputs):
            graph.remove(node, safe=True)
