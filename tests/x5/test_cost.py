"""The X5 cost model: MACs, hardware constants, per-op costs, transfers, the timeline,
and the fit to the calibration set."""

from __future__ import annotations

import json
import math

import pytest
from x5_helpers import HEADER, model_from_text, node

from edgec.analysis import model_macs, node_macs, param_count
from edgec.backends.x5.cost import CostModel, op_class
from edgec.backends.x5.hardware import HARDWARE_FILE, load_hardware
from edgec.backends.x5.mac_array import MacShape, array_fill, mac_shape

CONV_RELU = (
    HEADER
    + """
g (float[1,64,56,56] x) => (float[1,64,56,56] y) <float[64,64,3,3] w = {0.1}, float[64] b = {0.1}> {
    c = Conv <pads = [1, 1, 1, 1]> (x, w, b)
    y = Relu (c)
}"""
)

DEPTHWISE = (
    HEADER
    + """
g (float[1,64,56,56] x) => (float[1,64,56,56] y) <float[64,1,3,3] w = {0.1}> {
    y = Conv <pads = [1, 1, 1, 1], group = 64> (x, w)
}"""
)

LINEAR = (
    HEADER
    + """
g (float[1,1,302,512] x) => (float[1,1,302,512] y) <float[512,512] w = {0.1}, float[1,1,302,512] r = {0.1}> {
    m = MatMul (x, w)
    y = Add (m, r)
}"""
)

# BPU conv, a rank-3 op the partition puts on the CPU, then the BPU again
BPU_CPU_BPU = (
    HEADER
    + """
g (float[1,8,16,16] x) => (float[1,8,16,16] y)
  <float[8,8,1,1] w1 = {0.1}, float[8,8,1,1] w2 = {0.1}, int64[3] s3 = {1, 8, 256}, int64[4] s4 = {1, 8, 16, 16}> {
    c1 = Conv (x, w1)
    r3 = Reshape (c1, s3)
    n = Softmax <axis = 2> (r3)
    r4 = Reshape (n, s4)
    y = Conv (r4, w2)
}"""
)


def test_hardware_constants_are_documented_and_physical():
    raw = json.loads(HARDWARE_FILE.read_text())
    for key in (k for k in raw if not k.startswith("_")):
        assert f"_{key}_doc" in raw, f"hardware.json key {key!r} has no _{key}_doc"
    for key in raw["cpu"]:
        assert key in raw["_cpu_doc"], f"cpu.{key} is undocumented"
    hw = load_hardware()
    # 10 TOPS int8 = 5e12 MAC/s at 1 GHz; int16 a quarter of it
    assert hw.bpu_hz == 1e9
    assert hw["bpu_macs_per_cycle"]["int8"] * hw.bpu_hz * 2 == pytest.approx(10e12)
    assert hw["bpu_macs_per_cycle"]["int16"] == hw["bpu_macs_per_cycle"]["int8"] / 4
    assert 2e9 <= hw["ddr_bandwidth_bytes_per_s"] <= 12.8e9  # LPDDR4 32-bit peak
    cpu = hw["cpu"]
    gflops = cpu["clock_hz"] * cpu["gemm_flops_per_cycle"] * cpu["threads"] * cpu["thread_efficiency"] / 1e9
    assert 1 <= gflops <= 12 * cpu["threads"]  # an A55 peaks at 8 FLOP/cycle, 12 GFLOP/s at 1.5 GHz


def test_macs_and_params():
    m = model_from_text(CONV_RELU)
    assert node_macs(node(m, "c")) == 64 * 56 * 56 * 64 * 9
    assert node_macs(node(m, "y")) == 0
    assert model_macs(m) == 64 * 56 * 56 * 64 * 9
    assert param_count(m) == 64 * 64 * 9 + 64
    dw = model_from_text(DEPTHWISE)
    assert model_macs(dw) == 64 * 56 * 56 * 9
    lin = model_from_text(LINEAR)
    assert node_macs(node(lin, "m")) == 302 * 512 * 512


def test_bpu_op_is_max_of_compute_and_memory_plus_overhead():
    m = model_from_text(CONV_RELU)
    model = CostModel(dtype="int8")
    unit = {n.name: "bpu" for n in m.graph}
    conv = model.bpu_op(node(m, "c"), unit)
    overhead = model.hw["bpu_op_overhead_cycles"]
    assert conv.cycles == pytest.approx(max(conv.compute_s, conv.memory_s) * 1e9 + overhead)
    # weights and the model input are read from DDR (int8: one byte each); the output
    # (200 KB) stays on chip for the Relu
    assert conv.bytes_moved == 64 * 64 * 9 + 64 + 64 * 56 * 56
    assert 0 < conv.utilisation < model.hw["bpu_mac_efficiency"]["conv"] + 1e-9
    relu = CostModel(dtype="int8").estimate(m).ops[1]
    assert relu.bound == "fused" and relu.fused_into == "c"


