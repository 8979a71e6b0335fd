"""The artifact stores each distinct tensor once: every ONNX file of an x5 artifact lies at
its root and keeps its tensors of 1 KiB and more in the shared ``weights.data``; each file
still opens as a plain ONNX model, and every consumer of the artifact reads it."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from edgec import ir as eir
from edgec.artifact import load_artifact
from edgec.compiler import compile_model
from edgec.errors import BackendError

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "safety"))
from safety_helpers import assert_one_line_error, run_cli

# the middle MatMul on the CPU: three segments (bpu, cpu, bpu) besides model.onnx and quantized.onnx
OPTIONS = {"partition": {"run_on_cpu": "/net/net.3/Gemm", "cost_aware": False}}
ONNX_FILES = {"model.onnx", "quantized.onnx", "segment_000_bpu.onnx", "segment_001_cpu.onnx", "segment_002_bpu.onnx"}


@pytest.fixture(scope="module")
def compiled(zoo_model, tmp_path_factory):
    model = zoo_model("mlp_policy")
    art = compile_model(model, "x5", tmp_path_factory.mktemp("layout") / "out", calibration="random", options=OPTIONS)
    return model, art


def _tensor_bytes(path: Path) -> list[bytes]:
    """The bytes of every initializer of the ONNX file, external data read in."""
    proto = onnx.load(str(path))
    return [onnx.numpy_helper.to_array(t).tobytes() for t in proto.graph.initializer]


def test_each_distinct_tensor_is_stored_once(compiled):
    _, art = compiled
    files = {p.name for p in art.path.iterdir()}
    assert {f for f in files if f.endswith(".onnx")} == ONNX_FILES
    assert not [p for p in art.path.iterdir() if p.is_dir()]
    large = [b for name in ONNX_FILES for b in _tensor_bytes(art.path / name) if len(b) >= 1024]
    distinct = {hashlib.sha256(b).digest(): len(b) for b in large}
    float_bytes = sum(len(b) for b in _tensor_bytes(art.path / "model.onnx"))
    quantized_bytes = sum(len(b) for b in _tensor_bytes(art.path / "quantized.onnx"))
    weights = (art.path / "weights.data").stat().st_size
    assert sum(len(b) for b in large) > 2 * float_bytes  # the graphs do share tensors: the test means something
    # one copy of each distinct tensor (64-byte aligned), not one per ONNX file that uses it
    assert sum(distinct.values()) <= weights <= sum(distinct.values()) + 64 * len(distinct)
    # about one float copy plus the quantized data: the float model's bytes and the QDQ model's
    assert weights <= float_bytes + quantized_bytes
    assert art.program["weights"] == {
        "file": "weights.data",
        "bytes": weights,
        "tensors": len(distinct),
        "references": len(large),
    }
    # what stays inline in the ONNX files is small: shapes, scales, axes
    assert sum((art.path / f).stat().st_size for f in ONNX_FILES) < 64 << 10
    total = sum(p.stat().st_size for p in art.path.iterdir())
    assert total < weights + (512 << 10)


def test_every_onnx_file_opens_on_its_own_in_onnx_and_onnxruntime(compiled):
    model, art = compiled
    inputs = eir.random_inputs(eir.load_model(model), seed=2)
    reference = eir.run_model(eir.load_model(model), inputs)
    for name in sorted(ONNX_FILES):
        onnx.checker.check_model(str(art.path / name))  # external data resolved beside the file
        session = ort.InferenceSession(str(art.path / name), providers=["CPUExecutionProvider"])
        assert session.get_outputs(), name
    session = ort.InferenceSession(str(art.path / "model.onnx"), providers=["CPUExecutionProvider"])
    np.testing.assert_allclose(session.run(None, inputs)[0], reference["actions"], rtol=1e-4, atol=1e-5)


def test_every_consumer_reads_the_artifact(compiled, tmp_path, capsys):
    from edgec.accuracy import evaluate_artifact
    from edgec.backends.x5.export_oe import export_oe
    from edgec.backends.x5.intref import reference_executable

    model, art = compiled
    inputs = eir.random_inputs(eir.load_model(model), seed=2)
    reference = eir.run_model(eir.load_model(model), inputs)
    simulated = load_artifact(art.path).load_executable().run(inputs).outputs
    assert _cosine(simulated["actions"], reference["actions"]) > 0.999
    exact = reference_executable(load_artifact(art.path)).run(inputs).outputs
    assert np.array_equal(exact["actions"], simulated["actions"])  # the integer reference equals the simulator
    qdq = eir.run_model(eir.oracle_session(art.path / "quantized.onnx"), inputs)
    assert _cosine(qdq["actions"], reference["actions"]) > 0.999

    rng = np.random.default_rng(0)
    obs = rng.standard_normal((4, 1, 20)).astype(np.float32)
    float_model = eir.load_model(model)
    truth = np.stack([eir.run_model(float_model, {"obs": o})["actions"] for o in obs])
    np.savez(tmp_path / "data.npz", obs=obs, actions=truth)
    evaluation = evaluate_artifact(art.path, tmp_path / "data.npz")
    assert evaluation.samples == 4 and evaluation.runner == "x5-integer-simulator"

    export = export_oe(art.path, tmp_path / "oe", tmp_path / "data.npz")
    assert eir.load_model(export.path / "model.onnx").graph  # a standalone copy of the float model

    for args in (
        ["run", str(art.path)],
        ["inspect", str(art.path)],
        ["inspect", str(art.path / "segment_001_cpu.onnx")],
    ):
        code, out, err = run_cli(args, capsys)
        assert code == 0, (args, err)


def test_the_onnxruntime_artifact_is_one_self_contained_model(zoo_model, tmp_path):
    model = zoo_model("mlp_policy")
    art = compile_model(model, "onnxruntime", tmp_path / "out")
    assert sorted(p.name for p in art.path.iterdir()) == ["model.onnx", "program.json", "report.json", "report.md"]
    inputs = eir.random_inputs(eir.load_model(model), seed=2)
    got = art.load_executable().run(inputs).outputs["actions"]
    np.testing.assert_allclose(got, eir.run_model(eir.load_model(model), inputs)["actions"], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("umask, file_mode, dir_mode", [(0o022, 0o644, 0o755), (0o027, 0o640, 0o750)])
def test_files_and_directories_get_the_modes_the_umask_gives(zoo_model, tmp_path, umask, file_mode, dir_mode):
    previous = os.umask(umask)
    try:
        art = compile_model(zoo_model("mlp_policy"), "x5", tmp_path / "out", calibration="random", options=OPTIONS)
    finally:
        os.umask(previous)
    root = art.path.resolve()
    assert (root / "weights.data").is_file()
    paths = [root.parent, root, *root.iterdir()]  # .out.edgec, the version directory, its files
    wrong = {
        p.name: oct(p.stat().st_mode & 0o777)
        for p in paths
        if p.stat().st_mode & 0o777 != (dir_mode if p.is_dir() else file_mode)
    }
    assert not wrong, wrong


def _copy(art, tmp_path: Path) -> Path:
    destination = tmp_path / "art"
    shutil.copytree(art.path, destination)
    return destination


def test_a_truncated_or_missing_weights_file_is_named_in_one_line(compiled, tmp_path, capsys):
    _, art = compiled
    copy = _copy(art, tmp_path)
    with open(copy / "weights.data", "r+b") as f:
        f.truncate(1000)
    with pytest.raises(BackendError, match="weights.data: 1000 bytes, program.json says .*incomplete"):
        load_artifact(copy)
    code, out, err = run_cli(["run", str(copy)], capsys)
    assert_one_line_error(code, out, err, "weights.data", "incomplete")
    (copy / "weights.data").unlink()
    code, out, err = run_cli(["run", str(copy)], capsys)
    assert_one_line_error(code, out, err, "'weights.file'", "does not exist")


def test_an_artifact_of_format_1_is_still_read_and_replaced(compiled, tmp_path):
    """Format 1 (an earlier edgec): each ONNX file self-contained, the segments in segments/."""
    model, art = compiled
    old = _copy(art, tmp_path)
    program = json.loads((old / "program.json").read_text())
    (old / "segments").mkdir()
    for entry in program["segments"]:
        entry["file"] = f"segments/{entry['index']:03d}_{entry['unit']}.onnx"
    for name, target in [("model.onnx", "model.onnx"), ("quantized.onnx", "quantized.onnx")] + [
        (f"segment_{e['index']:03d}_{e['unit']}.onnx", e["file"]) for e in program["segments"]
    ]:
        proto = onnx.load(str(old / name))  # the data read in: saved inline
        (old / name).unlink()
        (old / target).write_bytes(proto.SerializeToString())
    (old / "weights.data").unlink()
    del program["weights"]
    program["format"] = 1
    (old / "program.json").write_text(json.dumps(program))

    inputs = eir.random_inputs(eir.load_model(model), seed=2)
    expected = load_artifact(art.path).load_executable().run(inputs).outputs
    got = load_artifact(old).load_executable().run(inputs).outputs
    assert np.array_equal(got["actions"], expected["actions"])
    replaced = compile_model(model, "x5", old, calibration="random", options=OPTIONS)
    assert (replaced.path / "weights.data").is_file() and replaced.program["format"] == 2


def _cosine(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a.ravel().astype(np.float64), b.ravel().astype(np.float64)
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
