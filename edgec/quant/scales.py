"""Scales: symmetric (zero point 0) scales of activations, weights and biases.

* activations: one scale per tensor, from the calibration method's threshold; with
  ``max`` in int16 with headroom (the spread of the per-sample maxima, at least a fifth
  of the max; an exponential's output: their ratio), and for a tensor whose range rests
  on few values with the spread in any type; never above a bounded op's bound
  (:func:`activation_thresholds`);
* weights of Conv / Gemm / MatMul: one scale per output channel, values in
  [-qmax, qmax]; other float constants an integer op reads: one scale per tensor;
* biases of Conv / Gemm, and the constant of an Add the plan folds into a Conv or
  MatMul: int32 at scale ``s_in * s_w[c]``, range-checked. A bias that
  does not fit is, by default (``bias_overflow=shift``), stored at ``s_in * s_w[c] * 2^k``
  with the smallest k that fits; ``raise_weight_scale`` raises that channel's weight
  scale instead, ``error`` refuses. Every such node is listed in ``QuantParams.fallbacks``.

:func:`scale_for` turns a threshold into a scale; a zero or denormal threshold (an
all-zero or vanishing tensor) gives the scale of ``1.0``, so a scale is always finite
and positive.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

import numpy as np
import onnx

from edgec.errors import CalibrationError
from edgec.quant.calibration.observers import FEW_VALUES, ZERO_THRESHOLD, AbsMaxObserver
from edgec.quant.calibration.run import CalibrationStats
from edgec.quant.dtypes import INT32_MAX, numpy_type, qmax
from edgec.quant.graph import GraphView
from edgec.quant.params import NodeQuant, QuantParams
from edgec.quant.plan import weight_axis

#: Fewer calibration samples than this get a warning.
FEW_SAMPLES = 8

__all__ = [
    "activation_thresholds",
    "bias_scales",
    "bias_values",
    "choose_scales",
    "quantize_bias",
    "quantize_weight",
    "scale_for",
    "scales_for",
]


def scales_for(thresholds: np.ndarray, dtype: str) -> np.ndarray:
    """:func:`scale_for` of every element of ``thresholds`` (float64 values of float32 scales)."""
    t = np.asarray(thresholds, np.float64)
    t = np.where(np.isfinite(t) & (t > ZERO_THRESHOLD), t, 1.0)
    scales = (t / qmax(dtype)).astype(np.float32)
    return np.maximum(scales, np.finfo(np.float32).tiny).astype(np.float64)


def scale_for(threshold: float, dtype: str) -> float:
    """The symmetric scale mapping ``threshold`` to the type's largest value.

    Never zero, NaN or Inf: a zero, vanishing or non-finite threshold (all-zero or
    constant-zero tensor) gives ``1 / qmax`` times 1.0, i.e. the scale of the range
    [-1, 1]; every value of such a tensor quantizes to 0 either way.
    """
    if not math.isfinite(threshold) or threshold <= ZERO_THRESHOLD:
        threshold = 1.0
    scale = float(np.float32(threshold / qmax(dtype)))
    # float32 keeps it a normal number: onnxruntime reads scales as float32.
    return max(scale, float(np.finfo(np.float32).tiny))


def choose_scales(
    proto: onnx.ModelProto | GraphView,
    nodes: dict[str, NodeQuant],
    tensors: dict[str, dict[str, Any]],
    stats: CalibrationStats,
    method: str,
    *,
    dtype: str,
    percentile: float = 99.99,
    bias_overflow: str = "shift",
) -> QuantParams:
    """Scales of every tensor, weight and bias for one calibration method; ``dtype`` is the
    model's default quantized type (the plan's nodes carry their own)."""
    g = GraphView.of(proto) if not isinstance(proto, GraphView) else proto
    thresholds, sparse = activation_thresholds(g, tensors, stats, method, percentile)
    out: dict[str, dict[str, Any]] = {}
    for name, threshold in thresholds.items():
        d = tensors[name]["dtype"]
        out[name] = {"scale": scale_for(threshold, d), "dtype": d}
    for name, info in tensors.items():
        if "alias" in info:
            out[name] = {
                "scale": out[info["alias"]]["scale"],
                "dtype": out[info["alias"]]["dtype"],
                "alias": info["alias"],
            }
    fallbacks: list[str] = []
    new_nodes: dict[str, NodeQuant] = {}
    for name, nq in nodes.items():
        spec = nq.bias  # the plan's: the node's own bias input or a folded Add's constant
        nq = NodeQuant(**{**asdict(nq), "weight": None, "bias": None, "consts": {}})
        node = g.node(name)
        if nq.kind == "integer":
            for i, x in enumerate(node.input):
                if not x or x not in g.constants or not g.is_float(x):
                    continue
                if spec is not None and "node" not in spec and i == spec["input"]:
                    continue  # the bias
                axis = weight_axis(node, g, i) if node.op_type in ("Conv", "Gemm", "MatMul") else None
                w = g.constants[x].astype(np.float64)
                if axis is None:
                    if node.op_type in ("Conv", "Gemm", "MatMul"):
                        nq.weight = {
                            "input": i,
                            "axis": None,
                            "scales": [scale_for(float(np.abs(w).max(initial=0.0)), nq.dtype)],
                            "name": x,
                        }
                    else:
                        nq.consts[str(i)] = scale_for(float(np.abs(w).max(initial=0.0)), nq.dtype)
                else:
                    amax = np.abs(np.moveaxis(w, axis, 0).reshape(w.shape[axis], -1)).max(axis=1, initial=0.0)
                    nq.weight = {"input": i, "axis": axis, "scales": scales_for(amax, nq.dtype).tolist(), "name": x}
            if spec is not None:
                if nq.weight is None:
                    raise CalibrationError(f"node '{name}' ({node.op_type}) has a bias but no constant weight")
                s_in = out[node.input[0]]["scale"]
                bias = bias_values(g.constants[spec["name"]], spec)
                scales = np.asarray(nq.weight["scales"], np.float64)
                if scales.size == 1 and bias.size > 1:
                    scales = np.full(bias.size, scales[0])
                need = np.abs(bias) / (s_in * float(INT32_MAX))
                over = need > scales
                shift = np.zeros(bias.size, dtype=np.int64)
                if over.any():
                    channels = np.flatnonzero(over)
                    message = (
                        f"node '{name}' ({node.op_type}): bias of {len(channels)} channel(s) (e.g. channel "
                        f"{int(channels[0])}: {bias[channels[0]]:.4g}) does not fit int32 at scale s_in*s_w "
                        f"(s_in={s_in:.3g})"
                    )
                    if bias_overflow == "error":
                        raise CalibrationError(message + "; set quantize.bias_overflow=shift or raise_weight_scale")
                    if bias_overflow == "shift":
                        shift = np.where(over, np.ceil(np.log2(np.maximum(need / scales, 1.0))), 0).astype(np.int64)
                        shift = np.where(
                            np.abs(np.rint(bias / (s_in * scales * 2.0**shift))) > INT32_MAX, shift + 1, shift
                        )
                        fallbacks.append(
                            message + f": stored at scale s_in*s_w*2^k, k up to {int(shift.max())} "
                            "(the accumulator adds bias << k)"
                        )
                    else:
                        raised = np.where(over, need * (1 + 1e-6), scales)
                        raised = np.asarray([float(np.nextafter(np.float32(v), np.float32(np.inf))) for v in raised])
                        fallbacks.append(
                            message + f": weight scale raised by up to {float((raised / scales).max()):.3g}x"
                        )
                        nq.weight["scales"] = (
                            [float(raised.max())] if len(nq.weight["scales"]) == 1 else [float(v) for v in raised]
                        )
                nq.bias = {**spec, "shift": [int(k) for k in shift]}
        new_nodes[name] = nq
    warnings = calibration_warnings(stats, sparse, list(thresholds))
    return QuantParams(dtype, method, stats.samples, out, new_nodes, fallbacks, warnings)


#: Ops whose output lies within their input's range (a mean of its values).
MEAN_OPS = frozenset({"ReduceMean", "GlobalAveragePool", "AveragePool"})
#: Ops whose output's magnitude never exceeds a bound, whatever the input.
BOUNDED_OPS = {"Softmax": 1.0, "Sigmoid": 1.0, "Tanh": 1.0, "HardSigmoid": 1.0}
#: int16 ``max``: the headroom over the calibrated max is this many spreads of the
#: per-sample maxima, and at least INT16_HEADROOM of the max.
INT16_SPREADS = 1.0
INT16_HEADROOM = 0.2
#: Ops whose output is an exponential of their input: its maxima vary by a factor.
EXPONENTIAL_OPS = frozenset({"Softmax", "Exp"})
#: Per-sample maxima spread by more than this fraction of the max: the range is volatile.
VOLATILE_SPREAD = 0.25


def int16_max_threshold(obs: AbsMaxObserver, exponential: bool = False) -> float:
    """int16 ``max``: the calibrated max plus headroom (the rule: :func:`activation_thresholds`);
    ``exponential``: the tensor is an exponential's output (:data:`EXPONENTIAL_OPS`)."""
    if not obs.samples:
        return obs.amax
    threshold = obs.amax + max(INT16_SPREADS * (obs.amax - obs.sample_low), INT16_HEADROOM * obs.amax)
    if exponential and obs.sample_low > ZERO_THRESHOLD:
        threshold = max(threshold, obs.amax * (obs.amax / obs.sample_low))
    return threshold


