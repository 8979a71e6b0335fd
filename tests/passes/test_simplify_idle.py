"""simplify skips onnxsim's quadratic passes only when they have nothing to rewrite."""

from __future__ import annotations

import numpy as np
from onnx import TensorProto, helper, numpy_helper

from edgec.passes.simplify import _LAYER_NORM_PASS, _UNIT_PASS, _idle_passes


def _model(nodes, inits):
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
        inits,
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def _const(name, values):
    return numpy_helper.from_array(np.asarray(values, np.float32).reshape(1, 4), name)


def test_a_chain_of_adds_skips_both():
    model = _model([helper.make_node("Add", ["x", "c"], ["y"])], [_const("c", [0.1, 0.2, 0.3, 0.4])])
    assert sorted(_idle_passes(model)) == sorted([_LAYER_NORM_PASS, _UNIT_PASS])


def test_a_constant_of_ones_keeps_the_unit_pass():
    model = _model([helper.make_node("Mul", ["x", "c"], ["y"])], [_const("c", [1, 1, 1, 1])])
    assert _idle_passes(model) == [_LAYER_NORM_PASS]


def test_a_foldable_node_keeps_the_unit_pass():
    nodes = [helper.make_node("Shape", ["x"], ["s"]), helper.make_node("Reshape", ["x", "s"], ["y"])]
    assert _idle_passes(_model(nodes, [])) == [_LAYER_NORM_PASS]


def test_a_reduce_mean_keeps_the_layer_norm_pass():
    nodes = [helper.make_node("ReduceMean", ["x"], ["m"], axes=[-1]), helper.make_node("Sub", ["x", "m"], ["y"])]
    assert _idle_passes(_model(nodes, [])) == [_UNIT_PASS]
