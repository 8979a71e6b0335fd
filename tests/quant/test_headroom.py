"""Ranges that hold on new inputs: int16 ``max`` leaves the spread of the per-sample maxima as
headroom, a normalization's few-element statistics get it in any type (capped by their input's
range, where the math bounds them), and a calibration resting on few values says so."""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper
from quant_models import as_ir, samples

from edgec.quant import QuantizeOptions, quantize_model
from edgec.quant.calibration import AbsMaxObserver
from edgec.quant.scales import INT16_HEADROOM, INT16_SPREADS, VOLATILE_SPREAD, int16_max_threshold


def group_norm_model() -> onnx.ModelProto:
    """x[1, 8, 16, 16] -> Conv -> per-group statistics (2 groups) -> normalized -> Conv: ISU's
    InstanceNormalization decomposition on [1, 2, 4*16, 16]."""
    rng = np.random.default_rng(3)
    inits = [
        numpy_helper.from_array((rng.standard_normal((8, 8, 3, 3)) * 0.2).astype(np.float32), "w1"),
        numpy_helper.from_array(np.asarray([1, 2, 64, 16], np.int64), "grouped"),
        numpy_helper.from_array(np.asarray([1, 8, 16, 16], np.int64), "ungrouped"),
        numpy_helper.from_array(np.asarray([2, 3], np.int64), "axes"),
        numpy_helper.from_array(np.full((1, 1, 1, 1), 1e-5, np.float32), "eps"),
        numpy_helper.from_array((rng.standard_normal((4, 8, 1, 1)) * 0.3).astype(np.float32), "w2"),
    ]
    nodes = [
        helper.make_node("Conv", ["x", "w1"], ["c"], name="conv1", pads=[1, 1, 1, 1]),
        helper.make_node("Reshape", ["c", "grouped"], ["g"], name="group"),
        helper.make_node("ReduceMean", ["g", "axes"], ["mean"], name="mean", keepdims=1),
        helper.make_node("Sub", ["g", "mean"], ["centred"], name="centre"),
        helper.make_node("Mul", ["centred", "centred"], ["square"], name="square"),
        helper.make_node("ReduceMean", ["square", "axes"], ["var"], name="var", keepdims=1),
        helper.make_node("Add", ["var", "eps"], ["var_eps"], name="var_eps"),
        helper.make_node("Sqrt", ["var_eps"], ["std"], name="std"),
        helper.make_node("Div", ["centred", "std"], ["n"], name="normalize"),
        helper.make_node("Reshape", ["n", "ungrouped"], ["u"], name="ungroup"),
        helper.make_node("Conv", ["u", "w2"], ["y"], name="conv2"),
    ]
    graph = helper.make_graph(
        nodes,
        "group_norm",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 8, 16, 16])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4, 16, 16])],
        initializer=inits,
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=8)


def quantize(proto: onnx.ModelProto, dtype: str = "int16", method: str = "max", count: int = 8):
    opts = QuantizeOptions(progress=False, accuracy_samples=0, dtype=dtype, method=method)
    return quantize_model(as_ir(proto), samples(proto, count), opts)


def per_sample_amax(proto: onnx.ModelProto, tensor: str, count: int = 8, seed: int = 0) -> list[float]:
    """The max of |tensor| on each of ``count`` samples (seed 0: the calibration samples)."""
    from edgec import ir as eir

    model = onnx.ModelProto()
    model.CopyFrom(proto)
    model.graph.output.append(helper.make_empty_tensor_value_info(tensor))
    session = eir.session(model, optimize="basic")
    return [float(np.abs(session.run([tensor], x)[0]).max()) for x in samples(proto, count, seed=seed)]


def test_observer_headroom_is_the_spread_of_the_per_sample_maxima():
    obs = AbsMaxObserver()
    for amax in (3.0, 2.5, 2.0):
        obs.update_amax(amax, 10)
    assert obs.threshold() == 3.0 and obs.headroom_threshold() == 4.0
    assert obs.values == 30 and obs.few_values()
    obs.update(np.ones(2000, np.float32))
    assert obs.elements == 2000 and not obs.few_values()


def test_int16_max_takes_headroom_and_int8_the_plain_max():
    """int16: the max plus the spread of the per-sample maxima, at least a fifth of the max."""
    proto = group_norm_model()
    maxima = per_sample_amax(proto, "c")
    expected = max(maxima) + max(INT16_SPREADS * (max(maxima) - min(maxima)), INT16_HEADROOM * max(maxima))
    s16 = quantize(proto).params.scale("c")
    s8 = quantize(proto, "int8").params.scale("c")
    assert abs(s16 * 32767 / expected - 1) < 1e-5
    assert abs(s8 * 127 / max(maxima) - 1) < 1e-5


def test_statistics_take_headroom_in_any_method_capped_by_the_input_range():
    proto = group_norm_model()
    params = quantize(proto, "int8", "percentile").params
    for stat in ("mean", "var", "var_eps", "std"):  # 2 elements x 8 samples each
        maxima = per_sample_amax(proto, stat)
        headroom = max(maxima) + (max(maxima) - min(maxima))
        threshold = params.scale(stat) * 127
        assert threshold >= max(maxima) * (1 - 1e-6), stat
        if stat in ("mean", "var"):  # a mean stays within its input's range
            source = params.scale("g" if stat == "mean" else "square") * 127
            assert threshold <= max(source, max(maxima)) * (1 + 1e-6)
            assert abs(threshold - min(headroom, max(source, max(maxima)))) <= 1e-6 * threshold
        else:
            assert abs(threshold / headroom - 1) < 1e-5, stat
    assert any("resting on fewer than 1024 values" in w and "2 element(s) x 8 sample(s)" in w for w in params.warnings)


