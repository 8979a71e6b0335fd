"""The RDK X5 backend: a cycle-costed simulator of the board's BPU + Cortex-A55 CPU.

``compile`` takes the partitioned model (pipeline ``simplify, isu, partition``), costs
it with :mod:`edgec.backends.x5.cost` and writes the artifact:

- ``model.onnx``: the float model after ISU and partitioning (graph inputs and outputs as
  in the original model), each node annotated ``edgec.unit`` / ``edgec.segment``; program.json
  names it for both roles, ``model`` and ``optimized_float`` (one file per distinct graph);
- ``segment_NNN_<unit>.onnx``: one model per segment, what ``load`` runs;
- ``weights.data``: the tensors of 1 KiB and more of every ONNX file of the artifact, each
  distinct tensor once (ONNX external data; program.json's ``weights`` gives its size);
- ``program.json``: segments, dtype, predicted latency;
- ``layers.csv``: per op name, op type, unit, MACs, cycles, share, utilisation, bytes;
- ``trace.json``: the timeline (Chrome trace format, opens in Perfetto);
- ``report.json`` / ``report.md`` (written by the compiler from the returned report).

With the ``quantize`` pass in the pipeline (the default) the artifact also has
``quantized.onnx`` (the QDQ model onnxruntime runs: a portable float32 approximation) and
``quantization.json`` (the scales), and BPU segments run in emulated integer arithmetic
(:mod:`edgec.backends.x5.intsim`; :mod:`edgec.backends.x5.intref` is its exact reference,
``reference_executable(artifact)``). Without it they run in float, costed in ``x5.dtype``.

The target's options (:class:`X5Options`: ``--set x5.dtype=int8`` or ``--dtype int8``,
``--set x5.hardware=FILE``) are decided once, when the backend is built: the partition's
cost model and size limits, the quantize pass's dtype and the report all read them.
"""

from __future__ import annotations

import csv
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import onnx_ir as ir

from edgec import ir as eir
from edgec.analysis import count_non4d, model_macs, param_count
from edgec.artifact import Artifact, write_program
from edgec.backends.base import RunResult, check_inputs, value_shapes
from edgec.backends.x5.cost import CostModel
from edgec.backends.x5.estimate import Estimate
from edgec.backends.x5.hardware import load_hardware
from edgec.backends.x5.ops import X5OperatorSupport
from edgec.backends.x5.report_md import blocks_table, cpu_nodes_table, decisions_text, time_table, top_layers_table
from edgec.backends.x5.segments import OrtRunner
from edgec.backends.x5.threads import THREADS_ENV, requested_threads, set_blas_threads
from edgec.backends.x5.trace import write_trace
from edgec.backends.x5.uncertainty import coverage_text, latency_band
from edgec.errors import BackendError, OptionError
from edgec.pipeline import Diagnostic, PassContext, PipelineResult
from edgec.placement import PartitionResult, annotate, partition_model
from edgec.report import CompileReport
from edgec.target import Accelerator

MODEL_FILE = "model.onnx"


@dataclass(frozen=True)
class X5Options:
    """Options of the x5 target: the BPU's quantization dtype and the hardware constants file."""

    dtype: Literal["int8", "int16"] = "int16"
    hardware: str | None = None  # a hardware.json; None: the bundled edgec/backends/x5/hardware.json


def _quant_method(dtype: str) -> str:
    return f"none (no quantize pass: float path, {dtype} costed)"


