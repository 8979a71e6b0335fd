"""SharedWeights: ONNX files in one directory sharing one data file, each distinct tensor once."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from edgec import ir as eir

W = np.arange(512, dtype=np.float32).reshape(16, 32) / 512  # 2 KiB: external
SMALL = np.ones(8, np.float32)  # 32 B: stays inline


def _model() -> onnx.ModelProto:
    """x @ W + twin (the same bytes under another name) + a Constant, and an If whose branch has its own W."""
    twin = numpy_helper.from_array(W.copy(), "twin")
    typed = helper.make_tensor("typed", TensorProto.FLOAT, W.shape, W.ravel().tolist())  # float_data, not raw
    branch = helper.make_graph(
        [helper.make_node("MatMul", ["x", "inner"], ["b"])],
        "branch",
        [],
        [helper.make_tensor_value_info("b", TensorProto.FLOAT, [1, 32])],
        [numpy_helper.from_array(W + 1, "inner")],
    )
    nodes = [
        helper.make_node("MatMul", ["x", "w"], ["a"]),
        helper.make_node("Add", ["a", "typed"], ["a2"]),
        helper.make_node("Constant", [], ["c"], value=numpy_helper.from_array(W * 2, "c")),
        helper.make_node("Add", ["a2", "c"], ["a3"]),
        helper.make_node("ReduceSum", ["x"], ["s"], keepdims=0),
        helper.make_node("Greater", ["s", "zero"], ["flag"]),
        helper.make_node("If", ["flag"], ["br"], then_branch=branch, else_branch=branch),
        helper.make_node("Add", ["a3", "br"], ["y0"]),
        helper.make_node("Mul", ["y0", "small"], ["y"]),
    ]
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 16])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [16, 32])],
        [
            numpy_helper.from_array(W, "w"),
            twin,
            typed,
            numpy_helper.from_array(np.float32(0), "zero"),
            numpy_helper.from_array(np.ones((1, 32), np.float32), "small"),
        ],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def _run(source) -> np.ndarray:
    session = ort.InferenceSession(source, providers=["CPUExecutionProvider"])
    return session.run(None, {"x": np.full((1, 16), 0.5, np.float32)})[0]


def test_files_share_one_copy_of_each_distinct_tensor(tmp_path):
    proto = _model()
    before = proto.SerializeToString()
    with eir.SharedWeights(tmp_path) as weights:
        weights.save(proto, "a.onnx")
        weights.save(proto, "b.onnx")
    summary = weights.summary()
    assert proto.SerializeToString() == before  # the caller's proto is left as it was
    # w == twin == typed (one copy), the Constant's W * 2 and the branch's W + 1: three tensors of 2 KiB
    assert summary.tensors == 3
    # w, twin, typed, the Constant, the branch initializer in then and else: six per file
    assert summary.references == 2 * 6
    assert summary.bytes == (tmp_path / "weights.data").stat().st_size
    assert 3 * W.nbytes <= summary.bytes < 3 * W.nbytes + 3 * 64
    expected = _run(before)
    for name in ("a.onnx", "b.onnx"):
        onnx.checker.check_model(str(tmp_path / name))
        np.testing.assert_array_equal(_run(str(tmp_path / name)), expected)
        loaded = eir.load_model(tmp_path / name)  # the safe loader follows the references too
        np.testing.assert_array_equal(eir.run_model(loaded, {"x": np.full((1, 16), 0.5, np.float32)})["y"], expected)
        shell = onnx.load(str(tmp_path / name), load_external_data=False).graph.initializer
        external = sorted(t.name for t in shell if t.data_location == TensorProto.EXTERNAL)
        assert external == ["twin", "typed", "w"]  # "zero" and "small" stay inline


def test_a_model_of_small_tensors_writes_no_data_file(tmp_path):
    graph = helper.make_graph(
        [helper.make_node("Mul", ["x", "s"], ["y"])],
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [8])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [8])],
        [numpy_helper.from_array(SMALL, "s")],
    )
    with eir.SharedWeights(tmp_path) as weights:
        weights.save(helper.make_model(graph), "m.onnx")
    assert not weights.written and not (tmp_path / "weights.data").exists()


def test_a_model_goes_beside_the_data_file(tmp_path):
    with eir.SharedWeights(tmp_path) as weights, pytest.raises(ValueError, match="a file name, not a path"):
        weights.save(_model(), "sub/m.onnx")
