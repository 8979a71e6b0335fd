"""Functional execution of a partitioned model: one ONNX model per segment, run in order.

:class:`SegmentedProgram` splits a model by its :class:`~edgec.placement.PartitionResult`:
each segment becomes a self-contained ONNX model whose inputs are the values crossing
into it and whose outputs are the values leaving it (read by a later segment or a graph
output). Initializers and constant nodes are copied into every segment that reads them.
Running the segments in order, each fed from the values computed before, gives the
original model's outputs.

How a segment runs is pluggable: a *runner* is any callable
``runner(segment_model, feeds) -> outputs``. The default runs every segment in
onnxruntime in float; a later runner replaces the BPU segments with integer emulation
(``run(inputs, runner={"bpu": emulator, "cpu": OrtRunner()})``).

On disk (an artifact directory) the segments are ``segment_NNN_<unit>.onnx`` at its root,
their large tensors in the artifact's one shared data file (:class:`edgec.ir.SharedWeights`);
:func:`program_segments` gives the entries ``program.json`` lists, and
:meth:`SegmentedProgram.load` opens them again (also an earlier edgec's ``segments/`` files,
which hold their data inline).
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import onnx
import onnx_ir as ir

from edgec.errors import BackendError
from edgec.placement import PartitionResult

if TYPE_CHECKING:
    from edgec.ir import SharedWeights


def segment_file(index: int, unit: str) -> str:
    """The file of a segment's model in an artifact directory (at its root, beside the shared data file)."""
    return f"segment_{index:03d}_{unit}.onnx"


def program_segments(partition: PartitionResult) -> list[dict[str, Any]]:
    """The ``segments`` entries of program.json: index, unit, file, nodes, inputs, outputs."""
    return [
        {
            "index": s.index,
            "unit": s.unit,
            "file": segment_file(s.index, s.unit),
            "nodes": list(s.nodes),
            "inputs": list(s.inputs),
            "outputs": list(s.outputs),
        }
        for s in partition.segments
    ]


@dataclass
class SegmentModel:
    """One segment as a standalone ONNX model."""

    index: int
    unit: str
    proto: onnx.ModelProto
    input_names: list[str]
    output_names: list[str]
    nodes: list[str] = field(default_factory=list)

    @property
    def file(self) -> str:
        return segment_file(self.index, self.unit)


class SegmentRunner(Protocol):
    """Runs one segment: ``feeds`` by input name in, outputs by name out."""

    def __call__(self, segment: SegmentModel, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]: ...


