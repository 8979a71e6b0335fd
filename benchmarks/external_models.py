"""edgec on models written by others: placement, predicted latency and int16 accuracy on the x5.

For each model of :mod:`corpus` (LeRobot ACT and Diffusion Policy, timm ViT/DeiT/ResNet/
ResNeXt/ConvNeXt/MobileViT/EfficientViT, ``torch.nn`` MultiheadAttention / Transformer /
Conv1d policies; random init), exported to ONNX as a user would, this compiles for
``--target x5`` with 8 random calibration samples given as data and prints one JSON line
per model and exporter (each model's own exporters by default: dynamo, TorchScript where
dynamo fails; LeRobot ACT in both; ``--exporter both`` for every model):

* ``exporter``, ``exported`` (what the file holds), ``nodes`` (of the exported ONNX),
  ``bpu_subgraphs``, ``cpu_ops`` (by op type, from the artifact's ``layers.csv``) and
  ``cpu_reasons`` (per op type, the X5 constraint each CPU node breaks, as ``edgec check``
  prints it), ``transfers``, ``non4d_before`` / ``non4d_after`` (ISU's statistics);
* ``latency_ms`` and its split ``bpu_ms`` / ``cpu_ms`` / ``transfer_ms`` (report.json);
* ``isu_max_abs_diff``: the float model after ISU (program.json's ``optimized_float``) against the
  exported model in onnxruntime, on 3 held-out inputs (another seed);
* ``sqnr_db``: the artifact's executable (integer-simulated BPU segments) against float
  onnxruntime on the same 3 held-out inputs, ``oracle_sqnr_db`` the artifact's QDQ model
  (``quantized.onnx``) in onnxruntime on them, run as written (graph optimizations off: their fused
  QDQ kernels requantize float weights), and the report's held-out ``report_sqnr_db`` (measured
  on the calibration samples the compile held out, ``report_sqnr_samples`` of them);
* ``ort_sqnr_db``: onnxruntime's ``quantize_static`` (QDQ, QInt16 activations and weights,
  symmetric, MinMax, the same 8 calibration samples) run on the same held-out inputs with
  graph optimizations off (the QDQ arithmetic as written), or ``ort_error``;
* ``sqnr_db_no_isu`` and ``no_isu`` (placement, latency, compile seconds): the same compile
  with ``--disable isu``;
* ``compile_seconds``, ``export_seconds``, ``ort_seconds``; ``checks``: the acceptance checks
  of :mod:`corpus_checks` (1 subgraph / 0 transfers, ViT latency, SQNR against onnxruntime,
  against the no-ISU build and against the report's own held-out figure).

Images are uniform in [0, 1], other float inputs N(0, 1), integer inputs (a diffusion
timestep) uniform below their bound. Each model compiles in its own process under
``--timeout`` seconds (default 1800), one at a time, smallest first, or, as an
:mod:`edgec.sweep` with one model per job, ``--workers N`` at a time (``--executor ray
--address auto``: on a Ray cluster). JSON lines go to stdout as the rows finish (and to
``--results FILE``, from which a second run resumes), the table of
:func:`corpus_checks.table` to stderr at the end (``--table FILE`` prints the table of a
saved run). ``--disable isu`` compiles without ISU only (no comparison build).

    PYTHONPATH=. python benchmarks/external_models.py --cache /tmp/edgec-corpus > corpus.jsonl
    PYTHONPATH=. python benchmarks/external_models.py --models timm_vit_tiny --exporter torchscript
    PYTHONPATH=. python benchmarks/external_models.py --table corpus.jsonl
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

CALIBRATION_SAMPLES = 8
HELD_OUT_SAMPLES = 3

_NP_TYPES = {1: np.float32, 6: np.int32, 7: np.int64, 10: np.float16, 11: np.float64}


def input_specs(path: Path) -> list[tuple[str, tuple[int, ...], Any]]:
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    specs = []
    for value in model.graph.input:
        tensor = value.type.tensor_type
        shape = tuple(d.dim_value if d.HasField("dim_value") else 1 for d in tensor.shape.dim)
        specs.append((value.name, shape, _NP_TYPES[tensor.elem_type]))
    return specs


def samples(path: Path, model: Any, count: int, seed: int) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        sample = {}
        for name, shape, dtype in input_specs(path):
            if np.issubdtype(dtype, np.integer):
                sample[name] = rng.integers(0, model.int_inputs.get(name, 100), size=shape).astype(dtype)
            elif name in model.image_inputs:
                sample[name] = rng.random(shape, dtype=np.float32).astype(dtype)
            else:
                sample[name] = rng.standard_normal(shape).astype(dtype)
        out.append(sample)
    return out


def run_float(path: Path, inputs: list[dict[str, np.ndarray]], optimize: bool = True) -> list[dict[str, np.ndarray]]:
    """``path`` in onnxruntime on each input; ``optimize=False`` runs the graph as written."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    if not optimize:
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    return [dict(zip(names, session.run(names, s), strict=True)) for s in inputs]


