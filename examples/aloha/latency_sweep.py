"""Success against prediction latency: one scheduler, the int16 model, t2 swept.

    python examples/aloha/latency_sweep.py --task transfer_cube \
        --artifact out/aloha/transfer_cube/x5 --m 0.1 --t2 0.002 0.02 0.04 0.06 0.088 \
        --episodes 10 --workers 2 --out examples/aloha/results/transfer_cube/latency

Runs ``evaluate.py``'s X5 scenario (t1 0.017 s, the artifact in the X5 integer
simulator, the same lockstep physics and 50 Hz execution) with ``--scheduler`` (default
``teda``) for each t2 in ``--t2``, on the evaluation seeds (1000-...): where between the
trained model's latency and the paper-size ACT's a policy stops working. Writes
``OUT/episodes.jsonl``, ``OUT/results.json`` (per t2: success per subtask, D, mean
|jerk|) and ``OUT/latency.png``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from evaluate import REWARD_NAMES, X5_T1, Scenario, add_episode_args, episode_config, episode_job, run_episodes

from edgec.sweep import Job


def plot(rows: list[dict], task: str, scheduler: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2))
    t2 = [r["t2_s"] * 1e3 for r in rows]
    for level, name in enumerate(REWARD_NAMES[task]):
        ax.plot(t2, [r["success_pct"][name] for r in rows], marker="o", label=f"{level + 1}: {name}")
    ax.set_xlabel("prediction latency t2 (ms), t1 = 17 ms")
    ax.set_ylabel("episodes reaching it (%)")
    ax.set_ylim(-3, 103)
    ax.set_title(f"{task}, X5 int16, {scheduler}: {rows[0]['episodes']} episodes per point")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_episode_args(ap, seed=1000, episodes=10, steps=400)
    ap.add_argument(
        "--scheduler",
        choices=("teda", "synchronous", "ensemble", "age", "age+look", "xfade", "xfade+look"),
        default="teda",
    )
    ap.add_argument("--smooth", type=int, default=0, help="AgeEnsemble's smoothing half-width (steps)")
    ap.add_argument("--fade-out", type=int, default=0, help="AgeEnsemble's fade-out (steps)")
    ap.add_argument("--window", type=int, default=4, help="CrossFade's window (steps)")
    ap.add_argument("--t2", type=float, nargs="+", default=[0.002, 0.02, 0.04, 0.06, 0.088])
    ap.add_argument("--m", type=float, default=0.01, help="ensemble weight exp(-m i) (TEDA)")
    args = ap.parse_args(argv)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = episode_config(args, args.m)
    seeds = list(range(args.seed, args.seed + args.episodes))
    scns = [Scenario(f"X5 {args.scheduler} t2={t2:g}", "X5", args.scheduler, X5_T1, t2, "sweep") for t2 in args.t2]
    jobs = [Job(episode_job, {"scenario": s.to_dict(), "cfg": cfg}, seed) for s in scns for seed in seeds]
    print(f"{len(jobs)} episodes ({len(scns)} latencies x {len(seeds)} seeds)", flush=True)
    t0 = time.perf_counter()
    results = run_episodes(
        jobs,
        args,
        out / "episodes.jsonl",
        lambda r: f"{r['scenario']} seed {r['seed']}: max reward {r['max_reward']:.0f}",
    )
    names = REWARD_NAMES[args.task]
    rows = []
    for scn in scns:
        eps = [r for r in results if r["scenario"] == scn.name]
        rows.append(
            {
                "t2_s": scn.t2,
                "episodes": len(eps),
                "success_pct": {
                    n: 100.0 * sum(e["max_reward"] >= lvl + 1 for e in eps) / len(eps) for lvl, n in enumerate(names)
                },
                "delay_steps_mean": float(np.mean([e["delay_steps"]["mean"] for e in eps])),
                "mean_abs_jerk": float(np.mean([e["mean_abs_jerk"] for e in eps])),
            }
        )
    summary = {
        "task": args.task,
        "artifact": str(args.artifact),
        "scheduler": args.scheduler,
        "m": args.m,
        "t1_s": X5_T1,
        "seeds": seeds,
        "steps": args.steps,
        "rows": rows,
        "wall_s": time.perf_counter() - t0,
    }
    (out / "results.json").write_text(json.dumps(summary, indent=1) + "\n")
    plot(rows, args.task, args.scheduler, out / "latency.png")
    print("| t2 (ms) | D (steps) | " + " | ".join(names) + " | mean abs jerk |")
    print("|---:|---:|" + "---:|" * len(names) + "---:|")
    for r in rows:
        print(
            f"| {r['t2_s'] * 1e3:.0f} | {r['delay_steps_mean']:.1f} | "
            + " | ".join(f"{v:.0f}" for v in r["success_pct"].values())
            + f" | {r['mean_abs_jerk']:.2e} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
