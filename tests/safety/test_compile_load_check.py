"""A compile that succeeds yields an artifact its backend loads; what it cannot load fails at compile."""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # tests/bad_models.py

import bad_models

import edgec
from edgec.cli import main
from edgec.compiler import (
    RANDOM_CALIBRATION_WARNING,
    CalibrationWarning,
    compile_model,
    one_line,
)
from edgec.errors import BackendError, EdgecError, OptionError


def _vi(name: str, shape) -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)


def _model(nodes, initializers=(), *, opset: int = 17, domains=(), ir_version: int | None = None) -> onnx.ModelProto:
    graph = helper.make_graph(nodes, "g", [_vi("x", [1, 1, 4, 4])], [_vi("y", None)], initializer=list(initializers))
    imports = [helper.make_opsetid("", opset)] + [helper.make_opsetid(d, 1) for d in domains]
    model = helper.make_model(graph, opset_imports=imports)
    if ir_version is not None:
        model.ir_version = ir_version
    return model


def unknown_op():
    return _model([helper.make_node("NoSuchOp", ["x"], ["y"], name="n")])


def unknown_domain_op():
    return _model([helper.make_node("NoSuchOp", ["x"], ["y"], name="n", domain="com.acme")], domains=["com.acme"])


def opset_99():
    return _model([helper.make_node("Relu", ["x"], ["y"], name="n")], opset=99)


def ir_version_99():
    return _model([helper.make_node("Relu", ["x"], ["y"], name="n")], ir_version=99)


def empty_op_type():
    return _model([helper.make_node("", ["x"], ["y"], name="n")])


def conv_pads_string():
    conv = helper.make_node("Conv", ["x", "w"], ["y"], name="conv")
    conv.attribute.append(helper.make_attribute("pads", "1111"))
    return _model([conv], [numpy_helper.from_array(np.ones((1, 1, 3, 3), np.float32), "w")])


def initializer_without_data():
    w = TensorProto(name="w", data_type=TensorProto.FLOAT, dims=[1, 1, 4, 4])
    return _model([helper.make_node("Add", ["x", "w"], ["y"], name="add")], [w])


def initializer_too_short():
    w = TensorProto(name="w", data_type=TensorProto.FLOAT, dims=[1, 1, 4, 4], raw_data=bytes(8))
    return _model([helper.make_node("Add", ["x", "w"], ["y"], name="add")], [w])


LOAD_CHECK = "edgec: error: the compiled artifact does not load on onnxruntime: model.onnx:"
# What is wrong with the model, and where edgec now refuses it: the loader (before any
# work) for what it can see in the file, the load check before commit for the rest.
CASES = {
    "unknown_op": (unknown_op, LOAD_CHECK, "No Op registered for NoSuchOp"),
    "unknown_domain_op": (unknown_domain_op, LOAD_CHECK, "com.acme:NoSuchOp"),
    "opset_99": (opset_99, LOAD_CHECK, "Opset 99"),
    "ir_version_99": (ir_version_99, LOAD_CHECK, "IR version: 99"),
    "empty_op_type": (empty_op_type, "edgec: error: ", "has an empty op_type"),
    "conv_pads_string": (conv_pads_string, LOAD_CHECK, "Mismatched attribute type"),
    "initializer_without_data": (initializer_without_data, "edgec: error: ", "has no data for its"),
    "initializer_too_short": (initializer_too_short, "edgec: error: ", "bytes of raw_data; its dims and type need"),
}


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.mark.parametrize("case", sorted(CASES))
def test_unloadable_model_fails_at_compile_in_one_line(case, workdir, capsys):
    build, prefix, fragment = CASES[case]
    path = bad_models.write(build(), workdir / "m.onnx")
    with pytest.raises(SystemExit) as exit_info:
        main(["compile", str(path), "-t", "onnxruntime", "-q", "-o", "a/out"])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert exit_info.value.code == 2
    assert len(lines) == 1, err  # no onnxruntime log lines beside it
    assert lines[0].startswith(prefix)
    assert fragment in lines[0]
    for noise in ("[ONNXRuntimeError]", "onnxruntime_src", ".cc:", "Traceback", ".tmp"):
        assert noise not in lines[0]
    assert sorted(os.listdir(workdir)) == ["m.onnx"]  # no artifact, no temp, no parents


