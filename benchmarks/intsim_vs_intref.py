"""The X5 integer simulator against the exact integer reference (``edgec.backends.x5.intref``).

For each model: ``edgec compile --target x5`` (int16, random calibration), then on one
random input: (1) end to end, per output, the share of elements where the simulator's
output equals the reference's; (2) per node, each quantized node of each BPU segment fed
the reference's integers, the share of its output elements equal (overall and the worst
tensor), and the same with the simulator on its own values (``--no-per-node`` skips
both); (3) the first and warm run times of both. Prints JSON.

    PYTHONPATH=$PWD python benchmarks/intsim_vs_intref.py --models act mlp_policy
    PYTHONPATH=$PWD /work/venv-ext/bin/python benchmarks/intsim_vs_intref.py --models \\
        --corpus timm_vit_tiny lerobot_act_240x320 --cache /tmp/corpus_cache

Zoo models are exported into ``--dir``; corpus models are exported (or read) from
``--cache`` as ``benchmarks/corpus.py`` does (needs the ``torch`` / ``lerobot`` extras).
``--threads N`` sets the reference session's intra-op threads (default 1).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ZOO = [
    "act",
    "act_2cam",
    "resnet18",
    "mobilenetv2",
    "efficientnet_b2",
    "yolov8n",
    "unet1d",
    "mlp_policy",
    "lstm_policy",
]


def _model_path(name: str, args: argparse.Namespace) -> Path:
    if name in args.corpus:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        import corpus

        return corpus.export(corpus.MODELS[name], args.cache, "auto").path
    from edgec.zoo.export import export_onnx

    path = args.dir / f"{name}.onnx"
    if not path.exists():
        export_onnx(name, path, check=False)
    return path


def _rates(counts: dict[str, tuple[int, int]]) -> dict[str, Any]:
    equal, total = sum(c[0] for c in counts.values()), sum(c[1] for c in counts.values())
    worst = min(counts.items(), key=lambda kv: kv[1][0] / max(kv[1][1], 1), default=(None, (1, 1)))
    return {
        "tensors": len(counts),
        "equal": equal / total if total else None,
        "worst_tensor": worst[0],
        "worst_equal": worst[1][0] / max(worst[1][1], 1),
    }


def measure(name: str, args: argparse.Namespace) -> dict[str, Any]:
    from edgec import ir as eir
    from edgec.artifact_schema import QUANTIZATION
    from edgec.backends.x5.intref import compare_exact, program_node_equality, reference_executable
    from edgec.compiler import compile_model
    from edgec.quant import QuantParams

    path = _model_path(name, args)
    start = time.perf_counter()
    artifact = compile_model(
        path, "x5", args.dir / "artifacts" / name, calibration="random", options={"quantize": {"random_samples": 4}}
    )
    compile_s = time.perf_counter() - start
    x = eir.random_inputs(eir.load_model(path), seed=1)
    row: dict[str, Any] = {"compile_seconds": compile_s}
    times = {}
    outputs = {}
    for label, load in (
        ("sim", artifact.load_executable),
        ("ref", lambda: reference_executable(artifact, args.threads)),
    ):
        executable = load()
        t = time.perf_counter()
        outputs[label] = executable.run(x).outputs
        first = time.perf_counter() - t
        warm = []
        for _ in range(args.runs):
            t = time.perf_counter()
            executable.run(x)
            warm.append(time.perf_counter() - t)
        times[label] = {"first_seconds": first, "warm_seconds": min(warm) if warm else None}
    row["end_to_end_equal"] = {k: v["equal"] for k, v in compare_exact(outputs["sim"], outputs["ref"]).items()}
    if args.per_node:
        params = QuantParams.from_json(artifact.read_json("quantization", "quantization.json", QUANTIZATION)["params"])
        program = artifact.load_executable().program
        row["per_node"] = _rates(program_node_equality(program, params, x, feed_reference=True))
        row["per_node_own_values"] = _rates(program_node_equality(program, params, x, feed_reference=False))
    row["seconds"] = times
    if times["sim"]["warm_seconds"] and times["ref"]["warm_seconds"]:
        row["ref_over_sim_warm"] = times["ref"]["warm_seconds"] / times["sim"]["warm_seconds"]
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="*", default=ZOO, help="zoo models (default: all)")
    parser.add_argument("--corpus", nargs="*", default=[], help="benchmarks/corpus.py models")
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "corpus_cache")
    parser.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()) / "edgec-intref-bench")
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="the reference session's intra-op threads")
    parser.add_argument("--no-per-node", dest="per_node", action="store_false")
    args = parser.parse_args(argv)
    args.dir.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {}
    for name in [*args.models, *args.corpus]:
        try:
            report[name] = measure(name, args)
        except Exception as exc:  # one model's failure is a row, not the end of the run
            report[name] = {"error": f"{type(exc).__name__}: {str(exc)[:300]}"}
        print(json.dumps({name: report[name]}), file=sys.stderr, flush=True)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
