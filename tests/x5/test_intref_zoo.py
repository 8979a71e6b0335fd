"""Every zoo model (a small variant) compiled for the x5: the integer simulation equals the
exact integer reference (``edgec.backends.x5.intref``) bit for bit, on every output and on
every tensor a quantized node makes (each implementation on its own values, end to end)."""

from __future__ import annotations

import pytest

from edgec import ir as eir
from edgec.artifact_schema import QUANTIZATION
from edgec.backends.x5.intref import compare_exact, program_node_equality, reference_executable
from edgec.compiler import compile_model
from edgec.quant import QuantParams

_ACT = dict(hidden=32, heads=2, ff_dim=64, enc_layers=1, chunk_size=5, vae_enc_layers=1)
SMALL = {
    "act": dict(image_height=64, image_width=64, **_ACT),
    "act_2cam": dict(image_height=64, image_width=64, **_ACT),
    "resnet18": dict(image_size=64, num_classes=10),
    "mobilenetv2": dict(image_size=64, num_classes=10, width_mult=0.5),
    "efficientnet_b2": dict(image_size=64, num_classes=10),
    "yolov8n": dict(image_size=64, nc=4),
    "unet1d": {},
    "mlp_policy": {},
    "lstm_policy": {},
}


@pytest.mark.parametrize("name", list(SMALL))
def test_zoo_model_simulator_equals_the_reference(zoo_model, tmp_path, name):
    path = zoo_model(name, **SMALL[name])
    options = {"quantize": {"random_samples": 2, "accuracy_samples": 0}}
    artifact = compile_model(path, "x5", tmp_path / "out", calibration="random", options=options)
    x = eir.random_inputs(eir.load_model(path), seed=3)
    simulated = artifact.load_executable().run(x).outputs
    reference = reference_executable(artifact).run(x).outputs
    assert {k: v["equal"] for k, v in compare_exact(simulated, reference).items()} == dict.fromkeys(reference, 1.0)
    params = QuantParams.from_json(artifact.read_json("quantization", "quantization.json", QUANTIZATION)["params"])
    counts = program_node_equality(artifact.load_executable().program, params, x, feed_reference=False)
    assert all(equal == total for equal, total in counts.values()), {k: v for k, v in counts.items() if v[0] != v[1]}
    if name != "lstm_policy":  # its LSTM runs on the CPU; the rest of it is too small to quantize
        assert len(counts) > 5
