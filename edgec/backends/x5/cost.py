"""The X5 cost model: cycles per BPU op, seconds per CPU op, transfer and quantize costs.

Every constant comes from ``hardware.json`` (documented there and in
docs/x5-cost-model.md). The model, per inference:

- **BPU op**: ``max(compute cycles, DDR cycles) + fixed overhead``. Compute cycles of a
  MAC op are ``MACs / (peak MACs/cycle[dtype] x utilisation)``, where utilisation is the
  conv efficiency times the fraction of the MAC array's lanes the op fills
  (:mod:`edgec.backends.x5.mac_array`: dense, grouped and depthwise convs by one rule).
  Other ops process ``elements/cycle[class]`` (vector unit).
  DDR bytes are the weights (always read) plus every activation too large to stay in the
  on-chip buffer (written by its producer, read by its consumers). Activation functions
  right after a MAC op (Relu, Clip, the SiLU Mul ...) are fused into it.
- **CPU op** (fp32 on the A55s): ``max(FLOPs / rate, bytes / memory bandwidth) +
  dispatch overhead``; dense ops at the SGEMM rate, the rest at the vector rate.
- **Transfer** (a value crossing CPU<->BPU): ``sync latency + layout conversion``,
  the conversion (quantize + pad to the BPU's aligned layout, or the reverse) being
  ``max(elements / conversion rate, bytes / CPU memory bandwidth)``.
- **Per inference**: the CPU quantizes the model inputs the BPU reads and dequantizes
  the outputs it writes (costed as conversions), plus a fixed runtime call overhead.

Execution is sequential (one inference, the segments depend on each other), so the
latency is the sum of everything above, laid out on a timeline for the trace.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping

import onnx_ir as ir

from edgec import ir as eir
from edgec.analysis import node_macs, num_elements
from edgec.backends.x5.estimate import HOST, Estimate, OpCost, TransferCost, build_timeline
from edgec.backends.x5.hardware import Hardware, load_hardware
from edgec.backends.x5.mac_array import node_fill
from edgec.backends.x5.opclass import ACTIVATION_OPS, MAC_CLASSES, op_class
from edgec.backends.x5.ops import activations
from edgec.placement import UNIT_KEY, PartitionResult, Transfer, Unit

__all__ = ["CostModel", "op_class"]


# the model ------------------------------------------------------------------------------
def _weight_elements(node: ir.Node) -> int:
    total = 0
    for v in node.inputs:
        if v is not None and eir.is_constant(v):
            n = num_elements(v)
            total += n or 0
    return total


def _elements(values: Iterable[ir.Value | None]) -> int:
    return sum((num_elements(v) or 0) for v in values if v is not None)


def _fusable_activation(node: ir.Node, unit: Mapping[str, str]) -> str | None:
    """The MAC/Add node an activation is fused into on the BPU, or None."""
    if node.op_type not in ACTIVATION_OPS and node.op_type != "Mul":
        return None
    acts = activations(node)
    if node.op_type == "Mul":  # SiLU: x * Sigmoid(x)
        if len(acts) != 2:
            return None
        sig = next((v for v in acts if v.producer() is not None and v.producer().op_type == "Sigmoid"), None)
        if sig is None:
            return None
        other = acts[0] if acts[1] is sig else acts[1]
        if sig.producer().inputs[0] is not other:
            return None
        src = other.producer()
    else:
        if len(acts) != 1:
            return None
        src = acts[0].producer()
    if src is None or unit.get(src.name) != "bpu":
        return None
    if op_class(src) in MAC_CLASSES or src.op_type == "Add" or src.op_type in ACTIVATION_OPS:
        return src.name
    return None


class _WithBpuNode(Mapping[str, str]):
    """``placement`` with ``name`` on the BPU, without copying it: the partition costs every
    node this way, and a copy per node made that quadratic in the graph's size."""

    def __init__(self, placement: Mapping[str, str], name: str) -> None:
        self.placement, self.name = placement, name

    def __getitem__(self, key: str) -> str:
        return "bpu" if key == self.name else self.placement[key]

    def __iter__(self) -> Iterator[str]:
        yield from self.placement
        if self.name not in self.placement:
            yield self.name

    def __len__(self) -> int:
        return len(self.placement) + (self.name not in self.placement)