def sqnr_db(reference: list[dict[str, np.ndarray]], candidate: list[dict[str, np.ndarray]]) -> float:
    signal = sum(float(np.sum(np.square(r[k].astype(np.float64)))) for r in reference for k in r)
    noise = sum(
        float(np.sum(np.square(r[k].astype(np.float64) - np.asarray(c[k], np.float64))))
        for r, c in zip(reference, candidate, strict=True)
        for k in r
    )
    return 10 * math.log10(signal / noise) if noise > 0 else math.inf


def max_abs_diff(reference: list[dict[str, np.ndarray]], candidate: list[dict[str, np.ndarray]]) -> float:
    return max(
        float(np.max(np.abs(r[k].astype(np.float64) - np.asarray(c[k], np.float64))))
        for r, c in zip(reference, candidate, strict=True)
        for k in r
    )


def cpu_ops(artifact_dir: Path) -> dict[str, int]:
    with open(artifact_dir / "layers.csv", newline="") as f:
        return dict(Counter(row["op_type"] for row in csv.DictReader(f) if row["unit"] == "cpu"))


def cpu_reasons(artifact_dir: Path) -> dict[str, list[str]]:
    """Per CPU op type, the distinct reasons the X5's operator support gives for its nodes (what
    ``edgec check`` prints), on the artifact's annotated model; "placed by the partition" for a
    node that breaks no constraint (a cost or neighbour decision)."""
    from edgec import ir as eir
    from edgec.backends.x5 import X5Backend

    model = eir.infer_shapes(eir.load_model(artifact_dir / "model.onnx"))
    support = X5Backend().accelerator.support
    reasons: dict[str, set[str]] = {}
    with support.scope():
        for node in model.graph:
            if node.metadata_props.get("edgec.unit") == "cpu":
                reason = support.reason(node) or "placed by the partition (no X5 constraint broken)"
                reasons.setdefault(node.op_type, set()).add(reason)
    return {op: sorted(found) for op, found in sorted(reasons.items())}


def ort_quantized(path: Path, calibration: list[dict[str, np.ndarray]], out: Path) -> float:
    """onnxruntime's ``quantize_static`` of ``path`` into ``out``: QDQ, QInt16 activations and
    weights, symmetric, MinMax on ``calibration``; returns its seconds."""
    from quantization_vs_ort import ort_quantize

    return ort_quantize(path, calibration, out)


def _rounded(row: dict[str, Any]) -> dict[str, Any]:
    return {k: round(v, 3) if isinstance(v, float) and k != "isu_max_abs_diff" else v for k, v in row.items()}


