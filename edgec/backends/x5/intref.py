"""The exact integer reference: the BPU arithmetic of :mod:`edgec.backends.x5.intsim`,
implemented a second time on onnxruntime's exact integer kernels.

Both implement one arithmetic, so the criterion between them is equality, element for
element. The QDQ model (``quantized.onnx``) stays the portable float32 approximation,
compared by SQNR. What the reference computes, per BPU segment:

* a float value entering a quantized node is quantized: float32 ``x / s``, round half to
  even, saturate (QuantizeLinear's arithmetic); values inside are int16 / int8 tensors;
* ``integer`` nodes: Conv and Gemm / MatMul as ``ConvInteger`` / ``MatMulInteger`` on
  the 8-bit parts of each operand, the partial int32 sums combined in int64
  (:mod:`.intref_graph`: the parts, the kernels, the bound on the reduction length), the
  int32 bias ``<< shift`` added in int64; Mul as an int32 product (exact: |a b| < 2^30);
  Add / Sub / Concat rescale each operand to the output's scale in float64
  (``q * (s_q / s_out)``) and add. Then requantization: float64 ``acc * s_in * s_w[c] /
  s_out``, round half to even, the fused Relu, saturation;
* ``passthrough`` nodes move the integers (index and copy ops on the integers
  themselves, the rest — MaxPool, Relu, ReduceMax, ... — on their float32 copy, exact
  up to 2^24) and keep the input's scale;
* ``float`` nodes: dequantize (``q * s`` in float64, rounded to float32), the float32 op
  (onnxruntime's kernel), requantize; nodes the plan leaves float run in float.

Each BPU segment becomes one ONNX graph, run in one onnxruntime session with graph
optimizations off: one session call per segment instead of a call per node, and no
optimizer between the graph as written and what runs (at its extended level
onnxruntime fuses ``MatMulInteger -> Cast -> Mul`` into float kernels). CPU segments run
in float32 as the simulator runs them. The session uses one intra-op thread unless told
otherwise (``threads``), as the simulator's float nodes do.

:class:`IntegerReference` runs a model this way (like ``IntegerSimulator``);
:class:`ReferenceRunner` is the segment runner; :func:`reference_executable` loads an
artifact with it (an ``Executable``); :func:`compare_exact` and :func:`node_equality` say
where the simulator and the reference agree.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from edgec.errors import BackendError
from edgec.placement import PartitionResult
from edgec.quant import NodeQuant, QuantParams, bias_scales, bias_values, quantize_weight

from .intref_graph import GraphWriter, Part

__all__ = ["IntegerReference", "ReferenceRunner", "compare_exact", "node_equality", "reference_executable"]

#: Passthrough ops onnxruntime runs on int16 / int8 tensors as they are (copies and selections).
_ON_INTEGERS = frozenset(
    {"Reshape", "Transpose", "Flatten", "Squeeze", "Unsqueeze", "Identity", "Slice", "Gather", "Split", "Expand"}
)
_INT_SUFFIX = "::q"


def _attr(node: onnx.NodeProto, name: str, default: Any = None) -> Any:
    for a in node.attribute:
        if a.name == name:
            return helper.get_attribute_value(a)
    return default


def _constant(node: onnx.NodeProto) -> np.ndarray | None:
    for a in node.attribute:
        if a.name == "value":
            return numpy_helper.to_array(a.t)
        if a.name in ("value_float", "value_floats"):
            return np.asarray(helper.get_attribute_value(a), np.float32)
        if a.name in ("value_int", "value_ints"):
            return np.asarray(helper.get_attribute_value(a), np.int64)
    return None


class _Translation:
    """One segment's model as its integer reference graph (built once)."""

    def __init__(
        self, proto: onnx.ModelProto, params: QuantParams, shapes: Callable[[], Mapping[str, Sequence[Any]]]
    ) -> None:
        self.params, self.w = params, GraphWriter()
        graph = proto.graph
        self.initializers = {t.name: t for t in graph.initializer}
        self.constants: dict[str, np.ndarray] = {}
        self.floats: set[str] = set(self.initializers)  # tensors whose float value exists under their name
        self.dequantized: set[str] = set()  # ... of those, the ones that are their integers dequantized
        self.ints: dict[str, tuple[str, float, str]] = {}  # tensor -> (int tensor, scale, dtype)
        self.produced: list[str] = []  # tensors nodes make in integers, in graph order
        self._parts: dict[str, list[Part]] = {}
        self._shapes, self._known = shapes, None  # shape inference, run only if a length is needed
        self.ops = {n.name: n.op_type for n in graph.node}
        self.inputs = [i for i in graph.input if i.name not in self.initializers]
        self.floats.update(i.name for i in self.inputs)
        fused = {f for nq in params.nodes.values() for f in nq.fused}
        for node in graph.node:
            if node.op_type == "Constant":
                value = _constant(node)
                if value is not None and node.output:
                    self.constants[node.output[0]] = value
                self.w.nodes.append(node)
                self.floats.update(node.output)
                continue
            if node.name in fused:
                continue
            nq = params.nodes.get(node.name)
            if nq is not None and nq.kind == "integer":
                self._integer(node, nq)
            elif nq is not None and nq.kind == "passthrough":
                self._passthrough(node)
            else:
                self._float(node, nq)

    def constant(self, name: str) -> np.ndarray:
        if name in self.constants:
            return self.constants[name]
        return numpy_helper.to_array(self.initializers[name])

    # ---------------------------------------------------------------- values

    def int_of(self, name: str) -> tuple[str, float, str]:
        """The integers of ``name`` (quantized here the first time a float value is read)."""
        if name not in self.ints:
            info = self.params.tensors.get(name)
            if info is None or name not in self.floats:
                raise BackendError(f"tensor '{name}' enters a quantized node but has no scale")
            scale, dtype = float(info["scale"]), str(info["dtype"])
            self.ints[name] = (self.w.quantize(name, scale, dtype, output=name + _INT_SUFFIX), scale, dtype)
        return self.ints[name]

    def float_of(self, name: str) -> str:
        """The float value of ``name``: its own, or its integers dequantized."""
        if name not in self.floats:
            q, scale, _ = self.ints[name]
            self.w.dequantize(q, scale, output=name)
            self.floats.add(name)
            self.dequantized.add(name)
        return name

    def quantized_float_of(self, name: str) -> str:
        """The float value a float node reads from a quantized input: its integers dequantized
        (a float value entering the segment is quantized first)."""
        if name in self.dequantized or name not in self.floats:
            return self.float_of(name)
        seen = name + "::dq"
        if seen not in self.floats:
            q, scale, _ = self.int_of(name)
            self.w.dequantize(q, scale, output=seen)
            self.floats.add(seen)
        return seen

    def parts(self, name: str) -> list[Part]:
        q, _, dtype = self.int_of(name)
        if q not in self._parts:
            self._parts[q] = self.w.split(q, dtype)
        return self._parts[q]

    def _set_int(self, name: str, q: str, scale: float, dtype: str) -> None:
        self.ints[name] = (q, scale, dtype)
        self.produced.append(name)

    def _out(self, name: str) -> tuple[float, str]:
        info = self.params.tensors[name]
        return float(info["scale"]), str(info["dtype"])

    # ---------------------------------------------------------------- integer nodes

    def _operand(self, node: onnx.NodeProto, nq: NodeQuant, i: int) -> tuple[str, Any, Any, str]:
        """("const", integers, scale(s), dtype) or ("data", tensor, scale, dtype) of input ``i``."""
        name = node.input[i]
        if nq.weight is not None and nq.weight["input"] == i:
            q = quantize_weight(self.constant(name), nq.weight["scales"], nq.weight["axis"], nq.dtype)
            scales = np.asarray(nq.weight["scales"], np.float64)
            return "const", q, scales if nq.weight["axis"] is not None else float(scales[0]), nq.dtype
        if str(i) in nq.consts:
            s = nq.consts[str(i)]
            return "const", quantize_weight(self.constant(name), [s], None, nq.dtype), float(s), nq.dtype
        q, scale, dtype = self.int_of(name)
        return "data", name, scale, dtype

    def _tensor(self, operand: tuple[str, Any, Any, str]) -> str:
        kind, value, _, _ = operand
        return self.w.const(value, hint="qconst") if kind == "const" else self.ints[value][0]

    def _operand_parts(self, operand: tuple[str, Any, Any, str], transpose: bool = False) -> list[Part]:
        kind, value, _, dtype = operand
        if kind == "const":
            return self.w.const_parts(value.T if transpose else value, dtype, "wpart")
        if transpose:
            t = self.w.op("Transpose", [self.ints[value][0]], perm=[1, 0])
            return self.w.split(t, dtype)
        return self.parts(value)

    def _bias(self, node: onnx.NodeProto, nq: NodeQuant) -> np.ndarray | None:
        """The int64 accumulator bias: the int32 bias ``<< shift``, shaped as the simulator adds it."""
        if nq.bias is None:
            return None
        b = bias_values(self.constant(nq.bias["name"]), nq.bias)
        scales = bias_scales(self.params, nq, node.input[0], b.size)
        shift = np.asarray(nq.bias.get("shift") or [0] * b.size, np.int64)
        b_q = np.clip(np.rint(b / scales), -(2**31 - 1), 2**31 - 1).astype(np.int64)
        bias = np.left_shift(b_q, shift)
        if "shape" in nq.bias:
            return bias.reshape(nq.bias["shape"])
        return bias.reshape(1, -1, 1, 1) if node.op_type == "Conv" else bias

    def _integer(self, node: onnx.NodeProto, nq: NodeQuant) -> None:
        op, out = node.op_type, nq.outputs[0]
        s_y, d_y = self._out(out)
        relu = any(self.ops.get(f) == "Relu" for f in nq.fused)
        w = self.w
        bias = self._bias(node, nq)
        skip = {nq.bias["input"]} if nq.bias is not None and "node" not in nq.bias else set()
        operands = [self._operand(node, nq, i) if i not in skip else None for i in range(len(node.input))]
        if op == "Conv":
            x, k = operands[0], operands[1]
            weight = k[1]
            group = _attr(node, "group", 1)
            attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
            acc = w.conv(
                self._operand_parts(x),
                self._operand_parts(k),
                weight.shape[1] * group,
                int(np.prod(weight.shape[2:])),
                group,
                attrs,
            )
            if bias is not None:
                acc = w.op("Add", [acc, w.const(bias, hint="bias")])
            mult = x[2] * np.asarray(k[2], np.float64) / s_y
            mult = mult.reshape(1, -1, 1, 1) if np.ndim(mult) else mult
        elif op in ("Gemm", "MatMul"):
            a, b = operands[0], operands[1]
            trans_a = op == "Gemm" and bool(_attr(node, "transA", 0))
            trans_b = op == "Gemm" and bool(_attr(node, "transB", 0))
            acc = w.matmul(
                self._operand_parts(a, trans_a), self._operand_parts(b, trans_b), self._reduction(node, a, trans_a)
            )
            if bias is not None:
                acc = w.op("Add", [acc, w.const(bias, hint="bias")])
            mult = float(a[2]) * np.asarray(b[2], np.float64) / s_y
            mult = float(mult.ravel()[0]) if mult.size == 1 else mult.reshape(-1)
        elif op == "Mul":
            a, b = (w.cast(self._tensor(o), TensorProto.INT32) for o in operands[:2])
            acc, mult = w.op("Mul", [a, b]), float(operands[0][2]) * float(operands[1][2]) / s_y
        elif op in ("Add", "Sub"):
            a, b = operands[0], operands[1]
            terms = [w.scaled(self._tensor(o), float(o[2]) / s_y) for o in (a, b)]
            q = w.requantize(w.op(op, terms), 1.0, d_y, relu, out + _INT_SUFFIX, floating=True)
            self._set_int(out, q, s_y, d_y)
            return
        elif op == "Concat":
            parts = [w.requantize(self._tensor(o), float(o[2]) / s_y, d_y, False) for o in operands]
            q = w.op("Concat", parts, output=out + _INT_SUFFIX, axis=_attr(node, "axis", 0))
            self._set_int(out, q, s_y, d_y)
            return
        else:
            raise BackendError(f"node '{node.name}': no integer kernel for {op}")
        self._set_int(out, w.requantize(acc, mult, d_y, relu, out + _INT_SUFFIX), s_y, d_y)

    def _reduction(self, node: onnx.NodeProto, a: tuple[str, Any, Any, str], transposed: bool) -> int:
        """The reduction length K of a Gemm / MatMul (a's last axis, or its first when transposed)."""
        if a[0] == "const":
            shape = list(a[1].shape)
        else:
            if self._known is None:
                self._known = self._shapes()
            shape = list(self._known.get(a[1]) or [])
        k = shape[0 if transposed else -1] if shape else None
        if not isinstance(k, int) or k <= 0:
            raise BackendError(f"node '{node.name}' ({node.op_type}): the reduction length is unknown")
        return k

    # ---------------------------------------------------------------- passthrough and float nodes

    def _passthrough(self, node: onnx.NodeProto) -> None:
        q, scale, dtype = self.int_of(node.input[0])
        others = [self.float_of(n) if n else "" for n in node.input[1:]]
        outs = [o for o in node.output if o]
        copy = onnx.NodeProto()
        copy.CopyFrom(node)
        del copy.output[:]
        if node.op_type in _ON_INTEGERS:
            copy.input[:] = [q, *others]
            copy.output.extend(o + _INT_SUFFIX for o in outs)
            self.w.nodes.append(copy)
            for o in outs:
                self._set_int(o, o + _INT_SUFFIX, scale, dtype)
            return
        copy.input[:] = [self.w.cast(q, TensorProto.FLOAT), *others]
        copy.output.extend(o + "::moved" for o in outs)
        self.w.nodes.append(copy)
        to = TensorProto.INT16 if dtype == "int16" else TensorProto.INT8
        for o in outs:
            self._set_int(o, self.w.op("Cast", [o + "::moved"], output=o + _INT_SUFFIX, to=to), scale, dtype)

    def _float(self, node: onnx.NodeProto, nq: NodeQuant | None) -> None:
        """Dequantize -> the float op -> requantize (``nq``'s outputs); without ``nq``, in float."""
        copy = onnx.NodeProto()
        copy.CopyFrom(node)
        data = set(nq.inputs) if nq is not None else set()
        copy.input[:] = [
            "" if not n else self.quantized_float_of(n) if n in data else self.float_of(n) for n in node.input
        ]
        requant = set(nq.outputs) if nq is not None else set()
        copy.output[:] = [o + "::raw" if o in requant else o for o in node.output]
        self.w.nodes.append(copy)
        for o in node.output:
            if o in requant:
                s, d = self._out(o)
                self._set_int(o, self.w.quantize(o + "::raw", s, d, output=o + _INT_SUFFIX), s, d)
            elif o:
                self.floats.add(o)

    # ---------------------------------------------------------------- the model

    def model(self, proto: onnx.ModelProto, outputs: Sequence[str], expose: bool) -> onnx.ModelProto:
        names = [self.float_of(n) for n in outputs if n not in self.initializers and n not in self.constants]
        if expose:
            names += [self.ints[n][0] for n in self.produced]
        read = {i for n in self.w.nodes for i in n.input}
        inits = [t for name, t in self.initializers.items() if name in read] + self.w.initializers
        graph = helper.make_graph(
            self.w.nodes,
            f"{proto.graph.name}_intref",
            list(self.inputs),
            [helper.make_empty_tensor_value_info(n) for n in dict.fromkeys(names)],
            initializer=inits,
        )
        model = helper.make_model(graph, opset_imports=list(proto.opset_import), ir_version=proto.ir_version)
        model.functions.extend(proto.functions)
        return model