class CostModel:
    """Costs a model whose nodes are placed on the BPU or the CPU."""

    def __init__(self, hardware: Hardware | None = None, dtype: str = "int16") -> None:
        self.hw = hardware or load_hardware()
        if dtype not in self.hw["bpu_dtype_bytes"]:
            raise ValueError(f"unknown BPU dtype {dtype!r}")
        self.dtype = dtype

    # per value -----------------------------------------------------------------------
    def _on_chip(self, value: ir.Value) -> bool:
        n = num_elements(value)
        return n is not None and n * self.hw.bpu_bytes(self.dtype) <= self.hw["bpu_onchip_tensor_bytes"]

    # per op --------------------------------------------------------------------------
    def bpu_op(self, node: ir.Node, unit: Mapping[str, str], fused_into: str | None = None) -> OpCost:
        hw, dtype = self.hw, self.dtype
        cls = op_class(node)
        macs = node_macs(node)
        nbytes = hw.bpu_bytes(dtype)
        if cls == "free" or node.op_type == "Constant":
            return OpCost(node.name, node.op_type, "bpu", cls, 0, 0.0, 0.0, 0.0, 0.0, 0, 0.0, "free")
        out_elems = _elements(node.outputs)
        if cls == "alias":
            cycles = float(hw["bpu_op_overhead_cycles"])
            return OpCost(
                node.name, node.op_type, "bpu", cls, 0, cycles, cycles / hw.bpu_hz, 0.0, 0.0, 0, 0.0, "overhead"
            )
        if fused_into is not None:
            cycles = out_elems / hw["bpu_elements_per_cycle"]["fused"][dtype]
            return OpCost(
                node.name,
                node.op_type,
                "bpu",
                cls,
                0,
                cycles,
                cycles / hw.bpu_hz,
                cycles / hw.bpu_hz,
                0.0,
                0,
                0.0,
                "fused",
                fused_into=fused_into,
            )
        # DDR traffic: weights always; activations that do not fit on chip, or that cross
        # to or from the CPU (those live in DDR).
        ddr = _weight_elements(node) * nbytes
        for v in activations(node):
            producer = v.producer()
            in_ddr = producer is None or unit.get(producer.name) != "bpu" or not self._on_chip(v)
            ddr += (num_elements(v) or 0) * nbytes if in_ddr else 0
        for v in node.outputs:
            to_ddr = v.is_graph_output() or not self._on_chip(v) or any(unit.get(c.name) != "bpu" for c, _ in v.uses())
            ddr += (num_elements(v) or 0) * nbytes if to_ddr else 0
        peak = hw["bpu_macs_per_cycle"][dtype]
        if cls in MAC_CLASSES:  # grouped and depthwise convs: the conv's efficiency at their own fill
            fill = node_fill(node, hw["bpu_mac_lanes"][dtype])
            util = hw["bpu_mac_efficiency"]["matmul" if cls == "matmul" else "conv"] * fill
            compute = macs / (peak * util) if macs else 0.0
        else:
            rate = hw["bpu_elements_per_cycle"][cls if cls in hw["bpu_elements_per_cycle"] else "other"][dtype]
            touched = max(out_elems, _elements(activations(node)))
            compute = touched / rate
        memory = ddr * hw.bpu_hz / hw["ddr_bandwidth_bytes_per_s"]
        overhead = hw["bpu_op_overhead_cycles"]
        cycles = max(compute, memory) + overhead
        bound = "compute" if compute >= memory else "memory"
        if overhead > max(compute, memory):
            bound = "overhead"
        util = macs / (cycles * peak) if macs and cycles else 0.0
        return OpCost(
            node.name,
            node.op_type,
            "bpu",
            cls,
            macs,
            cycles,
            cycles / hw.bpu_hz,
            compute / hw.bpu_hz,
            memory / hw.bpu_hz,
            int(ddr),
            util,
            bound,
        )

    def cpu_op(self, node: ir.Node) -> OpCost:
        cpu = self.hw["cpu"]
        cls = op_class(node)
        macs = node_macs(node)
        if node.op_type == "Constant":
            return OpCost(node.name, node.op_type, "cpu", cls, 0, 0.0, 0.0, 0.0, 0.0, 0, 0.0, "free")
        if cls == "free":  # a view: only the dispatch
            s = cpu["view_op_overhead_s"]
            return OpCost(node.name, node.op_type, "cpu", cls, 0, s * cpu["clock_hz"], s, 0.0, 0.0, 0, 0.0, "overhead")
        in_elems = _elements(activations(node))
        out_elems = _elements(node.outputs)
        nbytes = 4 * (in_elems + out_elems + _weight_elements(node))
        threads = cpu["threads"]
        if macs:
            flops_per_s = cpu["clock_hz"] * cpu["gemm_flops_per_cycle"] * threads * cpu["thread_efficiency"]
            compute = 2 * macs / flops_per_s
        else:
            per_elem = cpu["flops_per_element"].get(cls, cpu["flops_per_element"]["other"])
            flops_per_s = cpu["clock_hz"] * cpu["vector_flops_per_cycle"] * threads * cpu["thread_efficiency"]
            compute = per_elem * max(in_elems, out_elems) / flops_per_s
        memory = nbytes / cpu["memory_bandwidth_bytes_per_s"]
        seconds = max(compute, memory) + cpu["op_overhead_s"]
        bound = "compute" if compute >= memory else "memory"
        if cpu["op_overhead_s"] > max(compute, memory):
            bound = "overhead"
        peak = cpu["clock_hz"] * cpu["gemm_flops_per_cycle"] * threads
        util = 2 * macs / (seconds * peak) if macs else 0.0
        return OpCost(
            node.name,
            node.op_type,
            "cpu",
            cls,
            macs,
            seconds * cpu["clock_hz"],
            seconds,
            compute,
            memory,
            int(nbytes),
            util,
            bound,
        )

    def conversion(
        self,
        value: ir.Value | None,
        elements: int,
        direction: str,
        kind: str,
        src: int | None = None,
        dst: int | None = None,
    ) -> TransferCost:
        """A CPU-side conversion between fp32 NCHW and the BPU's quantized aligned layout;
        transfers between segments add the sync latency."""
        hw = self.hw
        cpu = hw["cpu"]
        nbytes = elements * (4 + hw.bpu_bytes(self.dtype))
        convert = max(elements / cpu["convert_elements_per_s"], nbytes / cpu["memory_bandwidth_bytes_per_s"])
        sync = hw["transfer_sync_s"] if kind == "transfer" else 0.0
        name = value.name if value is not None else "?"
        return TransferCost(name, direction, elements, nbytes, sync + convert, sync, convert, src, dst, kind)

    # what the partition compares (edgec.target.CostModel) ---------------------------
    def node_ms(self, node: ir.Node, unit: Unit, placement: Mapping[str, Unit]) -> float:
        """Milliseconds of ``node`` on ``unit``; on the BPU with its neighbours placed as given."""
        if unit == "bpu":
            return self.bpu_op(node, _WithBpuNode(placement, node.name)).seconds * 1e3
        return self.cpu_op(node).seconds * 1e3

    def transfer_ms(self, transfer: Transfer) -> float:
        """Milliseconds of one crossing between segments (sync + layout conversion)."""
        elements = transfer.elements or transfer.nbytes // 4
        return self.conversion(None, elements, transfer.direction, "transfer").seconds * 1e3

    # whole model ---------------------------------------------------------------------
    def estimate(
        self, model: ir.Model, placement: Mapping[str, str] | None = None, partition: PartitionResult | None = None
    ) -> Estimate:
        """Cost one inference. ``placement`` maps node names to "bpu"/"cpu" (default: the
        nodes' ``edgec.unit`` metadata, else the BPU); ``partition`` (a PartitionResult)
        supplies segments and transfers when given, else they are derived here."""
        with eir.constant_scope():  # the graph does not change while it is costed
            return self._estimate(model, placement, partition)

    def _estimate(
        self, model: ir.Model, placement: Mapping[str, str] | None, partition: PartitionResult | None
    ) -> Estimate:
        nodes = list(model.graph)
        unit = {n.name: _unit_of(n, placement) for n in nodes}
        segment_of = _segment_index(nodes, unit, partition)
        fused: dict[str, str] = {}
        for n in nodes:
            if unit[n.name] == "bpu":
                target = _fusable_activation(n, unit)
                if target is not None:
                    fused[n.name] = fused.get(target, target)
        ops: list[OpCost] = []
        by_name: dict[str, OpCost] = {}
        converts = partition.input_conversions if partition is not None else {}
        for n in nodes:
            cost = self.bpu_op(n, unit, fused.get(n.name)) if unit[n.name] == "bpu" else self.cpu_op(n)
            if n.name in converts:  # the host's conversion of an input: with the I/O conversions
                cost.unit = HOST
            cost.segment = segment_of.get(n.name)
            ops.append(cost)
            by_name[n.name] = cost

        crossings = self._transfers(model, unit, segment_of, partition)
        transfers = [t for t in crossings if t.kind == "transfer"]
        io = [t for t in crossings if t.kind != "transfer"]
        if partition is None:
            io = self._io(model, unit)
        overhead = self.hw["inference_overhead_s"]
        timeline = build_timeline(nodes, ops, transfers, io, overhead, segment_of)
        subgraphs = _count_subgraphs(nodes, unit, segment_of, partition)
        return Estimate(ops, transfers, io, overhead, timeline, self.dtype, subgraphs)

    def _transfers(
        self, model: ir.Model, unit: Mapping[str, str], segment_of: Mapping[str, int], partition: PartitionResult | None
    ) -> list[TransferCost]:
        values = _values_by_name(model)
        result: list[TransferCost] = []
        if partition is not None:
            for t in partition.transfers:
                name = t.value
                value = values.get(name)
                elements = t.elements or (num_elements(value) if value is not None else None)
                if not elements:
                    elements = t.nbytes // 4
                direction = t.direction
                src, dst = t.src_segment, t.dst_segment
                # a model input entering the BPU is the per-inference quantize, a model
                # output leaving it (read by nothing else) the dequantize: no segment handoff
                kind = {"input": "quantize", "output": "dequantize"}.get(t.kind, "transfer")
                result.append(self.conversion(value, elements, direction, kind, src, dst))
            return result
        seen: set[tuple[str, str]] = set()
        for n in model.graph:
            for v in n.inputs:
                if v is None or eir.is_constant(v) or v.producer() is None:
                    continue
                src, dst = unit[v.producer().name], unit[n.name]
                if src == dst or (v.name, dst) in seen or v.producer().op_type == "Constant":
                    continue
                seen.add((v.name, dst))
                result.append(
                    self.conversion(
                        v,
                        num_elements(v) or 0,
                        f"{src}->{dst}",
                        "transfer",
                        segment_of.get(v.producer().name),
                        segment_of.get(n.name),
                    )
                )
        return result

    def _io(self, model: ir.Model, unit: Mapping[str, str]) -> list[TransferCost]:
        io = []
        for v in model.graph.inputs:
            if any(unit.get(c.name) == "bpu" and op_class(c) != "free" for c, _ in v.uses()):
                io.append(self.conversion(v, num_elements(v) or 0, "cpu->bpu", "quantize"))
        for v in model.graph.outputs:
            p = v.producer()
            if p is not None and unit.get(p.name) == "bpu":
                io.append(self.conversion(v, num_elements(v) or 0, "bpu->cpu", "dequantize"))
        return io