def compiled(
    path: Path,
    calibration: list[dict[str, np.ndarray]],
    held_out: list[dict[str, np.ndarray]],
    reference: list[dict[str, np.ndarray]],
    out: Path,
    disable: list[str],
) -> dict[str, Any]:
    """Compile ``path`` for the x5 into ``out`` and measure it: placement, latency, accuracy."""
    import edgec

    start = time.perf_counter()
    artifact = edgec.compile(str(path), "x5", out, disable=disable, calibration=calibration)
    row: dict[str, Any] = {"compile_seconds": round(time.perf_counter() - start, 2)}
    report = artifact.report
    bpu, cpu, transfers = report.get("bpu") or {}, report.get("cpu") or {}, report.get("transfers") or {}
    isu = report.get("isu") or {}
    row.update(
        bpu_subgraphs=bpu.get("subgraphs"),
        bpu_ops=bpu.get("ops"),
        cpu_ops=cpu_ops(artifact.path),
        transfers=transfers.get("count"),
        latency_ms=report.get("latency_ms"),
        bpu_ms=bpu.get("ms"),
        cpu_ms=cpu.get("ms"),
        transfer_ms=transfers.get("ms"),
        io_ms=transfers.get("io_ms"),
        non4d_before=isu.get("non4d_before"),
        non4d_after=isu.get("non4d_after"),
    )
    if row["cpu_ops"]:
        row["cpu_reasons"] = cpu_reasons(artifact.path)
    if artifact.has_file("optimized_float"):  # program.json names it (often model.onnx itself)
        row["isu_max_abs_diff"] = max_abs_diff(reference, run_float(artifact.file("optimized_float"), held_out))
    executable = artifact.load_executable()
    row["sqnr_db"] = round(sqnr_db(reference, [executable.run(s).outputs for s in held_out]), 2)
    qdq = artifact.path / "quantized.onnx"
    if qdq.exists():  # the QDQ oracle in onnxruntime, on the same held-out inputs
        row["oracle_sqnr_db"] = round(sqnr_db(reference, run_float(qdq, held_out, optimize=False)), 2)
    quant = report.get("quantization") or {}
    row["dtype"] = quant.get("dtype") or bpu.get("dtype")
    row["report_sqnr_db"] = quant.get("output_sqnr_db")
    row["report_sqnr_samples"] = quant.get("accuracy_samples")
    return _rounded(row)


_NO_ISU_KEYS = ("bpu_subgraphs", "cpu_ops", "transfers", "latency_ms", "sqnr_db", "compile_seconds")


def measure(
    name: str | Any,
    cache: Path,
    exporter: str,
    disable: list[str],
    out_root: Path,
    *,
    compare_no_isu: bool = True,
    compare_ort: bool = True,
) -> dict[str, Any]:
    """Export, compile (with and, unless ``isu`` is in ``disable``, without ISU) and measure one
    model (a corpus name or a :class:`corpus.CorpusModel`); ``compare_ort``: quantize it with
    onnxruntime too. The JSON row."""
    import corpus
    import onnx
    from corpus_checks import checks

    model = corpus.MODELS[name] if isinstance(name, str) else name
    name = model.name
    exported = corpus.export(model, cache, exporter)
    row: dict[str, Any] = {
        "model": name,
        "source": model.source,
        "exporter": exported.exporter,
        "exported": model.exported_module(exported.exporter),
    }
    if exported.dynamo_error:
        row["dynamo_error"] = exported.dynamo_error
    row["nodes"] = len(onnx.load(str(exported.path), load_external_data=False).graph.node)
    calibration = samples(exported.path, model, CALIBRATION_SAMPLES, seed=0)
    held_out = samples(exported.path, model, HELD_OUT_SAMPLES, seed=1)
    reference = run_float(exported.path, held_out)
    stem = out_root / f"{name}.{exported.exporter}"
    suffix = "-no-" + "-".join(disable) if disable else ""
    row.update(compiled(exported.path, calibration, held_out, reference, Path(f"{stem}{suffix}"), disable))
    if compare_no_isu and "isu" not in disable:
        other = compiled(exported.path, calibration, held_out, reference, Path(f"{stem}-no-isu"), [*disable, "isu"])
        row["sqnr_db_no_isu"] = other["sqnr_db"]
        row["no_isu"] = {k: other.get(k) for k in _NO_ISU_KEYS}
    if compare_ort:
        out = Path(f"{stem}.ort_qdq.onnx")
        try:
            row["ort_seconds"] = round(ort_quantized(exported.path, calibration, out), 2)
            row["ort_sqnr_db"] = round(sqnr_db(reference, run_float(out, held_out, optimize=False)), 2)
        except Exception as exc:  # onnxruntime's quantizer refuses some graphs: record why
            first = (str(exc).strip().splitlines() or [""])[0]
            row["ort_error"] = f"{type(exc).__name__}: {first[:300]}"
        finally:
            out.unlink(missing_ok=True)
    row["export_seconds"] = round(exported.export_seconds, 1)
    row["checks"] = checks(row)
    return row


def _rows_to_run(models: list[str], exporter: str) -> list[tuple[str, str]]:
    """(model, exporter) pairs: each model's own exporters, or ``exporter`` for all ("both": two rows)."""
    import corpus

    if exporter == "default":
        return [(m, kind) for m in models for kind in corpus.MODELS[m].exporters]
    kinds = ["dynamo", "torchscript"] if exporter == "both" else [exporter]
    return [(m, kind) for m in models for kind in kinds]


