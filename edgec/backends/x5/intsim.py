"""Integer execution of BPU segments: the arithmetic the BPU does, emulated exactly.

:class:`IntegerRunner` is a segment runner for :class:`~edgec.backends.x5.segments.SegmentedProgram`
(``program.run(inputs, runner={"bpu": IntegerRunner(params)})``); it executes each node
of a BPU segment as :mod:`edgec.quant` planned it (``QuantParams``):

* values inside a segment are integers (held in float64 arrays) with a scale; a float
  value entering the segment is quantized (``rint(x / s)`` in float32, round half to
  even, saturate — what ONNX QuantizeLinear does), one leaving it is dequantized;
* ``integer`` nodes (Conv, Gemm, MatMul, Add, Sub, Mul, Concat): int16 (or int8) x int16
  products summed in float64 — exact, since every partial sum is an integer below 2^53
  for any reduction shorter than 2^23 terms — the int32 bias (``<< shift``; a Conv's or
  Gemm's own, or the constant of an Add the plan folded in) added in the accumulator,
  an optional fused Relu, then requantization: multiply by
  ``s_in * s_w[c] / s_out`` (float64), round half to even, saturate to the type.
  The kernels (:mod:`edgec.backends.x5.kernels`: Winograd F(2x2, 3x3), depthwise and
  grouped convolutions without a column-matrix blow-up, banded im2col, BLAS matrix products)
  are exact by a bound checked when the weights are prepared;
* ``passthrough`` nodes move integers unchanged (their scale is the input's); they run
  on the integer values (exact in float32 up to 2^24);
* ``float`` nodes (Softmax, LayerNormalization, Sigmoid, Div, average pooling, ...) are
  modelled as the BPU's float/LUT units: dequantize -> the float32 op (the same
  onnxruntime kernel the oracle runs) -> requantize;
* nodes the plan leaves float (shape arithmetic, constants) run in onnxruntime in float.

The QDQ model (``quantized.onnx``) computes the same thing with float32 accumulation,
so the two agree to within one output step on all but a few elements (where float32
rounding crosses a rounding boundary); ``tests/quant`` checks it per model.

A segment's program is made once (:meth:`IntegerRunner.prepare`, which the x5 executable
calls at load): integer weights, the kernels' prepared weights and the onnxruntime sessions
of single nodes, so a freshly loaded executable's first run costs what later runs cost.

:class:`IntegerSimulator` runs a whole model this way (through its partition's segments,
or as one BPU segment when no partition ran).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import onnx
from onnx import helper, numpy_helper

from edgec.backends.x5.kernels import PreparedConv, conv2d_int, matmul_int
from edgec.backends.x5.threads import requested_threads, set_blas_threads
from edgec.errors import BackendError
from edgec.placement import PartitionResult
from edgec.quant import NodeQuant, QuantParams, bias_scales, bias_values, qmax, qrange

__all__ = ["IntegerRunner", "IntegerSimulator", "compare_to_oracle", "conv2d_int"]


class _Q:
    """An integer tensor (float64 holding integers) and its scale."""

    __slots__ = ("q", "scale")

    def __init__(self, q: np.ndarray, scale: float) -> None:
        self.q, self.scale = q, scale

    def dequantize(self) -> np.ndarray:
        return (self.q * self.scale).astype(np.float32)


def quantize_float(x: np.ndarray, scale: float, dtype: str) -> np.ndarray:
    """QuantizeLinear's arithmetic: float32 division, round half to even, saturate."""
    lo, hi = qrange(dtype)
    q = np.rint(np.asarray(x, np.float32) / np.float32(scale))
    return np.clip(q, lo, hi, out=q).astype(np.float64)


def integer_weights(w: np.ndarray, scales: Sequence[float], axis: int | None, dtype: str) -> np.ndarray:
    """``edgec.quant.quantize_weight``'s integers, as float64 in one pass of in-place steps."""
    limit = float(qmax(dtype))
    s = np.asarray(scales, np.float64)
    if axis is not None:
        shape = [1] * np.ndim(w)
        shape[axis] = -1
        s = s.reshape(shape)
    q = np.asarray(w, np.float64) / s
    np.rint(q, out=q)
    return np.clip(q, -limit, limit, out=q)