def _unit_of(node: ir.Node, placement: Mapping[str, str] | None) -> str:
    if placement is not None and node.name in placement:
        return placement[node.name]
    return node.metadata_props.get(UNIT_KEY, "bpu")


def _values_by_name(model: ir.Model) -> dict[str, ir.Value]:
    values = {v.name: v for v in model.graph.inputs}
    for n in model.graph:
        for v in n.outputs:
            values[v.name] = v
    return values


def _segment_index(nodes: list[ir.Node], unit: Mapping[str, str], partition: PartitionResult | None) -> dict[str, int]:
    """Segment of each node: the partition's, else runs of one unit in topological order."""
    result: dict[str, int] = {}
    if partition is not None and partition.segments:
        for seg in partition.segments:
            for n in seg.nodes:
                result[n] = seg.index
        if all(n.name in result for n in nodes):
            return result
    seg, last = -1, None
    for n in nodes:
        if unit[n.name] != last:
            seg, last = seg + 1, unit[n.name]
        result.setdefault(n.name, seg)
    return result


def _count_subgraphs(
    nodes: list[ir.Node], unit: Mapping[str, str], segment_of: Mapping[str, int], partition: PartitionResult | None
) -> dict[str, int]:
    if partition is not None and partition.segments:  # a CPU segment that only converts inputs is I/O
        return {"bpu": partition.bpu_subgraphs, "cpu": partition.cpu_subgraphs}
    seen: dict[str, set[int]] = {"bpu": set(), "cpu": set()}
    for n in nodes:
        if op_class(n) != "free":
            seen.setdefault(unit[n.name], set()).add(segment_of[n.name])
    return {u: len(s) for u, s in seen.items()}