def row_job(
    model: str, exporter: str, cache: str, out: str, disable: list[str], no_compare: bool, timeout: float, seed: int = 0
) -> dict[str, Any]:
    """One row as an :mod:`edgec.sweep` job: :func:`measure` in its own process (``--one``) under
    ``timeout`` seconds; the row, or a row with the ``error`` that stopped it."""
    command = [sys.executable, str(Path(__file__).resolve()), "--one", "--models", model, "--cache", cache]
    command += ["--out", out, "--exporter", exporter] + [f"--disable={d}" for d in disable]
    command += ["--no-compare"] if no_compare else []
    start = time.perf_counter()
    try:
        done = subprocess.run(command, check=False, capture_output=True, text=True, timeout=timeout)
        lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
        if done.returncode == 0 and lines:
            return json.loads(lines[-1])
        tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
        row = {"model": model, "exporter": exporter, "error": tail[:500]}
    except subprocess.TimeoutExpired:
        row = {"model": model, "exporter": exporter, "error": f"timed out after {timeout:.0f} s"}
    row["seconds"] = round(time.perf_counter() - start, 1)
    return row


def main(argv: list[str] | None = None) -> int:
    import corpus
    from corpus_checks import read_rows, table

    from edgec.sweep import Job, add_executor_arguments, executor_from_args, run_sweep

    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--models", nargs="*", default=list(corpus.MODELS), help="corpus names (default: all)")
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "edgec-corpus")
    parser.add_argument("--out", type=Path, help="where the artifacts go (default: CACHE/artifacts)")
    parser.add_argument(
        "--exporter",
        choices=["default", "auto", "dynamo", "torchscript", "both"],
        default="default",
        help="default: each model's own (auto: dynamo, else TorchScript; LeRobot ACT: both)",
    )
    parser.add_argument("--disable", action="append", default=[], help="a pass to disable (e.g. isu)")
    parser.add_argument("--no-compare", action="store_true", help="skip the no-ISU build and onnxruntime's quantizer")
    parser.add_argument("--timeout", type=float, default=1800, help="seconds per row (export + compiles)")
    parser.add_argument("--table", type=Path, nargs="+", metavar="JSONL", help="print the table of saved runs")
    parser.add_argument(
        "--results", type=Path, help="also record the rows in this JSON-lines file; a second run resumes from it"
    )
    parser.add_argument("--one", action="store_true", help=argparse.SUPPRESS)  # the child process
    add_executor_arguments(parser)
    args = parser.parse_args(argv)
    if args.table:
        print(table(row for path in args.table for row in read_rows(path)))
        return 0
    out_root = args.out or args.cache / "artifacts"
    if args.one:
        compare = not args.no_compare
        row = measure(
            args.models[0],
            args.cache,
            args.exporter,
            args.disable,
            out_root,
            compare_no_isu=compare,
            compare_ort=compare,
        )
        print(json.dumps(row), flush=True)
        return 0
    unknown = [m for m in args.models if m not in corpus.MODELS]
    if unknown:
        parser.error(f"unknown models {unknown}; known: {list(corpus.MODELS)}")
    common = {
        "cache": str(args.cache.resolve()),
        "out": str(out_root.resolve()),
        "disable": args.disable,
        "no_compare": args.no_compare,
        "timeout": args.timeout,
    }
    jobs = [
        Job(row_job, {"model": name, "exporter": kind, **common})
        for name, kind in _rows_to_run(args.models, args.exporter)
    ]

    def emit(record: dict[str, Any]) -> None:  # stdout: the rows, as before
        print(json.dumps({k: v for k, v in record.items() if k != "job_id"}), flush=True)

    with executor_from_args(args) as executor:
        sweep = run_sweep(
            jobs,
            args.results,
            executor,
            on_record=emit,
            describe=lambda r: f"{r['model']} ({r['exporter']})" + (f": {r['error']}" if "error" in r else ""),
            log=sys.stderr,
            label="corpus",
        )
    rows = [{k: v for k, v in r.items() if k != "job_id"} for r in sweep.records]
    print(table(rows), file=sys.stderr)
    return 1 if sweep.failures or any("error" in row for row in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
