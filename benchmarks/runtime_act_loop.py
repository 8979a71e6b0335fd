"""A TEDA control loop driven by the bundled ACT compiled for x5, on a VirtualClock.

    python benchmarks/runtime_act_loop.py [--artifact DIR] [--steps 400] [--threads N]

The artifact is ``edgec compile zoo:act --target x5`` (compiled into ``--artifact`` when
that directory does not exist yet). Every prediction runs the integer simulator on the
host; virtual time advances by the simulator's predicted board latency (``Predicted``),
so the loop is the one a robot would see on the board. Prints JSON: host seconds for the
whole loop (wall and CPU time of the process: on a shared machine the CPU time at one thread
is what a quiet one takes), the predictions it ran, host seconds per prediction, the
executable's load time and threads, and whether the loop kept to the bar (under 300 s).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


class FixedObservation:
    """A robot that always sees the same observation and records the commands."""

    def __init__(self, obs: dict[str, np.ndarray]) -> None:
        self.obs, self.commands = obs, 0

    def observe(self):
        return self.obs

    def act(self, action) -> None:
        assert np.isfinite(action).all()
        self.commands += 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--artifact", type=Path, default=Path(tempfile.gettempdir()) / "edgec-bench" / "act-x5")
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--execute-s", type=float, default=0.02, help="virtual seconds per control step")
    parser.add_argument("--threads", type=int, default=None, help="EDGEC_THREADS for the simulator")
    parser.add_argument("--budget-s", type=float, default=300.0)
    args = parser.parse_args(argv)
    if args.threads is not None:
        os.environ["EDGEC_THREADS"] = str(args.threads)

    from edgec.artifact import load_artifact
    from edgec.compiler import compile_model
    from edgec.run_inputs import synthetic_inputs
    from edgec.runtime import TEDA, ControlLoop, LoopConfig, Predicted, VirtualClock, as_policy

    if not args.artifact.exists():
        args.artifact.parent.mkdir(parents=True, exist_ok=True)
        compile_model("zoo:act", "x5", args.artifact, calibration="random")
    start = time.perf_counter()
    executable = load_artifact(args.artifact).load_executable()
    load_s = time.perf_counter() - start
    policy = as_policy(executable)
    batched = synthetic_inputs(executable.input_shapes(), executable.input_dtypes())
    robot = FixedObservation({k: v[0] for k, v in batched.items()})  # unbatched observations
    clock = VirtualClock(predict_s=Predicted(fallback=0.1), execute_s=args.execute_s)
    loop = ControlLoop(policy, TEDA(), clock, robot=robot, config=LoopConfig(keep_chunks=False))
    start, cpu = time.perf_counter(), time.process_time()
    report = loop.run(args.steps)
    loop_s, loop_cpu_s = time.perf_counter() - start, time.process_time() - cpu
    predictions = len(report.predictions)
    result = {
        "steps": args.steps,
        "commands": robot.commands,
        "faults": len(report.faults),
        "predictions": predictions,
        "loop_host_s": loop_s,
        "loop_cpu_s": loop_cpu_s,  # CPU time of all threads: what a quiet machine would take (1 thread)
        "host_s_per_prediction": loop_s / max(predictions, 1),
        "predicted_board_latency_ms": executable.predicted_latency_s * 1e3,
        "load_s": load_s,
        "threads": executable.threads,
        "load_average": os.getloadavg()[0],
        "under_budget": loop_s < args.budget_s,
        "budget_s": args.budget_s,
    }
    print(json.dumps(result, indent=2))
    return 0 if result["under_budget"] and not report.faults else 1


if __name__ == "__main__":
    sys.exit(main())