class OrtRunner:
    """Runs segments in onnxruntime (CPU, float); one session per segment, made on first use."""

    def __init__(self, threads: int | None = None) -> None:
        self.threads = threads
        self._sessions: dict[int, Any] = {}

    def session(self, segment: SegmentModel) -> Any:
        key = id(segment.proto)
        if key not in self._sessions:
            from edgec import ir as eir

            label = f"segment {segment.index} ({segment.unit})"
            self._sessions[key] = eir.session(segment.proto, threads=self.threads, label=label, error=BackendError)
        return self._sessions[key]

    def __call__(self, segment: SegmentModel, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        session = self.session(segment)
        outputs = session.run(segment.output_names, dict(feeds))
        return dict(zip(segment.output_names, outputs, strict=True))


Runners = SegmentRunner | Mapping[str, SegmentRunner]


class SegmentedProgram:
    """A partitioned model as segment models run in order; see the module docstring."""

    def __init__(self, model: ir.Model, partition: PartitionResult, proto: onnx.ModelProto | None = None) -> None:
        """``proto``: ``model`` as a ModelProto when the caller has it already (else it is made here)."""
        from edgec import ir as eir

        proto = eir.model_to_proto(model) if proto is None else proto
        values = _typed_values(model, proto)
        graph_inputs = [v.name for v in model.graph.inputs if not v.is_initializer()]
        graph_outputs = [v.name for v in model.graph.outputs]
        reads = {n.name: {v.name for v in eir.values_read(n)} for n in model.graph}
        segments = [
            _extract(proto, s.index, s.unit, s.nodes, s.inputs, s.outputs, values, reads) for s in partition.segments
        ]
        self._setup(segments, graph_inputs, graph_outputs)

    def _setup(self, segments: list[SegmentModel], inputs: list[str], outputs: list[str]) -> None:
        self.segments = segments
        self.input_names = inputs
        self.output_names = outputs
        self.default_runner: SegmentRunner = OrtRunner()
        self.last_seconds: list[float] = []
        produced = set(inputs)
        for s in segments:
            missing = [n for n in s.input_names if n not in produced]
            if missing:
                raise BackendError(f"segment {s.index} reads {missing[0]!r}, which no earlier segment produces")
            produced.update(s.output_names)
        missing = [n for n in outputs if n not in produced]
        if missing:
            raise BackendError(f"graph output {missing[0]!r} is produced by no segment")

    @classmethod
    def from_segments(cls, segments: list[SegmentModel], inputs: list[str], outputs: list[str]) -> SegmentedProgram:
        program = cls.__new__(cls)
        program._setup(segments, inputs, outputs)
        return program

    @classmethod
    def of_model(cls, model: ir.Model | onnx.ModelProto, partition: PartitionResult | None) -> SegmentedProgram:
        """The partition's segments, or, with no partition, the whole model as one BPU segment."""
        if partition is not None:
            return cls(model, partition)
        from edgec import ir as eir

        proto = model if isinstance(model, onnx.ModelProto) else eir.model_to_proto(model)
        inits = {t.name for t in proto.graph.initializer}
        inputs = [i.name for i in proto.graph.input if i.name not in inits]
        outputs = [o.name for o in proto.graph.output]
        segment = SegmentModel(0, "bpu", proto, inputs, outputs, [n.name for n in proto.graph.node])
        return cls.from_segments([segment], inputs, outputs)

    # ------------------------------------------------------------------ running

    def run(self, inputs: Mapping[str, np.ndarray], runner: Runners | None = None) -> dict[str, np.ndarray]:
        """Run every segment in order; return the graph outputs by name.

        ``runner`` is one runner for all segments or a mapping from unit ("bpu", "cpu")
        to runner; units it does not name use onnxruntime.
        """
        missing = [n for n in self.input_names if n not in inputs]
        if missing:
            raise BackendError(f"missing model input {missing[0]!r}; inputs: {', '.join(self.input_names)}")
        env: dict[str, np.ndarray] = {n: np.asarray(inputs[n]) for n in self.input_names}
        self.last_seconds = []
        for s in self.segments:
            run = self._runner_for(s, runner)
            start = time.perf_counter()
            outputs = run(s, {n: env[n] for n in s.input_names})
            self.last_seconds.append(time.perf_counter() - start)
            absent = [n for n in s.output_names if n not in outputs]
            if absent:
                raise BackendError(f"segment {s.index} ({s.unit}) runner returned no {absent[0]!r}")
            env.update((n, outputs[n]) for n in s.output_names)
        return {n: env[n] for n in self.output_names}

    def _runner_for(self, segment: SegmentModel, runner: Runners | None) -> SegmentRunner:
        if runner is None:
            return self.default_runner
        if isinstance(runner, Mapping):
            return runner.get(segment.unit, self.default_runner)
        return runner

    # ------------------------------------------------------------------ files

    def save(self, directory: str | os.PathLike, weights: SharedWeights | None = None) -> list[dict[str, Any]]:
        """Write each segment into ``directory``, its large tensors in ``weights`` (an
        :class:`edgec.ir.SharedWeights` of that directory; None: one made and closed here);
        return the program.json entries."""
        from edgec import ir as eir

        own = weights is None
        store = eir.SharedWeights(directory) if own else weights
        entries = []
        for s in self.segments:
            store.save(s.proto, s.file)
            entries.append(
                {
                    "index": s.index,
                    "unit": s.unit,
                    "file": s.file,
                    "nodes": list(s.nodes),
                    "inputs": list(s.input_names),
                    "outputs": list(s.output_names),
                }
            )
        if own:
            store.close()
        return entries

    @classmethod
    def load(
        cls,
        directory: str | os.PathLike,
        entries: Sequence[Mapping[str, Any]],
        inputs: Sequence[str] | None = None,
        outputs: Sequence[str] | None = None,
    ) -> SegmentedProgram:
        """Open segments saved by :meth:`save` (``entries`` as in program.json).

        ``inputs``/``outputs`` are the model's; when not given they are read from
        ``directory/model.onnx``.
        """
        from edgec import ir as eir

        directory = Path(directory)
        segments = []
        for entry in sorted(entries, key=lambda e: int(e["index"])):
            try:
                index, unit, file = int(entry["index"]), str(entry["unit"]), str(entry["file"])
            except (KeyError, TypeError, ValueError) as error:
                raise BackendError(f"{directory}: malformed segment entry {dict(entry)!r}") from error
            path = (directory / file).resolve()
            if directory.resolve() not in path.parents:
                raise BackendError(f"{directory}: segment file {file!r} lies outside the artifact")
            model = eir.load_model(path)
            proto = eir.model_to_proto(model)
            segments.append(
                SegmentModel(
                    index,
                    unit,
                    proto,
                    [i.name for i in proto.graph.input if i.name not in {t.name for t in proto.graph.initializer}],
                    [o.name for o in proto.graph.output],
                    list(entry.get("nodes", ())),
                )
            )
        if inputs is None or outputs is None:
            main = onnx.load(str(directory / "model.onnx"), load_external_data=False)
            initializers = {t.name for t in main.graph.initializer}
            inputs = [i.name for i in main.graph.input if i.name not in initializers] if inputs is None else inputs
            outputs = [o.name for o in main.graph.output] if outputs is None else outputs
        return cls.from_segments(segments, list(inputs), list(outputs))

    @classmethod
    def from_artifact(cls, artifact: Any) -> SegmentedProgram:
        """The segments of an :class:`~edgec.artifact.Artifact` whose program.json lists them."""
        program = artifact.program
        if "segments" not in program:
            raise BackendError(f"{artifact.path}: program.json lists no segments")
        return cls.load(artifact.path, program["segments"], program.get("inputs"), program.get("outputs"))


# --------------------------------------------------------------------------- extraction


def _typed_values(model: ir.Model, proto: onnx.ModelProto) -> dict[str, onnx.ValueInfoProto]:
    """ValueInfo of every value with a known type (shape inference fills in the rest)."""
    infos: dict[str, onnx.ValueInfoProto] = {}
    for v in model.graph.inputs:
        infos[v.name] = ir.serde.serialize_value(v)
    untyped = False
    for n in ir.traversal.RecursiveGraphIterator(model.graph):
        for v in n.outputs:
            if v.type is not None:
                infos[v.name] = ir.serde.serialize_value(v)
            elif v.name:
                untyped = True
    if untyped:
        try:
            inferred = onnx.shape_inference.infer_shapes(proto, strict_mode=False)
        except Exception:  # inference is best effort here
            inferred = proto
        for info in list(inferred.graph.value_info) + list(inferred.graph.output):
            if info.type.HasField("tensor_type") and info.type.tensor_type.elem_type:
                infos.setdefault(info.name, info)
    return infos


def _extract(
    proto: onnx.ModelProto,
    index: int,
    unit: str,
    node_names: Sequence[str],
    inputs: Sequence[str],
    outputs: Sequence[str],
    values: Mapping[str, onnx.ValueInfoProto],
    reads: Mapping[str, set[str]],
) -> SegmentModel:
    """The segment's nodes as a model; ``reads`` gives the names each node reads
    (``edgec.ir.values_read``: inputs and subgraph captures)."""
    graph = proto.graph
    by_name = {n.name: n for n in graph.node}
    position = {n.name: i for i, n in enumerate(graph.node)}
    producer = {o: n for n in graph.node for o in n.output if o}
    initializers = {t.name: t for t in graph.initializer}
    wanted = set(node_names)
    missing = [n for n in node_names if n not in by_name]
    if missing:
        raise BackendError(f"segment {index}: the model has no node {missing[0]!r} (partition and model differ)")
    # Values read but neither crossing in nor made here are constants made by nodes of
    # other segments (Constant, Identity of an initializer, ...): copy those nodes in.
    available = set(inputs) | set(initializers)
    stack = list(wanted)
    while stack:
        node = by_name[stack.pop()]
        available.update(node.output)
        for name in reads[node.name]:
            if name in available or name in inputs or name in initializers:
                continue
            p = producer.get(name)
            if p is None:
                continue  # a subgraph's own value (inner scopes resolve their names)
            if p.name not in wanted:
                wanted.add(p.name)
                stack.append(p.name)
    nodes = sorted((by_name[n] for n in wanted), key=lambda n: position[n.name])
    read = set().union(*(reads[n.name] for n in nodes)) if nodes else set()
    produced_here = {o for n in nodes for o in n.output}

    def info(name: str) -> onnx.ValueInfoProto:
        if name in values:
            return values[name]
        raise BackendError(f"segment {index}: the type of {name!r} is unknown (run shape inference first)")

    segment_graph = onnx.helper.make_graph(
        nodes,
        f"segment_{index:03d}_{unit}",
        [info(n) for n in inputs],
        [info(n) for n in outputs],
        initializer=[initializers[n] for n in sorted(read & set(initializers)) if n not in produced_here],
    )
    model = onnx.helper.make_model(
        segment_graph,
        opset_imports=list(proto.opset_import),
        ir_version=proto.ir_version,
        producer_name="edgec",
    )
    model.functions.extend(proto.functions)
    return SegmentModel(index, unit, model, list(inputs), list(outputs), list(node_names))