def _requantize(acc: np.ndarray, multiplier: np.ndarray | float, dtype: str, relu: bool) -> np.ndarray:
    acc *= multiplier
    np.rint(acc, out=acc)
    if relu:
        np.maximum(acc, 0.0, out=acc)
    lo, hi = qrange(dtype)
    return np.clip(acc, lo, hi, out=acc)


def _attr(node: onnx.NodeProto, name: str, default: Any = None) -> Any:
    for a in node.attribute:
        if a.name == name:
            return helper.get_attribute_value(a)
    return default


class _NodeSession:
    """One node run in onnxruntime (float32 ops; also integer values held exactly in float32)."""

    def __init__(self, node: onnx.NodeProto, proto: onnx.ModelProto, constants: Mapping[str, np.ndarray]) -> None:
        self.node, self.proto, self.constants = node, proto, constants
        self.session = None
        self.feeds: list[str] = []

    def _build(self, values: Mapping[str, np.ndarray]) -> None:
        self._make({n: (helper.np_dtype_to_tensor_dtype(v.dtype), list(v.shape)) for n, v in values.items()})

    def prepare(self, elem_types: Mapping[str, int]) -> None:
        """Build the session before the first run, from the element types of the values it reads."""
        reads = [n for n in self.node.input if n and n not in self.constants]
        if self.session is None and all(n in elem_types for n in reads):
            self._make({n: (elem_types[n], None) for n in reads})

    def _make(self, types: Mapping[str, tuple[int, list[int] | None]]) -> None:
        from edgec import ir as eir

        inputs, inits = [], []
        seen: set[str] = set()
        self.feeds = []
        for name in self.node.input:
            if not name or name in seen:
                continue
            seen.add(name)
            if name in types:
                inputs.append(helper.make_tensor_value_info(name, *types[name]))
                self.feeds.append(name)
            else:
                inits.append(numpy_helper.from_array(np.asarray(self.constants[name]), name))
        outputs = [helper.make_empty_tensor_value_info(o) for o in self.node.output if o]
        graph = helper.make_graph([self.node], "node", inputs, outputs, initializer=inits)
        model = helper.make_model(graph, opset_imports=list(self.proto.opset_import), ir_version=self.proto.ir_version)
        model.functions.extend(self.proto.functions)
        label = f"node '{self.node.name}' ({self.node.op_type})"
        # unoptimized: onnxruntime's NCHWc pooling kernels (its higher levels) sum in another order
        self.session = eir.session(model, threads=1, optimize=False, label=label, error=BackendError)

    def __call__(self, values: Mapping[str, np.ndarray]) -> list[np.ndarray]:
        if self.session is None:
            self._build(values)
        names = [o for o in self.node.output if o]
        results = self.session.run(names, {k: values[k] for k in self.feeds})
        return results


_SIMPLE_MOVES = {"Reshape", "Transpose", "Flatten", "Squeeze", "Unsqueeze", "Identity", "Relu"}


# --------------------------------------------------------------------------- the program of a segment


@dataclass
class _Step:
    node: onnx.NodeProto
    run: Callable[[dict[str, Any]], None]


