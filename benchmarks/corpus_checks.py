"""The acceptance checks of the external-model corpus, per row of ``external_models.py``, and its table.

Each check is True (holds), False (fails) or None (does not apply, or a figure is missing):

* ``placement``: 1 BPU subgraph and 0 transfers (LeRobot ACT: 0 CPU ops as well);
* ``latency``: ViT-tiny / DeiT-tiny at most 12 ms on the x5 (int16);
* ``vs_ort``: edgec's held-out SQNR at least onnxruntime ``quantize_static``'s - 0.5 dB;
* ``vs_no_isu``: the ISU build's held-out SQNR at least the ``--disable isu`` build's - 1 dB
  (None when that build has no BPU subgraph: all in float, nothing to compare with);
* ``vs_report``: report.json's held-out output SQNR within 1 dB of the benchmark's own
  held-out measurement of the executable (other inputs than the report's).

    python benchmarks/corpus_checks.py /tmp/corpus.jsonl     # the table of a saved run
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

LATENCY_LIMIT_MS = 12.0
LATENCY_MODELS = ("timm_vit_tiny", "timm_deit_tiny")
ORT_MARGIN_DB = 0.5
NO_ISU_MARGIN_DB = 1.0
REPORT_MARGIN_DB = 1.0
CHECKS = ("placement", "latency", "vs_ort", "vs_no_isu", "vs_report")


def checks(row: dict[str, Any]) -> dict[str, bool | None]:
    """The acceptance checks of one measured row."""
    if "error" in row:
        return dict.fromkeys(CHECKS)
    subgraphs, transfers, cpu = row.get("bpu_subgraphs"), row.get("transfers"), row.get("cpu_ops") or {}
    placement = subgraphs == 1 and transfers == 0
    if row["model"].startswith("lerobot_act"):
        placement = placement and not cpu
    latency = row.get("latency_ms")
    sqnr, ort, no_isu = row.get("sqnr_db"), row.get("ort_sqnr_db"), row.get("sqnr_db_no_isu")
    report = row.get("report_sqnr_db")
    if (row.get("no_isu") or {}).get("bpu_subgraphs") == 0:
        no_isu = None  # the build without ISU ran everything in float
    return {
        "placement": placement,
        "latency": latency <= LATENCY_LIMIT_MS if row["model"] in LATENCY_MODELS and latency is not None else None,
        "vs_ort": sqnr >= ort - ORT_MARGIN_DB if sqnr is not None and ort is not None else None,
        "vs_no_isu": sqnr >= no_isu - NO_ISU_MARGIN_DB if sqnr is not None and no_isu is not None else None,
        "vs_report": abs(report - sqnr) <= REPORT_MARGIN_DB if sqnr is not None and report is not None else None,
    }


def _cell(value: Any, digits: int = 1) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "ok" if value else "FAIL"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def table(rows: Iterable[dict[str, Any]]) -> str:
    """A fixed-width table: per row its placement, latency, SQNRs and checks, then one summary line."""
    header = (
        "model",
        "exporter",
        "subg",
        "cpu",
        "xfer",
        "non4d",
        "lat_ms",
        "sqnr",
        "ort",
        "no_isu",
        "report",
        "comp_s",
        *CHECKS,
    )
    lines: list[tuple[str, ...]] = []
    tally = {c: [0, 0] for c in CHECKS}  # passed, applicable
    for row in rows:
        result = checks(row)
        for name, ok in result.items():
            if ok is not None:
                tally[name][0] += bool(ok)
                tally[name][1] += 1
        if "error" in row:
            lines.append((row["model"], row.get("exporter", "-"), "error: " + row["error"][:80]))
            continue
        lines.append(
            (
                row["model"],
                row["exporter"],
                _cell(row.get("bpu_subgraphs")),
                _cell(sum((row.get("cpu_ops") or {}).values())),
                _cell(row.get("transfers")),
                _cell(row.get("non4d_after")),
                _cell(row.get("latency_ms"), 2),
                _cell(row.get("sqnr_db")),
                _cell(row.get("ort_sqnr_db")),
                _cell(row.get("sqnr_db_no_isu")),
                _cell(row.get("report_sqnr_db")),
                _cell(row.get("compile_seconds")),
                *(_cell(result[c]) for c in CHECKS),
            )
        )
    widths = [
        max([len(h), *(len(line[i]) for line in lines if len(line) == len(header))]) for i, h in enumerate(header)
    ]
    out = ["  ".join(h.ljust(w) for h, w in zip(header, widths))]
    for line in lines:
        out.append("  ".join(c.ljust(w) for c, w in zip(line, widths)) if len(line) == len(header) else "  ".join(line))
    out.append("passed: " + ", ".join(f"{name} {ok}/{total}" for name, (ok, total) in tally.items()))
    return "\n".join(out)


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The JSON rows of a saved run (other lines are skipped)."""
    return [json.loads(line) for line in path.read_text().splitlines() if line.startswith("{")]


if __name__ == "__main__":
    print(table(row for p in sys.argv[1:] for row in read_rows(Path(p))))
