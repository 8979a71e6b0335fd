"""Steps 2 and 3 of the partition: segments and the tensors crossing between units.

A segment is what runs as one launch: it need not be connected, but contracting it must
not create a cycle in the segment DAG. Segments are runs of one unit in a topological
order chosen to keep each unit going as long as it can (acyclic by construction), then
same-unit segments are merged wherever the segment DAG stays acyclic. Graph inputs come
from the CPU and graph outputs go to it, so an input read by a BPU segment and a BPU
output that is a graph output are transfers too. A constant node is listed in the
segment of its first consumer; constants never cross.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass

import onnx_ir as ir

from edgec.placement.conversion import input_conversions
from edgec.placement.graph import GraphView
from edgec.placement.result import Segment, Transfer, Unit


def _unit_runs(view: GraphView, placement: Mapping[str, Unit]) -> list[list[ir.Node]]:
    """Runs of one unit in a topological order that stays on a unit while it has ready work."""
    placed = [n for n in view.nodes if n.name in placement]
    placed_ids = {id(n) for n in placed}
    indegree = {id(n): 0 for n in placed}
    succ: dict[int, list[ir.Node]] = {id(n): [] for n in placed}
    for n in placed:
        preds = {id(p): p for p in view.producers(n) if id(p) in placed_ids}
        indegree[id(n)] = len(preds)
        for p in preds.values():
            succ[id(p)].append(n)
    ready: dict[str, list[tuple[int, int, ir.Node]]] = {"bpu": [], "cpu": []}
    for n in placed:
        if indegree[id(n)] == 0:
            heapq.heappush(ready[placement[n.name]], (view.order[id(n)], id(n), n))
    runs: list[list[ir.Node]] = []
    unit: str | None = None
    while ready["bpu"] or ready["cpu"]:
        if unit is None or not ready[unit]:
            # Switch to the unit whose next ready node comes first in the graph's order.
            unit = min((u for u in ready if ready[u]), key=lambda u: ready[u][0][0])
            runs.append([])
        _, _, n = heapq.heappop(ready[unit])
        runs[-1].append(n)
        for s in succ[id(n)]:
            indegree[id(s)] -= 1
            if indegree[id(s)] == 0:
                heapq.heappush(ready[placement[s.name]], (view.order[id(s)], id(s), s))
    return runs


def _merge_segments(groups: list[list[ir.Node]], units: list[str], view: GraphView) -> list[list[ir.Node]]:
    """Merge same-unit groups wherever the group DAG stays acyclic (``groups`` in topological order)."""
    group_of = {id(n): g for g, nodes in enumerate(groups) for n in nodes}
    succ: dict[int, set[int]] = {g: set() for g in range(len(groups))}
    for g, nodes in enumerate(groups):
        for n in nodes:
            for s in view.successors(n):
                h = group_of.get(id(s))
                if h is not None and h != g:
                    succ[g].add(h)
    members = {g: list(nodes) for g, nodes in enumerate(groups)}

    def topological() -> list[int]:
        indegree = dict.fromkeys(succ, 0)
        for hs in succ.values():
            for h in hs:
                indegree[h] += 1
        heap = [g for g, d in indegree.items() if d == 0]
        heapq.heapify(heap)
        out = []
        while heap:
            g = heapq.heappop(heap)
            out.append(g)
            for h in succ[g]:
                indegree[h] -= 1
                if indegree[h] == 0:
                    heapq.heappush(heap, h)
        assert len(out) == len(succ), "segment DAG has a cycle"
        return out

    def reachable(order: list[int]) -> dict[int, int]:
        """Bitmask of the groups reachable from each group by a path of length >= 1."""
        reach: dict[int, int] = {}
        for g in reversed(order):
            mask = 0
            for h in succ[g]:
                mask |= (1 << h) | reach[h]
            reach[g] = mask
        return reach

    changed = True
    while changed:
        changed = False
        order = topological()
        position = {g: i for i, g in enumerate(order)}
        reach = reachable(order)
        for b in list(order):
            if b not in succ:
                continue
            # Earlier same-unit groups; those with an edge into b first, then the nearest.
            candidates = [a for a in succ if units[a] == units[b] and position[a] < position[b]]
            candidates.sort(key=lambda a: (b not in succ[a], -position[a]))
            for a in candidates:
                # a is before b, so b cannot reach a: merging makes a cycle iff a reaches b
                # through another group.
                if any(h != b and (reach[h] >> b) & 1 for h in succ[a]):
                    continue
                members[a].extend(members.pop(b))
                succ[a] = (succ[a] | succ.pop(b)) - {a, b}
                for g, hs in succ.items():
                    if b in hs:
                        hs.discard(b)
                        if g != a:
                            hs.add(a)
                order = topological()
                position = {g: i for i, g in enumerate(order)}
                reach = reachable(order)
                changed = True
                break
    return _toposort_groups(list(members.values()), view)


def _toposort_groups(groups: list[list[ir.Node]], view: GraphView) -> list[list[ir.Node]]:
    group_of = {id(n): g for g, nodes in enumerate(groups) for n in nodes}
    indegree = [0] * len(groups)
    succ: list[set[int]] = [set() for _ in groups]
    for g, nodes in enumerate(groups):
        for n in nodes:
            for s in view.successors(n):
                h = group_of.get(id(s))
                if h is not None and h != g and h not in succ[g]:
                    succ[g].add(h)
                    indegree[h] += 1
    first = [min(view.order[id(n)] for n in nodes) for nodes in groups]
    heap = [(first[g], g) for g in range(len(groups)) if indegree[g] == 0]
    heapq.heapify(heap)
    out: list[list[ir.Node]] = []
    while heap:
        _, g = heapq.heappop(heap)
        out.append(sorted(groups[g], key=lambda n: view.order[id(n)]))
        for h in succ[g]:
            indegree[h] -= 1
            if indegree[h] == 0:
                heapq.heappush(heap, (first[h], h))
    assert len(out) == len(groups), "segment DAG has a cycle"
    return out


def form_segments(view: GraphView, placement: Mapping[str, Unit], merge: bool = True) -> list[list[ir.Node]]:
    """Groups of same-unit nodes (constants excluded), in a topological order of the segment DAG."""
    runs = _unit_runs(view, placement)
    units = [placement[r[0].name] for r in runs]
    return _merge_segments(runs, units, view) if merge else _toposort_groups(runs, view)


def _value_nbytes(value: ir.Value) -> tuple[int, int]:
    """(elements, bytes) of a value with a static shape; (0, 0) when unknown."""
    shape = value.shape
    if shape is None or not all(isinstance(d, int) for d in shape.dims):
        return 0, 0
    elements = math.prod(shape.dims)
    if value.dtype == ir.DataType.STRING:  # strings have no fixed size: count 8 bytes (a pointer) each
        return elements, 8 * elements
    itemsize = value.dtype.itemsize if value.dtype is not None else 4
    return elements, int(math.ceil(elements * itemsize))


def _build_segments(
    view: GraphView, groups: list[list[ir.Node]], placement: Mapping[str, Unit], graph: ir.Graph
) -> tuple[list[Segment], dict[str, int]]:
    segment_of: dict[int, int] = {id(n): i for i, nodes in enumerate(groups) for n in nodes}
    members: list[list[ir.Node]] = [list(nodes) for nodes in groups]
    # Attach each constant node to the segment of its first reader.
    for c in reversed(view.constants):  # readers before what they read
        targets = [
            segment_of[id(m)] for v in c.outputs for m in view.constant_readers.get(id(v), ()) if id(m) in segment_of
        ]
        if not targets and not members:
            members.append([])
            groups.append([])
        index = min(targets) if targets else len(members) - 1
        segment_of[id(c)] = index
        members[index].append(c)
    graph_outputs = {id(v) for v in graph.outputs}
    segments = []
    for i, nodes in enumerate(members):
        nodes.sort(key=lambda n: view.order[id(n)])
        unit = placement[groups[i][0].name] if groups[i] else "cpu"
        ids = {id(n) for n in nodes}
        inputs: dict[int, ir.Value] = {}
        outputs: dict[int, ir.Value] = {}
        for n in nodes:
            for v in view.reads[id(n)]:
                p = v.producer()
                if p is None or id(p) not in ids:
                    inputs.setdefault(id(v), v)
            for v in n.outputs:
                readers = view.consumers.get(id(v), ())
                if id(v) in graph_outputs or any(id(r) not in ids for r in readers):
                    outputs.setdefault(id(v), v)
        segments.append(
            Segment(
                i, unit, [n.name for n in nodes], [v.name for v in inputs.values()], [v.name for v in outputs.values()]
            )
        )
    return segments, {n.name: segment_of[id(n)] for n in view.nodes if id(n) in segment_of}


def find_transfers(
    view: GraphView, segments: Sequence[Segment], graph: ir.Graph, conversions: Collection[str] = ()
) -> list[Transfer]:
    """Every CPU<->BPU crossing; graph inputs come from the CPU, graph outputs go to it.

    A BPU value read outside its segment leaves the BPU once (``bpu->cpu``, to the first
    CPU segment reading it, or to the host); each BPU segment reading a value produced
    elsewhere gets it once (``cpu->bpu``). A graph input, or a value made by one of the
    ``conversions`` nodes (the host's input conversion, :mod:`.conversion`), enters as an
    I/O conversion (kind ``input``), not a transfer.
    """
    seg_of = {n: s.index for s in segments for n in s.nodes}
    unit_of = {s.index: s.unit for s in segments}
    graph_outputs = {id(v) for v in graph.outputs}
    values: dict[int, ir.Value] = {id(v): v for v in graph.inputs if not v.is_initializer()}
    for n in view.nodes:
        values.update((id(v), v) for v in n.outputs if not view.is_constant_value(v))
    transfers: list[Transfer] = []
    for key, v in values.items():
        p = v.producer()
        src = seg_of.get(p.name) if p is not None else None
        src_unit = unit_of[src] if src is not None else "cpu"
        readers = sorted({seg_of[r.name] for r in view.consumers.get(key, ()) if r.name in seg_of} - {src})
        elements, nbytes = _value_nbytes(v)
        if src_unit == "bpu" and (readers or key in graph_outputs):
            cpu_readers = [d for d in readers if unit_of[d] == "cpu"]
            dst = cpu_readers[0] if cpu_readers else None
            kind = "output" if dst is None and key in graph_outputs else "transfer"
            transfers.append(Transfer(v.name, nbytes, src, dst, "bpu->cpu", elements, kind))
        for d in readers:
            if unit_of[d] == "bpu":
                kind = "input" if p is None or p.name in conversions else "transfer"
                transfers.append(Transfer(v.name, nbytes, src, d, "cpu->bpu", elements, kind))
    return transfers


@dataclass
class Layout:
    """A placement laid out: every node's unit (constants with their segment's), segments, transfers."""

    placement: dict[str, Unit]
    segments: list[Segment]
    segment_of: dict[str, int]
    transfers: list[Transfer]
    conversions: dict[str, str]  # the host's input conversion: node -> the graph input it converts


def layout_of(view: GraphView, placement: dict[str, Unit], graph: ir.Graph) -> Layout:
    """Segments and transfers of ``placement``; constant nodes take their segment's unit."""
    groups = form_segments(view, placement)
    segments, segment_of = _build_segments(view, groups, placement, graph)
    full = dict(placement)
    for n in view.constants:
        if n.name in segment_of:
            full[n.name] = segments[segment_of[n.name]].unit
    conversions = input_conversions(view, graph, full)
    return Layout(full, segments, segment_of, find_transfers(view, segments, graph, conversions), conversions)
