"""The x5 backend end to end: artifact files, report contract, trace, loading and running,
check, and the paper's Table II mechanism on the ACT reference."""

from __future__ import annotations

import csv
import json
import time

import numpy as np
import onnx
import pytest
from x5_helpers import HEADER, model_from_text

from edgec import ir as eir
from edgec.artifact import load_artifact
from edgec.backends.x5 import X5Backend
from edgec.compiler import compile_model
from edgec.registry import default_registry

# a conv net whose middle is rank 3: without ISU the Softmax runs on the CPU
MIXED = (
    HEADER
    + """
g (float[1,8,16,16] x) => (float[1,8,16,16] y)
  <float[8,8,1,1] w1 = {0.1}, float[8,8,1,1] w2 = {0.1}, int64[3] s3 = {1, 8, 256}, int64[4] s4 = {1, 8, 16, 16}> {
    c1 = Conv (x, w1)
    a = Relu (c1)
    r3 = Reshape (a, s3)
    n = Softmax <axis = 2> (r3)
    r4 = Reshape (n, s4)
    y = Conv (r4, w2)
}"""
)

REPORT_FIELDS = (
    "target",
    "model",
    "latency_ms",
    "fps",
    "bpu",
    "cpu",
    "transfers",
    "ddr_bytes",
    "isu",
    "quantization",
    "passes",
)


@pytest.fixture
def mixed_path(tmp_path):
    model = model_from_text(MIXED)
    path = tmp_path / "mixed.onnx"
    eir.save_model(model, path)
    return path


def compile_mixed(mixed_path, tmp_path, **kw):
    # cost_aware off: on a model this small the partition rightly moves everything to the CPU
    options = {"partition": {"cost_aware": "false"}}
    return compile_model(mixed_path, "x5", tmp_path / "out", calibration="random", options=options, **kw)


def test_registered_with_pipelines():
    backend = default_registry().get_backend("x5")
    assert isinstance(backend, X5Backend)
    assert backend.default_pipeline == ("simplify", "isu", "partition", "quantize")
    assert backend.check_pipeline == ("simplify", "isu", "partition")
    assert backend.description


@pytest.mark.parametrize("disable", [(), ("isu",)])
def test_artifact_files_and_report_contract(mixed_path, tmp_path, disable):
    art = compile_mixed(mixed_path, tmp_path, disable=disable)
    for f in (
        "model.onnx",
        "program.json",
        "layers.csv",
        "trace.json",
        "report.json",
        "report.md",
        "quantized.onnx",
        "quantization.json",
    ):
        assert (art.path / f).is_file(), f
    # one file per distinct graph: the float model serves both roles
    assert art.program["model"] == art.program["optimized_float"] == "model.onnx"
    assert not (art.path / "optimized_float.onnx").exists()
    onnx_files = sorted(p.name for p in art.path.glob("*.onnx"))
    contents = [(art.path / n).read_bytes() for n in onnx_files]
    assert len(set(contents)) == len(contents), onnx_files
    r = art.report
    for key in REPORT_FIELDS:
        assert r[key] is not None, key
    assert r["target"] == "x5" and r["latency_ms"] > 0 and r["fps"] == pytest.approx(1e3 / r["latency_ms"])
    assert set(r["bpu"]) >= {"ops", "subgraphs", "macs", "cycles", "ms"}
    assert set(r["cpu"]) >= {"ops", "ms"} and set(r["transfers"]) >= {"count", "bytes", "ms"}
    assert set(r["isu"]) >= {"non4d_before", "non4d_after"}
    assert r["quantization"]["dtype"] == "int16"
    assert r["quantization"]["method"] == "max" and r["quantization"]["samples"] > 0
    # calibrated on random inputs: no accuracy figure (tests/quant/test_random_calibration_report.py)
    assert r["quantization"]["calibration"] == "random" and r["quantization"]["min_cosine"] is None
    parts = r["bpu"]["ms"] + r["cpu"]["ms"] + r["transfers"]["ms"] + r["transfers"]["io_ms"]
    assert parts <= r["latency_ms"] + 1e-9
    md = (art.path / "report.md").read_text()
    for title in ("Where the time goes", "Top 10 layers", "CPU nodes", "Partition decisions", "Quantization"):
        assert f"## {title}" in md
    assert "int16" in md and "float" in md
    if disable:  # ISU off: the rank-3 Softmax stays on the CPU, between two BPU subgraphs
        assert r["isu"]["enabled"] is False and r["isu"]["non4d_before"] == r["isu"]["non4d_after"] > 0
        assert r["cpu"]["ops"] >= 1 and r["bpu"]["subgraphs"] == 2 and r["transfers"]["count"] == 2
        assert "Softmax" in md.split("## CPU nodes")[1].split("##")[0]
    else:
        assert r["isu"]["enabled"] is True and r["isu"]["non4d_after"] == 0
        assert r["cpu"]["ops"] == 0 and r["bpu"]["subgraphs"] == 1 and r["transfers"]["count"] == 0


