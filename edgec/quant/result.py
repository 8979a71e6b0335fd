"""What quantization found: the parameters, the QDQ model, per-node accuracy, and how it
goes into report.json, report.md and the artifact."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import onnx

from edgec.ir import json_default
from edgec.quant.holdout import MIN_TOTAL, ROUGH_BELOW, RULE
from edgec.quant.params import QuantParams

if TYPE_CHECKING:
    from edgec.ir import SharedWeights

__all__ = ["NodeAccuracy", "QuantWarning", "QuantizationResult", "RANDOM_ACCURACY_REASON", "in_sample_reason"]

RANDOM_ACCURACY_REASON = (
    "calibrated on random inputs (no --calib): the accuracy on real inputs is unknown, "
    "and figures measured on the random samples would say nothing about it"
)
ACCURACY_FIELDS = ("min_cosine", "output_cosine", "output_sqnr_db", "output_sqnr_db_per_sample", "worst")


def in_sample_reason(samples: int, holdout: bool = True) -> str:
    """Why the accuracy figures are in-sample, and what that means."""
    why = (
        f"{samples} --calib samples are too few to hold any out of calibration (it takes {MIN_TOTAL})"
        if holdout
        else "quantize.holdout=false: every --calib sample calibrates"
    )
    return (
        f"accuracy is in-sample: {why}, so the cosine/SQNR are measured on the calibration samples "
        "themselves, where the scales fit by construction, and overstate the accuracy on new inputs"
    )


@dataclass(frozen=True)
class QuantWarning:
    """A warning quantization leaves for the user (the pass turns it into a diagnostic)."""

    message: str
    severity: str = "warning"


@dataclass
class NodeAccuracy:
    """Float vs quantized at one tensor (accumulated over the accuracy samples)."""

    node: str
    op: str
    tensor: str
    dtype: str
    cosine: float
    sqnr_db: float


@dataclass
class QuantizationResult:
    """``ctx.analyses["quantization"]``."""

    params: QuantParams
    qdq: onnx.ModelProto
    per_node: list[NodeAccuracy] = field(default_factory=list)
    output_cosine: float = 1.0
    output_sqnr_db: float = math.inf
    method_scores: dict[str, float] = field(default_factory=dict)
    int8_nodes: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    # "data" (the user's calibration samples) or "random": then no accuracy figure is reported.
    calibration: str = "data"
    # what the accuracy figures are measured on: "held-out" (samples calibration did not
    # see), "in-sample" (too few samples to hold any out), "unknown" (random calibration)
    # or "unmeasured" (accuracy_samples=0)
    accuracy_basis: str = "in-sample"
    accuracy_samples: int = 0
    calibration_total: int = 0  # the samples given (calibration + held out)
    holdout: bool = True  # quantize.holdout: hold samples out when there are enough
    sample_sqnr_db: list[float] = field(default_factory=list)  # per accuracy sample: its output SQNR

    @property
    def accuracy_known(self) -> bool:
        """False when calibrated on random inputs: cosine/SQNR on those samples mean nothing."""
        return self.calibration != "random"

    @property
    def accuracy_reason(self) -> str:
        """One sentence: what the accuracy figures are measured on."""
        if not self.accuracy_known:
            return RANDOM_ACCURACY_REASON
        if self.accuracy_basis == "held-out":
            reason = (
                f"measured on {self.accuracy_samples} of the {self.calibration_total} --calib samples, held out "
                f"of calibration ({RULE}); the scales come from the other {self.params.samples}"
            )
            if self.accuracy_samples < ROUGH_BELOW:
                spread = ""
                if len(self.sample_sqnr_db) > 1:
                    low, high = min(self.sample_sqnr_db), max(self.sample_sqnr_db)
                    spread = f" (per sample {low:.1f} to {high:.1f} dB)"
                reason += (
                    f"; {self.accuracy_samples} sample(s) make a rough estimate{spread}: give "
                    f"{MIN_TOTAL * ROUGH_BELOW} or more --calib samples to hold {ROUGH_BELOW} out"
                )
            return reason
        if self.accuracy_basis == "unmeasured":
            return "not measured (quantize.accuracy_samples=0)"
        return in_sample_reason(self.params.samples, self.holdout)

    @property
    def min_cosine(self) -> float:
        return min((n.cosine for n in self.per_node), default=self.output_cosine)

    def worst(self, count: int = 10) -> list[NodeAccuracy]:
        return sorted(self.per_node, key=lambda n: n.cosine)[:count]

    def report(self) -> dict[str, Any]:
        """The ``quantization`` field of report.json (accuracy fields null after random calibration)."""
        data = {
            "dtype": self.params.dtype,
            "method": self.params.method,
            "samples": self.params.samples,
            "min_cosine": self.min_cosine,
            "output_cosine": self.output_cosine,
            "output_sqnr_db": _finite(self.output_sqnr_db),
            "output_sqnr_db_per_sample": [_finite(v) for v in self.sample_sqnr_db],
            "quantized_nodes": len(self.params.nodes),
            "int8_nodes": len(self.int8_nodes),
            "bias_fallbacks": len(self.params.fallbacks),
            "worst": [
                {"node": n.node, "op": n.op, "cosine": n.cosine, "sqnr_db": _finite(n.sqnr_db)} for n in self.worst(5)
            ],
            "calibration": self.calibration,
            "accuracy": self.accuracy_basis,
            "accuracy_samples": self.accuracy_samples,
            "accuracy_reason": self.accuracy_reason,
        }
        if not self.accuracy_known:
            data.update(dict.fromkeys(ACCURACY_FIELDS), accuracy="unknown", accuracy_samples=0)
        elif self.accuracy_basis == "unmeasured":
            data.update(dict.fromkeys(ACCURACY_FIELDS))
        return data

    def markdown(self, count: int = 10) -> str:
        """The report.md section: the layers that lose the most (none after random calibration)."""
        if not self.accuracy_known:
            return (
                f"{self.params.dtype} symmetric, method `{self.params.method}`, calibrated on "
                f"{self.params.samples} **random** samples (no `--calib`): **accuracy unknown**, so no "
                "float-vs-quantized cosine or SQNR is reported. "
                "The scales fit random data, not the robot's: the latency holds, the accuracy does not "
                "follow. Compile with `--calib DATA` (recorded inputs) for scales that fit and the "
                "per-layer cosine/SQNR." + self._fallbacks_markdown()
            )
        if self.accuracy_basis == "unmeasured":
            return (
                f"{self.params.dtype} symmetric, method `{self.params.method}`, calibrated on "
                f"{self.params.samples} samples; accuracy {self.accuracy_reason}." + self._fallbacks_markdown()
            )
        label = "**held-out**" if self.accuracy_basis == "held-out" else "**in-sample**"
        lines = [
            f"{self.params.dtype} symmetric, method `{self.params.method}`, calibrated on {self.params.samples} "
            f"samples; {label} output cosine {self.output_cosine:.6f}, SQNR {self.output_sqnr_db:.1f} dB "
            f"({self.accuracy_reason}).",
            "",
            f"Worst layers (float vs quantized, cumulative, on the {self.accuracy_basis} samples; "
            ">= 0.99 is normal, < 0.8 a clear loss):",
            "",
            "| node | op | dtype | cosine | SQNR dB |",
            "|---|---|---|---|---|",
        ]
        lines += [f"| {n.node} | {n.op} | {n.dtype} | {n.cosine:.6f} | {n.sqnr_db:.1f} |" for n in self.worst(count)]
        return "\n".join(lines) + self._fallbacks_markdown()

    def _fallbacks_markdown(self) -> str:
        if not self.params.fallbacks:
            return ""
        lines = ["", "", "Bias fallbacks (weight scale raised so the int32 bias fits):", ""]
        return "\n".join(lines + [f"- {f}" for f in self.params.fallbacks[:20]])

    def table(self) -> list[dict[str, Any]]:
        """Every quantized tensor, in graph order: the vendor's per-node table (cosine/SQNR null
        after random calibration)."""
        rows = [asdict(n) for n in self.per_node]
        if not self.accuracy_known:
            for row in rows:
                row.update(cosine=None, sqnr_db=None)
        return rows

    def save(self, directory: Any, weights: SharedWeights | None = None) -> dict[str, str]:
        """Write ``quantized.onnx`` and ``quantization.json``; return their program.json fields.

        ``weights``: the artifact's :class:`edgec.ir.SharedWeights`, where the QDQ model's large
        tensors go (the float ones it shares with the float model stored once); None: inline.
        """
        from pathlib import Path

        from edgec import ir as eir

        directory = Path(directory)
        if weights is None:
            eir.save_proto(self.qdq, directory / "quantized.onnx")
        else:
            weights.save(self.qdq, "quantized.onnx")
        data = {
            "params": self.params.to_json(),
            "summary": self.report(),
            "per_node": self.table(),
            "method_scores": self.method_scores,
            "int8_nodes": self.int8_nodes,
        }
        (directory / "quantization.json").write_text(json.dumps(data, indent=1, default=json_default) + "\n")
        return {"quantized_model": "quantized.onnx", "quantization": "quantization.json"}


def _finite(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None