class _SegmentProgram:
    def __init__(self, proto: onnx.ModelProto, params: QuantParams) -> None:
        self.proto, self.params = proto, params
        graph = proto.graph
        self.constants: dict[str, np.ndarray] = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
        self.steps: list[_Step] = []
        self.sessions: list[_NodeSession] = []
        for node in graph.node:
            if node.op_type == "Constant" and node.output:
                self.constants[node.output[0]] = _constant_value(node)
        self.ops = {n.name: n.op_type for n in graph.node}
        fused = {f for nq in params.nodes.values() for f in nq.fused}
        for node in graph.node:
            if node.op_type == "Constant" or node.name in fused:
                continue
            nq = params.nodes.get(node.name)
            if nq is None:
                self.steps.append(_Step(node, self._float_step(node, None)))
            elif nq.kind == "integer":
                self.steps.append(_Step(node, self._integer_step(node, nq)))
            elif nq.kind == "passthrough":
                self.steps.append(_Step(node, self._passthrough_step(node, nq)))
            else:
                self.steps.append(_Step(node, self._float_step(node, nq)))

    # ---------------------------------------------------------------- value access

    def _q(self, env: dict[str, Any], name: str) -> _Q:
        v = env[name]
        if isinstance(v, _Q):
            return v
        cached = env.get(("q", name))
        if cached is None:
            info = self.params.tensors.get(name)
            if info is None:
                raise BackendError(f"tensor '{name}' enters a quantized node but has no scale")
            cached = _Q(quantize_float(v, info["scale"], info["dtype"]), float(info["scale"]))
            env[("q", name)] = cached
        return cached

    def _f(self, env: dict[str, Any], name: str) -> np.ndarray:
        if name in env:
            v = env[name]
            return v.dequantize() if isinstance(v, _Q) else v
        return self.constants[name]

    def _out(self, name: str) -> tuple[float, str]:
        info = self.params.tensors[name]
        return float(info["scale"]), str(info["dtype"])

    # ---------------------------------------------------------------- steps

    def _integer_step(self, node: onnx.NodeProto, nq: NodeQuant) -> Callable[[dict[str, Any]], None]:
        op = node.op_type
        out_name = nq.outputs[0]
        s_y, d_y = self._out(out_name)
        relu = any(self.ops.get(f) == "Relu" for f in nq.fused)
        operands: list[Any] = []  # per input: ("data", name) or ("const", int array, scales, axis)
        for i, name in enumerate(node.input):
            if not name:
                operands.append(None)
                continue
            if nq.weight is not None and nq.weight["input"] == i:
                w = integer_weights(self.constants[name], nq.weight["scales"], nq.weight["axis"], nq.dtype)
                operands.append(("const", w, np.asarray(nq.weight["scales"], np.float64), nq.weight["axis"]))
            elif str(i) in nq.consts:
                s = nq.consts[str(i)]
                qc = integer_weights(self.constants[name], [s], None, nq.dtype)
                operands.append(("const", qc, np.asarray([s]), None))
            elif nq.bias is not None and "node" not in nq.bias and i == nq.bias["input"]:
                operands.append(("bias", name))
            else:
                operands.append(("data", name))

        def value(env: dict[str, Any], i: int) -> tuple[np.ndarray, np.ndarray | float]:
            kind = operands[i]
            if kind[0] == "const":
                return kind[1], kind[2] if kind[3] is not None else float(kind[2][0])
            qv = self._q(env, kind[1])
            return qv.q, qv.scale

        bias_int = None
        if nq.bias is not None:  # the node's own bias input, or the constant of the Add it folds in
            b = bias_values(self.constants[nq.bias["name"]], nq.bias)
            bs = bias_scales(self.params, nq, node.input[0], b.size)
            shift = np.asarray(nq.bias.get("shift") or [0] * b.size, np.float64)
            b_q = np.clip(np.rint(b / bs), -(2**31 - 1), 2**31 - 1)
            bias_int = b_q * 2.0**shift  # what the accumulator adds
            if "shape" in nq.bias:  # a folded Add's: broadcast as its constant was
                bias_int = bias_int.reshape(nq.bias["shape"])
            elif op == "Conv":
                bias_int = bias_int[None, :, None, None]

        if op == "Conv":
            geometry = {
                "strides": _attr(node, "strides", [1, 1]),
                "pads": _attr(node, "pads", [0, 0, 0, 0]),
                "dilations": _attr(node, "dilations", [1, 1]),
                "group": _attr(node, "group", 1),
            }
            kernel = None
            if operands[1][0] == "const":  # the weights prepared once: the kernel chosen, transformed
                x_dtype = self.params.tensors.get(node.input[0], {}).get("dtype", nq.dtype)
                kernel = PreparedConv(operands[1][1], **geometry, x_bound=-float(qrange(x_dtype)[0]))

            def run(env: dict[str, Any]) -> None:
                x, s_x = value(env, 0)
                w, s_w = value(env, 1)
                acc = kernel(x) if kernel is not None else conv2d_int(x, w, **geometry)
                if bias_int is not None:
                    acc = acc + bias_int
                mult = s_x * np.asarray(s_w, np.float64) / s_y
                mult = mult[None, :, None, None] if np.ndim(mult) else mult
                env[out_name] = _Q(_requantize(acc, mult, d_y, relu), s_y)

            return run

        if op in ("Gemm", "MatMul"):
            trans_a = op == "Gemm" and _attr(node, "transA", 0)
            trans_b = op == "Gemm" and _attr(node, "transB", 0)

            def run(env: dict[str, Any]) -> None:
                a, s_a = value(env, 0)
                b, s_b = value(env, 1)
                if trans_a:
                    a = a.T
                if trans_b:
                    b = b.T
                acc = matmul_int(a, b)
                if bias_int is not None:
                    acc = acc + bias_int
                s_b = np.asarray(s_b, np.float64)
                # per-channel weight scales run along the output's last axis
                mult = float(s_a) * s_b / s_y
                mult = float(mult.ravel()[0]) if mult.size == 1 else mult.reshape(-1)
                env[out_name] = _Q(_requantize(acc, mult, d_y, relu), s_y)

            return run

        if op in ("Add", "Sub", "Mul"):

            def run(env: dict[str, Any]) -> None:
                a, s_a = value(env, 0)
                b, s_b = value(env, 1)
                if op == "Mul":
                    acc = a * b
                    acc = _requantize(acc, float(s_a) * float(s_b) / s_y, d_y, relu)
                else:
                    acc = a * (float(s_a) / s_y)
                    if op == "Add":
                        acc = acc + b * (float(s_b) / s_y)
                    else:
                        acc = acc - b * (float(s_b) / s_y)
                    acc = _requantize(acc, 1.0, d_y, relu)
                env[out_name] = _Q(acc, s_y)

            return run

        if op == "Concat":
            axis = _attr(node, "axis", 0)

            def run(env: dict[str, Any]) -> None:
                parts = []
                for i in range(len(node.input)):
                    q, s = value(env, i)
                    parts.append(_requantize(q.copy(), float(s) / s_y, d_y, False))
                env[out_name] = _Q(np.concatenate(parts, axis=axis), s_y)

            return run
        raise BackendError(f"node '{node.name}': no integer kernel for {op}")

    def _passthrough_step(self, node: onnx.NodeProto, nq: NodeQuant) -> Callable[[dict[str, Any]], None]:
        op = node.op_type
        data = node.input[0]
        session = _NodeSession(node, self.proto, self.constants)
        if op not in _SIMPLE_MOVES:
            self.sessions.append(session)
        outs = [o for o in node.output if o]

        def other(env: dict[str, Any], name: str) -> np.ndarray:
            return self._f(env, name)

        def run(env: dict[str, Any]) -> None:
            qv = self._q(env, data)
            if op in _SIMPLE_MOVES:
                results = [_simple_move(node, qv.q, [other(env, n) for n in node.input[1:] if n])]
            else:
                values = {data: qv.q.astype(np.float32)}
                for n in node.input[1:]:
                    if n and n in env:
                        values[n] = other(env, n)
                results = [r.astype(np.float64) if r.dtype == np.float32 else r for r in session(values)]
            for name, r in zip(outs, results, strict=True):
                env[name] = _Q(r, qv.scale) if name in self.params.tensors else r

        return run

    def _float_step(self, node: onnx.NodeProto, nq: NodeQuant | None) -> Callable[[dict[str, Any]], None]:
        session = _NodeSession(node, self.proto, self.constants)
        self.sessions.append(session)
        outs = [o for o in node.output if o]
        requant = set(nq.outputs) if nq is not None else set()
        data = set(nq.inputs) if nq is not None else set()  # read quantized, even when they arrive in float

        def run(env: dict[str, Any]) -> None:
            values = {n: self._q(env, n).dequantize() if n in data else self._f(env, n) for n in node.input if n in env}
            for name, r in zip(outs, session(values), strict=True):
                if name in requant:
                    s, d = self._out(name)
                    env[name] = _Q(quantize_float(r, s, d), s)
                else:
                    env[name] = r

        return run

    def prepare_sessions(self) -> None:
        """Build the onnxruntime sessions of the float and passthrough nodes now (not on the first run)."""
        if not self.sessions:
            return
        source = self.proto.graph
        graph = helper.make_graph(  # the initializers as typed inputs: no weight data to copy
            list(source.node),
            source.name,
            [*source.input, *(helper.make_tensor_value_info(t.name, t.data_type, t.dims) for t in source.initializer)],
            list(source.output),
        )
        model = helper.make_model(graph, opset_imports=list(self.proto.opset_import), ir_version=self.proto.ir_version)
        model.functions.extend(self.proto.functions)
        try:
            graph = onnx.shape_inference.infer_shapes(model, strict_mode=False).graph
        except Exception:  # best effort: sessions whose input types stay unknown are built on first use
            pass
        types = {
            v.name: v.type.tensor_type.elem_type
            for v in [*graph.input, *graph.value_info, *graph.output]
            if v.type.HasField("tensor_type") and v.type.tensor_type.elem_type
        }
        for session in self.sessions:
            session.prepare(types)

    # ---------------------------------------------------------------- run

    def run(self, feeds: Mapping[str, np.ndarray], outputs: Sequence[str]) -> dict[str, np.ndarray]:
        env: dict[Any, Any] = dict(feeds)
        for step in self.steps:
            step.run(env)
        result = {}
        for name in outputs:
            v = env[name] if name in env else self.constants[name]
            result[name] = v.dequantize() if isinstance(v, _Q) else v
        return result


