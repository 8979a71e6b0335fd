"""The whole partition: placement, segments, transfers, then the cost-aware step.

The cost-aware step moves a small BPU island to the CPU when the target's cost model
says its transfers cost more than the BPU saves; each such move is a reported decision.
:func:`partition_model` is what the ``partition`` pass runs, and what a backend runs
when that pass did not; :func:`annotate` writes the result into the nodes' metadata.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import onnx_ir as ir

from edgec import ir as eir
from edgec.errors import OptionError
from edgec.placement.graph import GraphView
from edgec.placement.place import format_reason, place_nodes
from edgec.placement.result import (
    INPUT_CONVERSION_REASON,
    MOVED_REASON,
    SEGMENT_KEY,
    UNIT_KEY,
    PartitionResult,
    PlacementWarning,
    Transfer,
    Unit,
)
from edgec.placement.segments import Layout, layout_of

if TYPE_CHECKING:
    from edgec.target import CostModel, OperatorSupport


class _Costs:
    """Milliseconds from the target's cost model, cached per node and unit."""

    def __init__(self, model: CostModel) -> None:
        self.model = model
        self.cache: dict[tuple[int, str], float] = {}

    def node_ms(self, node: ir.Node, unit: Unit, placement: Mapping[str, Unit]) -> float:
        key = (id(node), unit)
        if key not in self.cache:
            self.cache[key] = float(self.model.node_ms(node, unit, placement))
        return self.cache[key]

    def transfer_ms(self, t: Transfer) -> float:
        return float(self.model.transfer_ms(t))


# --------------------------------------------------------------------------- the whole partition


def _total_ms(view: GraphView, layout: Layout, costs: _Costs) -> float:
    constants = {id(n) for n in view.constants}
    nodes = sum(
        costs.node_ms(n, layout.placement[n.name], layout.placement) for n in view.nodes if id(n) not in constants
    )
    return nodes + sum(costs.transfer_ms(t) for t in layout.transfers)


def _move_islands(
    view: GraphView,
    placement: dict[str, Unit],
    reasons: dict[str, str],
    layout: Layout,
    costs: _Costs,
    graph: ir.Graph,
    pinned: set[str],
    max_island_nodes: int,
) -> tuple[Layout, list[str], float]:
    """Move small BPU segments to the CPU while that lowers the estimated total; report each move."""
    decisions: list[str] = []
    by_name = {n.name: n for n in view.nodes}
    constants = {n.name for n in view.constants}
    total = _total_ms(view, layout, costs)
    rejected: set[frozenset[str]] = set()
    improved = True
    while improved:
        improved = False
        islands = [s for s in layout.segments if s.unit == "bpu"]
        islands = [s for s in islands if len([n for n in s.nodes if n not in constants]) <= max_island_nodes]
        islands.sort(key=lambda s: len(s.nodes))
        for seg in islands:
            names = [n for n in seg.nodes if n not in constants]
            key = frozenset(names)
            if key in rejected or not names or any(n in pinned for n in names):
                continue
            nodes = [by_name[n] for n in names]
            saving = sum(costs.node_ms(n, "cpu", placement) - costs.node_ms(n, "bpu", placement) for n in nodes)
            crossing = sum(
                costs.transfer_ms(t)
                for t in layout.transfers
                if t.src_segment == seg.index or t.dst_segment == seg.index
            )
            if crossing <= saving:  # cannot win: skip the full re-evaluation
                rejected.add(key)
                continue
            trial = dict(placement)
            for n in names:
                trial[n] = "cpu"
            candidate = layout_of(view, trial, graph)
            new_total = _total_ms(view, candidate, costs)
            if new_total < total - 1e-9:
                moved = ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")
                decisions.append(
                    f"moved BPU subgraph of {len(names)} node(s) ({moved}) to the CPU: estimated "
                    f"{total:.3f} ms -> {new_total:.3f} ms (its transfers cost {crossing:.3f} ms, "
                    f"the BPU saved {saving:.3f} ms)"
                )
                placement.update(trial)
                for n in nodes:
                    reasons[n.name] = format_reason(MOVED_REASON, n)
                layout, total = candidate, new_total
                improved = True
                break
            rejected.add(key)
    return layout, decisions, total


def partition_model(
    model: ir.Model,
    support: OperatorSupport,
    *,
    run_on_cpu: Sequence[str] = (),
    run_on_bpu: Sequence[str] = (),
    cost_model: CostModel | None = None,
    max_island_nodes: int = 8,
) -> tuple[PartitionResult, list[PlacementWarning]]:
    """Partition ``model`` (its top-level graph); does not touch the model except node names.

    ``cost_model`` None skips the cost-aware step.
    """
    graph = model.graph
    eir.name_nodes(graph)
    names = {n.name for n in graph}
    for option, given in (("run_on_cpu", run_on_cpu), ("run_on_bpu", run_on_bpu)):
        for name in given:
            if name not in names:
                raise OptionError(f"partition.{option}: no node named {name!r} in the model")
    both = sorted(set(run_on_cpu) & set(run_on_bpu))
    if both:
        raise OptionError(f"partition: node {both[0]!r} is in both run_on_cpu and run_on_bpu")
    with support.scope():  # the graph does not change from here on
        view = GraphView.of(graph, support)
        placement, reasons, warnings = place_nodes(view, support, run_on_cpu, run_on_bpu)
        layout = layout_of(view, placement, graph)
        decisions: list[str] = []
        estimated: float | None = None
        if cost_model is not None:
            costs = _Costs(cost_model)
            pinned = set(run_on_bpu) | set(run_on_cpu)
            layout, decisions, estimated = _move_islands(
                view, placement, reasons, layout, costs, graph, pinned, max_island_nodes
            )
    by_name = {n.name: n for n in view.nodes}
    for name, source in layout.conversions.items():
        reasons[name] = INPUT_CONVERSION_REASON.format(op=by_name[name].op_type, input=source)
    result = PartitionResult(
        layout.placement,
        reasons,
        layout.segments,
        layout.transfers,
        decisions,
        estimated,
        [n.name for n in view.constants],
        dict(layout.conversions),
    )
    return result, warnings


def annotate(model: ir.Model, result: PartitionResult) -> bool:
    """Write each node's unit and segment into its metadata_props; return whether any changed."""
    segment_of = result.segment_of
    changed = False
    for n in model.graph:
        unit, seg = result.placement.get(n.name), segment_of.get(n.name)
        if unit is None or seg is None:
            continue
        new = {UNIT_KEY: unit, SEGMENT_KEY: str(seg)}
        if any(n.metadata_props.get(k) != v for k, v in new.items()):
            n.metadata_props.update(new)
            changed = True
    return changed