def activation_thresholds(
    g: GraphView, tensors: dict[str, dict[str, Any]], stats: CalibrationStats, method: str, percentile: float
) -> tuple[dict[str, float], list[str]]:
    """The threshold of every non-alias activation, and the sparse ones (in plan order).

    The X5 quantizes an activation per tensor, symmetric, and saturates what falls
    outside (requantization clips to the type); the range measured on the calibration
    samples must therefore hold on new inputs. A range taken as the samples' max is
    exceeded by the next sample's with probability 1/(samples + 1), so:

    * ``max`` in int16 takes the max plus a headroom: :data:`INT16_SPREADS` (1) times the
      spread of the per-sample maxima (max - smallest max), and at least
      :data:`INT16_HEADROOM` (1/5) of the max; an exponential's output (Softmax, Exp:
      :data:`EXPONENTIAL_OPS`) at least the max times the ratio of the largest to the
      smallest per-sample max, as its maxima vary by a factor (an input max higher by d
      multiplies it by e^d). In int16 a step is 1/32767 of the range: resolution is cheap
      (a fifth wider costs 1.6 dB of rounding noise, still near -85 dB), while clipping on
      a new input costs far more (one element 2% over the range of a conv output took its
      SQNR from 78 to 68 dB; spatial-softmax logits 3% over: 72 to 42 dB). Measured on 6
      calibration samples of six corpus models (about 420 tensors, 5 new inputs each):
      where the maxima spread by more than a fifth of the max, a new input's max rose at
      most 1.3 spreads above it (attention logits), mostly less than one; where they
      spread less, up to 21% above it (ViT-tiny's residual stream and qkv product: 6
      maxima within 2% to 4% of each other): the spread of a few maxima then says
      little, hence the floor; ACT's attention probabilities reached 1.49 times the max
      with maxima 0.64 to 1 of it (a ratio of 1.55). Two spreads instead of one cost 2 to
      5 dB where the maxima vary widely and new inputs stay within them (a small ACT-like
      policy whose output follows a 14-element state: maxima 0.58 to 1 of the max, new
      inputs at most 1.01). What no rule on few samples covers: a max that depends on one
      input scalar (a diffusion UNet's FiLM product of the timestep: 6 maxima 1.7 to 2.6,
      the next 4.3). int8, whose steps are 256 times coarser, keeps the plain max;
    * a sparse tensor (``AbsMaxObserver.few_values``: a normalization's per-group mean,
      variance, std) takes the spread whatever the method or type: its max is the max of
      few draws, and one group's statistic saturating scales a whole group wrong;
    * a mean (ReduceMean, GlobalAveragePool, AveragePool) never leaves its input's range
      (a variance is the mean of squares, within the square's range): its headroom stops
      at its input's threshold; an op whose output is bounded (Softmax, Sigmoid, Tanh,
      HardSigmoid: ``|y| <= 1``) never gets a threshold above its bound.
    """
    thresholds: dict[str, float] = {}
    sparse: list[str] = []
    headroom: list[str] = []
    for name, info in tensors.items():
        if "alias" in info:
            continue
        obs = stats.absmax.get(name)
        if obs is not None and obs.few_values():
            sparse.append(name)
        if obs is not None and (obs.few_values() or (method == "max" and info["dtype"] == "int16")):
            if method == "max" and info["dtype"] == "int16":
                producer = g.producer.get(name)
                exponential = producer is not None and producer.op_type in EXPONENTIAL_OPS
                thresholds[name] = int16_max_threshold(obs, exponential)
            else:
                thresholds[name] = obs.headroom_threshold()
            headroom.append(name)
        else:
            thresholds[name] = stats.threshold(name, method, qmax(info["dtype"]), percentile)
    for name in headroom:
        producer = g.producer.get(name)
        if producer is None or producer.op_type not in MEAN_OPS:
            continue
        source = tensors.get(producer.input[0], {}).get("alias", producer.input[0])
        if source in thresholds and thresholds[source] > ZERO_THRESHOLD:
            thresholds[name] = min(thresholds[name], max(thresholds[source], stats.absmax[name].amax))
    for name in headroom:
        producer = g.producer.get(name)
        bound = BOUNDED_OPS.get(producer.op_type) if producer is not None else None
        if bound is not None and producer.output[0] == name:
            thresholds[name] = min(thresholds[name], max(bound, stats.absmax[name].amax))
    return thresholds, sparse


