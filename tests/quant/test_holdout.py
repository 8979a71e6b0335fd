"""Accuracy figures come from samples calibration did not see: the held-out tail of --calib."""

from __future__ import annotations

import math

import numpy as np
import pytest
from quant_models import as_ir, conv_model, samples

from edgec import ir as eir
from edgec.quant import QuantizeOptions, QuantWarning, float_reference, output_agreement, quantize_model
from edgec.quant.holdout import held_out_count
from edgec.summary import quantization_items

FAST = QuantizeOptions(progress=False)


def _sqnr(reference: list[np.ndarray], candidate: list[np.ndarray]) -> float:
    signal = sum(float(np.sum(np.square(r.astype(np.float64)))) for r in reference)
    noise = sum(float(np.sum(np.square(r.astype(np.float64) - c))) for r, c in zip(reference, candidate, strict=True))
    return 10 * math.log10(signal / noise)


@pytest.mark.parametrize(("total", "cap", "held"), [(1, 4, 0), (3, 4, 0), (4, 4, 1), (8, 4, 2), (16, 4, 4), (40, 4, 4)])
def test_the_split_rule(total, cap, held):
    assert held_out_count(total, cap) == held
    assert held_out_count(total, 0) == 0


def test_figures_come_from_the_held_out_tail():
    proto = conv_model()
    data = samples(proto, 8)
    result = quantize_model(as_ir(proto), data, FAST)
    assert (result.accuracy_basis, result.accuracy_samples, result.params.samples) == ("held-out", 2, 6)
    # the scales are those of the first 6 samples alone
    alone = quantize_model(as_ir(proto), data[:6], QuantizeOptions(progress=False, holdout=False))
    assert result.params.tensors == alone.params.tensors
    # the reported SQNR is an independent measurement on the last 2 (float vs the oracle)
    held = data[6:]
    reference = [eir.session(proto).run(["y"], x)[0] for x in held]
    oracle = eir.oracle_session(result.qdq)
    assert result.output_sqnr_db == pytest.approx(_sqnr(reference, [oracle.run(["y"], x)[0] for x in held]), abs=0.01)
    report = result.report()
    assert report["accuracy"] == "held-out" and report["accuracy_samples"] == 2 and report["samples"] == 6
    assert "2 of the 8 --calib samples, held out" in report["accuracy_reason"]
    assert "**held-out** output cosine" in result.markdown()
    rough = "held-out (2 samples not used for calibration; a rough estimate: give 16+ --calib samples)"
    assert ("accuracy", rough) in quantization_items(report)
    # two held-out samples: a rough estimate, said with the per-sample spread
    per_sample = [_sqnr([r], [oracle.run(["y"], x)[0]]) for r, x in zip(reference, held, strict=True)]
    assert report["output_sqnr_db_per_sample"] == pytest.approx(per_sample, abs=0.01)
    low, high = min(per_sample), max(per_sample)
    assert f"2 sample(s) make a rough estimate (per sample {low:.1f} to {high:.1f} dB)" in report["accuracy_reason"]


def test_enough_held_out_samples_are_no_rough_estimate():
    proto = conv_model()
    report = quantize_model(as_ir(proto), samples(proto, 16), FAST).report()
    assert report["accuracy_samples"] == 4 and len(report["output_sqnr_db_per_sample"]) == 4
    assert "rough" not in report["accuracy_reason"]
    assert ("accuracy", "held-out (4 samples not used for calibration)") in quantization_items(report)


def test_a_stream_of_unknown_length_splits_the_same():
    proto = conv_model()
    data = samples(proto, 8)
    listed = quantize_model(as_ir(proto), data, FAST)
    streamed = quantize_model(as_ir(proto), (x for x in data), FAST)
    assert streamed.params.tensors == listed.params.tensors
    assert (streamed.accuracy_samples, streamed.output_sqnr_db) == (2, listed.output_sqnr_db)


def test_too_few_samples_are_in_sample_and_say_so():
    proto = conv_model()
    warnings: list[QuantWarning] = []
    result = quantize_model(as_ir(proto), samples(proto, 3), FAST, diagnostics=warnings)
    assert (result.accuracy_basis, result.params.samples, result.accuracy_samples) == ("in-sample", 3, 3)
    assert any("in-sample" in w.message and "too few" in w.message for w in warnings)
    report = result.report()
    assert report["accuracy"] == "in-sample" and "overstate" in report["accuracy_reason"]
    assert "**in-sample**" in result.markdown()
    assert any(k == "accuracy" and v.startswith("IN-SAMPLE") for k, v in quantization_items(report))
    every = quantize_model(as_ir(proto), samples(proto, 8), QuantizeOptions(progress=False, holdout=False))
    assert every.accuracy_basis == "in-sample" and every.params.samples == 8
    assert "quantize.holdout=false" in every.report()["accuracy_reason"]


def test_random_calibration_stays_unknown():
    result = quantize_model(as_ir(conv_model()), "random", FAST)
    report = result.report()
    assert report["accuracy"] == "unknown" and report["output_sqnr_db"] is None and result.params.samples == 8


def test_auto_chooses_on_the_held_out_samples():
    proto = conv_model()
    data = samples(proto, 8)
    result = quantize_model(as_ir(proto), data, QuantizeOptions(progress=False, method="auto"))
    held = data[6:]
    chosen = quantize_model(as_ir(proto), data, QuantizeOptions(progress=False, method=result.params.method))
    expected = output_agreement(float_reference(proto, held), chosen.qdq, held)[0]
    assert result.method_scores[result.params.method] == pytest.approx(expected, abs=1e-12)
