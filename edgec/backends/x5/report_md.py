"""The sections of an x5 artifact's report.md: where the time goes, by block and by layer,
the CPU nodes and why, and the partition's decisions — written for the engineer deploying it."""

from __future__ import annotations

from collections import defaultdict

from edgec.backends.x5.estimate import HOST, Estimate
from edgec.placement import PartitionResult


def _io_what(estimate: Estimate) -> str:
    host = [o for o in estimate.ops_on(HOST) if o.op_type != "Constant"]
    converts = f", {len(host)} host node(s) converting an input ({', '.join(sorted({o.op_type for o in host}))})"
    return f"{len(estimate.io)} tensors" + (converts if host else "")


def time_table(estimate: Estimate) -> str:
    total = estimate.latency_s * 1e3 or 1.0
    b = estimate.breakdown_ms()
    rows = [
        (
            "BPU",
            b["bpu"],
            f"{len([o for o in estimate.ops_on('bpu') if o.bound != 'free'])} ops, "
            f"{estimate.subgraphs.get('bpu', 0)} subgraphs, {estimate.bpu_macs / 1e9:.2f} GMACs",
        ),
        (
            "CPU ops (A55, fp32)",
            b["cpu"],
            f"{len([o for o in estimate.ops_on('cpu') if o.bound != 'free'])} ops, "
            f"{estimate.subgraphs.get('cpu', 0)} subgraphs",
        ),
        (
            "CPU<->BPU transfers",
            b["transfers"],
            f"{len(estimate.transfers)} transfers, "
            f"{sum(t.nbytes for t in estimate.transfers) / 2**20:.2f} MiB converted",
        ),
        ("I/O conversions (quantize inputs, dequantize outputs)", b["quantize"], _io_what(estimate)),
        ("runtime call", b["runtime"], ""),
    ]
    lines = ["| where | ms | share | what |", "|---|---:|---:|---|"]
    lines += [f"| {name} | {ms:.3f} | {100 * ms / total:.1f}% | {what} |" for name, ms, what in rows]
    lines.append(f"| **total** | **{total:.3f}** | 100% | |")
    return "\n".join(lines)


# Leading name components that say nothing about the block (exporters' roots).
_ROOTS = {"", "model", "module", "_model", "self", "torch_jit", "main_graph"}


def block_of(name: str, depth: int = 2) -> str:
    """The block a node belongs to, from its name's scope prefix.

    ``/model/encoder/layers.0/self_attn/MatMul`` -> ``encoder/layers.0``; ISU's own nodes
    (``isu/<rule>/<original name>``) count in their original node's block; a name with no
    scope (``node_MatMul_12``) is ``(no scope)``.
    """
    if name.startswith("isu/"):
        name = name.split("/", 2)[2] if name.count("/") >= 2 else name
    parts = [p for p in name.split("/") if p]
    scope = parts[:-1]  # the last part names the node itself
    while scope and scope[0].lower() in _ROOTS:
        scope = scope[1:]
    return "/".join(scope[:depth]) if scope else "(no scope)"


