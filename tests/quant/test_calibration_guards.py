"""Calibration data sources and the guards on bad calibration data."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from quant_models import as_ir, conv_model, mlp_model, samples

from edgec.errors import CalibrationError
from edgec.quant import QuantizeOptions, quantize_model, scale_for
from edgec.quant.calibration import HistogramObserver, calibration_samples, input_specs
from edgec.quant.scales import INT16_HEADROOM

FAST = QuantizeOptions(progress=False, accuracy_samples=0)


def specs_of(proto):
    return input_specs(as_ir(proto))


def test_nan_in_calibration_data_names_input_and_sample():
    proto = mlp_model()
    data = samples(proto, 3)
    data[2]["q"][0, 1, 3] = np.nan
    with pytest.raises(CalibrationError, match=r"sample 2: input 'q' has 1 NaN and 0 Inf"):
        quantize_model(as_ir(proto), data, FAST)


def test_inf_in_npz_stack_names_input_and_sample(tmp_path):
    proto = conv_model()
    x = np.random.default_rng(0).standard_normal((4, 1, 3, 16, 16)).astype(np.float32)
    x[3, 0, 1, 2, 2] = np.inf
    np.savez(tmp_path / "calib.npz", x=x)
    with pytest.raises(CalibrationError, match=r"sample 3: input 'x' has 0 NaN and 1 Inf"):
        quantize_model(as_ir(proto), str(tmp_path / "calib.npz"), FAST)


def test_empty_calibration_set_is_an_error(tmp_path):
    proto = conv_model()
    with pytest.raises(CalibrationError, match="empty"):
        quantize_model(as_ir(proto), [], FAST)
    (tmp_path / "empty").mkdir()
    with pytest.raises(CalibrationError, match="empty"):
        quantize_model(as_ir(proto), str(tmp_path / "empty"), FAST)


def test_shape_mismatch_names_the_input():
    proto = mlp_model()
    data = samples(proto, 2)
    data[1]["s"] = np.zeros((1, 4, 7), np.float32)
    with pytest.raises(
        CalibrationError, match=r"sample 1: input 's' has shape \[1, 4, 7\], the model expects \[1, 4, 6\]"
    ):
        quantize_model(as_ir(proto), data, FAST)


def test_missing_input_is_named():
    proto = mlp_model()
    data = [{"s": np.zeros((1, 4, 6), np.float32)}]
    with pytest.raises(CalibrationError, match="has no input 'q'"):
        quantize_model(as_ir(proto), data, FAST)


def test_zero_and_constant_tensors_get_finite_nonzero_scales():
    for threshold in (0.0, 1e-40, math.nan, math.inf, 5.0):
        for dtype in ("int8", "int16"):
            s = scale_for(threshold, dtype)
            assert math.isfinite(s) and s > 0
    proto = conv_model(zero_branch=True)
    data = samples(proto, 2)
    result = quantize_model(as_ir(proto), data, FAST)
    scales = {t: info["scale"] for t, info in result.params.tensors.items()}
    assert scales["z"] > 0 and math.isfinite(scales["z"])  # the all-zero tensor
    assert all(s > 0 and math.isfinite(s) for s in scales.values())
    constant = [{"x": np.full((1, 3, 16, 16), 2.5, np.float32)}]
    result = quantize_model(as_ir(conv_model()), constant, FAST)
    # int16 max: the constant's range plus the least headroom
    assert result.params.tensors["x"]["scale"] == pytest.approx(2.5 * (1 + INT16_HEADROOM) / 32767, rel=1e-6)


def test_sources_npz_stack_directory_and_iterable(tmp_path):
    proto = mlp_model()
    specs = specs_of(proto)
    data = samples(proto, 5)
    np.savez(tmp_path / "stack.npz", s=np.stack([d["s"] for d in data]), q=np.stack([d["q"] for d in data]))
    streamed = list(calibration_samples(str(tmp_path / "stack.npz"), specs))
    assert len(streamed) == 5 and np.array_equal(streamed[4]["q"], data[4]["q"])
    directory = tmp_path / "dir"
    directory.mkdir()
    for i, d in enumerate(data[:3]):
        np.savez(directory / f"{i:03d}.npz", **d)
    sub = directory / "zz_sample"
    sub.mkdir()
    for k, v in data[3].items():
        np.save(sub / f"{k}.npy", v)
    from_dir = list(calibration_samples(str(directory), specs))
    assert len(from_dir) == 4 and np.array_equal(from_dir[3]["s"], data[3]["s"])
    assert len(list(calibration_samples(iter(data), specs))) == 5
    assert len(list(calibration_samples("random", specs, random_samples=3))) == 3


def test_random_calibration_warns_through_the_pass():
    from edgec.passes.quantize import Quantize
    from edgec.pipeline import PassContext, PassManager

    ctx = PassContext(calibration="random", options={"quantize": {"progress": "false", "accuracy_samples": "1"}})
    result = PassManager([Quantize()]).run(as_ir(conv_model()), ctx)
    assert any("random" in d.message and d.severity == "warning" for d in result.diagnostics)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(min_value=0.01, max_value=1000.0), min_size=1, max_size=6), st.integers(0, 10_000))
def test_histogram_rebinning_keeps_counts_and_matches_direct_binning(maxima, seed):
    rng = np.random.default_rng(seed)
    obs = HistogramObserver(bins=256)
    chunks = []
    for m in maxima:
        chunk = rng.uniform(-m, m, size=200)
        chunk[0] = m
        obs.update(chunk)
        chunks.append(chunk)
    everything = np.abs(np.concatenate(chunks))
    assert obs.counts.sum() == everything.size
    assert obs.range >= everything.max() * (1 - 1e-12)
    assert obs.amax == pytest.approx(everything.max())
    # every value lies in a bin no more than one bin away from where direct binning puts it
    direct = np.minimum((everything * (obs.bins / obs.range)).astype(np.int64), obs.bins - 1)
    cumulative_direct = np.cumsum(np.bincount(direct, minlength=obs.bins))
    cumulative = np.cumsum(obs.counts)
    assert np.all(cumulative[1:] >= cumulative_direct[:-1]) and np.all(cumulative[:-1] <= cumulative_direct[1:])
    for method in ("max", "percentile", "mse", "kl"):
        t = obs.threshold(method, 32767)
        assert 0 < t <= obs.amax * (1 + 1e-9)


@pytest.mark.parametrize("histograms", [False, True])
def test_calibration_leaves_the_callers_proto_as_it_was_and_reads_large_weights_from_memory(histograms):
    """The observer outputs are added to the caller's proto only while the session is made;
    a weight over edgec.ir.IN_MEMORY_MIN_BYTES reaches onnxruntime as an array."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from edgec import ir as eir
    from edgec.quant import calibrate

    rng = np.random.default_rng(3)
    weight = rng.standard_normal((64, 128)).astype(np.float32)
    assert weight.nbytes >= eir.IN_MEMORY_MIN_BYTES
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["x", "w"], ["h"], name="mm"), helper.make_node("Relu", ["h"], ["y"], name="relu")],
        "big_weight",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 64])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 128])],
        initializer=[numpy_helper.from_array(weight, "w")],
    )
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    before = proto.SerializeToString()
    data = samples(proto, 3)
    stats = calibrate(as_ir(proto), ["h", "y"], data, histograms=histograms, threads=1, proto=proto)
    assert proto.SerializeToString() == before
    onnx.checker.check_model(proto)
    h = np.stack([d["x"] @ weight for d in data])
    assert stats.absmax["h"].amax == pytest.approx(float(np.abs(h).max()), rel=1e-6)
    assert stats.absmax["y"].amax == pytest.approx(float(np.maximum(h, 0).max()), rel=1e-6)