def test_trace_is_a_chrome_trace_summing_to_the_latency(mixed_path, tmp_path):
    art = compile_mixed(mixed_path, tmp_path, disable=("isu",))
    trace = json.loads((art.path / "trace.json").read_text())
    events = trace["traceEvents"]
    complete = [e for e in events if e["ph"] == "X"]
    assert complete
    for e in complete:
        assert {"name", "ph", "ts", "dur", "pid", "tid"} <= set(e)
        assert e["dur"] >= 0 and e["ts"] >= 0
    assert sum(e["dur"] for e in complete) / 1e3 == pytest.approx(art.report["latency_ms"], rel=1e-9)
    lanes = {e["args"]["name"] for e in events if e["ph"] == "M" and e["name"] == "thread_name"}
    assert any("BPU" in n for n in lanes) and any("CPU" in n for n in lanes) and any("transfer" in n for n in lanes)
    used = {e["tid"] for e in complete}
    named = {e["tid"] for e in events if e["ph"] == "M" and e["name"] == "thread_name"}
    assert used <= named


def test_layers_csv_and_program(mixed_path, tmp_path):
    art = compile_mixed(mixed_path, tmp_path, disable=("isu",))
    rows = list(csv.DictReader((art.path / "layers.csv").open()))
    model = eir.load_model(art.path / "model.onnx")
    assert [r["name"] for r in rows] == [n.name for n in model.graph]
    for col in ("name", "op_type", "unit", "macs", "cycles", "share", "utilisation", "bytes_moved"):
        assert col in rows[0]
    assert {r["unit"] for r in rows} == {"bpu", "cpu"}
    assert sum(float(r["share"]) for r in rows) <= 1.0 + 1e-6
    conv = next(r for r in rows if r["name"] == "c1")
    assert int(conv["macs"]) == 8 * 8 * 16 * 16 and int(conv["bytes_moved"]) > 0
    program = art.program
    assert program["backend"] == "x5" and program["dtype"] == "int16"
    assert program["predicted_latency_ms"] == pytest.approx(art.report["latency_ms"])
    assert [s["unit"] for s in program["segments"]] == ["bpu", "cpu", "bpu"]
    assert all(n.metadata_props.get("edgec.unit") in ("bpu", "cpu") for n in model.graph)


def test_optimized_float_keeps_the_original_interface(mixed_path, tmp_path):
    art = compile_mixed(mixed_path, tmp_path)
    original = onnx.load(str(mixed_path))
    optimized = onnx.load(str(art.path / art.program["optimized_float"]))

    def interface(m, which):
        return [(v.name, [d.dim_value for d in v.type.tensor_type.shape.dim]) for v in getattr(m.graph, which)]

    assert interface(optimized, "input") == interface(original, "input")
    assert interface(optimized, "output") == interface(original, "output")


