"""The summary ``edgec compile`` prints: latency, units, transfers, quantization, passes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from rich.table import Table

from edgec.artifact import Artifact
from edgec.quant.holdout import ROUGH_BELOW
from edgec.report import band_text, human


def summary_table(artifact: Artifact, output: Path) -> Table:
    """The compile's summary; ``output`` is the -o path as given (a link to the version written)."""
    report = artifact.report
    table = Table(title=f"{report.get('model')} -> {report.get('target')}", show_header=False)
    size = sum(f.stat().st_size for f in Path(artifact.path).rglob("*") if f.is_file())
    table.add_row("artifact", f"{output} ({human('bytes', size)}{_weights_text(artifact.program.get('weights'))})")
    if report.get("latency_ms") is not None:
        band = band_text(report["latency_ms"], report.get("latency_band"))
        table.add_row("latency", f"{report['latency_ms']:.3f} ms{band} ({report.get('fps') or 0:.1f} FPS)")
    for key in ("bpu", "cpu", "transfers", "isu", "quantization"):
        if report.get(key):
            items = report[key].items()
            if key == "quantization":
                items = quantization_items(report[key])
            table.add_row(key, ", ".join(f"{k}={human(k, v)}" for k, v in items if not isinstance(v, (list, dict))))
    warnings = [
        d for d in report.get("diagnostics", []) if d.get("severity") == "warning" and d.get("pass_name") == "quantize"
    ]
    if warnings:  # how far the quantization can be trusted: shown, not only written to report.md
        table.add_row("warnings", "\n".join(str(d.get("message")) for d in warnings))
    table.add_row(
        "passes",
        ", ".join(f"{p['name']} {p['seconds']:.2f}s" for p in report.get("passes", []) if not p.get("skipped")),
    )
    verified = [
        (p["name"], p["stats"]["verified"]) for p in report.get("passes", []) if "verified" in p.get("stats", {})
    ]
    if verified:  # --verify: say what was checked, not only that nothing failed
        table.add_row(
            "verified",
            ", ".join(
                f"{name} (max abs error {v['max_abs_error']:.3g}, cosine {v['min_cosine']:.6f})" for name, v in verified
            )
            + " in onnxruntime on random inputs",
        )
    return table


def _weights_text(weights: dict[str, Any] | None) -> str:
    """How the artifact's ONNX files share their tensors, for the size row."""
    if not weights:
        return ""
    return (
        f"; {weights['file']} {human('bytes', weights['bytes'])}: {weights.get('tensors', '?')} distinct tensors, "
        f"each stored once for its {weights.get('references', '?')} uses in the ONNX files"
    )


def quantization_items(quant: dict[str, Any]) -> list[tuple[str, Any]]:
    """The quantization row: its fields, the accuracy labelled with what it is measured on."""
    basis = quant.get("accuracy")
    hidden = ("accuracy", "accuracy_samples", "accuracy_reason", "output_sqnr_db_per_sample")
    items = [(k, v) for k, v in quant.items() if v is not None and k not in hidden]
    if basis == "unknown":  # random calibration
        items.append(("accuracy", "UNKNOWN (calibrated on random inputs; pass --calib DATA)"))
    elif basis == "held-out":
        count = quant.get("accuracy_samples") or 0
        rough = f"; a rough estimate: give {4 * ROUGH_BELOW}+ --calib samples" if count < ROUGH_BELOW else ""
        items.append(("accuracy", f"held-out ({count} samples not used for calibration{rough})"))
    elif basis == "in-sample":
        items.append(("accuracy", "IN-SAMPLE (measured on the calibration samples themselves: it overstates)"))
    elif basis is not None:
        items.append(("accuracy", basis))
    return items