GROUPED = (
    HEADER
    + """
g (float[1,256,28,28] x) => (float[1,256,28,28] y) <float[256,64,3,3] w = {0.1}> {
    y = Conv <pads = [1, 1, 1, 1], group = 4> (x, w)
}"""
)
DENSE_64 = (
    HEADER
    + """
g (float[1,64,28,28] x) => (float[1,64,28,28] y) <float[64,64,3,3] w = {0.1}> {
    y = Conv <pads = [1, 1, 1, 1]> (x, w)
}"""
)
RESNEXT_GROUPS = (
    HEADER
    + """
g (float[1,128,28,28] x) => (float[1,128,28,28] y) <float[128,4,3,3] w = {0.1}> {
    y = Conv <pads = [1, 1, 1, 1], group = 32> (x, w)
}"""
)


def _compute_per_mac(text: str, dtype: str = "int8") -> float:
    m = model_from_text(text)
    cost = CostModel(dtype=dtype).bpu_op(node(m, "y"), {"y": "bpu"})
    return cost.compute_s / cost.macs


@pytest.mark.parametrize("dtype", ["int8", "int16"])
def test_grouped_conv_costs_what_a_dense_conv_costs_at_equal_lane_fill(dtype):
    """The rule (docs/x5-cost-model.md): a group runs as a dense conv on the same array, so at
    equal lane fill (64 channels per group: the 16 lanes full) it costs the same per MAC."""
    m = model_from_text(GROUPED)
    assert op_class(node(m, "y")) == "grouped" and array_fill(mac_shape(node(m, "y")), 16) == 1.0
    ratio = _compute_per_mac(GROUPED, dtype) / _compute_per_mac(DENSE_64, dtype)
    assert 0.5 <= ratio <= 2.0 and ratio == pytest.approx(1.0)


def test_lane_fill_of_grouped_and_depthwise_convs():
    lanes = 16
    # one group per tile: reduction over channels per group x taps, outputs per group
    assert array_fill(MacShape(64 * 9, 64, groups=4, taps=9), lanes) == 1.0
    # groups packed on the block diagonal: depthwise 1/16, 4-channel groups 1/4, 8-channel 1/2
    assert array_fill(MacShape(9, 1, groups=64, taps=9), lanes) == pytest.approx(1 / 16)
    assert array_fill(MacShape(4 * 9, 4, groups=32, taps=9), lanes) == pytest.approx(1 / 4)
    assert array_fill(MacShape(8 * 9, 8, groups=16, taps=9), lanes) == pytest.approx(1 / 2)
    # a dense conv: 3 input channels x 9 taps fill 27 of 32 reduction lanes
    assert array_fill(MacShape(27, 64, taps=9), lanes) == pytest.approx(27 / 32)
    # ResNeXt-50's 4-channel groups: 4x a dense conv's cost per MAC, a quarter of a depthwise conv's
    resnext = _compute_per_mac(RESNEXT_GROUPS) / _compute_per_mac(DENSE_64)
    depthwise = _compute_per_mac(DEPTHWISE) / _compute_per_mac(DENSE_64)
    assert resnext == pytest.approx(4.0) and depthwise == pytest.approx(16.0)


def test_conv_transpose_groups_read_the_weight_the_other_way():
    text = (
        HEADER
        + """
g (float[1,32,8,8] x) => (float[1,32,16,16] y) <float[32,8,2,2] w = {0.1}> {
    y = ConvTranspose <strides = [2, 2], group = 4> (x, w)
}"""
    )
    shape = mac_shape(node(model_from_text(text), "y"))
    assert shape == MacShape(8 * 4, 8, groups=4, taps=4) and shape.input_channels == 8


def test_int16_and_depthwise_cost_more_per_mac():
    m = model_from_text(CONV_RELU)
    unit = {n.name: "bpu" for n in m.graph}
    c8 = CostModel(dtype="int8").bpu_op(node(m, "c"), unit)
    c16 = CostModel(dtype="int16").bpu_op(node(m, "c"), unit)
    assert c16.compute_s == pytest.approx(4 * c8.compute_s)
    dw = model_from_text(DEPTHWISE)
    d8 = CostModel(dtype="int8").bpu_op(node(dw, "y"), {"y": "bpu"})
    per_mac_dense = c8.compute_s / c8.macs
    per_mac_dw = d8.compute_s / d8.macs
    assert per_mac_dw > 5 * per_mac_dense


