"""The quantize pass: QDQ oracle, BPU-only quantization, bias range, mixed precision, methods."""

from __future__ import annotations

import math

import numpy as np
import onnx
import pytest
from quant_models import as_ir, conv_model, mlp_model, samples

from edgec import ir as eir
from edgec.errors import CalibrationError, OptionError
from edgec.passes.quantize import Quantize
from edgec.pipeline import PassContext, PassManager
from edgec.quant import QuantizeOptions, quantize_model

FAST = QuantizeOptions(progress=False, accuracy_samples=2)


def run(session, feeds):
    return session.run(None, feeds)[0]


def test_qdq_model_is_int16_opset21_and_close_to_float():
    proto = conv_model()
    result = quantize_model(as_ir(proto), samples(proto, 4), FAST)
    qdq = result.qdq
    opset = next(o.version for o in qdq.opset_import if o.domain in ("", "ai.onnx"))
    assert opset >= 21
    ops = [n.op_type for n in qdq.graph.node]
    assert ops.count("QuantizeLinear") >= 4 and "DequantizeLinear" in ops
    zero_points = [t for t in qdq.graph.initializer if t.name.endswith("__zp")]
    assert {t.data_type for t in zero_points} <= {onnx.TensorProto.INT16, onnx.TensorProto.INT32}
    biases = [t for t in qdq.graph.initializer if t.name.endswith("/bias__int")]
    assert biases and all(t.data_type == onnx.TensorProto.INT32 for t in biases)
    weights = [t for t in qdq.graph.initializer if t.name.endswith("/w1__int")]
    assert weights and all(t.data_type == onnx.TensorProto.INT16 for t in weights)
    x = samples(proto, 1, seed=9)[0]
    float_y = run(eir.session(proto, optimize="basic"), x)
    quant_y = run(eir.session(qdq, optimize="basic"), x)
    cos = float(np.dot(float_y.ravel(), quant_y.ravel()) / np.linalg.norm(float_y) / np.linalg.norm(quant_y))
    assert cos > 0.99999
    assert result.min_cosine > 0.9999 and result.per_node
    report = result.report()
    assert {"dtype", "method", "samples", "min_cosine"} <= set(report) and report["dtype"] == "int16"


def test_pass_is_an_analysis_and_leaves_the_float_model_alone():
    proto = mlp_model()
    model = as_ir(proto)
    ctx = PassContext(calibration=samples(proto, 3), options={"quantize": {"progress": "false"}})
    result = PassManager([Quantize()]).run(model, ctx)
    assert result.model is model
    analysis = ctx.analyses["quantization"]
    assert analysis.params.samples == 3 and analysis.params.method == "max"
    from edgec import ir as eir

    x = samples(proto, 1, seed=3)[0]
    np.testing.assert_array_equal(eir.run_model(model, x)["y"], run(eir.session(proto, optimize="basic"), x))
    assert result.records[0].stats["min_cosine"] == analysis.min_cosine


def test_only_bpu_nodes_are_quantized():
    model = as_ir(conv_model())
    for node in model.graph:
        node.metadata_props["edgec.unit"] = "cpu" if node.name in ("gap", "flatten", "softmax") else "bpu"
    result = quantize_model(model, samples(conv_model(), 2), FAST)
    assert "softmax" not in result.params.nodes and "gap" not in result.params.nodes
    assert "fc" in result.params.nodes and "conv1" in result.params.nodes
    # the CPU-produced input of the BPU Gemm is quantized at the boundary
    assert "f" in result.params.tensors
    ops = {n.name: n for n in result.qdq.graph.node}
    assert ops["softmax"].input[0] == "g__dq"


def test_bias_that_saturates_is_reported_or_refused():
    proto = conv_model(bias_scale=1e5)
    data = [{"x": s["x"] * 1e-3} for s in samples(proto, 2)]
    diagnostics = []
    result = quantize_model(as_ir(proto), data, FAST, diagnostics=diagnostics)
    assert result.params.fallbacks and any("does not fit int32" in d.message for d in diagnostics)
    assert max(result.params.nodes["conv1"].bias["shift"]) > 0
    raised = quantize_model(
        as_ir(proto), data, QuantizeOptions(progress=False, accuracy_samples=0, bias_overflow="raise_weight_scale")
    )
    assert any("weight scale raised" in f for f in raised.params.fallbacks)
    with pytest.raises(CalibrationError, match="does not fit int32"):
        quantize_model(as_ir(proto), data, QuantizeOptions(progress=False, accuracy_samples=0, bias_overflow="error"))
    # the fallback keeps the QDQ model close to float
    x = data[0]
    float_y, quant_y = run(eir.session(proto, optimize="basic"), x), run(eir.session(result.qdq, optimize="basic"), x)
    assert np.abs(float_y - quant_y).max() < 1e-3


