"""Fixtures of the sweep tests: one local Ray instance for the session, a tiny ALOHA policy."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

CHUNK, HEIGHT, WIDTH = 4, 48, 64


@pytest.fixture(scope="session")
def ray_instance():
    """A local Ray instance with 2 CPUs (skips the test where Ray is not installed)."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, configure_logging=False)
    yield ray
    ray.shutdown()


def _policy_onnx(path: Path) -> None:
    """actions [1, CHUNK, 14] = qpos + 0.1 x the frame's mean brightness: the arm holds its pose,
    offset by what the camera sees (so an episode's result depends on the rendering too)."""
    import onnx
    from onnx import TensorProto, helper

    nodes = [
        helper.make_node("ReduceMean", ["image"], ["mean"], keepdims=1),
        helper.make_node("Reshape", ["mean", "shape"], ["mean3"]),
        helper.make_node("Mul", ["mean3", "scale"], ["offset"]),
        helper.make_node("Unsqueeze", ["qpos", "axis"], ["q3"]),
        helper.make_node("Add", ["q3", "offset"], ["step"]),
        helper.make_node("Tile", ["step", "repeats"], ["actions"]),
    ]
    inits = [
        helper.make_tensor("shape", TensorProto.INT64, [3], [1, 1, 1]),
        helper.make_tensor("scale", TensorProto.FLOAT, [], [0.1]),
        helper.make_tensor("axis", TensorProto.INT64, [1], [1]),
        helper.make_tensor("repeats", TensorProto.INT64, [3], [1, CHUNK, 1]),
    ]
    graph = helper.make_graph(
        nodes,
        "tiny_aloha_policy",
        [
            helper.make_tensor_value_info("qpos", TensorProto.FLOAT, [1, 14]),
            helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, HEIGHT, WIDTH]),
        ],
        [helper.make_tensor_value_info("actions", TensorProto.FLOAT, [1, CHUNK, 14])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    onnx.save(model, path)


@pytest.fixture(scope="session")
def tiny_policy(tmp_path_factory) -> dict[str, Path]:
    """``artifact``: a folder with the tiny policy as ``model.onnx`` (what the PC scenario runs)
    and a ``program.json`` latency; ``data``: a ``meta.json`` with its render settings."""
    root = tmp_path_factory.mktemp("tiny_aloha")
    artifact, data = root / "artifact", root / "data"
    artifact.mkdir()
    data.mkdir()
    _policy_onnx(artifact / "model.onnx")
    (artifact / "program.json").write_text(json.dumps({"predicted_latency_ms": 2.0}))
    render = {"height": HEIGHT, "width": WIDTH, "shadowsize": 256, "offsamples": 0}
    (data / "meta.json").write_text(json.dumps({"task": "transfer_cube", "render": render}))
    return {"artifact": artifact, "data": data}