class X5Executable:
    """An X5 artifact loaded for running: segments executed in order (BPU segments in
    integer arithmetic when the artifact is quantized), with the predicted board latency."""

    def __init__(self, artifact: Artifact) -> None:
        from edgec.backends.x5.segments import SegmentedProgram

        self.artifact = artifact
        self.program = SegmentedProgram.from_artifact(artifact)
        requested = requested_threads()
        self.threads = set_blas_threads(requested)  # what the integer kernels use (None: unknown BLAS)
        self.program.default_runner = OrtRunner(threads=requested)
        self.runner = None
        if artifact.has_file("quantization"):
            from edgec.artifact_schema import QUANTIZATION
            from edgec.backends.x5.intsim import IntegerRunner
            from edgec.quant import QuantParams

            data = artifact.read_json("quantization", "quantization.json", QUANTIZATION)
            self.runner = {"bpu": IntegerRunner(QuantParams.from_json(data["params"]))}
        self._prepare()
        declared = self._segment_input_shapes()
        self._shapes = {k: list(v) for k, v in artifact.program.get("inputs", declared).items()}
        differ = {k: v for k, v in self._shapes.items() if k in declared and declared[k] != v}
        if differ:
            raise BackendError(
                f"{artifact.path}: program.json inputs {differ} differ from the "
                f"segments' inputs { {k: declared[k] for k in differ} }"
            )
        self.input_names = list(self._shapes)
        self.output_names = list(self.program.output_names)
        latency_ms = artifact.program.get("predicted_latency_ms")
        self.predicted_latency_s = float(latency_ms) / 1e3 if latency_ms is not None else None

    def _prepare(self) -> None:
        """Weights and sessions made at load, so the first run costs what later runs cost."""
        try:
            if self.runner is not None:
                self.runner["bpu"].prepare([s for s in self.program.segments if s.unit == "bpu"])
        except KeyError as error:
            raise BackendError(
                f"{self.artifact.path}: quantization.json does not match the segments (no value {error})"
            ) from None
        for segment in self.program.segments:
            if self.runner is None or segment.unit != "bpu":
                self.program.default_runner.session(segment)

    @property
    def execution(self) -> str:
        """How the host runs the artifact, with the thread count (for ``edgec run``)."""
        how = str(self.artifact.program.get("execution") or "segments in onnxruntime")
        threads = f"{self.threads} thread(s)" if self.threads is not None else "the BLAS default threads"
        return f"{how}; {threads} (set {THREADS_ENV} or edgec run --threads)"

    def input_shapes(self) -> dict[str, tuple[int, ...]]:
        return {k: tuple(v) for k, v in self._shapes.items()}

    def _segment_input_shapes(self) -> dict[str, list[int]]:
        """Each model input's shape as the segments that read it declare it (-1: symbolic)."""
        infos = {i.name: i for segment in self.program.segments for i in segment.proto.graph.input}
        shapes = {}
        for name in self.program.input_names:
            if name in infos:  # an input no segment reads keeps program.json's shape
                dims = infos[name].type.tensor_type.shape.dim
                shapes[name] = [d.dim_value if d.HasField("dim_value") else -1 for d in dims]
        return shapes

    def input_dtypes(self) -> dict[str, np.dtype | str]:
        """Each model input's dtype, read from the segments that take it."""
        from edgec.run_inputs import onnx_dtype

        wanted = set(self.input_names)
        return {
            i.name: onnx_dtype(i.type.tensor_type.elem_type)
            for segment in self.program.segments
            for i in segment.proto.graph.input
            if i.name in wanted
        }

    def run(self, inputs: dict[str, np.ndarray]) -> RunResult:
        check_inputs(inputs, self._shapes)
        start = time.perf_counter()
        try:
            outputs = self.program.run(inputs, runner=self.runner)
        except KeyError as error:
            if self.runner is None:
                raise
            # quantization.json names tensors or nodes the segments do not have (edited or mixed up)
            raise BackendError(
                f"{self.artifact.path}: quantization.json does not match the segments (no value {error})"
            ) from None
        elapsed = time.perf_counter() - start
        return RunResult(
            outputs,
            elapsed,
            self.predicted_latency_s,
            {"segment_host_seconds": list(self.program.last_seconds), "threads": self.threads},
        )


