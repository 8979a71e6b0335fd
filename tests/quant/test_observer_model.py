"""The observer model: a few outputs whatever the number of tensors, the same ranges, and
costs that grow with the graph, not faster."""

from __future__ import annotations

import time

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper
from quant_models import as_ir

from edgec import ir as eir
from edgec.quant import QuantizeOptions, quantize_model
from edgec.quant.calibration.observer_model import FAN_IN, observer_model
from edgec.quant.calibration.run import calibrate


def chain(nodes: int, width: int = 8, dynamic: bool = False) -> onnx.ModelProto:
    """``x`` through ``nodes`` Adds of distinct constants (shapes declared when not ``dynamic``)."""
    rng = np.random.default_rng(0)
    inits = [numpy_helper.from_array(rng.uniform(-1, 1, (1, width)).astype(np.float32), f"c{i}") for i in range(nodes)]
    names = ["x"] + [f"t{i}" for i in range(nodes - 1)] + ["y"]
    graph_nodes = [helper.make_node("Add", [names[i], f"c{i}"], [names[i + 1]], name=f"add{i}") for i in range(nodes)]
    shape = ["n", width] if dynamic else [1, width]
    graph = helper.make_graph(
        graph_nodes,
        "chain",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, shape)],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    return model if dynamic else onnx.shape_inference.infer_shapes(model)


@pytest.mark.parametrize("dynamic", [False, True])
def test_ranges_come_back_through_a_few_outputs(dynamic):
    proto = chain(3 * FAN_IN + 5, dynamic=dynamic)
    tensors = [n.output[0] for n in proto.graph.node]
    before = proto.SerializeToString()
    types = dict.fromkeys(tensors, TensorProto.FLOAT)  # what the caller knows when shapes are symbolic
    with observer_model(proto, tensors, histograms=False, types=types) as (observer, layout):
        session = eir.session(observer, mem_pattern=False)
    assert proto.SerializeToString() == before  # the observers are gone after the with
    # one vector of maxima and one of minima (static shapes); a Size per tensor otherwise
    assert len(layout.names) == (2 + len(tensors) if dynamic else 2)
    x = np.random.default_rng(1).normal(size=(1, 8)).astype(np.float32)
    ranges = {t: (hi, lo, n) for t, hi, lo, n in layout.ranges(session.run(layout.names, {"x": x}))}
    plain = onnx.ModelProto()
    plain.CopyFrom(proto)
    plain.graph.output.extend(helper.make_empty_tensor_value_info(t) for t in tensors[:-1])
    values = dict(zip(tensors[:-1] + ["y"], eir.session(plain).run(tensors[:-1] + ["y"], {"x": x}), strict=True))
    for t in tensors:
        assert ranges[t] == (float(values[t].max()), float(values[t].min()), values[t].size)


def test_calibration_stats_match_numpy():
    proto = chain(100)
    data = [{"x": np.random.default_rng(i).normal(size=(1, 8)).astype(np.float32)} for i in range(3)]
    tensors = [n.output[0] for n in proto.graph.node]
    stats = calibrate(as_ir(proto), tensors, data, threads=1, proto=proto)
    consts = [numpy_helper.to_array(t) for t in proto.graph.initializer]
    for d in data:
        d["t"] = np.cumsum([d["x"], *consts], axis=0)[1:]
    for i, t in enumerate(tensors):
        per_sample = [float(np.abs(d["t"][i]).max()) for d in data]
        assert stats.absmax[t].amax == pytest.approx(max(per_sample), rel=1e-6)
        assert stats.absmax[t].sample_low == pytest.approx(min(per_sample), rel=1e-6)
        assert stats.absmax[t].elements == 8 and stats.absmax[t].samples == 3


def _seconds(nodes: int) -> float:
    model = as_ir(chain(nodes))
    best = float("inf")
    for _ in range(2):
        start = time.process_time()
        quantize_model(model, "random", QuantizeOptions(progress=False, random_samples=2))
        best = min(best, time.process_time() - start)
    return best


def test_quantize_time_grows_linearly():
    """4x the nodes costs well under 16x (quadratic) the time: the bound leaves room for noise."""
    small, large = _seconds(200), _seconds(800)
    assert large / small < 8.0, (small, large)