@pytest.mark.parametrize("disable", [(), ("isu",)])
def test_load_and_run_matches_onnxruntime(mixed_path, tmp_path, disable):
    art = compile_mixed(mixed_path, tmp_path, disable=disable)
    exe = load_artifact(art.path).load_executable()
    session = eir.ort_session(mixed_path)
    inputs = eir.random_inputs(session, seed=1)
    expected = eir.run_model(session, inputs)
    result = exe.run(inputs)
    assert exe.input_names == ["x"] and exe.output_names == ["y"]
    assert exe.input_shapes() == {"x": (1, 8, 16, 16)}
    np.testing.assert_allclose(result.outputs["y"], expected["y"], rtol=1e-4, atol=1e-5)
    assert result.predicted_latency_s == pytest.approx(art.report["latency_ms"] / 1e3)
    assert result.host_seconds > 0
    from edgec.errors import BackendError

    with pytest.raises(BackendError, match="shape"):
        exe.run({"x": np.zeros((1, 8, 4, 4), np.float32)})


def test_check_returns_the_placement_table(mixed_path):
    from edgec.compiler import run_pipeline
    from edgec.pipeline import PassContext

    backend = X5Backend()
    ctx = PassContext(target=backend, disabled=frozenset({"isu"}), options={"partition": {"cost_aware": False}})
    result = run_pipeline(eir.load_model(mixed_path), ctx, backend.check_pipeline, registry=default_registry())
    table = backend.check(result.model, ctx)
    from rich.console import Console

    console = Console(width=200, record=True)
    console.print(table)
    text = console.export_text()
    assert "Softmax" in text and "CPU" in text and "BPU" in text


# ------------------------------------------------------------------ Table II on the ACT reference

import torch  # noqa: E402 - the torch extra is part of the dev install


@pytest.fixture(scope="module")
def act_reports(tmp_path_factory):
    from edgec.zoo.export import export_onnx

    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("act")
    path = export_onnx("act", tmp / "act.onnx")
    reports, seconds = {}, {}
    for label, disable in (("without_isu", ("isu",)), ("with_isu", ())):
        start = time.perf_counter()
        art = compile_model(path, "x5", tmp / label, disable=disable, calibration="random")
        seconds[label] = time.perf_counter() - start
        reports[label] = art.report
    return reports, seconds


def test_act_with_isu_is_within_25_percent_of_the_paper(act_reports):
    reports, seconds = act_reports
    r = reports["with_isu"]
    assert abs(r["latency_ms"] / 103.0 - 1) <= 0.25, r
    assert r["bpu"]["subgraphs"] == 1 and r["cpu"]["ops"] == 0
    assert r["quantization"]["dtype"] == "int16"
    assert max(seconds.values()) < 60  # compiling the ACT reference for x5


def test_act_reports_show_where_the_time_goes(act_reports):
    reports, _ = act_reports
    without, with_isu = reports["without_isu"], reports["with_isu"]
    assert without["cpu"]["ops"] > 0 and without["transfers"]["count"] > 0
    assert without["bpu"]["subgraphs"] > with_isu["bpu"]["subgraphs"]
    assert without["isu"]["non4d_after"] > with_isu["isu"]["non4d_after"] == 0
    for r in reports.values():
        assert r["bpu"]["ms"] + r["cpu"]["ms"] + r["transfers"]["ms"] <= r["latency_ms"]


def test_act_isu_speedup_is_at_least_4x(act_reports):
    reports, _ = act_reports
    ratio = reports["without_isu"]["latency_ms"] / reports["with_isu"]["latency_ms"]
    assert ratio >= 4, ratio


def test_run_states_and_sets_the_threads(mixed_path, tmp_path, capsys, monkeypatch):
    """`edgec run --threads N` runs the simulator on N threads and says so; the executable states it."""
    from edgec.backends.x5.threads import blas_threads, set_blas_threads
    from edgec.cli import main

    art = compile_mixed(mixed_path, tmp_path)
    monkeypatch.delenv("EDGEC_THREADS", raising=False)
    try:
        with pytest.raises(SystemExit) as exit_info:
            main(["run", str(art.path), "--threads", "1"])
        out = capsys.readouterr().out
        assert exit_info.value.code in (0, None)
        if blas_threads() is not None:  # numpy's BLAS is OpenBLAS: the count is read back
            assert "1 thread(s)" in " ".join(out.split())
            assert load_artifact(art.path).load_executable().threads == 1
    finally:
        monkeypatch.delenv("EDGEC_THREADS", raising=False)
        set_blas_threads(None)