@pytest.mark.parametrize("case", sorted(CASES))
def test_unloadable_model_api_error(case, workdir):
    build, prefix, fragment = CASES[case]
    path = bad_models.write(build(), workdir / "m.onnx")
    with pytest.raises(EdgecError) as info:
        compile_model(path, "onnxruntime", "out")
    assert isinstance(info.value, BackendError) == (prefix == LOAD_CHECK)
    assert "\n" not in str(info.value) and fragment in str(info.value)
    assert sorted(os.listdir(workdir)) == ["m.onnx"]


def test_failed_load_check_keeps_the_previous_artifact(workdir):
    good = bad_models.write(bad_models.good_model(), workdir / "good.onnx")
    first = compile_model(good, "onnxruntime", "out")
    before = (first.path / "model.onnx").read_bytes()
    bad = bad_models.write(unknown_op(), workdir / "bad.onnx")
    with pytest.raises(BackendError):
        compile_model(bad, "onnxruntime", "out")
    assert (workdir / "out" / "model.onnx").read_bytes() == before
    edgec.load("out").load_executable()


def test_one_line_drops_onnxruntime_source_locations():
    text = (
        "[ONNXRuntimeError] : 1 : FAIL : Load model from /t/model.onnx failed:/onnxruntime_src/onnxruntime/"
        "core/graph/model.cc:181 onnxruntime::Model::Model(int) Unsupported\n\n  model IR version: 99"
    )
    assert one_line(text) == "Unsupported model IR version: 99"


def test_x5_artifact_loads_and_random_calibration_warns(workdir):
    path = bad_models.write(bad_models.good_model(), workdir / "m.onnx")
    with pytest.warns(CalibrationWarning, match="calibrating on random inputs"):
        artifact = edgec.compile(path, target="x5", output="out")
    result = artifact.load_executable().run({"x": np.ones((1, 4), np.float32)})
    assert result.outputs["y"].shape == (1, 4)


def test_cli_prints_the_random_calibration_warning_once(workdir, capsys):
    path = bad_models.write(bad_models.good_model(), workdir / "m.onnx")
    with pytest.raises(SystemExit) as exit_info:
        main(["compile", str(path), "-t", "x5", "-q", "-o", "out"])
    err = capsys.readouterr().err
    assert exit_info.value.code in (0, None)
    assert err.count(f"edgec: warning: {RANDOM_CALIBRATION_WARNING}") == 1


def test_calibration_given_no_warning(workdir):
    path = bad_models.write(bad_models.good_model(), workdir / "m.onnx")
    with warnings.catch_warnings():
        warnings.simplefilter("error", CalibrationWarning)
        compile_model(path, "onnxruntime", "out")  # no quantize pass: nothing to warn about


def test_python_api_resolves_zoo_specs(workdir, monkeypatch):
    from edgec.zoo import resolve

    monkeypatch.setenv("XDG_CACHE_HOME", str(workdir / "cache"))
    cached = resolve.zoo_cache_dir() / f"act-{resolve._zoo_digest()}.onnx"  # as if exported before
    cached.parent.mkdir(parents=True)
    bad_models.write(bad_models.good_model(), cached)
    artifact = edgec.compile("zoo:act", target="onnxruntime", output="out")
    assert artifact.report["model"] == "act"
    assert resolve.resolve_model("zoo:act") == cached
    with pytest.raises(OptionError, match="unknown bundled model 'nope'; available.*act"):
        edgec.compile("zoo:nope", target="onnxruntime", output="out2")
    assert not (workdir / "out2").exists()


def test_cli_and_api_share_the_resolver():
    from edgec import cli, compiler
    from edgec.zoo import resolve

    assert cli.resolve_model is resolve.resolve_model is compiler.resolve_model
