"""The exact integer reference (``edgec.backends.x5.intref``) and the simulator: equal, bit for bit.

The reference computes the simulator's arithmetic a second way, on onnxruntime's integer
kernels (MatMulInteger / ConvInteger on 8-bit parts). On every op kind edgec quantizes
(the cases of ``test_oracle``), small models and a tiny ACT, every output and every
tensor a quantized node makes are equal in both, per node (each simulator node fed the
reference's integers) and end to end (each on its own values)."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper
from quant_models import as_ir, conv_model, mlp_model, samples
from test_oracle import CASES, Case, _model, _samples

from edgec import ir as eir
from edgec.backends.x5.intref import IntegerReference, compare_exact, node_equality
from edgec.backends.x5.intref_graph import GraphWriter, Part, max_terms, split_int
from edgec.backends.x5.intsim import IntegerSimulator
from edgec.quant import QuantizeOptions, quantize_model


def _run(writer: GraphWriter, inputs: dict[str, np.ndarray], output: str) -> np.ndarray:
    graph = helper.make_graph(
        writer.nodes,
        "k",
        [helper.make_tensor_value_info(k, TensorProto.INT16, list(v.shape)) for k, v in inputs.items()],
        [helper.make_empty_tensor_value_info(output)],
        initializer=writer.initializers,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    return eir.session(model, optimize=False).run([output], inputs)[0]


def test_parts_rebuild_the_integers():
    q = np.arange(-32768, 32768, dtype=np.int64)
    rebuilt = sum((v.astype(np.int64) - zp) << shift for v, zp, shift in split_int(q, "int16"))
    np.testing.assert_array_equal(rebuilt, q)
    q8 = np.arange(-128, 128)
    ((v, zp, shift),) = split_int(q8, "int8")
    np.testing.assert_array_equal(v.astype(np.int64) - zp, q8)
    writer = GraphWriter()
    hi, lo = writer.split("x", "int16")
    assert (hi.zero_point, hi.shift, lo.zero_point, lo.shift) == (128, 8, 0, 0)
    out = writer.combine([(hi.name, 8), (lo.name, 0)])  # 256 * (x_hi + 128) + x_lo, as onnxruntime makes them
    np.testing.assert_array_equal(_run(writer, {"x": q.astype(np.int16)}, out) - 32768, q)


def test_reduction_bound():
    lo, hi = Part("lo", 0, 0), Part("hi", 128, 8)
    assert (max_terms(lo, lo), max_terms(hi, lo), max_terms(hi, hi)) == (33025, 65793, 131071)
    assert max_terms(lo, lo) * 255 * 255 <= 2**31 - 1 < (max_terms(lo, lo) + 1) * 255 * 255


@pytest.mark.parametrize("k", [33025, 40000])
def test_matmul_is_exact_at_and_beyond_one_int32_sum(k):
    """At the extremes (every low half 255, every high half -128) the int32 partial sums
    sit at their bound; beyond it the reduction is split and summed in int64."""
    rng = np.random.default_rng(0)
    a = np.full((2, k), -1, np.int16)  # x_hi = -1, x_lo = 255
    a[1] = rng.integers(-32768, 32768, k)
    b = np.stack([np.full(k, -1), np.full(k, -32768), rng.integers(-32767, 32768, k)], axis=1).astype(np.int16)
    writer = GraphWriter()
    out = writer.matmul(writer.split("a", "int16"), writer.const_parts(b, "int16", "b"), k)
    np.testing.assert_array_equal(_run(writer, {"a": a}, out), a.astype(np.int64) @ b.astype(np.int64))


def test_conv_is_exact_beyond_one_int32_sum():
    """A 3x3 conv over 4000 channels (36000 terms) split along its input channels."""
    rng = np.random.default_rng(1)
    x = rng.integers(-32768, 32768, (1, 4000, 3, 3)).astype(np.int16)
    x[0, :, 0, 0] = -1
    w = rng.integers(-32767, 32768, (2, 4000, 3, 3)).astype(np.int16)
    w[0] = -1
    writer = GraphWriter()
    attrs = {"pads": [1, 1, 1, 1]}
    out = writer.conv(writer.split("x", "int16"), writer.const_parts(w, "int16", "w"), 4000, 9, 1, attrs)
    got = _run(writer, {"x": x}, out)
    xp = np.pad(x.astype(np.int64), ((0, 0), (0, 0), (1, 1), (1, 1)))
    expected = np.einsum("ncij,mcij->nm", xp[:, :, 0:3, 0:3], w.astype(np.int64))
    np.testing.assert_array_equal(got[:, :, 0, 0], expected)


def _assert_equal(
    proto: onnx.ModelProto, params, inputs: list[dict[str, np.ndarray]], label: str, modes=(True, False)
) -> None:
    sim, ref = IntegerSimulator(proto, params), IntegerReference(proto, params)
    for x in inputs:
        match = compare_exact(sim.run(x), ref.run(x))
        assert all(m["equal"] == 1.0 for m in match.values()), (label, match)
    for feed in modes:
        counts = node_equality(proto, params, inputs[0], feed_reference=feed)
        assert counts, label
        unequal = {k: f"{e}/{t}" for k, (e, t) in counts.items() if e != t}
        assert not unequal, (label, "fed the reference" if feed else "end to end", unequal)


@pytest.mark.parametrize("dtype", ["int16", "int8"])
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_every_op_kind_equals_the_reference(case, dtype):
    model = _model(case)
    result = quantize_model(
        as_ir(model), _samples(case, 4, seed=0), QuantizeOptions(progress=False, accuracy_samples=0, dtype=dtype)
    )
    assert "op" in result.params.nodes
    _assert_equal(model, result.params, _samples(case, 3, seed=5), case.id)


@pytest.mark.parametrize(
    "case",
    [
        Case("GlobalAveragePool", inputs=((1, 2048, 7, 7),)),
        Case("AveragePool", {"kernel_shape": [3, 3], "pads": [1, 1, 1, 1]}, inputs=((1, 64, 28, 28),)),
    ],
    ids=lambda c: c.op,
)
def test_pooling_over_many_channels_equals_the_reference(case):
    """Many channels: onnxruntime's optimizer would run its NCHWc pooling kernels here, which sum
    in another order; the simulator's float nodes run the plain kernel, as the reference does."""
    model = _model(case)
    result = quantize_model(
        as_ir(model), _samples(case, 4, seed=0), QuantizeOptions(progress=False, accuracy_samples=0)
    )
    _assert_equal(model, result.params, _samples(case, 2, seed=5), case.op)


