"""edgec compile of the ACT reference for the host target, against onnxsim alone, side by side.

Prints JSON: seconds for each (best of a few alternating runs) and their ratio.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import onnx
import onnxsim

from edgec.compiler import compile_model
from edgec.zoo.export import export_onnx


def time_onnxsim(path: Path) -> float:
    start = time.perf_counter()
    model = onnx.load(str(path))
    simplified, _ = onnxsim.simplify(model, check_n=0)
    onnx.save(simplified, str(path.with_suffix(".sim.onnx")))
    return time.perf_counter() - start


def time_edgec(path: Path, out: Path) -> float:
    start = time.perf_counter()
    compile_model(path, "onnxruntime", out)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--model", default="act", help="zoo model name")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        path = export_onnx(args.model, tmp / f"{args.model}.onnx")
        onnxsim_s, edgec_s = [], []
        for i in range(args.repeats):
            onnxsim_s.append(time_onnxsim(path))
            edgec_s.append(time_edgec(path, tmp / f"out{i}"))
    result = {
        "model": args.model,
        "onnxsim_seconds": min(onnxsim_s),
        "edgec_compile_seconds": min(edgec_s),
        "ratio": min(edgec_s) / min(onnxsim_s),
        "runs": {"onnxsim": onnxsim_s, "edgec": edgec_s},
        "limit_ratio": 2.0,
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
