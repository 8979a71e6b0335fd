"""The compile report: ``report.json`` for scripts, ``report.md`` for people.

The JSON fields are a contract (see DESIGN.md): ``target, model, latency_ms, fps,
bpu, cpu, transfers, ddr_bytes, isu, quantization, passes`` (and ``latency_band``, the
range a simulated latency is good to). Backends fill the
fields that apply to them and leave the others ``null``.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edgec.ir import json_default
from edgec.pipeline import Diagnostic, PassRecord


@dataclass
class CompileReport:
    target: str
    model: str
    latency_ms: float | None = None
    # How far the latency can be trusted: {"low_ms", "high_ms", "basis", ...} (a simulator's estimate)
    latency_band: dict[str, Any] | None = None
    fps: float | None = None
    bpu: dict[str, Any] | None = None
    cpu: dict[str, Any] | None = None
    transfers: dict[str, Any] | None = None
    ddr_bytes: int | None = None
    isu: dict[str, Any] | None = None
    quantization: dict[str, Any] | None = None
    passes: list[PassRecord] = field(default_factory=list)
    inputs: dict[str, list[int]] = field(default_factory=dict)
    outputs: dict[str, list[int]] = field(default_factory=dict)
    host: dict[str, Any] | None = None
    notes: list[str] = field(default_factory=list)
    diagnostics: list[Diagnostic] = field(default_factory=list)
    # Extra markdown sections a backend adds to report.md: (title, body).
    sections: list[tuple[str, str]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data.pop("sections")
        data["diagnostics"] = [dataclasses.asdict(d) for d in self.diagnostics]
        return data

    def write(self, out_dir: Path) -> None:
        (out_dir / "report.json").write_text(json.dumps(self.to_dict(), indent=2, default=json_default) + "\n")
        (out_dir / "report.md").write_text(self.to_markdown())

    def to_markdown(self) -> str:
        lines = [f"# edgec report: {self.model} on {self.target}", ""]
        if self.latency_ms is not None:
            fps = f" ({self.fps:.1f} FPS)" if self.fps else ""
            lines += [f"**Latency: {self.latency_ms:.3f} ms**{band_text(self.latency_ms, self.latency_band)}{fps}", ""]
        summary = [
            ("BPU", self.bpu),
            ("CPU", self.cpu),
            ("Transfers", self.transfers),
            ("ISU", self.isu),
            ("Quantization", self.quantization),
            ("Host measurement", self.host),
        ]
        rows = [(title, _inline(value)) for title, value in summary if value]
        if self.ddr_bytes is not None:
            rows.append(("DDR traffic", f"{self.ddr_bytes / 2**20:.2f} MiB"))
        if rows:
            lines += ["| | |", "|---|---|"] + [f"| {t} | {v} |" for t, v in rows] + [""]
        lines += ["## Inputs and outputs", "", "| name | kind | shape |", "|---|---|---|"]
        lines += [f"| {n} | input | {s} |" for n, s in self.inputs.items()]
        lines += [f"| {n} | output | {s} |" for n, s in self.outputs.items()]
        lines += ["", "## Passes", "", "| pass | seconds | modified | stats |", "|---|---|---|---|"]
        for r in self.passes:
            state = "disabled" if r.skipped else ("yes" if r.modified else "no")
            lines.append(f"| {r.name} | {r.seconds:.3f} | {state} | {_inline(r.stats)} |")
        lines.append("")
        for title, body in self.sections:
            lines += [f"## {title}", "", body.rstrip(), ""]
        if self.notes:
            lines += ["## Notes", ""] + [f"- {n}" for n in self.notes] + [""]
        if self.diagnostics:
            distinct = _deduplicated([str(d) for d in self.diagnostics])
            lines += ["## Diagnostics", ""] + [f"- {d}" for d in distinct[:200]]
            if len(distinct) > 200:
                lines.append(f"- ... and {len(distinct) - 200} more (see report.json)")
            lines.append("")
        return "\n".join(lines)


def band_text(latency_ms: float, band: dict[str, Any] | None) -> str:
    """`` (band 2.79-3.56 ms, +/- 12%)`` for a latency with a band, else nothing."""
    if not band or latency_ms <= 0:
        return ""
    half = 100 * (band["high_ms"] - band["low_ms"]) / 2 / latency_ms
    return f" (band {band['low_ms']:.3f}-{band['high_ms']:.3f} ms, +/- {half:.0f}%)"


def _inline(value: Any) -> str:
    if isinstance(value, dict):
        # null fields (unknown, or not applicable) are left to report.json, with their reasons
        return ", ".join(
            f"{k}: {human(k, v)}"
            for k, v in value.items()
            if v is not None and not isinstance(v, (list, dict)) and not k.endswith("_reason")
        )
    return _fmt(value)


def human(key: str, value: Any) -> str:
    """A report field for a person: MACs and cycles with SI prefixes (17.0 G), bytes in KiB/MiB/GiB."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return _fmt(value)
    if key.endswith("bytes"):
        for unit, size in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
            if abs(value) >= size:
                return f"{value / size:.2f} {unit}"
        return f"{value} B"
    if key.endswith(("macs", "cycles")):
        for prefix, size in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
            if abs(value) >= size:
                return f"{value / size:.1f} {prefix}"
    return _fmt(value)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _deduplicated(lines: list[str]) -> list[str]:
    """Each distinct line once, in first-seen order, with its count when repeated."""
    counts: dict[str, int] = {}
    for line in lines:
        counts[line] = counts.get(line, 0) + 1
    return [line if n == 1 else f"{line} (x{n})" for line, n in counts.items()]