class X5Backend:
    """D-Robotics RDK X5 (Bayes-e BPU + 8x Cortex-A55), simulated and costed in cycles."""

    name: ClassVar[str] = "x5"
    description: ClassVar[str] = (
        "D-Robotics RDK X5 simulator: BPU/CPU partition, int16 or int8 (x5.dtype) cycle cost model, "
        "placement table, per-layer CSV and timeline trace"
    )
    default_pipeline: ClassVar[tuple[str, ...]] = ("simplify", "isu", "partition", "quantize")
    check_pipeline: ClassVar[tuple[str, ...]] = ("simplify", "isu", "partition")
    Options: ClassVar[type] = X5Options

    def __init__(self, options: X5Options | None = None) -> None:
        self.options: X5Options = options or X5Options()
        try:
            self.hardware = load_hardware(self.options.hardware)
            self.hardware.bpu_bytes(self.dtype)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise OptionError(
                f"x5.hardware: cannot use {self.options.hardware!r} ({type(exc).__name__}: {exc})"
            ) from None

    @property
    def dtype(self) -> str:
        """The BPU's quantization dtype (``x5.dtype``), fixed for the backend's lifetime."""
        return self.options.dtype

    @cached_property
    def cost_model(self) -> CostModel:
        return CostModel(self.hardware, self.dtype)

    @cached_property
    def accelerator(self) -> Accelerator:
        """The BPU as the passes see it: its operators, its cost model, the dtype."""
        return Accelerator("BPU", X5OperatorSupport(self.dtype), self.cost_model, self.dtype)

    # ------------------------------------------------------------------ check
    def check(self, model: ir.Model, ctx: PassContext) -> Any:
        """The placement check (node, op, unit, subgraph, reason; the counts) of the partitioned model:
        rich renders it as a table, ``to_dict()`` gives it as JSON."""
        from edgec.backends.x5.check import placement_check

        return placement_check(model, self._partition(model, ctx))

    # ------------------------------------------------------------------ compile
    def _partition(self, model: ir.Model, ctx: PassContext) -> PartitionResult:
        partition = ctx.partition
        if partition is None:  # the partition pass was disabled: partition here, cost-unaware
            partition, warnings = partition_model(model, self.accelerator.support, cost_model=None)
            annotate(model, partition)
            ctx.partition = partition
            ctx.diagnostics.extend(Diagnostic("warning", w.message, "partition", w.node) for w in warnings)
        return partition

    def estimate(self, model: ir.Model, ctx: PassContext) -> Estimate:
        """Cost the partitioned model (shapes inferred first when some are missing)."""
        partition = self._partition(model, ctx)
        if any(v.shape is None for n in model.graph for v in n.outputs):
            eir.infer_shapes(model)
        return self.cost_model.estimate(model, partition=partition)

    def compile(self, model: ir.Model, ctx: PassContext, pipeline: PipelineResult, out_dir: Path) -> CompileReport:
        from edgec.backends.x5.segments import SegmentedProgram

        out_dir = Path(out_dir)
        partition = self._partition(model, ctx)
        quant = ctx.quantization
        if quant is not None and quant.params.dtype != self.dtype:
            raise BackendError(
                f"the model was quantized to {quant.params.dtype} but the target compiles "
                f"for x5.dtype={self.dtype}: set the dtype once, with --dtype or x5.dtype"
            )
        estimate = self.estimate(model, ctx)
        latency_ms = estimate.latency_s * 1e3

        # The float graph, annotated: quantization is kept apart (quantized.onnx, quantization.json).
        # Every ONNX file shares one data file, each distinct tensor stored once.
        proto = eir.model_to_proto(model)
        with eir.SharedWeights(out_dir) as weights:
            weights.save(proto, MODEL_FILE)
            segments = SegmentedProgram(model, partition, proto).save(out_dir, weights)
            del proto  # not needed past here: free it before the QDQ model is written
            quant_files = quant.save(out_dir, weights) if quant is not None else {}
        shared = {"weights": weights.summary().to_json()} if weights.written else {}
        inputs = value_shapes(v for v in model.graph.inputs if not v.is_initializer())
        outputs = value_shapes(model.graph.outputs)
        write_program(
            out_dir,
            self.name,
            inputs=inputs,
            outputs=outputs,
            segments=segments,
            dtype=self.dtype,
            execution=(
                "BPU segments in emulated integer arithmetic, CPU segments in float32"
                if quant
                else "float (no quantize pass: BPU segments run in float)"
            ),
            predicted_latency_ms=latency_ms,
            model=MODEL_FILE,
            optimized_float=MODEL_FILE,
            **quant_files,
            **shared,
        )
        write_layers_csv(out_dir / "layers.csv", estimate)
        write_trace(out_dir / "trace.json", estimate)
        return self._report(model, ctx, pipeline, partition, estimate, inputs, outputs)

    # ------------------------------------------------------------------ report
    def _report(
        self,
        model: ir.Model,
        ctx: PassContext,
        pipeline: PipelineResult,
        partition: PartitionResult,
        estimate: Estimate,
        inputs: dict,
        outputs: dict,
    ) -> CompileReport:
        latency_ms = estimate.latency_s * 1e3
        bpu_ops = [o for o in estimate.ops_on("bpu") if o.bound != "free"]
        cpu_ops = [o for o in estimate.ops_on("cpu") if o.bound != "free"]
        breakdown = estimate.breakdown_ms()
        band = latency_band(estimate).to_dict()
        if self.options.hardware:  # the calibration's errors are those of the bundled constants
            band["basis"] += f"; measured for the bundled hardware.json, not for {self.options.hardware}"
        report = CompileReport(
            target=self.name,
            model=ctx.model_name or model.graph.name or "model",
            latency_ms=latency_ms,
            latency_band=band,
            fps=1e3 / latency_ms if latency_ms > 0 else None,
            bpu={
                "nodes": list(partition.placement.values()).count("bpu"),
                "ops": len(bpu_ops),
                "subgraphs": partition.bpu_subgraphs,
                "macs": estimate.bpu_macs,
                "cycles": estimate.bpu_cycles,
                "ms": breakdown["bpu"],
                "dtype": self.dtype,
            },
            cpu={
                "nodes": len(partition.cpu_nodes),
                "ops": len(cpu_ops),
                "subgraphs": partition.cpu_subgraphs,
                "macs": sum(o.macs for o in cpu_ops),
                "ms": breakdown["cpu"],
            },
            transfers={
                "count": len(estimate.transfers),
                "bytes": 4 * sum(t.elements for t in estimate.transfers),  # the fp32 tensors crossing
                "converted_bytes": sum(t.nbytes for t in estimate.transfers),  # read + written by the CPU
                "ms": breakdown["transfers"],
                "io_conversions": len(estimate.io),
                "io_conversion_nodes": len(partition.input_conversions),  # the host's Cast of an integer input
                "io_bytes": sum(t.nbytes for t in estimate.io),
                "io_ms": breakdown["quantize"],
            },
            ddr_bytes=estimate.ddr_bytes,
            isu=self._isu(model, ctx),
            quantization=self._quantization(ctx),
            passes=pipeline.records,
            inputs=inputs,
            outputs=outputs,
            diagnostics=pipeline.diagnostics,
        )
        report.notes += [
            "latency is the simulator's estimate for the RDK X5 (hardware constants: "
            f"{self.options.hardware or 'edgec/backends/x5/hardware.json, fit in docs/x5-cost-model.md'}), "
            "not a measurement",
            f"compiled graph: {model_macs(model) / 1e6:,.1f} MMACs, {param_count(model):,} parameters "
            "(after constant folding and ISU; the exported model's count is the line below)",
            "nodes: every node placed on the unit (what `edgec check` lists); ops: the nodes that take "
            "time there (shape-only and constant nodes are free)",
        ]
        quant = ctx.quantization
        if quant is None:
            report.notes.append(f"no quantize pass ran: BPU ops are costed as {self.dtype} and executed in float")
        else:
            report.sections.append(("Quantization", quant.markdown()))
        if ctx.calibration == "random":
            report.notes.append("calibrated on random inputs (no --calib): accuracy unknown, so none is reported")
        report.sections += [
            ("Where the time goes", time_table(estimate)),
            ("How far the estimate can be trusted", coverage_text(estimate)),
            ("Time by block", blocks_table(estimate)),
            ("Top 10 layers", top_layers_table(estimate, 10, dict(self.hardware["bpu_mac_efficiency"]))),
            ("CPU nodes", cpu_nodes_table(estimate, partition)),
            ("Partition decisions", decisions_text(partition)),
        ]
        return report

    def _quantization(self, ctx: PassContext) -> dict[str, Any]:
        quant = ctx.quantization
        if quant is None:
            return {
                "dtype": self.dtype,
                "method": _quant_method(self.dtype),
                "samples": None,
                "min_cosine": None,
                "calibration": _calibration_label(ctx.calibration),
            }
        return {**quant.report(), "calibration": _calibration_label(ctx.calibration)}

    def _isu(self, model: ir.Model, ctx: PassContext) -> dict[str, Any]:
        stats = ctx.isu_stats
        if stats:
            result = {k: stats.get(k) for k in ("non4d_before", "non4d_after", "refused_by_target") if k in stats}
            result["enabled"] = True
            return result
        n = len(count_non4d(model))
        return {"non4d_before": n, "non4d_after": n, "enabled": False}

    # ------------------------------------------------------------------ load
    def load(self, artifact: Artifact) -> X5Executable:
        if "segments" not in artifact.program:
            raise BackendError(f"{artifact.path}: program.json lists no segments (not an x5 artifact?)")
        return X5Executable(artifact)


def _calibration_label(calibration: Any) -> Any:
    if calibration is None or isinstance(calibration, (str, int, float)):
        return calibration
    return type(calibration).__name__


# ---------------------------------------------------------------------- artifact tables
LAYER_COLUMNS = (
    "name",
    "op_type",
    "unit",
    "segment",
    "op_class",
    "macs",
    "cycles",
    "ms",
    "share",
    "utilisation",
    "bytes_moved",
    "bound",
    "fused_into",
)


def write_layers_csv(path: Path, estimate: Estimate) -> None:
    """One row per op: cycles are BPU cycles (1 GHz) for BPU ops, A55 cycles for CPU ops."""
    total = estimate.latency_s or 1.0
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(LAYER_COLUMNS)
        for o in estimate.ops:
            writer.writerow(
                [
                    o.name,
                    o.op_type,
                    o.unit,
                    "" if o.segment is None else o.segment,
                    o.op_class,
                    o.macs,
                    f"{o.cycles:.0f}",
                    f"{o.seconds * 1e3:.6f}",
                    f"{o.seconds / total:.6f}",
                    f"{o.utilisation:.4f}",
                    o.bytes_moved,
                    o.bound,
                    o.fused_into or "",
                ]
            )
