"""The models that ship with the onnx package under backend/test/data, with their test data."""

from __future__ import annotations

import glob
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
from onnx import numpy_helper

SUITES = ("light", "pytorch-converted", "pytorch-operator", "simple")
DATA_ROOT = Path(onnx.__file__).parent / "backend" / "test" / "data"


@dataclass
class BackendCase:
    name: str
    model_path: Path
    inputs: dict[str, np.ndarray]
    expected: list[np.ndarray]


def _read_pb(path: str) -> np.ndarray:
    tensor = onnx.TensorProto()
    with open(path, "rb") as f:
        tensor.ParseFromString(f.read())
    return numpy_helper.to_array(tensor)


def _graph_inputs(model: onnx.ModelProto) -> list[onnx.ValueInfoProto]:
    inits = {i.name for i in model.graph.initializer}
    return [i for i in model.graph.input if i.name not in inits]


def _light_inputs(model: onnx.ModelProto) -> dict[str, np.ndarray]:
    """The inputs onnx's own runner uses for the 'light' models: arange(n) / n."""
    feeds = {}
    for x in _graph_inputs(model):
        shape = tuple(d.dim_value if d.HasField("dim_value") else 1 for d in x.type.tensor_type.shape.dim)
        n = int(np.prod(shape))
        feeds[x.name] = (np.arange(n).reshape(shape) / n).astype(np.float32)
    return feeds


def iter_cases() -> list[BackendCase]:
    cases = []
    for suite in SUITES:
        root = DATA_ROOT / suite
        if suite == "light":
            for path in sorted(root.glob("*.onnx")):
                model = onnx.load(str(path), load_external_data=False)
                prefix = os.path.splitext(path)[0]
                expected = [_read_pb(p) for p in sorted(glob.glob(f"{prefix}_output_*.pb"))]
                cases.append(BackendCase(f"{suite}/{path.stem}", path, _light_inputs(model), expected))
            continue
        for model_dir in sorted(p for p in root.iterdir() if (p / "model.onnx").exists()):
            data = model_dir / "test_data_set_0"
            model = onnx.load(str(model_dir / "model.onnx"), load_external_data=False)
            names = [i.name for i in _graph_inputs(model)]
            input_files = sorted(data.glob("input_*.pb"), key=lambda p: int(p.stem.split("_")[1]))
            output_files = sorted(data.glob("output_*.pb"), key=lambda p: int(p.stem.split("_")[1]))
            inputs = {n: _read_pb(str(f)) for n, f in zip(names, input_files)}
            expected = [_read_pb(str(f)) for f in output_files]
            cases.append(BackendCase(f"{suite}/{model_dir.name}", model_dir / "model.onnx", inputs, expected))
    return cases
