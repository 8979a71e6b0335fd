"""The x5 integer simulator's speed against onnxruntime float, side by side in one run.

    python benchmarks/simulator_speed.py [--models act resnet18] [--warm 5] [--fresh 3]

For each model (``act``: the bundled ACT, ``zoo:act``; ``resnet18``: timm's export from the
corpus cache when present, else the bundled torchvision-style ``zoo:resnet18``) the x5
artifact is compiled once (random calibration) into ``--dir``. Then, at 1 thread and at
the libraries' defaults (the simulator's BLAS and onnxruntime's intra-op pool):

* ``first``: a freshly loaded executable's first run (``--fresh`` fresh loads; the load is
  timed apart, as ``load_s``), and onnxruntime's first run after its session is made;
* ``warm``: ``--warm`` runs of each, interleaved (simulator, onnxruntime, simulator, ...) so
  both see the same machine; ``warm_ratio`` is the median of the per-pair ratios of wall
  time, ``warm_cpu_ratio`` the same of the process's CPU time (at 1 thread the figure a
  shared, busy machine distorts least).

Prints JSON (medians in seconds; the load average says how busy the machine was).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

TIMM_RESNET18 = Path("/tmp/corpus_cache/timm_resnet18.dynamo.onnx")


def model_source(name: str) -> str:
    if name == "resnet18" and TIMM_RESNET18.exists():
        return str(TIMM_RESNET18)
    return f"zoo:{name}"


def artifact_for(name: str, directory: Path) -> Path:
    from edgec.compiler import compile_model

    out = directory / f"{name}-x5"
    if not (out / "program.json").exists():
        directory.mkdir(parents=True, exist_ok=True)
        compile_model(model_source(name), "x5", out, calibration="random")
    return out


def timed(fn, cpu: list[float] | None = None) -> float:
    """Wall seconds of ``fn()``; its CPU seconds (all the process's threads) appended to ``cpu``."""
    start, cpu_start = time.perf_counter(), time.process_time()
    fn()
    if cpu is not None:
        cpu.append(time.process_time() - cpu_start)
    return time.perf_counter() - start


def measure(artifact: Path, model_path: str, threads: int | None, fresh: int, warm: int) -> dict:
    from edgec import ir as eir
    from edgec.artifact import load_artifact
    from edgec.run_inputs import synthetic_inputs

    if threads is None:
        os.environ.pop("EDGEC_THREADS", None)
    else:
        os.environ["EDGEC_THREADS"] = str(threads)
    art = load_artifact(artifact)
    loads, firsts = [], []
    for _ in range(fresh):
        exe = None
        start = time.perf_counter()
        exe = art.load_executable()
        loads.append(time.perf_counter() - start)
        inputs = synthetic_inputs(exe.input_shapes(), exe.input_dtypes())
        firsts.append(timed(lambda exe=exe, inputs=inputs: exe.run(inputs)))
    start = time.perf_counter()
    session = eir.ort_session(model_path, threads=threads)
    session_s = time.perf_counter() - start
    feeds = {i.name: inputs[i.name] for i in session.get_inputs()}
    ort_first = timed(lambda: session.run(None, feeds))
    sim_warm, ort_warm, sim_cpu, ort_cpu = [], [], [], []
    for _ in range(warm):
        sim_warm.append(timed(lambda: exe.run(inputs), sim_cpu))
        ort_warm.append(timed(lambda: session.run(None, feeds), ort_cpu))
    median = statistics.median
    return {
        "threads": {"simulator": getattr(exe, "threads", None), "onnxruntime": threads or "default"},
        "simulator": {"load_s": median(loads), "first_s": median(firsts), "warm_s": median(sim_warm)},
        "onnxruntime_float": {"session_s": session_s, "first_s": ort_first, "warm_s": median(ort_warm)},
        "warm_ratio": median(s / o for s, o in zip(sim_warm, ort_warm)),
        # CPU seconds: at 1 thread the figure a busy machine inflates least (spinning pools inflate it)
        "warm_cpu_s": {"simulator": median(sim_cpu), "onnxruntime_float": median(ort_cpu)},
        "warm_cpu_ratio": median(s / o for s, o in zip(sim_cpu, ort_cpu)),
        "first_over_warm": median(firsts) / median(sim_warm),
        "load_average": os.getloadavg()[0],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["act", "resnet18"], choices=["act", "resnet18"])
    parser.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()) / "edgec-bench")
    parser.add_argument("--warm", type=int, default=5)
    parser.add_argument("--fresh", type=int, default=3)
    parser.add_argument("--threads", nargs="+", default=["1", "default"], help="thread settings to measure")
    args = parser.parse_args(argv)
    from edgec.zoo.resolve import resolve_model

    report = {}
    for name in args.models:
        artifact = artifact_for(name, args.dir)
        source = model_source(name)
        model_path = str(resolve_model(source))
        report[name] = {"model": source}
        for setting in args.threads:
            threads = None if setting == "default" else int(setting)
            report[name][f"threads_{setting}"] = measure(artifact, model_path, threads, args.fresh, args.warm)
            print(json.dumps({name: {setting: report[name][f"threads_{setting}"]}}), file=sys.stderr, flush=True)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