def test_large_activations_spill_to_ddr():
    m = model_from_text(CONV_RELU.replace("56,56", "240,320"))
    unit = {n.name: "bpu" for n in m.graph}
    conv = CostModel(dtype="int16").bpu_op(node(m, "c"), unit)
    activation = 64 * 240 * 320 * 2
    weights = (64 * 64 * 9 + 64) * 2
    assert conv.bytes_moved == weights + 2 * activation  # read the input, write the output


def test_cpu_matmul_is_far_slower_than_bpu():
    m = model_from_text(LINEAR)
    model = CostModel(dtype="int16")
    cpu = model.cpu_op(node(m, "m"))
    bpu = model.bpu_op(node(m, "m"), {"m": "bpu", "y": "bpu"})
    gflops = 2 * cpu.macs / cpu.seconds / 1e9
    assert 4 < gflops < 4 * 12  # a few GFLOP/s on each of the runtime's A55 threads
    assert cpu.seconds > 5 * bpu.seconds
    assert op_class(node(m, "m")) == "conv"  # a MatMul with a weight is a 1x1 conv on the BPU


def test_transfer_costs_sync_and_conversion():
    model = CostModel(dtype="int16")
    small = model.conversion(None, 1000, "bpu->cpu", "transfer")
    big = model.conversion(None, 1_000_000, "bpu->cpu", "transfer")
    assert small.sync_s == model.hw["transfer_sync_s"] > 0
    assert small.seconds == pytest.approx(small.sync_s + small.convert_s)
    assert big.convert_s == pytest.approx(1000 * small.convert_s)
    assert big.nbytes == 1_000_000 * (4 + 2)  # fp32 on the CPU side, int16 on the BPU side
    q = model.conversion(None, 1000, "cpu->bpu", "quantize")
    assert q.sync_s == 0


def test_estimate_timeline_sums_to_latency_and_counts_transfers():
    m = model_from_text(BPU_CPU_BPU)
    placement = {n.name: "bpu" for n in m.graph}
    placement.update({"r3": "cpu", "n": "cpu", "r4": "cpu"})
    est = CostModel().estimate(m, placement)
    assert est.latency_s == pytest.approx(sum(e.seconds for e in est.timeline))
    assert len(est.transfers) == 2
    assert {t.direction for t in est.transfers} == {"bpu->cpu", "cpu->bpu"}
    assert [q.kind for q in est.io] == ["quantize", "dequantize"]
    assert est.subgraphs == {"bpu": 2, "cpu": 1}
    lanes = [e.lane for e in est.timeline]
    assert lanes.index("transfer") > lanes.index("bpu") and "cpu" in lanes
    starts = [e.start_s for e in est.timeline]
    assert starts == sorted(starts)
    parts = est.breakdown_ms()
    assert sum(parts.values()) == pytest.approx(est.latency_s * 1e3)
    all_bpu = CostModel().estimate(m)
    assert all_bpu.transfers == [] and all_bpu.latency_s < est.latency_s


def test_estimate_uses_partition_transfers():
    from edgec.backends.x5.ops import X5_SUPPORT
    from edgec.placement import partition_model

    m = model_from_text(BPU_CPU_BPU)
    partition, _ = partition_model(m, X5_SUPPORT)
    est = CostModel().estimate(m, partition.placement, partition)
    crossings = len(partition.transfers)
    assert len(est.transfers) + len(est.io) == crossings
    # one vocabulary: `edgec check`'s transfers / I/O conversions are the compile report's
    assert len(est.transfers) == len(partition.segment_transfers) == partition.stats()["transfers"] > 0
    assert len(est.io) == len(partition.io_conversions) == partition.stats()["io_conversions"] > 0
    assert est.subgraphs == {"bpu": partition.bpu_subgraphs, "cpu": partition.cpu_subgraphs}


# ------------------------------------------------------------------ calibration set

import torch  # noqa: E402 - the torch extra is part of the dev install

CALIBRATION = [("resnet18", 2.95), ("mobilenetv2", 1.42), ("efficientnet_b2", 3.31), ("yolov8n", 7.0)]


@pytest.mark.parametrize("name,measured_ms", CALIBRATION)
def test_calibration_set_within_25_percent(name, measured_ms, tmp_path):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    try:
        from x5_calibration import _export, estimate
    finally:
        sys.path.pop(0)
    torch.set_num_threads(1)
    est = estimate(_export(name, tmp_path), "int8")
    error = (est["estimated_ms"] - measured_ms) / measured_ms
    assert math.isfinite(error) and abs(error) <= 0.25, f"{name}: {est}"
    assert est["cpu_subgraphs"] == 0 and est["bpu_subgraphs"] == 1
