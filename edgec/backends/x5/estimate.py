"""What the X5 cost model predicts for one inference: per-op and per-transfer costs, and
the sequential timeline they make (what ``trace.json`` and ``layers.csv`` show)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import onnx_ir as ir

#: The unit of the nodes that are the host's conversion of a graph input (placement.conversion).
HOST = "host"


@dataclass
class OpCost:
    """The cost of one node on its unit. ``cycles`` are BPU cycles (BPU ops) or A55 cycles
    (CPU ops); ``seconds`` is what the timeline uses. ``unit`` is "bpu", "cpu", or
    :data:`HOST` for a node of an input's conversion (an integer input's Cast: A55 cycles,
    counted with the I/O conversions)."""

    name: str
    op_type: str
    unit: str
    op_class: str
    macs: int
    cycles: float
    seconds: float
    compute_s: float
    memory_s: float
    bytes_moved: int
    utilisation: float
    bound: str  # compute, memory, overhead, fused, free
    segment: int | None = None
    fused_into: str | None = None


@dataclass
class TransferCost:
    """A value crossing between the CPU and the BPU (or entering/leaving the model)."""

    value: str
    direction: str  # "cpu->bpu", "bpu->cpu"
    elements: int
    nbytes: int
    seconds: float
    sync_s: float
    convert_s: float
    src_segment: int | None = None
    dst_segment: int | None = None
    kind: str = "transfer"  # "transfer", "quantize" (model input), "dequantize" (model output)


@dataclass
class TimelineEvent:
    lane: str  # "bpu", "cpu", "transfer", "quantize", "runtime"
    name: str
    start_s: float
    seconds: float
    args: dict[str, Any] = field(default_factory=dict)


@dataclass
class Estimate:
    """Everything the simulator predicts for one inference."""

    ops: list[OpCost]
    transfers: list[TransferCost]
    io: list[TransferCost]
    overhead_s: float
    timeline: list[TimelineEvent]
    dtype: str
    subgraphs: dict[str, int]

    @property
    def latency_s(self) -> float:
        return sum(e.seconds for e in self.timeline)

    def ops_on(self, unit: str) -> list[OpCost]:
        return [o for o in self.ops if o.unit == unit]

    @property
    def bpu_s(self) -> float:
        return sum(o.seconds for o in self.ops_on("bpu"))

    @property
    def cpu_s(self) -> float:
        return sum(o.seconds for o in self.ops_on("cpu"))

    @property
    def transfer_s(self) -> float:
        return sum(t.seconds for t in self.transfers)

    @property
    def quantize_s(self) -> float:
        """The I/O conversions: quantized inputs, dequantized outputs, and the host's nodes
        that convert an input (its Cast) before it is quantized."""
        return sum(t.seconds for t in self.io) + sum(o.seconds for o in self.ops_on(HOST))

    @property
    def bpu_cycles(self) -> int:
        return int(round(sum(o.cycles for o in self.ops_on("bpu"))))

    @property
    def bpu_macs(self) -> int:
        return sum(o.macs for o in self.ops_on("bpu"))

    @property
    def ddr_bytes(self) -> int:
        """Bytes the BPU ops move to and from DDR, plus what transfers and the input and
        output conversions move."""
        return (
            sum(o.bytes_moved for o in self.ops_on("bpu"))
            + sum(t.nbytes for t in self.transfers)
            + sum(t.nbytes for t in self.io)
        )

    def breakdown_ms(self) -> dict[str, float]:
        return {
            "bpu": self.bpu_s * 1e3,
            "cpu": self.cpu_s * 1e3,
            "transfers": self.transfer_s * 1e3,
            "quantize": self.quantize_s * 1e3,
            "runtime": self.overhead_s * 1e3,
        }


def build_timeline(
    nodes: list[ir.Node],
    ops: list[OpCost],
    transfers: list[TransferCost],
    io: list[TransferCost],
    overhead_s: float,
    segment_of: Mapping[str, int],
) -> list[TimelineEvent]:
    """Sequential schedule: runtime call, input quantize, then segments in order, each
    preceded by the transfers into it, then output dequantize."""
    events: list[TimelineEvent] = []
    t = 0.0

    def add(lane: str, name: str, seconds: float, **args: Any) -> None:
        nonlocal t
        if seconds <= 0:
            return
        events.append(TimelineEvent(lane, name, t, seconds, args))
        t += seconds

    add("runtime", "runtime call", overhead_s)
    for q in io:
        if q.kind == "quantize":
            add("quantize", f"quantize {q.value}", q.seconds, elements=q.elements, bytes=q.nbytes)
    order = sorted({segment_of[n.name] for n in nodes})
    by_segment: dict[int, list[OpCost]] = {s: [] for s in order}
    for o in ops:
        by_segment.setdefault(o.segment if o.segment is not None else -1, []).append(o)

    # A transfer runs just before the segment that reads it; one read by no segment (it
    # leaves the BPU for the host, or for a later BPU segment) just after its producer.
    def slot(tr: TransferCost) -> float:
        if tr.dst_segment is not None:
            return tr.dst_segment - 0.5
        return (tr.src_segment if tr.src_segment is not None else -1) + 0.25

    pending = sorted(transfers, key=slot)
    for s in sorted(by_segment):
        while pending and slot(pending[0]) < s:
            tr = pending.pop(0)
            add("transfer", f"{tr.direction} {tr.value}", tr.seconds, bytes=tr.nbytes, sync_s=tr.sync_s)
        for o in by_segment[s]:
            add(
                "quantize" if o.unit == HOST else o.unit,
                o.name,
                o.seconds,
                op_type=o.op_type,
                macs=o.macs,
                cycles=o.cycles,
                bound=o.bound,
                segment=o.segment,
            )
    for tr in pending:
        add("transfer", f"{tr.direction} {tr.value}", tr.seconds, bytes=tr.nbytes, sync_s=tr.sync_s)
    for q in io:
        if q.kind == "dequantize":
            add("quantize", f"dequantize {q.value}", q.seconds, elements=q.elements, bytes=q.nbytes)
    return events