@pytest.mark.parametrize("op", ["Tanh", "Softmax", "LayerNormalization"])
def test_a_float_node_reads_a_float_input_quantized(op):
    """A float node whose input enters the BPU in float reads it quantized (the plan's
    arithmetic, and the QDQ model's): the one-op graph's output is the oracle's, exactly."""
    case = next(c for c in CASES if c.id == op)
    model = _model(case)
    result = quantize_model(
        as_ir(model), _samples(case, 4, seed=0), QuantizeOptions(progress=False, accuracy_samples=0)
    )
    oracle = eir.oracle_session(result.qdq)
    x = _samples(case, 1, seed=5)[0]
    np.testing.assert_array_equal(IntegerSimulator(model, result.params).run(x)["y0"], oracle.run(["y0"], x)[0])


@pytest.mark.parametrize(
    "make,dtype", [(conv_model, "int16"), (mlp_model, "int16"), (conv_model, "int8"), (mlp_model, "int8")]
)
def test_small_models_equal_the_reference(make, dtype):
    proto = make()
    result = quantize_model(
        as_ir(proto), samples(proto, 4), QuantizeOptions(progress=False, accuracy_samples=0, dtype=dtype)
    )
    _assert_equal(proto, result.params, samples(proto, 3, seed=11), make.__name__)


def test_partitioned_program_equals_the_reference():
    from edgec.backends.x5.ops import X5OperatorSupport
    from edgec.passes.partition import Partition
    from edgec.pipeline import PassContext, PassManager

    proto = conv_model()
    model = as_ir(proto)
    ctx = PassContext(options={"partition": {"cost_aware": "false"}})
    PassManager([Partition(support=X5OperatorSupport())]).run(model, ctx)
    partition = ctx.analyses["partition"]
    result = quantize_model(model, samples(proto, 3), QuantizeOptions(progress=False, accuracy_samples=0))
    sim = IntegerSimulator(model, result.params, partition)
    ref = IntegerReference(model, result.params, partition)
    assert len(ref.program.segments) > 1
    for x in samples(proto, 2, seed=4):
        assert compare_exact(sim.run(x), ref.run(x)) == {"y": {"equal": 1.0, "elements": 5}}


@pytest.mark.parametrize("dtype", ["int16", "int8"])
def test_tiny_act_equals_the_reference(tiny_act, dtype):
    model = eir.load_model(tiny_act)
    result = quantize_model(
        model, "random", QuantizeOptions(progress=False, accuracy_samples=0, random_samples=4, dtype=dtype)
    )
    # end to end, every tensor: where all are equal, each node was also fed equal inputs
    _assert_equal(onnx.load(tiny_act), result.params, [eir.random_inputs(model, seed=5)], "tiny act", (False,))
