"""Placement: each node's unit, the segments and the tensors crossing, and the algorithm
that finds them (which the ``partition`` pass runs, and a backend when that pass did not).

- ``result``: :class:`PartitionResult`, :class:`Segment`, :class:`Transfer`, the units,
  the metadata keys and the partition's own reasons;
- ``graph``: :class:`GraphView`, the graph as the partition sees it;
- ``place``: :func:`place_nodes` (step 1); ``conversion``: :func:`input_conversions`, the
  nodes that are the host's conversion of an input (an integer input's Cast); ``segments``: :func:`form_segments`,
  :func:`find_transfers` (steps 2 and 3); ``partition``: :func:`partition_model` (all
  steps, then the cost-aware one) and :func:`annotate`.

What the algorithm asks of a target (operator support, a cost model) is declared in
:mod:`edgec.target`; this package never imports a backend or a pass.
"""

from edgec.placement.conversion import input_conversions
from edgec.placement.graph import GraphView
from edgec.placement.partition import annotate, partition_model
from edgec.placement.place import place_nodes
from edgec.placement.result import (
    INPUT_CONVERSION_REASON,
    MOVED_REASON,
    NO_BPU_NEIGHBOUR,
    SEGMENT_KEY,
    UNIT_KEY,
    USER_CPU_REASON,
    Direction,
    PartitionResult,
    PlacementWarning,
    Segment,
    Transfer,
    Unit,
)
from edgec.placement.segments import find_transfers, form_segments

__all__ = [
    "INPUT_CONVERSION_REASON",
    "MOVED_REASON",
    "NO_BPU_NEIGHBOUR",
    "SEGMENT_KEY",
    "UNIT_KEY",
    "USER_CPU_REASON",
    "Direction",
    "GraphView",
    "PartitionResult",
    "PlacementWarning",
    "Segment",
    "Transfer",
    "Unit",
    "annotate",
    "find_transfers",
    "form_segments",
    "input_conversions",
    "partition_model",
    "place_nodes",
]
