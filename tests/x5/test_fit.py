"""The fit of the X5 cost model's BPU constants (leave-one-out, sensitivity) and the band on
an estimate that calibration.json gives."""

from __future__ import annotations

import numpy as np
import pytest
from x5_helpers import HEADER, model_from_text

from edgec.backends.x5 import fit as x5fit
from edgec.backends.x5.cost import CostModel
from edgec.backends.x5.hardware import load_hardware
from edgec.backends.x5.uncertainty import coverage_text, latency_band, load_calibration, uncovered_ops

SMALL_NET = (
    HEADER
    + """
g (float[1,16,64,64] x) => (float[1,32,32,32] y)
  <float[32,16,3,3] w1 = {0.1}, float[32,1,3,3] w2 = {0.1}, float[32,32,1,1] w3 = {0.1}> {
    a = Conv <pads = [1, 1, 1, 1], strides = [2, 2]> (x, w1)
    b = Relu (a)
    c = Conv <pads = [1, 1, 1, 1], group = 32> (b, w2)
    d = Conv (c, w3)
    y = Add (d, b)
}"""
)

GRID = x5fit.Grid(
    conv_efficiency=(0.12, 0.15, 0.18, 0.21, 0.24),
    bpu_op_overhead_cycles=(1000.0, 2000.0, 3000.0, 4000.0, 5000.0),
    ddr_bandwidth_bytes_per_s=(6e9, 8e9, 10e9),
    bpu_onchip_tensor_bytes=(2**20, 2 * 2**20),
)
TRUTH = {
    "conv_efficiency": 0.18,
    "bpu_op_overhead_cycles": 3000.0,
    "ddr_bandwidth_bytes_per_s": 8e9,
    "bpu_onchip_tensor_bytes": 2 * 2**20,
}


def test_features_reproduce_the_cost_model():
    hw = load_hardware()
    model = model_from_text(SMALL_NET)
    f = x5fit.features("small", model, 1e-3, hw, "int8", GRID)  # check=True compares with CostModel
    point = {**TRUTH, "bpu_onchip_tensor_bytes": float(2**20)}
    expected = CostModel(x5fit.hardware_with(hw, point), "int8").estimate(model).latency_s
    assert f.at(point) == pytest.approx(expected, rel=1e-9)
    assert f.op_types["Conv"] == 3 and f.overhead_ops == 4  # the Relu is fused into the first conv


def _synthetic(rng: np.random.Generator, n: int) -> list[x5fit.Features]:
    """Models whose 'measured' latency is the latency at TRUTH."""
    models = []
    for i in range(n):
        ops = 40
        ddr = rng.uniform(0, 4e5, ops)
        f = x5fit.Features(
            f"m{i}",
            1.0,
            fixed_s=1e-4,
            mac_cycles=rng.uniform(0, 4e4, ops) * (i + 1),
            other_cycles=rng.uniform(0, 2e3, ops),
            ddr_bytes={2**20: 1.5 * ddr, 2 * 2**20: ddr},
            fused_cycles=1e3,
            overhead_ops=ops + 10 * i,
        )
        f.measured_s = f.at(TRUTH)
        models.append(f)
    return models


def test_fit_and_leave_one_out_recover_constants_that_generated_the_data():
    models = _synthetic(np.random.default_rng(0), 6)
    best = x5fit.fit(models, GRID)
    assert best.constants == TRUTH and best.rms_log_error == pytest.approx(0.0, abs=1e-12)
    loo = x5fit.leave_one_out(models, GRID)
    assert loo.worst_abs_pct < 1e-6 and set(loo.errors_pct) == {m.name for m in models}
    for s in x5fit.sensitivity(models, GRID, best.constants, points=5.0):
        assert s.low <= best.constants[s.constant] <= s.high


def test_leave_one_out_predicts_each_model_from_the_others_only():
    models = _synthetic(np.random.default_rng(1), 4)
    models[0].measured_s *= 1.5  # a model the others cannot explain
    loo = x5fit.leave_one_out(models, GRID)
    # predicted from the three consistent models, its error is the 1.5x it does not share
    assert loo.errors_pct["m0"] == pytest.approx(100 * (1 / 1.5 - 1), abs=1.0)
    assert abs(loo.errors_pct["m0"]) > max(abs(loo.errors_pct[m.name]) for m in models[1:])