def _shapes(proto: onnx.ModelProto, feeds: Mapping[str, np.ndarray]) -> dict[str, list[Any]]:
    """Static shapes of the segment's values for these feeds (shape inference; best effort)."""
    model = onnx.ModelProto()
    model.CopyFrom(proto)
    for i in model.graph.input:
        if i.name in feeds:
            dims = i.type.tensor_type.shape
            dims.ClearField("dim")
            for d in np.shape(feeds[i.name]):
                dims.dim.add().dim_value = int(d)
    try:
        model = onnx.shape_inference.infer_shapes(model, data_prop=True)
    except Exception:  # inference is best effort: an unknown length is refused where it matters
        pass
    shapes: dict[str, list[Any]] = {name: list(np.shape(v)) for name, v in feeds.items()}
    for info in list(model.graph.value_info) + list(model.graph.output):
        dims = info.type.tensor_type.shape.dim
        shapes.setdefault(info.name, [d.dim_value if d.HasField("dim_value") else None for d in dims])
    return shapes


class _SegmentReference:
    def __init__(self, proto: onnx.ModelProto, params: QuantParams, feeds: Mapping[str, np.ndarray], **kw: Any):
        from edgec import ir as eir

        self.translation = _Translation(proto, params, lambda: _shapes(proto, feeds))
        self.model = self.translation.model(proto, [o.name for o in proto.graph.output], kw["expose"])
        self.expose = kw["expose"]
        self.session = eir.session(
            self.model, threads=kw["threads"], optimize=False, label="integer reference", error=BackendError
        )
        self.names = [o.name for o in self.session.get_outputs()]
        self.feeds = [i.name for i in self.session.get_inputs()]

    def run(self, feeds: Mapping[str, np.ndarray], outputs: Sequence[str]) -> tuple[dict, dict]:
        values = dict(zip(self.names, self.session.run(self.names, {k: feeds[k] for k in self.feeds})))
        t = self.translation
        result = {}
        for name in outputs:
            if name in values:
                result[name] = values[name]
            elif name in feeds:
                result[name] = np.asarray(feeds[name])
            else:
                result[name] = t.constant(name)
        integers = {n: values[t.ints[n][0]] for n in t.produced} if self.expose else {}
        return result, integers