def test_dtype_override_and_unknown_node():
    proto = conv_model()
    opts = QuantizeOptions(progress=False, accuracy_samples=1, dtype_override=("dwconv=int8",))
    result = quantize_model(as_ir(proto), samples(proto, 2), opts)
    assert result.params.nodes["dwconv"].dtype == "int8" and result.params.nodes["conv1"].dtype == "int16"
    assert result.params.tensors["c2"]["dtype"] == "int8"
    assert "dwconv" in result.int8_nodes
    with pytest.raises(OptionError, match="no node 'nope'"):
        quantize_model(as_ir(proto), samples(proto, 1), QuantizeOptions(progress=False, dtype_override=("nope=int8",)))
    with pytest.raises(OptionError, match="dtype must be one of"):
        quantize_model(as_ir(proto), samples(proto, 1), QuantizeOptions(progress=False, dtype_override=("fc=int4",)))


def test_cli_style_override_string_is_parsed():
    ctx = PassContext(
        calibration=samples(conv_model(), 1),
        options={"quantize": {"dtype_override": "dwconv=int8,fc=int8", "progress": "false"}},
    )
    PassManager([Quantize()]).run(as_ir(conv_model()), ctx)
    assert set(ctx.analyses["quantization"].int8_nodes) == {"dwconv", "fc"}


@pytest.mark.parametrize("method", ["percentile", "kl", "mse", "auto"])
def test_histogram_methods_and_auto(method):
    proto = mlp_model()
    # every sample calibrates (holdout off): the scales fit the samples they come from
    options = QuantizeOptions(progress=False, accuracy_samples=2, method=method, holdout=False)
    result = quantize_model(as_ir(proto), samples(proto, 4), options)
    assert all(math.isfinite(t["scale"]) and t["scale"] > 0 for t in result.params.tensors.values())
    assert result.accuracy_basis == "in-sample" and result.output_cosine > 0.999
    if method == "auto":
        assert set(result.method_scores) == {"max", "percentile", "kl", "mse"}
        assert result.params.method == max(result.method_scores, key=result.method_scores.get) or result.method_scores[
            result.params.method
        ] == max(result.method_scores.values())


def test_int8_and_sensitivity_mode():
    proto = conv_model()
    data = samples(proto, 3)
    int8 = quantize_model(as_ir(proto), data, QuantizeOptions(progress=False, accuracy_samples=2, dtype="int8"))
    int16 = quantize_model(as_ir(proto), data, FAST)
    assert int8.output_sqnr_db < int16.output_sqnr_db
    sens = quantize_model(
        as_ir(proto),
        data,
        QuantizeOptions(progress=False, accuracy_samples=2, sensitivity=True, sensitivity_min_cosine=0.9999),
    )
    assert sens.int8_nodes  # some nodes lowered
    assert sens.output_cosine >= 0.9999


def test_sensitivity_scores_in_worker_processes_are_the_same():
    """quantize.sensitivity_workers=2 scores the nodes in an edgec.sweep of 2 processes: the same
    scores and the same int8 nodes as in this process."""
    proto = conv_model()
    data = samples(proto, 3)
    opts = {"progress": False, "accuracy_samples": 2, "sensitivity": True, "sensitivity_min_cosine": 0.9999}
    here = quantize_model(as_ir(proto), data, QuantizeOptions(**opts))
    pooled = quantize_model(as_ir(proto), data, QuantizeOptions(**opts, sensitivity_workers=2))
    assert pooled.int8_nodes == here.int8_nodes
    single = {k: v for k, v in here.method_scores.items() if k.startswith("int8:")}
    assert len(single) > 1
    assert {k: pooled.method_scores[k] for k in single} == pytest.approx(single, abs=1e-9)