def _constant_value(node: onnx.NodeProto) -> np.ndarray:
    for a in node.attribute:
        if a.name == "value":
            return numpy_helper.to_array(a.t)
        if a.name == "value_float":
            return np.asarray(a.f, np.float32)
        if a.name == "value_floats":
            return np.asarray(list(a.floats), np.float32)
        if a.name == "value_int":
            return np.asarray(a.i, np.int64)
        if a.name == "value_ints":
            return np.asarray(list(a.ints), np.int64)
    raise BackendError(f"Constant node '{node.name}' has no supported value attribute")


def _simple_move(node: onnx.NodeProto, x: np.ndarray, args: list[np.ndarray]) -> np.ndarray:
    op = node.op_type
    if op == "Identity":
        return x
    if op == "Relu":
        return np.maximum(x, 0.0)
    if op == "Transpose":
        perm = _attr(node, "perm")
        return np.ascontiguousarray(np.transpose(x, perm))
    if op == "Reshape":
        shape = [int(d) for d in args[0]]
        if not _attr(node, "allowzero", 0):
            shape = [x.shape[i] if d == 0 else d for i, d in enumerate(shape)]
        return x.reshape(shape)
    if op == "Flatten":
        axis = _attr(node, "axis", 1)
        axis = axis if axis >= 0 else x.ndim + axis
        return x.reshape(int(np.prod(x.shape[:axis], dtype=np.int64)), -1)
    if op == "Squeeze":
        axes = [int(a) for a in args[0]] if args else _attr(node, "axes")
        return np.squeeze(x, axis=tuple(axes)) if axes is not None else np.squeeze(x)
    if op == "Unsqueeze":
        axes = [int(a) for a in args[0]] if args else list(_attr(node, "axes"))
        out_rank = x.ndim + len(axes)
        for a in sorted(a if a >= 0 else a + out_rank for a in axes):
            x = np.expand_dims(x, a)
        return x
    raise AssertionError(op)