class ReferenceRunner:
    """A segment runner executing BPU segments as the integer reference.

    With ``expose`` every tensor a node makes in integers is kept after a run
    (``integers``: tensor name -> int16 / int8 array)."""

    def __init__(self, params: QuantParams, threads: int | None = 1, expose: bool = False) -> None:
        self.params, self.threads, self.expose = params, threads, expose
        self._segments: dict[int, tuple[onnx.ModelProto, _SegmentReference]] = {}
        self.integers: dict[str, np.ndarray] = {}

    def __call__(self, segment: Any, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        key = id(segment.proto)
        if key not in self._segments:
            ref = _SegmentReference(segment.proto, self.params, feeds, threads=self.threads, expose=self.expose)
            self._segments[key] = (segment.proto, ref)
        outputs, integers = self._segments[key][1].run(feeds, segment.output_names)
        self.integers.update(integers)
        return outputs

    def models(self) -> list[onnx.ModelProto]:
        """The reference graphs built so far (one per BPU segment run)."""
        return [ref.model for _, ref in self._segments.values()]


class IntegerReference:
    """A whole model with its BPU part run by the integer reference (CPU segments in float32),
    built like ``IntegerSimulator``: ``partition`` is the partition pass's result; without
    one the whole model is one BPU segment."""

    def __init__(
        self,
        model: Any,
        params: QuantParams,
        partition: PartitionResult | None = None,
        *,
        threads: int | None = 1,
        expose: bool = False,
    ) -> None:
        from edgec.backends.x5.segments import SegmentedProgram

        self.program = SegmentedProgram.of_model(model, partition)
        self.runner = ReferenceRunner(params, threads, expose)
        self.params = params

    @property
    def input_names(self) -> list[str]:
        return list(self.program.input_names)

    @property
    def integers(self) -> dict[str, np.ndarray]:
        """The last run's integers of every tensor a node made (with ``expose``)."""
        return self.runner.integers

    def run(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        return self.program.run(inputs, runner={"bpu": self.runner})


def reference_executable(artifact: Any, threads: int | None = 1) -> Any:
    """A quantized x5 artifact loaded with its BPU segments run by the integer reference:
    an ``Executable`` (``run`` gives a ``RunResult``), otherwise what ``load_executable`` gives."""
    from edgec.artifact_schema import QUANTIZATION
    from edgec.backends.x5.backend import X5Executable

    if not artifact.has_file("quantization"):
        raise BackendError(f"{artifact.path}: not quantized (no quantization.json): there is no integer reference")
    executable = X5Executable(artifact)
    data = artifact.read_json("quantization", "quantization.json", QUANTIZATION)
    executable.runner = {"bpu": ReferenceRunner(QuantParams.from_json(data["params"]), threads)}
    return executable


# --------------------------------------------------------------------------- comparison


def equal_fraction(a: np.ndarray, b: np.ndarray) -> float:
    """The share of elements of ``a`` and ``b`` that are equal (NaN equal to NaN)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return 0.0
    same = a == b
    if a.dtype.kind == "f" and b.dtype.kind == "f":
        same |= np.isnan(a) & np.isnan(b)
    return float(same.mean()) if same.size else 1.0


def compare_exact(got: Mapping[str, np.ndarray], reference: Mapping[str, np.ndarray]) -> dict[str, dict[str, Any]]:
    """Per output of ``reference``: the share of ``got``'s elements equal to it, and the element count."""
    return {
        name: {"equal": equal_fraction(got[name], ref), "elements": int(np.size(ref))}
        for name, ref in reference.items()
    }


def node_equality(
    proto: onnx.ModelProto, params: QuantParams, inputs: Mapping[str, np.ndarray], *, feed_reference: bool = True
) -> dict[str, tuple[int, int]]:
    """Per tensor a quantized node makes, in graph order: (elements where the simulator's
    integers equal the reference's, elements); ``proto`` run as one BPU segment. With
    ``feed_reference`` each simulator node reads the reference's integers (each node
    checked on its own); without, the simulator runs on its own values (end to end, every
    tensor along the way)."""
    reference = IntegerReference(proto, params)
    return program_node_equality(reference.program, params, inputs, feed_reference=feed_reference)


def program_node_equality(
    program: Any, params: QuantParams, inputs: Mapping[str, np.ndarray], *, feed_reference: bool = True
) -> dict[str, tuple[int, int]]:
    """:func:`node_equality` over each BPU segment of a ``SegmentedProgram`` (an artifact's:
    ``X5Executable.program``); every segment is fed the reference's values."""
    from edgec.backends.x5.intsim import integer_values

    runner = ReferenceRunner(params, expose=True)
    counts: dict[str, tuple[int, int]] = {}

    def check(segment: Any, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        runner.integers = {}
        outputs = runner(segment, feeds)
        ref = runner.integers
        sim = integer_values(segment.proto, params, feeds, given=ref if feed_reference else None)
        for name, r in ref.items():
            s = sim.get(name)
            equal = int(np.sum(np.asarray(s, np.float64) == r)) if s is not None and np.shape(s) == r.shape else 0
            counts[name] = (equal, int(r.size))
        return outputs

    program.run(inputs, runner={"bpu": check})
    return counts
