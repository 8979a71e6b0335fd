"""optimized_float.onnx and the simulator keep every policy's outputs (float and int16 paths)."""

from __future__ import annotations

import numpy as np
import pytest

from edgec import ir as eir
from edgec.compiler import compile_model

SMALL_ACT = dict(image_height=96, image_width=128, hidden=64, heads=4, ff_dim=128, enc_layers=2)
POLICIES = [("act", SMALL_ACT), ("act_2cam", SMALL_ACT), ("unet1d", {}), ("mlp_policy", {}), ("lstm_policy", {})]


def _close(out: dict, reference: dict) -> None:
    assert set(out) == set(reference)
    for key, ref in reference.items():
        assert out[key].shape == ref.shape
        assert np.max(np.abs(out[key] - ref)) <= 1e-4 * np.max(np.abs(ref)), key


def _cosine(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a.ravel().astype(np.float64), b.ravel().astype(np.float64)
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


@pytest.mark.parametrize("name, overrides", POLICIES, ids=[p[0] for p in POLICIES])
def test_float_path_matches_the_original(zoo_model, tmp_path, name, overrides):
    path = zoo_model(name, **overrides)
    artifact = compile_model(path, "x5", tmp_path / "out", disable=["quantize"])
    inputs = eir.random_inputs(eir.load_model(path), seed=3)
    reference = eir.run_model(eir.load_model(path), inputs)
    _close(eir.run_model(eir.load_model(artifact.path / "optimized_float.onnx"), inputs), reference)
    simulated = artifact.load_executable().run(inputs)
    _close(simulated.outputs, reference)
    assert simulated.predicted_latency_s == pytest.approx(artifact.report["latency_ms"] / 1e3)
    if name == "act":
        assert artifact.report["isu"]["non4d_after"] == 0
    if name == "lstm_policy":
        assert artifact.report["cpu"]["ops"] >= 1


@pytest.mark.parametrize("name, overrides", POLICIES[:1] + POLICIES[3:], ids=["act", "mlp_policy", "lstm_policy"])
def test_int16_path_stays_close_to_float_and_to_the_oracle(zoo_model, tmp_path, name, overrides):
    path = zoo_model(name, **overrides)
    artifact = compile_model(path, "x5", tmp_path / "out", calibration="random")
    inputs = eir.random_inputs(eir.load_model(path), seed=3)
    reference = eir.run_model(eir.load_model(path), inputs)
    _close(eir.run_model(eir.load_model(artifact.path / "optimized_float.onnx"), inputs), reference)
    simulated = artifact.load_executable().run(inputs).outputs
    oracle = eir.run_model(eir.load_model(artifact.path / "quantized.onnx"), inputs)
    for key, ref in reference.items():
        assert _cosine(simulated[key], ref) >= 0.999, key
        assert _cosine(simulated[key], oracle[key]) >= 0.999, key
