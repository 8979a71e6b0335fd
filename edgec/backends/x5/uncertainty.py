"""How far an X5 estimate can be trusted: a band on its latency from the cost model's
cross-validated errors, and the ops no calibration figure covers.

``calibration.json`` (beside this file, written by ``benchmarks/x5_calibration.py --write``)
holds, per side of the board, the band (percent) and the op types the calibration covers:
the BPU side from the leave-one-out errors on the vendor's measured int8 models (widened for
int16 by the paper's int16 ACT, a figure the fit does not use), the CPU side from the public
Cortex-A55 measurements the CPU-op model was checked against. An estimate's band is each
side's time times its band: BPU ops, the I/O conversions and the runtime call (what the BPU
calibration figures include) at the BPU band; CPU ops and transfers at the CPU band.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

from edgec.backends.x5.estimate import Estimate

CALIBRATION_FILE = Path(__file__).with_name("calibration.json")


@lru_cache(maxsize=2)
def load_calibration(path: str | None = None) -> dict[str, Any]:
    """The calibration summary (``calibration.json`` unless ``path``)."""
    return json.loads(Path(path or CALIBRATION_FILE).read_text())


def op_label(op_type: str, op_class: str) -> str:
    """What coverage is counted by: the op type, and for a conv its kind."""
    return f"{op_type} ({op_class})" if op_class in ("grouped", "depthwise") else op_type


@dataclass(frozen=True)
class LatencyBand:
    """``latency_ms`` is within ``[low_ms, high_ms]`` as far as the calibration says."""

    low_ms: float
    high_ms: float
    bpu_pct: float
    cpu_pct: float
    basis: str

    def to_dict(self) -> dict[str, Any]:
        return {
            "low_ms": round(self.low_ms, 4),
            "high_ms": round(self.high_ms, 4),
            "bpu_pct": self.bpu_pct,
            "cpu_pct": self.cpu_pct,
            "basis": self.basis,
        }

    def text(self, latency_ms: float) -> str:
        half = (self.high_ms - self.low_ms) / 2
        pct = 100 * half / latency_ms if latency_ms else 0.0
        return f"+/- {pct:.0f}%: {self.low_ms:.3f}-{self.high_ms:.3f} ms"


def bpu_band_pct(calibration: dict[str, Any], dtype: str) -> float:
    side = calibration["bpu"]
    return float(side["band_pct"] if dtype == side["dtype"] else side["band_pct_other_dtype"])


def latency_band(estimate: Estimate, calibration: dict[str, Any] | None = None) -> LatencyBand:
    calibration = calibration or load_calibration()
    b = estimate.breakdown_ms()
    bpu_pct = bpu_band_pct(calibration, estimate.dtype)
    cpu_pct = float(calibration["cpu"]["band_pct"])
    half = (b["bpu"] + b["quantize"] + b["runtime"]) * bpu_pct / 100 + (b["cpu"] + b["transfers"]) * cpu_pct / 100
    total = estimate.latency_s * 1e3
    side = calibration["bpu"]
    bpu_basis = side["basis_fit"] if estimate.dtype == side["dtype"] else side["basis_other"]
    basis = f"BPU side +/- {bpu_pct:g}% ({bpu_basis}), CPU side +/- {cpu_pct:g}% ({calibration['cpu']['basis']})"
    return LatencyBand(max(total - half, 0.0), total + half, bpu_pct, cpu_pct, basis)


def uncovered_ops(estimate: Estimate, calibration: dict[str, Any] | None = None) -> list[tuple[str, str, int, float]]:
    """(unit, op, count, ms) of the ops whose kind no calibration figure of their unit has, slowest first."""
    calibration = calibration or load_calibration()
    covered = {unit: set(calibration[unit]["op_types"]) for unit in ("bpu", "cpu")}
    found: dict[tuple[str, str], list[float]] = {}
    for o in estimate.ops:
        if o.bound == "free":
            continue
        label = op_label(o.op_type, o.op_class)
        if label not in covered.get(o.unit, set()):
            found.setdefault((o.unit, label), []).append(o.seconds * 1e3)
    rows = [(unit, label, len(ms), sum(ms)) for (unit, label), ms in found.items()]
    return sorted(rows, key=lambda r: -r[3])


def coverage_text(estimate: Estimate, calibration: dict[str, Any] | None = None) -> str:
    """report.md's section: the band, what it rests on, and the ops outside the calibration."""
    calibration = calibration or load_calibration()
    total = estimate.latency_s * 1e3
    band = latency_band(estimate, calibration)
    lines = [f"Latency {total:.3f} ms, {band.text(total)}. {band.basis[0].upper()}{band.basis[1:]}.", ""]
    if estimate.dtype != calibration["bpu"]["dtype"] and estimate.ops_on("bpu"):
        lines += [
            f"The BPU calibration models are {calibration['bpu']['dtype']}; this model's BPU ops are "
            f"{estimate.dtype}, costed at the peak the {estimate.dtype} datapath derives from it.",
            "",
        ]
    rows = uncovered_ops(estimate, calibration)
    if not rows:
        lines.append("Every op kind here occurs in the calibration set of its unit.")
        return "\n".join(lines)
    share = sum(r[3] for r in rows)
    lines += [
        f"Ops of a kind no calibration model of their unit has ({share:.3f} ms, "
        f"{100 * share / (total or 1.0):.1f}% of the latency): their cost follows from the model's rules, "
        "not from a measurement.",
        "",
        "| unit | op | count | ms |",
        "|---|---|---:|---:|",
    ]
    lines += [f"| {unit.upper()} | {label} | {count} | {ms:.3f} |" for unit, label, count, ms in rows[:30]]
    if len(rows) > 30:
        lines.append(f"| ... {len(rows) - 30} more | | | |")
    return "\n".join(lines)
