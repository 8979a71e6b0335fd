"""The X5 integer simulator against quantized.onnx (the QDQ oracle) and the float model.

For each model: int16 quantization on deterministic random calibration samples, then on
held-out inputs: (1) end to end, the share of output elements within one output step of
the oracle; (2) per node, each quantized node fed the oracle's own inputs, the share of
its outputs within one step (what the simulator's arithmetic is checked by); (3) the
simulator's run time against the float model in onnxruntime. Prints JSON.

    python benchmarks/intsim_vs_oracle.py --models act resnet18 mobilenetv2 efficientnet_b2 yolov8n

``--threads N`` runs both the float model (onnxruntime's intra-op threads) and the
simulator (the BLAS under numpy, set before numpy loads) on N threads; by default each
uses its library's default (all cores).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path


def _threads_from_argv() -> int | None:
    """--threads must reach the BLAS before numpy is imported."""
    for i, arg in enumerate(sys.argv):
        if arg == "--threads" and i + 1 < len(sys.argv):
            return int(sys.argv[i + 1])
        if arg.startswith("--threads="):
            return int(arg.split("=", 1)[1])
    return None


if _threads_from_argv() is not None:
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(_threads_from_argv())

import numpy as np  # noqa: E402


def per_node(proto, result, x):
    """Overall share of quantized node outputs within one step of the oracle, and the worst node's."""
    from edgec.backends.x5.intsim import per_node_match

    counts = per_node_match(proto, result, x).values()
    within, total = sum(c[0] for c in counts), sum(c[1] for c in counts)
    worst = min((w / t for w, t in counts if t), default=1.0)
    return within / max(total, 1), worst


def depth_profile(proto, result, x, points: int = 10):
    """End to end (the simulator on its own values, the oracle on its own): the share of
    elements within one step at each quantized tensor, in graph order, sampled at
    ``points`` depths. Shows how per-layer float32 rounding differences compound."""
    from edgec.backends.x5.intsim import per_node_match

    rates = [(name, w / t) for name, (w, t) in per_node_match(proto, result, x, feed_oracle=False).items() if t]
    picks = sorted({round(i * (len(rates) - 1) / max(points - 1, 1)) for i in range(points)})
    return [{"index": i, "tensor": rates[i][0], "within_one_step": rates[i][1]} for i in picks]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["act", "resnet18", "mobilenetv2", "efficientnet_b2", "yolov8n"])
    parser.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()) / "edgec-bench")
    parser.add_argument("--samples", type=int, default=4)
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument(
        "--depth-profile",
        action="store_true",
        help="also the end-to-end agreement at --depth-points depths along the graph",
    )
    parser.add_argument("--depth-points", type=int, default=10)
    parser.add_argument("--threads", type=int, default=None, help="threads for both (default: the libraries')")
    args = parser.parse_args(argv)
    import onnx

    from edgec import ir as eir
    from edgec.backends.x5.intsim import IntegerSimulator, compare_to_oracle
    from edgec.quant import QuantizeOptions, quantize_model
    from edgec.zoo.export import export_onnx

    args.dir.mkdir(parents=True, exist_ok=True)
    report = {}
    for name in args.models:
        path = args.dir / f"{name}.onnx"
        if not path.exists():
            export_onnx(name, path)
        model = eir.load_model(path)
        proto = onnx.load(str(path))
        result = quantize_model(
            model, "random", QuantizeOptions(progress=False, accuracy_samples=0, random_samples=args.samples)
        )
        x = eir.random_inputs(model, seed=1)
        oracle = eir.oracle_session(result.qdq)
        names = [o.name for o in oracle.get_outputs()]
        expected = dict(zip(names, oracle.run(names, x)))
        sim = IntegerSimulator(model, result.params)
        got = sim.run(x)
        end_to_end = compare_to_oracle(got, expected, result.params)
        node_rate, node_worst = per_node(proto, result, x)
        float_session = eir.ort_session(path, threads=args.threads)
        float_session.run(None, x)
        t = time.perf_counter()
        for _ in range(args.runs):
            float_session.run(None, x)
        float_s = (time.perf_counter() - t) / args.runs
        t = time.perf_counter()
        for _ in range(args.runs):
            sim.run(x)
        sim_s = (time.perf_counter() - t) / args.runs
        if args.depth_profile:
            report.setdefault("depth_profile", {})[name] = depth_profile(proto, result, x, args.depth_points)
        reference = eir.run_model(float_session, x)
        sqnr = {}
        for label, out in (("sim", got), ("oracle", expected)):
            noise = sum(float(np.sum((out[k].astype(np.float64) - reference[k]) ** 2)) for k in reference)
            signal = sum(float(np.sum(reference[k].astype(np.float64) ** 2)) for k in reference)
            sqnr[label] = 10 * np.log10(signal / noise) if noise else float("inf")
        report[name] = {
            "end_to_end_within_one_step": {k: v["within_one_step"] for k, v in end_to_end.items()},
            "per_node_within_one_step": node_rate,
            "per_node_worst_node": node_worst,
            "sqnr_vs_float_db": sqnr,
            "sim_seconds": sim_s,
            "float_ort_seconds": float_s,
            "sim_over_float": sim_s / float_s,
            "threads": args.threads or "default",
        }
        print(json.dumps({name: report[name]}), file=sys.stderr, flush=True)
        if args.depth_profile:
            print(json.dumps({name: report["depth_profile"][name]}), file=sys.stderr, flush=True)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
