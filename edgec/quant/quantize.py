"""quantize_model: plan, calibrate, choose scales (per method, or the best of them), mixed
precision, the QDQ model and its per-node accuracy — the work of the ``quantize`` pass,
callable without a pipeline.

The accuracy figures, ``method=auto``'s choice and the sensitivity search are measured on
samples calibration did not see: the held-out tail of the data (:mod:`.holdout`)."""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import onnx
import onnx_ir as ir

from edgec.quant.agreement import float_reference, output_agreement, per_node_accuracy, table_rows
from edgec.quant.calibration.observers import METHODS
from edgec.quant.calibration.run import Progress, calibrate
from edgec.quant.calibration.sources import input_specs
from edgec.quant.graph import GraphView
from edgec.quant.holdout import ROUGH_BELOW, split_calibration
from edgec.quant.options import QuantizeOptions
from edgec.quant.plan import name_nodes, parse_overrides, plan_quantization, units_of
from edgec.quant.qdq import build_qdq, upgrade_opset
from edgec.quant.result import NodeAccuracy, QuantizationResult, QuantWarning, in_sample_reason
from edgec.quant.scales import choose_scales
from edgec.quant.sensitivity import lower_to_int8

__all__ = ["quantize_model"]


def quantize_model(
    model: ir.Model | onnx.ModelProto,
    calibration: Any,
    options: QuantizeOptions | None = None,
    *,
    units: Mapping[str, str] | None = None,
    diagnostics: list[QuantWarning] | None = None,
    progress: Progress | None = None,
) -> QuantizationResult:
    """Calibrate and quantize; the work of the pass, callable without a pipeline.

    ``units`` (node -> "bpu"/"cpu") defaults to the partition's metadata on the model;
    ``diagnostics`` receives a :class:`QuantWarning` per bias fallback; ``progress(done,
    total)`` is called after each calibration sample when ``options.progress`` is on.
    """
    from edgec import ir as eir

    opts = options or QuantizeOptions()
    timings: dict[str, float] = {}
    start = time.perf_counter()
    if isinstance(model, onnx.ModelProto):
        model = ir.serde.deserialize_model(model)
    name_nodes(model)
    if units is None:
        units = units_of(model)
    proto = eir.model_to_proto(model)
    timings["serialize"] = time.perf_counter() - start
    overrides = parse_overrides(opts.dtype_override)
    t0 = time.perf_counter()
    g = GraphView.of(proto)  # with shape inference (the element types)
    timings["graph_view"] = time.perf_counter() - t0
    nodes, tensors, observed = plan_quantization(g, units, opts.dtype, overrides)
    upgraded = upgrade_opset(proto)
    qdq_args = {"upgraded": upgraded, "graph_view": g}
    timings["plan"] = time.perf_counter() - start  # serialize and graph_view included
    needs_hist = opts.method != "max"
    keep = max(opts.accuracy_samples, 1 if opts.method == "auto" or opts.sensitivity else 0)
    random = isinstance(calibration, str) and calibration == "random"
    part = None
    if not random and opts.holdout:
        part = split_calibration(calibration, input_specs(model), keep, opts.random_samples)
    stats = calibrate(
        model,
        observed,
        part if part is not None else calibration,
        histograms=needs_hist,
        bins=opts.bins,
        keep=0 if part is not None or (random and not (opts.method == "auto" or opts.sensitivity)) else keep,
        random_samples=opts.random_samples,
        progress=progress if opts.progress else None,
        proto=proto,
    )
    evaluation = part.evaluation if part is not None else stats.kept
    basis = "unknown" if random else (part.basis if part is not None else "in-sample")
    timings["calibrate"] = stats.seconds
    timings["calibrate_setup"] = stats.setup_seconds  # observer model + session; the rest is the forward passes
    t0 = time.perf_counter()
    methods = list(METHODS) if opts.method == "auto" else [opts.method]
    candidates = {
        m: choose_scales(
            g, nodes, tensors, stats, m, dtype=opts.dtype, percentile=opts.percentile, bias_overflow=opts.bias_overflow
        )
        for m in methods
    }
    scores: dict[str, float] = {}
    float_ref = None
    if len(methods) > 1:
        float_ref = float_reference(proto, evaluation)
        for m, p in candidates.items():
            scores[m] = output_agreement(float_ref, build_qdq(proto, p, **qdq_args)[0], evaluation)[0]
        method = max(methods, key=lambda m: (scores[m], m == "max"))
    else:
        method = methods[0]
    params = candidates[method]
    timings["scales"] = time.perf_counter() - t0
    int8_nodes = [n for n, nq in params.nodes.items() if nq.dtype == "int8"]
    if opts.sensitivity and opts.dtype == "int16":
        t0 = time.perf_counter()
        float_ref = float_ref or float_reference(proto, evaluation)
        params, int8_nodes, sens_scores = lower_to_int8(
            proto, g, params, stats, method, opts, overrides, units, float_ref, evaluation, qdq_args
        )
        scores.update(sens_scores)
        timings["sensitivity"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    qdq, dq = build_qdq(proto, params, **qdq_args)
    timings["qdq"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    per_node: list[NodeAccuracy] = []
    out_cos, out_sqnr = 1.0, math.inf
    sample_sqnr: list[float] = []
    # after random calibration the figures say nothing: the table lists the tensors only
    measured = [] if random else evaluation[: opts.accuracy_samples]
    if measured:  # the output figures: the plain float model vs the table's QDQ runs (the artifact's QDQ)
        reference = float_ref[: len(measured)] if float_ref is not None else float_reference(proto, measured)
        per_node, out_cos, out_sqnr = per_node_accuracy(
            proto, params, measured, qdq=(qdq, dq), float_outputs=reference, per_sample=sample_sqnr
        )
    elif random and opts.accuracy_samples > 0:
        per_node, out_cos, out_sqnr = table_rows(params, dq), math.nan, math.nan
    timings["accuracy"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - start
    result = QuantizationResult(
        params,
        qdq,
        per_node,
        out_cos,
        out_sqnr,
        scores,
        int8_nodes,
        timings,
        calibration="random" if random else "data",
        accuracy_basis=basis if measured or random else "unmeasured",
        accuracy_samples=len(measured),
        calibration_total=part.total if part is not None else stats.samples,
        holdout=opts.holdout,
        sample_sqnr_db=sample_sqnr,
    )
    if diagnostics is not None:
        for message in params.fallbacks:
            diagnostics.append(QuantWarning(message))
        if basis == "in-sample" and measured:
            diagnostics.append(QuantWarning(in_sample_reason(stats.samples, opts.holdout)))
        if basis == "held-out" and len(measured) < ROUGH_BELOW:
            diagnostics.append(QuantWarning("accuracy " + result.accuracy_reason))
    return result
