"""``edgec check --target x5``: the placement table, as the vendor tools print it.

One row per node (name, op, BPU/CPU, subgraph, and for CPU nodes the reason), then
the counts of subgraphs and transfers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import onnx_ir as ir

from edgec.placement import PartitionResult

CONSTANT_NOTE = "constant: folded, copied into each subgraph that reads it"
# One definition of the words, printed by `edgec check` and written in report.md.
TRANSFERS_NOTE = (
    "transfers: tensors handed between a CPU and a BPU segment inside the model (a BPU-to-BPU handoff "
    "through the CPU counts twice); I/O conversions: model inputs quantized onto the BPU and outputs "
    "dequantized off it, paid on every inference whatever the placement"
)


def format_bytes(n: int) -> str:
    for unit, size in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n / size:.2f} {unit}"
    return f"{n} B"


def _rows(model: ir.Model, partition: PartitionResult) -> list[tuple[str, str, str, str, str]]:
    segment_of = partition.segment_of
    constants = set(partition.constants)
    rows = []
    for node in model.graph:
        unit = partition.placement.get(node.name)
        if unit is None:
            continue
        seg = segment_of.get(node.name)
        reason = partition.reasons.get(node.name, "") if unit == "cpu" else ""
        if node.name in constants:
            reason = CONSTANT_NOTE
        shown = "HOST" if node.name in partition.input_conversions else unit.upper()  # an input's conversion
        rows.append((node.name, node.op_type, shown, "" if seg is None else str(seg), reason))
    return rows


def placement_summary(partition: PartitionResult) -> str:
    """``nodes: ...; BPU subgraphs: 1, CPU subgraphs: 0; transfers: 0 (0 B); I/O conversions: 3 (3.52 MiB)``
    and the cost decisions; the words are the compile report's (see :data:`TRANSFERS_NOTE`)."""
    units = list(partition.placement.values())
    io = partition.io_conversions
    count = len(partition.input_conversions)
    converts = f" ({count} more converting inputs on the host, with the I/O conversions)" if count else ""
    lines = [
        f"nodes: {units.count('bpu')} on the BPU, {len(partition.cpu_nodes)} on the CPU{converts}; "
        f"BPU subgraphs: {partition.bpu_subgraphs}, CPU subgraphs: {partition.cpu_subgraphs}; "
        f"transfers: {len(partition.segment_transfers)} ({format_bytes(partition.transfer_bytes)}); "
        f"I/O conversions: {len(io)} ({format_bytes(sum(t.nbytes for t in io))})",
        TRANSFERS_NOTE,
    ]
    lines += [f"cost model: {d}" for d in partition.decisions]
    return "\n".join(lines)


_COLUMNS = ("node", "op", "unit", "subgraph", "reason")


@dataclass(frozen=True)
class PlacementCheck:
    """What ``edgec check`` shows: a row per node, the counts, the cost model's decisions.

    Rendered by rich as a table (``console.print(check)``), as plain text, or as JSON.
    """

    rows: list[tuple[str, str, str, str, str]]
    summary: str
    stats: dict[str, Any]
    decisions: list[str]

    def __rich__(self) -> Any:
        return placement_table_rich(self.rows, self.summary)

    def to_text(self) -> str:
        widths = [max([len(_COLUMNS[i])] + [len(r[i]) for r in self.rows]) for i in range(4)]
        lines = ["  ".join(h.ljust(w) for h, w in zip(_COLUMNS, widths)) + "  reason"]
        for row in self.rows:
            lines.append(("  ".join(c.ljust(w) for c, w in zip(row, widths)) + "  " + row[4]).rstrip())
        return "\n".join(lines + ["", self.summary])

    def to_dict(self) -> dict[str, Any]:
        nodes = [
            {"node": n, "op": op, "unit": unit.lower(), "subgraph": int(seg) if seg else None, "reason": reason or None}
            for n, op, unit, seg, reason in self.rows
        ]
        return {"nodes": nodes, "counts": self.stats, "decisions": self.decisions, "terms": TRANSFERS_NOTE}


def placement_check(model: ir.Model, partition: PartitionResult) -> PlacementCheck:
    return PlacementCheck(_rows(model, partition), placement_summary(partition), partition.stats(), partition.decisions)


def placement_table_rich(rows: list[tuple[str, str, str, str, str]], summary: str) -> Any:
    from rich.table import Table

    table = Table(title="X5 placement", caption=summary, caption_justify="left")
    for column in _COLUMNS:
        table.add_column(column, overflow="fold")
    for row in rows:
        style = "yellow" if row[2] == "CPU" else None
        table.add_row(*row, style=style)
    return table


def placement_table(model: ir.Model, partition: PartitionResult, *, rich: bool = True) -> Any:
    """The placement table: a ``rich.table.Table`` (summary as its caption), or plain text."""
    check = placement_check(model, partition)
    return check.__rich__() if rich else check.to_text()