def test_calibration_json_was_written_for_these_constants():
    """calibration.json holds the leave-one-out errors of hardware.json's constants: rerun
    `python benchmarks/x5_calibration.py --write` after changing a fitted constant."""
    calibration = load_calibration()
    assert calibration["constants"] == x5fit.constants_of(load_hardware())
    loo = calibration["bpu"]["loo_errors_pct"]
    assert np.median([abs(v) for v in loo.values()]) <= 15 and max(abs(v) for v in loo.values()) <= 25
    assert calibration["bpu"]["band_pct"] >= max(abs(v) for k, v in loo.items() if k != "act")
    assert 0 < calibration["cpu"]["band_pct"] <= 50


def test_band_scales_each_side_by_its_calibration():
    calibration = {
        "bpu": {
            "dtype": "int8",
            "band_pct": 10,
            "band_pct_other_dtype": 20,
            "basis_fit": "a",
            "basis_other": "b",
            "op_types": ["Conv", "Relu"],
        },
        "cpu": {"band_pct": 30, "basis": "c", "op_types": ["Softmax"]},
    }
    model = model_from_text(SMALL_NET)
    for dtype, pct in (("int8", 10), ("int16", 20)):
        est = CostModel(dtype=dtype).estimate(model)
        band = latency_band(est, calibration)
        total = est.latency_s * 1e3
        assert band.low_ms == pytest.approx(total * (1 - pct / 100))
        assert band.high_ms == pytest.approx(total * (1 + pct / 100))
    placement = {n.name: "bpu" for n in model.graph}
    placement["y"] = "cpu"
    est = CostModel(dtype="int8").estimate(model, placement)
    b = est.breakdown_ms()
    half = (b["bpu"] + b["quantize"] + b["runtime"]) * 0.1 + (b["cpu"] + b["transfers"]) * 0.3
    assert latency_band(est, calibration).high_ms == pytest.approx(est.latency_s * 1e3 + half)
    # the depthwise conv and the CPU Add are kinds no calibration figure has
    rows = {(unit, label) for unit, label, _, _ in uncovered_ops(est, calibration)}
    assert rows == {("bpu", "Conv (depthwise)"), ("cpu", "Add")}
    text = coverage_text(est, calibration)
    assert "Conv (depthwise)" in text and "| CPU | Add |" in text


GROUPED_NET = (
    HEADER
    + """
g (float[1,32,16,16] x) => (float[1,32,16,16] y) <float[32,8,3,3] w1 = {0.1}, float[32,32,1,1] w2 = {0.1}> {
    a = Conv <pads = [1, 1, 1, 1], group = 4> (x, w1)
    b = Relu (a)
    y = Conv (b, w2)
}"""
)


def test_artifact_reports_its_band_and_the_ops_outside_the_calibration(tmp_path):
    from rich.console import Console

    from edgec import ir as eir
    from edgec.compiler import compile_model
    from edgec.summary import summary_table

    path = tmp_path / "grouped.onnx"
    eir.save_model(model_from_text(GROUPED_NET), path)
    art = compile_model(
        path, "x5", tmp_path / "out", calibration="random", options={"partition": {"cost_aware": "false"}}
    )
    r = art.report
    band = r["latency_band"]
    assert band["low_ms"] < r["latency_ms"] < band["high_ms"] and "leave-one-out" in band["basis"]
    md = (art.path / "report.md").read_text()
    assert f"band {band['low_ms']:.3f}-{band['high_ms']:.3f} ms" in md.splitlines()[2]
    trust = md.split("## How far the estimate can be trusted")[1].split("\n## ")[0]
    assert "| BPU | Conv (grouped) | 1 |" in trust and "int8; this model's BPU ops are int16" in trust
    console = Console(record=True, width=200)
    console.print(summary_table(art, tmp_path / "out"))
    assert f"band {band['low_ms']:.3f}-{band['high_ms']:.3f} ms" in console.export_text()