def calibration_warnings(stats: CalibrationStats, sparse: Sequence[str], tensors: Sequence[str] = ()) -> list[str]:
    """What the user should know about how much the ranges rest on: few samples, few values,
    and among ``tensors`` the volatile ones, whose per-sample maxima spread by more than
    :data:`VOLATILE_SPREAD` of their max (a new input's max is then poorly known: on 6
    samples of a diffusion UNet's FiLM product, maxima of 1.7 to 2.6, and the next input's 4.3)."""
    messages = []
    if 0 < stats.samples < FEW_SAMPLES:
        messages.append(
            f"calibrated on {stats.samples} sample(s): ranges measured on so few inputs often clip on new "
            f"ones ({FEW_SAMPLES} or more recommended)"
        )
    if sparse:
        obs = stats.absmax[sparse[0]]
        messages.append(
            f"{len(sparse)} tensor(s) have a calibrated range resting on fewer than {FEW_VALUES} values, e.g. "
            f"'{sparse[0]}' ({obs.elements} element(s) x {obs.samples} sample(s)): their scales get headroom "
            "(the spread of the per-sample maxima), but more calibration samples make them reliable"
        )
    spread = {}
    for name in tensors:
        obs = stats.absmax.get(name)
        if obs is not None and obs.samples > 1 and obs.amax > ZERO_THRESHOLD:
            spread[name] = (obs.amax - obs.sample_low) / obs.amax
    volatile = sorted((t for t, v in spread.items() if v > VOLATILE_SPREAD), key=lambda t: -spread[t])
    if volatile:
        obs = stats.absmax[volatile[0]]
        messages.append(
            f"{len(volatile)} tensor(s) have per-sample maxima that vary by more than {VOLATILE_SPREAD:.0%} of their "
            f"max, e.g. '{volatile[0]}' ({obs.sample_low:.4g} to {obs.amax:.4g} over {obs.samples} samples): new "
            "inputs may well exceed their ranges (the int16 headroom is one spread); more calibration samples, covering "
            "the inputs the model will see, make them reliable"
        )
    return messages


