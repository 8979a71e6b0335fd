"""Choose the temporal ensemble's weight ``m`` on validation seeds, before evaluating.

    python examples/aloha/tune_ensemble.py --task transfer_cube \
        --artifact out/aloha/transfer_cube/x5 --m 0.01 0.03 0.1 0.3 \
        --out examples/aloha/results/transfer_cube/ensemble_m

ACT averages the chunks that cover a step with weights ``exp(-m * i)``, ``i = 0`` the
oldest: ``m`` sets how fast new observations take over from older plans (ACT uses 0.01
with chunks of 100). The best value depends on the policy and on how often chunks come
(every step for the blocking ensemble, every D steps under TEDA), so it is chosen per
scenario of ``evaluate.py`` (``--scenario``, default ``PC``: float model, ensemble, the
PC latency profile), on seeds that neither the demonstrations (0-49) nor the
evaluation (1000-1024) use (default 2000-2007). ``evaluate.py --m`` (and ``--m-for
SCENARIO=M``) then apply the chosen values; the X5 baseline executes one action per
prediction and has no ``m``.

Writes ``OUT/episodes.jsonl`` and ``OUT/results.json`` (success per ``m``, the chosen
one: most successes, then the highest mean max reward, then the smallest ``m``) and
prints a table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from evaluate import (
    ENSEMBLING,
    add_episode_args,
    artifact_latency,
    episode_config,
    episode_job,
    extra_scenarios,
    run_episodes,
    scenarios,
)

from edgec.sweep import Job


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_episode_args(ap, seed=2000, episodes=8, steps=400)
    ap.add_argument(
        "--scenario", default="PC", help="the evaluate.py scenario to tune, by its full name (e.g. 'X5 TEDA @paper')"
    )
    ap.add_argument("--paper-artifact", default=None, help="x5 artifact of zoo:act (for the @paper rows)")
    ap.add_argument("--m", type=float, nargs="+", default=[0.01, 0.03, 0.1, 0.3])
    ap.add_argument("--smooth", type=int, default=0, help="AgeEnsemble's smoothing half-width (steps)")
    ap.add_argument("--fade-out", type=int, default=0, help="AgeEnsemble's fade-out (steps; scenarios 'X5 age...')")
    args = ap.parse_args(argv)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    paper_s = artifact_latency(args.paper_artifact) if args.paper_artifact else None
    trained_s = artifact_latency(args.artifact)
    source = "x5 estimate, zoo:act"
    every = scenarios(trained_s or 0.0, paper_s, source) + extra_scenarios(paper_s, source)
    found = [s for s in every if s.name == args.scenario]
    if not found or found[0].scheduler not in ENSEMBLING:
        raise SystemExit(
            f"--scenario {args.scenario!r}: not an ensembling scenario of evaluate.py "
            "(the @paper ones need --paper-artifact)"
        )
    scn = found[0]
    seeds = list(range(args.seed, args.seed + args.episodes))
    jobs = [
        Job(episode_job, {"scenario": scn.to_dict(), "cfg": episode_config(args, m)}, seed)
        for m in args.m
        for seed in seeds
    ]
    print(f"{len(jobs)} episodes ({len(args.m)} values of m x {len(seeds)} seeds)", flush=True)
    t0 = time.perf_counter()
    results = run_episodes(
        jobs,
        args,
        out / "episodes.jsonl",
        lambda r: f"m {r['m']:<6g} seed {r['seed']}: max reward {r['max_reward']:.0f}",
    )
    rows = []
    for m in args.m:
        eps = sorted((r for r in results if r["m"] == m), key=lambda r: r["seed"])
        rows.append(
            {
                "m": m,
                "episodes": len(eps),
                "successes": sum(r["success"] for r in eps),
                "mean_max_reward": float(np.mean([r["max_reward"] for r in eps])),
                "max_rewards": [r["max_reward"] for r in eps],
            }
        )
    best = max(rows, key=lambda r: (r["successes"], r["mean_max_reward"], -r["m"]))
    summary = {
        "task": args.task,
        "artifact": str(args.artifact),
        "scenario": scn.to_dict(),
        "seeds": seeds,
        "steps": args.steps,
        "rows": rows,
        "chosen_m": best["m"],
        "wall_s": time.perf_counter() - t0,
    }
    (out / "results.json").write_text(json.dumps(summary, indent=1) + "\n")
    print("| m | success | mean max reward | max reward per seed |\n|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['m']:g} | {r['successes']}/{r['episodes']} | {r['mean_max_reward']:.2f} | "
            f"{' '.join(f'{v:.0f}' for v in r['max_rewards'])} |"
        )
    print(f"chosen m = {best['m']:g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
