"""An ALOHA evaluation as an edgec.sweep: 1 worker against 2, local executor and Ray.

    PYTHONPATH=. nice -n 10 python benchmarks/sweep_scaling.py \
        --artifact /tmp/aloha/final/transfer_cube/x5 --data /tmp/aloha/data/transfer_cube

Runs the same ``--episodes`` episodes (one scenario of ``examples/aloha/evaluate.py``,
seeds from ``--seed``) four times: the local executor with 1 worker (in this process, the
scripts' default) and 2 worker processes, then Ray with a local instance of 1 and of 2
CPUs. Each time counts from starting the executor (worker processes, the Ray instance) to
the last episode recorded (``episode_s``: an episode's own mean wall time). Prints one JSON
object: the seconds of each run, the ratio
2 workers / 1 worker per executor (the acceptance asks <= 0.6), whether the four runs gave
the same episodes (wall times aside), the machine's cores and its load average before
and after (a shared machine: other processes take cores from the workers).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples" / "aloha"))
os.environ.setdefault("MUJOCO_GL", "egl")

import evaluate

from edgec.sweep import LocalExecutor, run_sweep


def _episodes(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in ("wall_s", "job_id")} for r in records]


def timed(jobs: list, executor, path: Path) -> tuple[float, list[dict]]:
    t0 = time.perf_counter()
    with executor:
        sweep = run_sweep(jobs, path, executor, progress=False)
    seconds = time.perf_counter() - t0
    if sweep.failures:
        raise SystemExit(f"{path}: {len(sweep.failures)} episodes failed: {sweep.failures[0]['job_error']}")
    return seconds, sweep.records


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--artifact", required=True, help="x5 artifact of the trained policy (deploy.py)")
    ap.add_argument("--data", default=None, help="the demonstrations (their meta.json: the render settings)")
    ap.add_argument("--task", default="transfer_cube")
    ap.add_argument("--scenario", default="PC", help="an evaluate.py scenario (full name)")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--m", type=float, default=0.1)
    ap.add_argument("--x5-runner", choices=("qdq", "intsim"), default="intsim")
    ap.add_argument("--executors", nargs="+", choices=("local", "ray"), default=["local", "ray"])
    ap.add_argument("--out", type=Path, default=None, help="where the runs' episodes.jsonl go (default: a temp dir)")
    args = ap.parse_args(argv)

    trained_s = evaluate.artifact_latency(args.artifact) or 0.0
    found = [s for s in evaluate.scenarios(trained_s, None, "") if s.name == args.scenario]
    if not found:
        raise SystemExit(f"--scenario {args.scenario!r}: not one of evaluate.py's (the @paper ones are left out)")
    scn = evaluate.with_m(found, args.m, [])[0]
    cfg = evaluate.episode_config(args, args.m)
    seeds = list(range(args.seed, args.seed + args.episodes))
    jobs = evaluate.episode_jobs([scn], seeds, cfg)
    out = args.out or Path(tempfile.mkdtemp(prefix="sweep-scaling-"))
    out.mkdir(parents=True, exist_ok=True)

    load_before = os.getloadavg()
    runs, episodes = [], {}
    for name in args.executors:
        for workers in (1, 2):
            if name == "local":
                executor = LocalExecutor(workers)
            else:
                from edgec.sweep.ray_executor import RayExecutor

                executor = RayExecutor(workers)
            path = out / f"{name}-{workers}.jsonl"
            path.unlink(missing_ok=True)
            seconds, records = timed(jobs, executor, path)
            mean_episode = sum(r["wall_s"] for r in records) / len(records)
            runs.append(
                {
                    "executor": name,
                    "workers": workers,
                    "seconds": round(seconds, 1),
                    "episode_s": round(mean_episode, 1),
                }
            )
            episodes[(name, workers)] = _episodes(records)
            print(f"{name} x{workers}: {seconds:.1f} s", file=sys.stderr, flush=True)
    by = {(r["executor"], r["workers"]): r["seconds"] for r in runs}
    ratios = {name: round(by[(name, 2)] / by[(name, 1)], 3) for name in args.executors}
    first = next(iter(episodes.values()))
    result = {
        "task": args.task,
        "scenario": scn.name,
        "episodes": args.episodes,
        "steps": args.steps,
        "seeds": seeds,
        "cores": os.cpu_count(),
        "loadavg_before": [round(v, 2) for v in load_before],
        "loadavg_after": [round(v, 2) for v in os.getloadavg()],
        "runs": runs,
        "ratio_2_to_1": ratios,
        "within_0.6": {name: ratio <= 0.6 for name, ratio in ratios.items()},
        "same_episodes": all(e == first for e in episodes.values()),
    }
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
