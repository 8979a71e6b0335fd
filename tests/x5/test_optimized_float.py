"""optimized_float.onnx (after ISU and partition) and the simulator keep every policy's outputs."""

from __future__ import annotations

import numpy as np
import pytest

from edgec import ir as eir
from edgec.compiler import compile_model

SMALL_ACT = dict(image_height=96, image_width=128, hidden=64, heads=4, ff_dim=128, enc_layers=2)
POLICIES = [("act", SMALL_ACT), ("act_2cam", SMALL_ACT), ("unet1d", {}), ("mlp_policy", {}), ("lstm_policy", {})]


@pytest.mark.parametrize("name, overrides", POLICIES, ids=[p[0] for p in POLICIES])
def test_optimized_float_and_simulator_match_the_original(zoo_model, tmp_path, name, overrides):
    path = zoo_model(name, **overrides)
    artifact = compile_model(path, "x5", tmp_path / "out", calibration="random")
    inputs = eir.random_inputs(eir.load_model(path), seed=3)
    reference = eir.run_model(eir.load_model(path), inputs)
    optimized = eir.run_model(eir.load_model(artifact.path / "optimized_float.onnx"), inputs)
    simulated = artifact.load_executable().run(inputs)
    for out in (optimized, simulated.outputs):
        assert set(out) == set(reference)
        for key, ref in reference.items():
            assert out[key].shape == ref.shape
            assert np.max(np.abs(out[key] - ref)) <= 1e-4 * np.max(np.abs(ref)), key
    assert simulated.predicted_latency_s == pytest.approx(artifact.report["latency_ms"] / 1e3)
    if name == "act":
        assert artifact.report["isu"]["non4d_after"] == 0
    if name == "lstm_policy":
        assert artifact.report["cpu"]["ops"] >= 1