def bias_values(constant: np.ndarray, spec: dict[str, Any]) -> np.ndarray:
    """The per-channel float64 bias of a plan's bias ``spec`` (a folded Add's constant
    broadcast to its ``shape``)."""
    b = np.asarray(constant, np.float64)
    if "shape" in spec:
        b = np.broadcast_to(b.reshape([1] * (len(spec["shape"]) - b.ndim) + list(b.shape)), spec["shape"])
    return b.ravel()


def quantize_weight(w: np.ndarray, scales: Sequence[float], axis: int | None, dtype: str) -> np.ndarray:
    """Integer weights in [-qmax, qmax] (round half to even)."""
    limit = qmax(dtype)
    s = np.asarray(scales, np.float64)
    if axis is not None:
        shape = [1] * w.ndim
        shape[axis] = -1
        s = s.reshape(shape)
    return np.clip(np.rint(w.astype(np.float64) / s), -limit, limit).astype(numpy_type(dtype))


def bias_scales(params: QuantParams, nq: NodeQuant, input_name: str, channels: int) -> np.ndarray:
    """Per-channel float64 scales of an int32 bias: s_in * s_w[c] * 2^shift[c]."""
    s_w = np.asarray(nq.weight["scales"], np.float64)
    if s_w.size == 1:
        s_w = np.full(channels, s_w[0])
    shift = np.asarray(nq.bias.get("shift") or [0] * channels, np.float64)
    return params.scale(input_name) * s_w * 2.0**shift


def quantize_bias(b: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """An int32 bias at per-channel ``scales`` (round half to even)."""
    q = np.rint(b.astype(np.float64).ravel() / scales)
    return np.clip(q, -INT32_MAX, INT32_MAX).astype(np.int32)  # in range by construction of the scales
