"""What the partition produces: each node's unit, the segments and the tensors crossing.

Shared by the partition (which builds a :class:`PartitionResult`) and the backends
(which cost, split and report it). The metadata keys name the node
annotations the partition writes into the model.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

Unit = Literal["bpu", "cpu"]
Direction = Literal["cpu->bpu", "bpu->cpu"]
# "transfer": a tensor handed between a CPU and a BPU segment inside the model; "input" /
# "output": a model input quantized onto the BPU, a model output dequantized off it (an
# "I/O conversion": every inference pays it, whatever the partition).
TransferKind = Literal["transfer", "input", "output"]

UNIT_KEY = "edgec.unit"
SEGMENT_KEY = "edgec.segment"

# The reasons the partition itself gives (an operator's constraints give the others).
USER_CPU_REASON = "{op} is placed on the CPU by the user (partition.run_on_cpu)"
NO_BPU_NEIGHBOUR = "{op} is not a BPU operator and has no BPU neighbour to fold into: placing on CPU"
INPUT_CONVERSION_REASON = (
    "{op} converts the graph input '{input}' to the float tensor the BPU reads: the host runs it with the "
    "input's conversion (an I/O conversion, like quantizing a float input), not as a CPU op"
)
MOVED_REASON = (
    "{op} is in a small BPU island whose transfers cost more than the BPU saves: placed on CPU by the cost model"
)


@dataclass(frozen=True)
class PlacementWarning:
    """Something the partition did that the user asked for against a constraint."""

    message: str
    node: str | None = None


@dataclass(frozen=True)
class Segment:
    """Nodes of one unit run as one launch; ``inputs``/``outputs`` are the values crossing in and out."""

    index: int
    unit: Unit
    nodes: list[str]
    inputs: list[str]
    outputs: list[str]


@dataclass(frozen=True)
class Transfer:
    """A tensor crossing between the CPU and the BPU.

    ``src_segment`` is the producing segment (None: a graph input, from the host);
    ``dst_segment`` the consuming one (None: only the host reads it, a graph output).
    A value from one BPU segment to another crosses twice (out to the CPU, back in).
    ``kind`` tells a transfer proper from an I/O conversion (see :data:`TransferKind`).
    """

    value: str
    nbytes: int
    src_segment: int | None
    dst_segment: int | None
    direction: Direction
    elements: int = 0
    kind: TransferKind = "transfer"


@dataclass
class PartitionResult:
    """Every node's unit (and, for CPU nodes, why), the segments, transfers and cost decisions."""

    placement: dict[str, Unit]
    reasons: dict[str, str]
    segments: list[Segment]
    transfers: list[Transfer]
    decisions: list[str] = field(default_factory=list)
    estimated_ms: float | None = None
    constants: list[str] = field(default_factory=list)  # constant nodes: copied, never transferred
    # CPU nodes that are the host's conversion of a graph input (node -> input; see placement.conversion)
    input_conversions: dict[str, str] = field(default_factory=dict)

    @property
    def bpu_subgraphs(self) -> int:
        return sum(1 for s in self.segments if s.unit == "bpu")

    @property
    def cpu_subgraphs(self) -> int:
        """CPU segments with a node other than an input's conversion (which the host runs as I/O)."""
        return sum(1 for s in self.segments if s.unit == "cpu" and not self._converts_only(s))

    def _converts_only(self, segment: Segment) -> bool:
        constants = set(self.constants)
        nodes = [n for n in segment.nodes if n not in constants]
        return bool(nodes) and all(n in self.input_conversions for n in nodes)

    @property
    def cpu_nodes(self) -> list[str]:
        """The nodes placed on the CPU, the host's input conversions apart."""
        return [n for n, u in self.placement.items() if u == "cpu" and n not in self.input_conversions]

    @property
    def segment_transfers(self) -> list[Transfer]:
        """The transfers proper: tensors handed between CPU and BPU segments inside the model."""
        return [t for t in self.transfers if t.kind == "transfer"]

    @property
    def io_conversions(self) -> list[Transfer]:
        """Model inputs entering the BPU and model outputs leaving it."""
        return [t for t in self.transfers if t.kind != "transfer"]

    @property
    def transfer_bytes(self) -> int:
        """Bytes of the transfers proper (the I/O conversions apart)."""
        return sum(t.nbytes for t in self.segment_transfers)

    @property
    def segment_of(self) -> dict[str, int]:
        return {n: s.index for s in self.segments for n in s.nodes}

    def stats(self) -> dict[str, Any]:
        units = list(self.placement.values())
        return {
            "bpu_nodes": units.count("bpu"),
            "cpu_nodes": len(self.cpu_nodes),
            "input_conversion_nodes": len(self.input_conversions),
            "bpu_subgraphs": self.bpu_subgraphs,
            "cpu_subgraphs": self.cpu_subgraphs,
            "transfers": len(self.segment_transfers),
            "transfer_bytes": self.transfer_bytes,
            "io_conversions": len(self.io_conversions),
            "decisions": len(self.decisions),
        }
