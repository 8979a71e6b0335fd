"""Tampered artifacts: every path read from one stays inside it, and program.json,
report.json and quantization.json are checked before anything runs.

Each case edits a fresh copy of a real compiled artifact; ``edgec run`` (and, for the
fields evaluate reads, ``edgec evaluate``) must exit 2 with one line naming what is
wrong, print nothing on stdout and never open a file outside the artifact.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from safety_helpers import assert_one_line_error, run_cli

from edgec.artifact import load_artifact
from edgec.errors import BackendError

Tamper = Callable[[Path, Path], None]  # (artifact, a directory outside it holding evil.onnx, evil.json)


def write(text: str, name: str) -> Tamper:
    def tamper(art: Path, outside: Path) -> None:
        (art / name).unlink()
        (art / name).write_text(text)

    return tamper


def edit(name: str, change: Callable[[dict[str, Any]], Any]) -> Tamper:
    def tamper(art: Path, outside: Path) -> None:
        data = json.loads((art / name).read_text())
        change(data)
        (art / name).write_text(json.dumps(data))

    return tamper


def setting(name: str, key: str, value: Any) -> Tamper:
    """Set ``key`` (dotted, list indices as digits) in the JSON file ``name``; ``None`` value
    with ``key`` ending in '!' deletes it. ``value`` may be a callable of the outside directory."""

    def tamper(art: Path, outside: Path) -> None:
        data = json.loads((art / name).read_text())
        *parents, last = key.rstrip("!").split(".")
        node = data
        for part in parents:
            node = node[int(part)] if isinstance(node, list) else node[part]
        if key.endswith("!"):
            del node[last]
        else:
            node[int(last) if isinstance(node, list) else last] = value(outside) if callable(value) else value
        (art / name).write_text(json.dumps(data))  # NaN/Infinity are written as JSON literals

    return tamper


def symlink(name: str, target: Callable[[Path], Path]) -> Tamper:
    def tamper(art: Path, outside: Path) -> None:
        (art / name).unlink()
        (art / name).symlink_to(target(outside))

    return tamper


def replace_by(name: str, make: Callable[[Path], None]) -> Tamper:
    def tamper(art: Path, outside: Path) -> None:
        path = art / name
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink()
        make(path)

    return tamper


def first_node(data: dict[str, Any]) -> dict[str, Any]:
    return next(iter(data["params"]["nodes"].values()))


def first_tensor(data: dict[str, Any]) -> dict[str, Any]:
    return next(iter(data["params"]["tensors"].values()))


def EVIL_MODEL(outside):
    return str(outside / "evil.onnx")


P, R, Q = "program.json", "report.json", "quantization.json"

# case -> (tamper, words the error line must contain)
COMMON: dict[str, tuple[Tamper, tuple[str, ...]]] = {
    "program_list": (write("[]", P), ("program.json", "JSON object", "list")),
    "program_null": (write("null", P), ("program.json", "null")),
    "program_string": (write('"abc"', P), ("program.json", "str")),
    "program_number": (write("1", P), ("program.json", "int")),
    "program_truncated": (write('{"format": 1, "back', P), ("program.json", "not valid JSON")),
    "program_empty": (write("", P), ("program.json", "not valid JSON")),
    "program_not_utf8": (replace_by(P, lambda p: p.write_bytes(b"\xff\xfe{")), ("program.json", "UTF-8")),
    "program_deep_nesting": (write("[" * 100_000 + "]" * 100_000, P), ("program.json",)),
    "format_missing": (setting(P, "format!", None), ("program.json", "format None")),
    "format_string": (setting(P, "format", "1"), ("program.json", "format '1'")),
    "format_3": (setting(P, "format", 3), ("program.json", "format 3", "reads formats 1, 2")),
    "backend_missing": (setting(P, "backend!", None), ("program.json", "backend is missing")),
    "backend_int": (setting(P, "backend", 5), ("program.json", "backend must be a string")),
    "backend_empty": (setting(P, "backend", ""), ("program.json", "backend must not be empty")),
    "model_absolute": (setting(P, "model", EVIL_MODEL), ("'model'", "absolute path")),
    "model_dotdot": (setting(P, "model", "../outside/evil.onnx"), ("'model'", "'..'")),
    "model_etc_passwd": (setting(P, "model", "/etc/passwd"), ("'model'", "absolute path")),
    "model_int": (setting(P, "model", 5), ("program.json", "model must be a string")),
    "model_empty": (setting(P, "model", ""), ("program.json", "model must not be empty")),
    "model_dot": (setting(P, "model", "."), ("'model'", "outside the artifact")),
    "model_directory": (setting(P, "model", "sub"), ("'model'", "directory")),
    "model_missing_file": (setting(P, "model", "nothere.onnx"), ("'model'", "does not exist")),
    "model_symlink_outside": (symlink("model.onnx", lambda o: o / "evil.onnx"), ("'model'", "outside the artifact")),
    "model_fifo": (replace_by("model.onnx", lambda p: os.mkfifo(p)), ("'model'", "FIFO")),
    "inputs_string": (setting(P, "inputs", "abc"), ("program.json", "inputs must be an object")),
    "inputs_shape_string": (setting(P, "inputs", {"x": "abc"}), ("program.json", "inputs['x'] must be a list")),
    "inputs_dim_string": (setting(P, "inputs", {"x": [1, "a", 8, 8]}), ("inputs['x'][1] must be an integer",)),
    "outputs_list": (setting(P, "outputs", [1, 2]), ("program.json", "outputs must be an object")),
    "program_symlink_outside": (symlink(P, lambda o: o / "evil.json"), ("program.json", "outside the artifact")),
    "program_directory": (replace_by(P, lambda p: p.mkdir()), ("program.json", "directory")),
    "program_fifo": (replace_by(P, lambda p: os.mkfifo(p)), ("program.json", "FIFO")),
    "report_list": (write("[]", R), ("report.json", "JSON object", "list")),
    "report_null": (write("null", R), ("report.json", "null")),
    "report_string": (write('"abc"', R), ("report.json", "str")),
    "report_truncated": (write('{"target": ', R), ("report.json", "not valid JSON")),
    "report_latency_string": (setting(R, "latency_ms", "fast"), ("report.json", "latency_ms must be a number")),
    "report_latency_nan": (setting(R, "latency_ms", float("nan")), ("report.json", "latency_ms must be finite")),
    "report_passes_string": (setting(R, "passes", "abc"), ("report.json", "passes must be a list")),
    "report_pass_seconds": (setting(R, "passes.0.seconds", "slow"), ("report.json", "passes[0].seconds")),
    "report_model_int": (setting(R, "model", 5), ("report.json", "model must be a string")),
    "report_symlink_outside": (symlink(R, lambda o: o / "evil.json"), ("report.json", "outside the artifact")),
    "report_fifo": (replace_by(R, lambda p: os.mkfifo(p)), ("report.json", "FIFO")),
}

X5_ONLY: dict[str, tuple[Tamper, tuple[str, ...]]] = {
    "segments_string": (setting(P, "segments", "abc"), ("program.json", "segments must be a list")),
    "segments_missing": (setting(P, "segments!", None), ("lists no segments",)),
    "segments_entry_string": (setting(P, "segments", ["abc"]), ("segments[0] must be an object",)),
    "segment_index_string": (setting(P, "segments.0.index", "a"), ("segments[0].index must be an integer",)),
    "segment_file_missing_key": (setting(P, "segments.0.file!", None), ("segments[0].file is missing",)),
    "segment_file_dotdot": (setting(P, "segments.0.file", "../outside/evil.onnx"), ("segments[0].file", "'..'")),
    "segment_file_absolute": (setting(P, "segments.0.file", EVIL_MODEL), ("segments[0].file", "absolute")),
    "segment_file_symlink_outside": (
        symlink("segment_000_bpu.onnx", lambda o: o / "evil.onnx"),
        ("segments[0].file", "outside the artifact"),
    ),
    "inputs_shape_differs": (setting(P, "inputs", {"x": [1, 3, 9, 8]}), ("program.json inputs", "differ")),
    "segment_nodes_string": (setting(P, "segments.0.nodes", "conv"), ("segments[0].nodes must be a list",)),
    "latency_string": (setting(P, "predicted_latency_ms", "fast"), ("predicted_latency_ms must be a number",)),
    "latency_nan": (setting(P, "predicted_latency_ms", float("nan")), ("predicted_latency_ms must be finite",)),
    "latency_inf": (setting(P, "predicted_latency_ms", float("inf")), ("predicted_latency_ms must be finite",)),
    "latency_negative": (setting(P, "predicted_latency_ms", -1), ("predicted_latency_ms must be at least 0",)),
    "quantization_absolute": (
        setting(P, "quantization", lambda o: str(o / "evil.json")),
        ("'quantization'", "absolute"),
    ),
    "quantization_dotdot": (setting(P, "quantization", "../outside/evil.json"), ("'quantization'", "'..'")),
    "quantization_int": (setting(P, "quantization", 5), ("quantization must be a string",)),
    "quantization_symlink_outside": (symlink(Q, lambda o: o / "evil.json"), ("'quantization'", "outside")),
    "quantization_fifo": (replace_by(Q, lambda p: os.mkfifo(p)), ("'quantization'", "FIFO")),
    "quantized_model_dotdot": (setting(P, "quantized_model", "../outside/evil.onnx"), ("'quantized_model'", "'..'")),
    "quantized_model_absolute": (setting(P, "quantized_model", EVIL_MODEL), ("'quantized_model'", "absolute")),
    "optimized_float_absolute": (setting(P, "optimized_float", "/etc/passwd"), ("'optimized_float'", "absolute")),
    "quant_list": (write("[]", Q), ("quantization.json", "JSON object", "list")),
    "quant_null": (write("null", Q), ("quantization.json", "null")),
    "quant_string": (write('"abc"', Q), ("quantization.json", "str")),
    "quant_truncated": (write('{"params": {', Q), ("quantization.json", "not valid JSON")),
    "quant_params_missing": (setting(Q, "params!", None), ("quantization.json", "params is missing")),
    "quant_nodes_string": (setting(Q, "params.nodes", "abc"), ("params.nodes must be an object",)),
    "quant_samples_string": (setting(Q, "params.samples", "8"), ("params.samples must be an integer",)),
    "scale_nan": (edit(Q, lambda d: first_tensor(d).update(scale=float("nan"))), ("scale must be finite",)),
    "scale_inf": (edit(Q, lambda d: first_tensor(d).update(scale=float("inf"))), ("scale must be finite",)),
    "scale_zero": (edit(Q, lambda d: first_tensor(d).update(scale=0.0)), ("scale must be positive",)),
    "scale_negative": (edit(Q, lambda d: first_tensor(d).update(scale=-0.5)), ("scale must be positive",)),
    "scale_string": (edit(Q, lambda d: first_tensor(d).update(scale="big")), ("scale must be a number",)),
    "scale_missing": (edit(Q, lambda d: first_tensor(d).pop("scale")), ("scale is missing",)),
    "weight_scale_nan": (
        edit(Q, lambda d: first_node(d)["weight"]["scales"].__setitem__(0, float("nan"))),
        ("weight.scales[0] must be finite",),
    ),
    "weight_scale_zero": (
        edit(Q, lambda d: first_node(d)["weight"]["scales"].__setitem__(0, 0.0)),
        ("weight.scales[0] must be positive",),
    ),
    "weight_scales_string": (
        edit(Q, lambda d: first_node(d)["weight"].update(scales="abc")),
        ("weight.scales must be a list",),
    ),
    "node_unknown_field": (edit(Q, lambda d: first_node(d).update(extra=1)), ("unknown field 'extra'",)),
    "node_kind_bogus": (edit(Q, lambda d: first_node(d).update(kind="bogus")), ("kind must be",)),
    "node_inputs_string": (edit(Q, lambda d: first_node(d).update(inputs="x")), ("inputs must be a list",)),
    "node_renamed": (
        edit(Q, lambda d: d["params"]["nodes"].update(ghost=d["params"]["nodes"].pop("conv"))),
        ("quantization.json does not match the segments",),
    ),
}

CASES = [(target, name) for target in ("onnxruntime", "x5") for name in COMMON] + [("x5", name) for name in X5_ONLY]
# The fields `edgec evaluate` reads as well (model, quantized_model, quantization).
EVALUATE_CASES = [c for c in CASES if any(k in c[1] for k in ("model", "quantiz", "scale", "program_", "node_"))]


def _tamper(target: str, case: str, artifact_copy, tmp_path: Path) -> Path:
    art = artifact_copy(target)
    (art / "sub").mkdir()
    outside = tmp_path / "outside"
    outside.mkdir()
    shutil.copy(art / "model.onnx", outside / "evil.onnx")
    shutil.copy(art / "program.json", outside / "evil.json")
    tamper, _ = {**COMMON, **X5_ONLY}[case]
    tamper(art, outside)
    return art


def _needles(case: str) -> tuple[str, ...]:
    return {**COMMON, **X5_ONLY}[case][1]


def test_the_table_has_every_case():
    assert len(CASES) >= 72
    assert len(EVALUATE_CASES) >= 30


@pytest.mark.parametrize(("target", "case"), CASES)
def test_tampered_artifact_run(target, case, artifact_copy, tmp_path, capsys, no_hang):
    art = _tamper(target, case, artifact_copy, tmp_path)
    code, out, err = run_cli(["run", str(art)], capsys)
    assert_one_line_error(code, out, err, *_needles(case))


@pytest.mark.parametrize(("target", "case"), EVALUATE_CASES)
def test_tampered_artifact_evaluate(target, case, artifact_copy, tmp_path, capsys, no_hang):
    art = _tamper(target, case, artifact_copy, tmp_path)
    data = tmp_path / "data.npz"
    np.savez(data, x=np.ones((2, 1, 3, 8, 8), np.float32), y=np.ones((2, 1, 4, 8, 8), np.float32))
    code, out, err = run_cli(["evaluate", str(art), "--data", str(data)], capsys)
    assert_one_line_error(code, out, err, *_needles(case))


@pytest.mark.parametrize("target", ["onnxruntime", "x5"])
def test_untampered_artifact_runs_and_evaluates(target, artifact_copy, tmp_path, capsys):
    art = artifact_copy(target)
    code, out, err = run_cli(["run", str(art)], capsys)
    assert code == 0 and "[1, 4, 8, 8]" in out, err
    data = tmp_path / "data.npz"
    np.savez(data, x=np.ones((2, 1, 3, 8, 8), np.float32), y=np.ones((2, 1, 4, 8, 8), np.float32))
    code, out, err = run_cli(["evaluate", str(art), "--data", str(data)], capsys)
    assert code == 0 and "2 samples" in out, err


def test_symlink_inside_the_artifact_is_allowed(artifact_copy):
    art = artifact_copy("onnxruntime")
    (art / "model.onnx").rename(art / "real.onnx")
    (art / "model.onnx").symlink_to("real.onnx")
    assert load_artifact(art).model_path == art / "model.onnx"


def test_api_raises_backend_error(artifact_copy, tmp_path):
    art = _tamper("x5", "scale_nan", artifact_copy, tmp_path)
    with pytest.raises(BackendError, match="scale must be finite"):
        load_artifact(art).load_executable()


def test_x5_inputs_missing_from_program_come_from_the_segments(artifact_copy, capsys):
    art = artifact_copy("x5")
    setting(P, "inputs!", None)(art, art)
    code, out, err = run_cli(["run", str(art)], capsys)
    assert code == 0 and "[1, 4, 8, 8]" in out, err