# --------------------------------------------------------------------------- runner and simulator


class IntegerRunner:
    """A :class:`~edgec.backends.x5.segments.SegmentRunner` executing BPU segments in integers."""

    def __init__(self, params: QuantParams) -> None:
        self.params = params
        self._programs: dict[int, tuple[onnx.ModelProto, _SegmentProgram]] = {}

    def program(self, segment: Any) -> _SegmentProgram:
        key = id(segment.proto)
        if key not in self._programs:
            self._programs[key] = (segment.proto, _SegmentProgram(segment.proto, self.params))
        return self._programs[key][1]

    def prepare(self, segments: Sequence[Any]) -> None:
        """Everything a run needs, made now: integer weights (and their transforms) and node sessions,
        so the first run costs what later runs cost."""
        for segment in segments:
            self.program(segment).prepare_sessions()

    def __call__(self, segment: Any, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        return self.program(segment).run(feeds, segment.output_names)


class IntegerSimulator:
    """A whole model with its BPU part in integer arithmetic (CPU segments in float32).

    ``partition`` is the partition pass's result; without one the whole model is one
    BPU segment (nodes the plan does not quantize then run in float).
    """

    def __init__(self, model: Any, params: QuantParams, partition: PartitionResult | None = None) -> None:
        from edgec.backends.x5.segments import SegmentedProgram

        self.program = SegmentedProgram.of_model(model, partition)
        self.runner = IntegerRunner(params)
        self.params = params
        self.threads = set_blas_threads(requested_threads())  # EDGEC_THREADS, else the BLAS default

    @property
    def input_names(self) -> list[str]:
        return list(self.program.input_names)

    def run(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        return self.program.run(inputs, runner={"bpu": self.runner})


def compare_to_oracle(
    sim_outputs: Mapping[str, np.ndarray], oracle_outputs: Mapping[str, np.ndarray], params: QuantParams
) -> dict[str, dict[str, float]]:
    """Per output: the share of elements within one output step of the oracle, and the max error in steps."""
    result = {}
    for name, ref in oracle_outputs.items():
        ref = np.asarray(ref, np.float64)
        sim = np.asarray(sim_outputs[name], np.float64)
        info = params.tensors.get(name)
        if info:  # a quantized output: compare the integers both dequantized
            step = float(info["scale"])
            diff = np.abs(np.rint(sim / step) - np.rint(ref / step))
        else:
            step = max(float(np.abs(ref).max()), 1e-30) / float(qmax("int16"))
            diff = np.abs(sim - ref) / step
        result[name] = {
            "within_one_step": float(np.mean(diff <= 1.0 + 1e-6)),
            "max_steps": float(diff.max()),
            "step": step,
            "elements": int(diff.size),
        }
    return result


def per_node_match(
    proto: onnx.ModelProto, result: Any, inputs: Mapping[str, np.ndarray], feed_oracle: bool = True
) -> dict[str, tuple[int, int]]:
    """Each quantized node fed the oracle's own inputs: per output, in graph order,
    (elements within one step of the oracle, elements). ``result`` is the quantize pass's
    QuantizationResult. With ``feed_oracle=False`` the simulator runs on its own values
    throughout (end to end: how per-node differences compound along the graph)."""
    from edgec import ir as eir
    from edgec.quant import build_qdq

    qdq, dq = build_qdq(proto, result.params, extra_outputs=True)
    oracle = eir.oracle_session(qdq)
    names = [o.name for o in oracle.get_outputs()]
    values = dict(zip(names, oracle.run(names, dict(inputs))))
    program = _SegmentProgram(proto, result.params)
    env = dict(inputs)
    counts: dict[str, tuple[int, int]] = {}
    for step in program.steps:
        for name in step.node.input if feed_oracle else ():
            if name in dq and dq[name] in values and name in result.params.tensors:
                scale = result.params.tensors[name]["scale"]
                env[name] = _Q(np.rint(values[dq[name]].astype(np.float64) / scale), scale)
        step.run(env)
        planned = result.params.nodes.get(step.node.name)
        for name in dict.fromkeys([*step.node.output, *(planned.outputs if planned else [])]):  # fused outputs too
            v = env.get(name)
            if isinstance(v, _Q) and name in dq and dq[name] in values:
                steps = np.abs(v.q - np.rint(values[dq[name]].astype(np.float64) / v.scale))
                counts[name] = (int(np.sum(steps <= 1.0 + 1e-6)), int(steps.size))
    return counts


def integer_values(proto: onnx.ModelProto, params: QuantParams, inputs: Mapping, given: Mapping | None = None) -> dict:
    """The integers of every tensor a quantized node makes (``proto`` run as one BPU segment);
    with ``given`` (tensor -> integers) each node reads those for its inputs instead of its own."""
    env: dict[Any, Any] = dict(inputs)
    values = {}
    for step in _SegmentProgram(proto, params).steps:
        for name in [n for n in step.node.input if given and n in given and n in params.tensors]:
            env[name] = _Q(np.asarray(given[name], np.float64), params.scale(name))
        step.run(env)
        planned = params.nodes.get(step.node.name)
        for name in [*step.node.output, *(planned.outputs if planned else ())]:
            if isinstance(env.get(name), _Q):
                values[name] = env[name].q
    return values