def test_few_samples_warn():
    proto = group_norm_model()
    assert any("calibrated on 3 sample(s)" in w for w in quantize(proto, count=3).params.warnings)
    assert not any("sample(s): ranges" in w for w in quantize(proto, count=8).params.warnings)


def test_statistics_hold_on_new_inputs():
    """No statistic of 16 new inputs saturates."""
    proto = group_norm_model()
    params = quantize(proto).params
    for stat in ("mean", "var", "std"):
        held_out = per_sample_amax(proto, stat, 16, seed=7)
        assert max(held_out) <= params.scale(stat) * 32767, stat


def softmax_model() -> onnx.ModelProto:
    """x[1, 4, 8, 8] -> Conv -> Softmax over the last axis -> Conv: attention-like probabilities."""
    rng = np.random.default_rng(5)
    inits = [
        numpy_helper.from_array((rng.standard_normal((4, 4, 1, 1)) * 3.0).astype(np.float32), "w1"),
        numpy_helper.from_array((rng.standard_normal((2, 4, 1, 1)) * 0.5).astype(np.float32), "w2"),
    ]
    nodes = [
        helper.make_node("Conv", ["x", "w1"], ["logits"], name="conv1"),
        helper.make_node("Softmax", ["logits"], ["p"], name="softmax", axis=-1),
        helper.make_node("Conv", ["p", "w2"], ["y"], name="conv2"),
    ]
    graph = helper.make_graph(
        nodes,
        "softmax",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4, 8, 8])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2, 8, 8])],
        initializer=inits,
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=8)


def test_a_bounded_output_never_gets_a_threshold_above_its_bound():
    """Softmax's |y| <= 1: its int16 headroom stops at 1; an unbounded tensor keeps all of it."""
    proto = softmax_model()
    params = quantize(proto).params
    p, logits = per_sample_amax(proto, "p"), per_sample_amax(proto, "logits")
    assert max(p) + max(INT16_SPREADS * (max(p) - min(p)), INT16_HEADROOM * max(p)) > 1.0  # would pass the bound
    assert abs(params.scale("p") * 32767 - 1.0) < 1e-6
    assert params.scale("logits") * 32767 >= max(logits) * (1 + INT16_HEADROOM) * (1 - 1e-6)


def test_volatile_ranges_warn():
    """A tensor whose per-sample maxima spread by more than the int16 headroom is named."""
    proto = softmax_model()
    stats_free = quantize(proto).params.warnings
    maxima = per_sample_amax(proto, "logits")
    volatile = (max(maxima) - min(maxima)) / max(maxima) > VOLATILE_SPREAD
    named = [w for w in stats_free if "per-sample maxima that vary by more than 25%" in w]
    assert bool(named) == volatile
    scaled = [{"x": x["x"] * (1.0 + 3.0 * i)} for i, x in enumerate(samples(proto, 8))]
    warnings = quantize_model(as_ir(proto), scaled, QuantizeOptions(progress=False, accuracy_samples=0)).params.warnings
    (message,) = [w for w in warnings if "per-sample maxima that vary by more than 25%" in w]
    assert message.startswith("2 tensor(s)") and ("'x'" in message or "'logits'" in message)  # not p: bounded


def exp_model() -> onnx.ModelProto:
    """x[1, 4, 8, 8] -> Conv -> Exp -> Conv: an exponential whose maxima vary by a factor."""
    rng = np.random.default_rng(11)
    inits = [
        numpy_helper.from_array((rng.standard_normal((4, 4, 1, 1)) * 0.8).astype(np.float32), "w1"),
        numpy_helper.from_array((rng.standard_normal((2, 4, 1, 1)) * 0.5).astype(np.float32), "w2"),
    ]
    nodes = [
        helper.make_node("Conv", ["x", "w1"], ["logits"], name="conv1"),
        helper.make_node("Exp", ["logits"], ["e"], name="exp"),
        helper.make_node("Conv", ["e", "w2"], ["y"], name="conv2"),
    ]
    graph = helper.make_graph(
        nodes,
        "exp",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4, 8, 8])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2, 8, 8])],
        initializer=inits,
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=8)


def test_an_exponentials_headroom_is_the_ratio_of_its_maxima():
    """Exp's maxima vary by a factor: int16 max takes max * (max / smallest max) when that is more
    than the spread rule gives; its input (a conv) keeps the spread rule."""
    proto = exp_model()
    params = quantize(proto).params
    e, logits = per_sample_amax(proto, "e"), per_sample_amax(proto, "logits")
    spread_rule = max(e) + max(INT16_SPREADS * (max(e) - min(e)), INT16_HEADROOM * max(e))
    assert max(e) / min(e) > 1.5 and max(e) * max(e) / min(e) > spread_rule  # the ratio decides here
    assert abs(params.scale("e") * 32767 / (max(e) * max(e) / min(e)) - 1) < 1e-5
    expected = max(logits) + max(INT16_SPREADS * (max(logits) - min(logits)), INT16_HEADROOM * max(logits))
    assert abs(params.scale("logits") * 32767 / expected - 1) < 1e-5
    obs = AbsMaxObserver()
    for amax in (1.0, 2.0):
        obs.update_amax(amax, 4096)
    assert int16_max_threshold(obs) == 3.0 and int16_max_threshold(obs, exponential=True) == 4.0
