"""edgec's int16 quantization against onnxruntime's ``quantize_static`` on the ACT reference.

Both get the same deterministic random calibration samples (N(0, 1) images and joint
states, seeds 0..N-1 of one generator) and make a QDQ model with symmetric int16
activations and weights. Measured, side by side, for each sample count:

* ``seconds``: wall time of calibration + quantization (onnxruntime: ``quantize_static``
  with MinMax, QDQ, QInt16/QInt16, symmetric; edgec: :func:`quantize_model` with
  ``method=max``, first without the per-node accuracy table, then with it);
* ``compile_seconds`` (``--compile``): the whole ``edgec compile --target x5`` on the same
  samples (in-process: the imports are warm for both), and its ratio to onnxruntime;
* with ``--repeats N`` each timing is the median of N alternating runs;
* ``sqnr_db``: output SQNR of each QDQ model against the float model, on held-out
  samples (``--held-out`` more from another seed) run in onnxruntime; for edgec also the
  integer simulator's outputs (:mod:`edgec.backends.x5.intsim`).

Prints one JSON object. ``--small`` uses a 96x128, 2-encoder-layer ACT (fast).

    python benchmarks/quantization_vs_ort.py --samples 8 32
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx


def act_model(directory: Path, small: bool) -> Path:
    from edgec.zoo.export import export_onnx

    path = directory / ("act_small.onnx" if small else "act.onnx")
    if not path.exists():
        overrides = {"image_height": 96, "image_width": 128, "enc_layers": 2} if small else {}
        export_onnx("act", path, **overrides)
    return path


def samples_for(path: Path, count: int, seed: int) -> list[dict[str, np.ndarray]]:
    from edgec import ir as eir
    from edgec.quant import gaussian_samples, input_specs

    specs = input_specs(eir.load_model(path))
    return list(gaussian_samples(specs, count, seed))


def sqnr(reference: list[dict[str, np.ndarray]], candidate: list[dict[str, np.ndarray]]) -> float:
    signal = sum(float(np.sum(np.square(r[k].astype(np.float64)))) for r in reference for k in r)
    noise = sum(
        float(np.sum(np.square(r[k].astype(np.float64) - c[k]))) for r, c in zip(reference, candidate) for k in r
    )
    return 10 * math.log10(signal / noise) if noise > 0 else math.inf


def run_all(session, samples):
    names = [o.name for o in session.get_outputs()]
    return [dict(zip(names, session.run(names, s), strict=True)) for s in samples]


def ort_quantize(path: Path, samples, out: Path) -> float:
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.items = iter(samples)

        def get_next(self):
            return next(self.items, None)

    start = time.perf_counter()
    quantize_static(
        str(path),
        str(out),
        Reader(),
        quant_format=QuantFormat.QDQ,
        activation_type=QuantType.QInt16,
        weight_type=QuantType.QInt16,
        calibrate_method=CalibrationMethod.MinMax,
        extra_options={"ActivationSymmetric": True, "WeightSymmetric": True},
    )
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, nargs="+", default=[8, 32])
    parser.add_argument("--small", action="store_true")
    parser.add_argument("--model", type=Path, help="an ACT ONNX file (default: exported from the zoo)")
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "edgec-bench")
    parser.add_argument("--no-sim", action="store_true", help="skip the integer simulator")
    parser.add_argument("--held-out", type=int, default=4, help="held-out samples for the SQNR")
    parser.add_argument("--compile", action="store_true", help="also time the whole compile for x5")
    parser.add_argument("--repeats", type=int, default=1, help="median of this many alternating runs")
    args = parser.parse_args(argv)

    from edgec import ir as eir
    from edgec.quant import QuantizeOptions, quantize_model

    args.cache.mkdir(parents=True, exist_ok=True)
    path = args.model or act_model(args.cache, args.small)
    held_out = samples_for(path, args.held_out, seed=12345)
    float_session = eir.ort_session(path)
    reference = run_all(float_session, held_out)
    report: dict = {"model": str(path), "small": args.small, "held_out_samples": len(held_out), "runs": []}
    for count in args.samples:
        calib = samples_for(path, count, seed=0)
        entry: dict = {"samples": count}
        times: dict[str, list[float]] = {"ort": [], "edgec": [], "table": [], "compile": []}
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory() as tmp:
                ort_out = Path(tmp) / "ort_qdq.onnx"
                times["ort"].append(ort_quantize(path, calib, ort_out))
                if "ort_sqnr_db" not in entry:
                    ort_session = eir.session(onnx.load(str(ort_out)), optimize="basic")
                    entry["ort_sqnr_db"] = sqnr(reference, run_all(ort_session, held_out))
                    del ort_session
            model = eir.load_model(path)
            start = time.perf_counter()
            result = quantize_model(model, calib, QuantizeOptions(progress=False, accuracy_samples=0))
            times["edgec"].append(time.perf_counter() - start)
            entry["edgec_stage_seconds"] = {k: round(v, 3) for k, v in result.seconds.items()}
            start = time.perf_counter()
            with_table = quantize_model(eir.load_model(path), calib, QuantizeOptions(progress=False))
            times["table"].append(time.perf_counter() - start)
            entry["edgec_stage_seconds_with_per_node_table"] = {k: round(v, 3) for k, v in with_table.seconds.items()}
            if args.compile:
                from edgec.compiler import compile_model

                with tempfile.TemporaryDirectory() as tmp:
                    start = time.perf_counter()
                    compile_model(path, "x5", Path(tmp) / "out", calibration=calib)
                    times["compile"].append(time.perf_counter() - start)
                    report_passes = json.loads((Path(tmp) / "out" / "report.json").read_text())["passes"]
                    entry["compile_pass_seconds"] = {p["name"]: round(p["seconds"], 3) for p in report_passes}
        entry["ort_seconds"] = float(np.median(times["ort"]))
        entry["edgec_seconds"] = float(np.median(times["edgec"]))
        entry["edgec_seconds_with_per_node_table"] = float(np.median(times["table"]))
        entry["runs"] = {k: [round(t, 3) for t in v] for k, v in times.items() if v}
        if args.compile:
            entry["compile_seconds"] = float(np.median(times["compile"]))
            entry["compile_ratio"] = entry["compile_seconds"] / entry["ort_seconds"]
            entry["accept_compile"] = entry["compile_ratio"] <= 1.0
        entry["edgec_min_cosine"] = with_table.min_cosine
        qdq_session = eir.oracle_session(result.qdq)
        entry["edgec_sqnr_db"] = sqnr(reference, run_all(qdq_session, held_out))
        del qdq_session
        if not args.no_sim:
            from edgec.backends.x5.intsim import IntegerSimulator

            sim = IntegerSimulator(model, result.params)
            sim_out = [sim.run(s) for s in held_out[:2]]
            entry["edgec_sim_sqnr_db"] = sqnr(reference[:2], sim_out)
            entry["edgec_qdq_sqnr_db_same_2"] = sqnr(
                reference[:2], run_all(eir.oracle_session(result.qdq), held_out[:2])
            )
        entry["sqnr_margin_db"] = entry["edgec_sqnr_db"] - entry["ort_sqnr_db"]
        entry["time_ratio"] = entry["edgec_seconds"] / entry["ort_seconds"]
        entry["time_ratio_with_per_node_table"] = entry["edgec_seconds_with_per_node_table"] / entry["ort_seconds"]
        entry["accept_sqnr"] = entry["sqnr_margin_db"] >= -1.0
        entry["accept_time"] = entry["time_ratio"] <= 0.5
        report["runs"].append(entry)
        print(json.dumps(entry), file=sys.stderr, flush=True)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "2")
    sys.exit(main())