def blocks_table(estimate: Estimate, limit: int = 15) -> str:
    """Time and MACs by block (the first scope of the node names: backbone, encoder, decoder),
    slowest first, with each block's slowest sub-blocks: which part of the policy costs what."""
    total = estimate.latency_s or 1.0
    seconds: dict[str, float] = defaultdict(float)
    inner: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    macs: dict[str, int] = defaultdict(int)
    units: dict[str, set[str]] = defaultdict(set)
    for o in estimate.ops:
        if o.bound == "free":
            continue
        block, _, sub = block_of(o.name).partition("/")
        seconds[block] += o.seconds
        macs[block] += o.macs
        units[block].add(o.unit.upper())
        if sub:
            inner[block][sub] += o.seconds
    if len(seconds) <= 1:
        return "The node names carry no scopes to group by (see the layers below)."
    lines = ["| block | ms | share | GMACs | units | slowest inside (ms) |", "|---|---:|---:|---:|---|---|"]
    ranked = sorted(seconds, key=lambda b: -seconds[b])
    for block in ranked[:limit]:
        subs = sorted(inner[block].items(), key=lambda kv: -kv[1])
        inside = ", ".join(f"{k} {v * 1e3:.2f}" for k, v in subs[:3]) + (", ..." if len(subs) > 3 else "")
        lines.append(
            f"| {block} | {seconds[block] * 1e3:.3f} | {100 * seconds[block] / total:.1f}% | "
            f"{macs[block] / 1e9:.3f} | {'+'.join(sorted(units[block]))} | {inside} |"
        )
    if len(ranked) > limit:
        rest = sum(seconds[b] for b in ranked[limit:])
        lines.append(f"| ... {len(ranked) - limit} more | {rest * 1e3:.3f} | {100 * rest / total:.1f}% | | | |")
    return "\n".join(lines)


BOUND_NOTE = (
    "utilisation: the op's MACs over what the BPU's peak would do in its cycles. A MAC op is "
    "*compute bound* at a low utilisation because the BPU sustains only a fraction of its peak "
    "even with every lane busy (`bpu_mac_efficiency`: {efficiency}), and less when the op's "
    "channel counts leave lanes empty (lane fill); *memory* bound: its DDR traffic takes longer "
    "than its arithmetic; *overhead*: the per-op launch cost dominates. The constants and their "
    "fit: docs/x5-cost-model.md."
)


def top_layers_table(estimate: Estimate, n: int = 10, efficiency: dict[str, float] | None = None) -> str:
    total = estimate.latency_s or 1.0
    ops = sorted(estimate.ops, key=lambda o: -o.seconds)[:n]
    lines = [
        "| layer | op | unit | ms | share | MMACs | utilisation | bound |",
        "|---|---|---|---:|---:|---:|---:|---|",
    ]
    for o in ops:
        lines.append(
            f"| {o.name} | {o.op_type} | {o.unit.upper()} | {o.seconds * 1e3:.3f} | "
            f"{100 * o.seconds / total:.1f}% | {o.macs / 1e6:.1f} | {100 * o.utilisation:.1f}% | {o.bound} |"
        )
    if efficiency:
        lines += ["", BOUND_NOTE.format(efficiency=", ".join(f"{k} {v:g}" for k, v in efficiency.items()))]
    return "\n".join(lines)


def cpu_nodes_table(estimate: Estimate, partition: PartitionResult, limit: int = 100) -> str:
    cpu = [o for o in estimate.ops_on("cpu") if o.op_type != "Constant"]
    if not cpu:
        return "None: every node runs on the BPU."
    reasons = partition.reasons
    lines = ["| node | op | ms | reason |", "|---|---|---:|---|"]
    for o in cpu[:limit]:
        lines.append(f"| {o.name} | {o.op_type} | {o.seconds * 1e3:.3f} | {reasons.get(o.name, '')} |")
    if len(cpu) > limit:
        lines.append(f"| ... {len(cpu) - limit} more (see layers.csv) | | | |")
    return "\n".join(lines)


def decisions_text(partition: PartitionResult) -> str:
    from edgec.backends.x5.check import TRANSFERS_NOTE

    lines = [
        f"{partition.bpu_subgraphs} BPU subgraph(s), {partition.cpu_subgraphs} "
        f"CPU subgraph(s), {len(partition.segments)} segments, {len(partition.segment_transfers)} transfers "
        f"and {len(partition.io_conversions)} I/O conversions.",
        "",
        TRANSFERS_NOTE[0].upper() + TRANSFERS_NOTE[1:] + ".",
    ]
    decisions = partition.decisions
    lines += [""] + [f"- {d}" for d in decisions] if decisions else ["", "No cost-model moves."]
    return "\n".join(lines)
