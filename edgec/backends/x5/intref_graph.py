"""The integer kernels of the exact reference (:mod:`edgec.backends.x5.intref`), as ONNX nodes.

An int16 operand is split into 8-bit halves, ``x = 256 * x_hi + x_lo`` with ``x_hi`` in
[-128, 127] (``floor(x / 256)``) and ``x_lo`` in [0, 255]; an int8 operand is one part.
Every part is fed to onnxruntime as **uint8**: ``x_lo`` as is, ``x_hi`` (and an int8
operand) offset by 128 with zero point 128. uint8 x uint8 is the one integer GEMM that
onnxruntime computes exactly on every CPU: its u8 x s8 kernel on AVX2 without VNNI adds
products pairwise in saturating int16 (``vpmaddubsw``), which gives wrong sums.

``MatMulInteger`` / ``ConvInteger`` then sum ``(a - za) * (b - zb)`` over the reduction in
int32; each of the (up to) four partial sums is cast to int64 and the four are combined
there, ``65536 * hh + 256 * (hl + lh) + ll``. A partial sum fits int32 when

    K * max|a_part| * max|b_part| <= 2^31 - 1,

max|part| being 128 for a high half (and an int8 operand), 255 for a low half: for int16
x int16 the low x low product (255^2 = 65025 per term) sets the bound at
``K <= 33025`` terms (high x high: 131071, high x low: 65793). Longer reductions are split
into chunks of at most that many terms (a MatMul along K, a Conv along its input
channels), each chunk its own kernel call, the chunks summed in int64.

Requantization is the simulator's rule: the int64 accumulator (bias included) cast to
float64 (exact below 2^53), times ``s_in * s_w[c] / s_out`` (float64), ``Round`` (half to
even), an optional Relu, saturation to the type, cast.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from edgec.errors import BackendError
from edgec.quant import qrange

__all__ = ["INT32_LIMIT", "GraphWriter", "Part", "max_terms"]

INT32_LIMIT = 2**31 - 1
_ONNX = {"int8": TensorProto.INT8, "int16": TensorProto.INT16}


@dataclass(frozen=True)
class Part:
    """One 8-bit part of an operand: a uint8 tensor (name), its zero point, its weight 2^shift."""

    name: str
    zero_point: int  # 0 (a low half) or 128 (a high half, an int8 operand)
    shift: int  # 8 for a high half of an int16, else 0

    @property
    def magnitude(self) -> int:
        """The largest |value - zero_point| of the part."""
        return 128 if self.zero_point else 255


def max_terms(a: Part, b: Part) -> int:
    """The longest reduction whose int32 partial sum of ``a`` x ``b`` cannot overflow."""
    return INT32_LIMIT // (a.magnitude * b.magnitude)


def split_int(q: np.ndarray, dtype: str) -> list[tuple[np.ndarray, int, int]]:
    """A constant integer array as uint8 parts: (values, zero point, shift)."""
    q = np.asarray(q, np.int64)
    if dtype == "int8":
        return [((q + 128).astype(np.uint8), 128, 0)]
    hi = np.floor_divide(q, 256)
    return [((hi + 128).astype(np.uint8), 128, 8), ((q - 256 * hi).astype(np.uint8), 0, 0)]


class GraphWriter:
    """Collects the nodes and initializers of one reference graph, with unique names."""

    def __init__(self, prefix: str = "ref") -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []
        self._prefix = prefix
        self._count = 0
        self._consts: dict[tuple[Any, ...], str] = {}

    def fresh(self, hint: str) -> str:
        self._count += 1
        return f"{self._prefix}::{hint}::{self._count}"

    def const(self, value: np.ndarray | float | int, dtype: Any = None, hint: str = "c") -> str:
        array = np.asarray(value, dtype)
        key = (array.dtype.str, array.shape, array.tobytes()) if array.size <= 64 else None
        if key is not None and key in self._consts:
            return self._consts[key]
        name = self.fresh(hint)
        self.initializers.append(numpy_helper.from_array(array, name))
        if key is not None:
            self._consts[key] = name
        return name

    def op(self, op_type: str, inputs: Sequence[str], hint: str | None = None, output: str | None = None, **attrs):
        out = output or self.fresh(hint or op_type)
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], name=self.fresh(op_type), **attrs))
        return out

    def cast(self, name: str, to: int) -> str:
        return self.op("Cast", [name], "cast", to=to)

    # ---------------------------------------------------------------- quantized values

    def quantize(self, x: str, scale: float, dtype: str, output: str | None = None) -> str:
        """QuantizeLinear's arithmetic: float32 ``x / scale``, round half to even, saturate."""
        lo, hi = qrange(dtype)
        x = self.cast(x, TensorProto.FLOAT)
        q = self.op("Round", [self.op("Div", [x, self.const(scale, np.float32)])])
        q = self.op("Min", [self.op("Max", [q, self.const(lo, np.float32)]), self.const(hi, np.float32)])
        return self.op("Cast", [q], output=output, to=_ONNX[dtype])

    def dequantize(self, q: str, scale: float, output: str | None = None) -> str:
        """``q * scale`` in float64, rounded to float32 (the simulator's dequantize)."""
        x = self.op("Mul", [self.cast(q, TensorProto.DOUBLE), self.const(scale, np.float64)])
        return self.op("Cast", [x], output=output, to=TensorProto.FLOAT)

    def requantize(
        self,
        acc: str,
        multiplier: np.ndarray | float,
        dtype: str,
        relu: bool,
        output: str | None = None,
        *,
        floating: bool = False,
    ) -> str:
        """float64 ``acc * multiplier``, round half to even, Relu, saturate, cast to ``dtype``.
        ``acc`` is int64 (cast to float64: exact below 2^53), or float64 when ``floating``."""
        lo, hi = qrange(dtype)
        if not floating:
            acc = self.cast(acc, TensorProto.DOUBLE)
        y = self.op("Round", [self.op("Mul", [acc, self.const(multiplier, np.float64, "mult")])])
        y = self.op("Max", [y, self.const(0.0 if relu else lo, np.float64)])
        y = self.op("Min", [y, self.const(hi, np.float64)])
        return self.op("Cast", [y], output=output, to=_ONNX[dtype])

    def scaled(self, q: str, multiplier: float) -> str:
        """``q`` (integers) times a float64 multiplier, in float64 (an Add's, a Concat's rescale)."""
        return self.op("Mul", [self.cast(q, TensorProto.DOUBLE), self.const(multiplier, np.float64)], "scaled")

    # ---------------------------------------------------------------- 8-bit parts

    def split(self, q: str, dtype: str) -> list[Part]:
        """A runtime int16/int8 tensor as uint8 parts (see the module docstring)."""
        wide = self.cast(q, TensorProto.INT32)
        if dtype == "int8":
            u = self.op("Add", [wide, self.const(128, np.int32)])
            return [Part(self.cast(u, TensorProto.UINT8), 128, 0)]
        u = self.op("Add", [wide, self.const(32768, np.int32)])  # 256 * (x_hi + 128) + x_lo, in [0, 65535]
        hi = self.op("Div", [u, self.const(256, np.int32)])  # non-negative: Div is floor
        lo = self.op("Sub", [u, self.op("Mul", [hi, self.const(256, np.int32)])])
        return [Part(self.cast(hi, TensorProto.UINT8), 128, 8), Part(self.cast(lo, TensorProto.UINT8), 0, 0)]

    def const_parts(self, q: np.ndarray, dtype: str, hint: str) -> list[Part]:
        return [Part(self.const(v, hint=hint), zp, shift) for v, zp, shift in split_int(q, dtype)]

    def combine(self, terms: list[tuple[str, int]]) -> str:
        """The int64 sum of int32 partial sums, each times 2^shift."""
        total = None
        for name, shift in terms:
            v = self.cast(name, TensorProto.INT64)
            if shift:
                v = self.op("Mul", [v, self.const(1 << shift, np.int64)])
            total = v if total is None else self.op("Add", [total, v])
        assert total is not None
        return total

    def _zero_point(self, part: Part) -> str:
        return self.const(part.zero_point, np.uint8, "zp") if part.zero_point else ""

    def matmul(self, a: list[Part], b: list[Part], k: int) -> str:
        """int64 ``a @ b`` (numpy matmul semantics) from MatMulInteger over the parts."""
        chunk = min(max_terms(pa, pb) for pa in a for pb in b)
        terms = []
        for start in range(0, k, chunk):
            stop = min(k, start + chunk)
            for pa in a:
                for pb in b:
                    xa, xb = pa.name, pb.name
                    if k > chunk:
                        xa = self._slice(xa, start, stop, -1)
                        xb = self._slice(xb, start, stop, -2)
                    y = self.op("MatMulInteger", [xa, xb, self._zero_point(pa), self._zero_point(pb)], "mm")
                    terms.append((y, pa.shift + pb.shift))
        return self.combine(terms)

    def conv(self, x: list[Part], w: list[Part], channels: int, taps: int, group: int, attrs: dict[str, Any]) -> str:
        """int64 convolution from ConvInteger over the parts (pads read as the zero point: 0)."""
        chunk = min(max_terms(px, pw) for px in x for pw in w)
        per_group = channels // group * taps
        if per_group > chunk and (group > 1 or taps > chunk):
            raise BackendError(f"a {per_group}-term grouped convolution is longer than one exact int32 sum ({chunk})")
        step = channels if per_group <= chunk else chunk // taps
        terms = []
        for start in range(0, channels, step):
            stop = min(channels, start + step)
            for px in x:
                for pw in w:
                    xs, ws = px.name, pw.name
                    if step < channels:
                        xs, ws = self._slice(xs, start, stop, 1), self._slice(ws, start, stop, 1)
                    y = self.op("ConvInteger", [xs, ws, self._zero_point(px), self._zero_point(pw)], "conv", **attrs)
                    terms.append((y, px.shift + pw.shift))
        return self.combine(terms)

    def _slice(self, name: str, start: int, stop: int, axis: int) -> str:
        args = [self.const([start], np.int64), self.const([stop], np.int64), self.const([axis], np.int64)]
        return self.op("Slice", [name, *args], "chunk")
