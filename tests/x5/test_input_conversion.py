"""An integer input's Cast (and the data-free reshapes before it) is the host's input
conversion: no CPU op, no transfer, and the model computes what it did."""

from __future__ import annotations

import csv

import numpy as np
from x5_helpers import HEADER, model_from_text

from edgec import ir as eir
from edgec.backends.x5.ops import X5_SUPPORT
from edgec.backends.x5.segments import SegmentedProgram
from edgec.placement import INPUT_CONVERSION_REASON, partition_model

# a diffusion step's timestep: int64 [1] -> Reshape -> Cast -> a sinusoidal embedding added to conv features
TIMESTEP = (
    HEADER
    + """
g (int64[1] t, float[1,32,64,64] x) => (float[1,32,64,64] y)
  <int64[4] shape = {1, 1, 1, 1}, float[1,32,1,1] freq = {0.1}, float[32,32,3,3] w1 = {0.1}, float[32,32,3,3] w2 = {0.1}> {
    t4 = Reshape (t, shape)
    tf = Cast <to = 1> (t4)
    e = Mul (tf, freq)
    s = Sin (e)
    c = Conv <pads = [1, 1, 1, 1]> (x, w1)
    h = Add (c, s)
    y = Conv <pads = [1, 1, 1, 1]> (h, w2)
}"""
)


def test_an_integer_inputs_cast_is_an_io_conversion():
    model = model_from_text(TIMESTEP)
    result, _ = partition_model(model, X5_SUPPORT)
    assert result.input_conversions == {"t4": "t", "tf": "t"}
    assert result.placement["t4"] == result.placement["tf"] == "cpu"  # the host runs them
    assert result.reasons["tf"] == INPUT_CONVERSION_REASON.format(op="Cast", input="t")
    assert result.cpu_nodes == [] and (result.bpu_subgraphs, result.cpu_subgraphs) == (1, 0)
    assert result.segment_transfers == []
    assert sorted((t.value, t.kind) for t in result.io_conversions) == [
        ("tf", "input"),
        ("x", "input"),
        ("y", "output"),
    ]
    assert result.stats()["input_conversion_nodes"] == 2 and result.stats()["transfers"] == 0
    inputs = {"t": np.array([37], np.int64), "x": np.random.default_rng(0).standard_normal((1, 32, 64, 64), np.float32)}
    got, expected = SegmentedProgram(model, result).run(inputs)["y"], eir.run_model(model, inputs)["y"]
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


def test_the_x5_report_counts_them_with_the_io_conversions(tmp_path):
    import edgec

    path = tmp_path / "timestep.onnx"
    eir.save_model(model_from_text(TIMESTEP), path)
    artifact = edgec.compile(str(path), "x5", tmp_path / "out")
    report = artifact.report
    assert report["bpu"]["subgraphs"] == 1 and report["transfers"]["count"] == 0
    assert (report["cpu"]["ops"], report["cpu"]["nodes"], report["cpu"]["subgraphs"]) == (0, 0, 0)
    assert report["transfers"]["io_conversion_nodes"] == 2 and report["transfers"]["io_ms"] > 0
    with open(artifact.path / "layers.csv", newline="") as f:
        units = {row["op_type"]: row["unit"] for row in csv.DictReader(f)}
    assert units["Reshape"] == units["Cast"] == "host" and "cpu" not in units.values()


def test_integer_tensors_read_by_the_cpu_or_float_casts_stay_cpu_ops():
    """A Cast whose float tensor a CPU op reads converts nothing for the BPU: a CPU op as before."""
    model = model_from_text(
        HEADER
        + """
    g (int64[1] t, float[1,4] x) => (float[1,4] y) <int64[2] shape = {1, 1}> {
        t2 = Reshape (t, shape)
        tf = Cast <to = 1> (t2)
        z = Shrink (tf)
        y = Mul (z, x)
    }"""
    )
    result, _ = partition_model(model, X5_SUPPORT)
    assert result.placement["z"] == "cpu" and result.input_conversions == {}
