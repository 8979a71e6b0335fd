"""Why asynchronous execution loses success with latency: ablations of TEDA, per step.

    python examples/aloha/analyze_async.py --task transfer_cube \
        --artifact out/aloha/transfer_cube/x5 --paper-artifact out/aloha/act-x5 \
        --seed 2000 --episodes 5 --variants teda@paper fresh-ens@paper fresh-latest@paper naive@paper \
        --out /tmp/async

Each variant is a scheduler (and policy wrapper) at a latency, run on the same seeds
with ``evaluate.py``'s X5 setup (t1 0.017 s, the int16 artifact in the X5 integer
simulator, lockstep physics, 50 Hz). Latency tags: ``@paper`` (the x5 estimate for the
paper-size ACT in ``--paper-artifact``, as ``evaluate.py`` uses), ``@20`` (t2 = 20 ms),
``@est`` (the trained model's estimate). Variants (``m`` per chunk for TEDA, per step
of observation age for the ``age`` ones; ``--m`` sets TEDA's):

- ``teda``: the paper's TEDA; ``naive``: TEDA without averaging (the newest chunk after
  dropping the stale actions);
- ``fresh-ens`` / ``fresh-latest``: no latency at all (t1 = t2 = 0, the loop waits zero
  time) but a chunk only every D steps, D the variant's latency's delay, ensembled as
  TEDA does / newest only: TEDA's chunk pattern without stale observations;
- ``age``: :class:`~edgec.runtime.AgeEnsemble` (``--age-m``, ``--fade-out``, ``--smooth``);
  ``xfade``: :class:`~edgec.runtime.CrossFade` (``--window``);
- ``NAME:key=value,...`` sets options for one variant (``teda:m=0.1``,
  ``age:age_m=0.1,smooth=3``);
- a ``+look`` suffix (``age+look``, ``xfade+look``, ``naive+look``): the policy gets the
  state expected when its chunk starts (:class:`~edgec.runtime.StateLookahead`) and the
  chunk is read as planned from there (``lookahead = D``).

Prints JSON (per variant: success per subtask, where the failures stop, mean |jerk|,
the command's step at chunk arrivals and at chunk ends against the other steps) and
writes ``OUT/analysis.json`` and, for the first seed, ``OUT/chunks_<variant>.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import time
from pathlib import Path

import numpy as np
from evaluate import PERIOD_S, REWARD_NAMES, T3_S, T4_S, X5_T1, _policy, _robot, artifact_latency, read_render

from edgec.runtime import (
    TEDA,
    AgeEnsemble,
    ControlLoop,
    CrossFade,
    Latest,
    LoopConfig,
    NaiveAsync,
    StateLookahead,
    TemporalEnsemble,
    VirtualClock,
)


class FreshEvery(TemporalEnsemble):
    """A chunk every ``every`` steps from the observation of that step, awaited (zero time)."""

    every: int = 6

    def wants_prediction(self, step: int) -> bool:
        return step % self.every == 0


def delay_steps(t2: float) -> int:
    return max(1, math.ceil((X5_T1 + t2) / PERIOD_S - 1e-9))


OPTIONS = {"m": "m", "age_m": "age_m", "fade": "fade_out", "smooth": "smooth", "window": "window"}


def make(variant: str, t2: float, args) -> tuple[object, float, float, bool]:
    """(scheduler, t1, t2, wrap the policy in StateLookahead) for one variant.

    ``NAME:key=value,...`` overrides options for this variant (keys m, age_m, fade, smooth, window).
    """
    variant, _, opts = variant.partition(":")
    args = argparse.Namespace(**vars(args))
    for item in filter(None, opts.split(",")):
        key, _, value = item.partition("=")
        setattr(args, OPTIONS[key], type(getattr(args, OPTIONS[key]))(value))
    base, look = variant.removesuffix("+look"), variant.endswith("+look")
    d = delay_steps(t2)
    shift = d if look else 0
    if base == "teda":
        return TEDA(m=args.m), X5_T1, t2, False
    if base == "naive":
        return (CrossFade(window=1, lookahead=shift) if look else NaiveAsync()), X5_T1, t2, look
    if base in ("fresh-ens", "fresh-latest"):
        sched = FreshEvery(m=args.m) if base == "fresh-ens" else FreshEvery(aggregation=Latest())
        sched.every = d
        return sched, 0.0, 0.0, False
    if base == "age":
        return AgeEnsemble(m=args.age_m, fade_out=args.fade_out, smooth=args.smooth, lookahead=shift), X5_T1, t2, look
    if base == "xfade":
        return CrossFade(window=args.window, lookahead=shift), X5_T1, t2, look
    raise SystemExit(f"unknown variant {variant!r}")


def command_steps(report) -> dict:
    """Mean |command step| (max over dims) at chunk arrivals, at chunk ends, elsewhere."""
    a = report.actions
    ok = ~np.isnan(a).any(axis=1)
    delta = np.full(len(a), np.nan)
    delta[1:] = np.abs(np.diff(a, axis=0)).max(axis=1)
    jerk = np.full(len(a), np.nan)
    jerk[3:] = np.abs(np.diff(a, n=3, axis=0)).mean(axis=1)
    arrivals = {p.arrival_step for p in report.predictions if p.outcome == "used" and not p.warmup}
    k = max((len(p.actions) for p in report.predictions if p.actions is not None), default=0)
    ends = {p.stamp + k for p in report.predictions if p.outcome == "used"}
    steps = np.arange(len(a))
    is_arr = np.isin(steps, list(arrivals)) & ok
    is_end = np.isin(steps, list(ends)) & ok & ~is_arr
    other = ok & ~is_arr & ~is_end
    out = {}
    for name, mask in (("arrival", is_arr), ("chunk_end", is_end), ("other", other)):
        d, j = delta[mask], jerk[mask]
        out[name] = {
            "steps": int(mask.sum()),
            "mean_step": float(np.nanmean(d)) if np.isfinite(d).any() else None,
            "jerk_share": float(np.nansum(j) / max(np.nansum(jerk), 1e-12)),
        }
    return out


def arrival_gap(report) -> float | None:
    """Mean max-dim |new chunk's action - the command it replaced| at each arrival step."""
    a, gaps = report.actions, []
    for p in report.predictions:
        if p.outcome != "used" or p.warmup or p.actions is None or p.arrival_step is None:
            continue
        s = p.arrival_step
        j = s - p.stamp
        if 0 < s < len(a) and 0 <= j < len(p.actions) and s - 1 >= 0:
            gaps.append(float(np.abs(p.actions[j] - a[s - 1]).max()))
    return float(np.mean(gaps)) if gaps else None


def run(variant: str, tag: str, t2: float, seed: int, cfg: dict, args, plot: Path | None) -> dict:
    sched, t1, t2_used, look = make(variant, t2, args)
    robot = _robot(cfg["task"], cfg["render"])
    robot.reset(seed)
    policy = _policy_for(cfg, look)
    clock = VirtualClock(predict_s=t2_used, observe_s=t1, communicate_s=T3_S, execute_s=T4_S, on_advance=robot.advance)
    t0 = time.perf_counter()
    report = ControlLoop(policy, sched, clock, robot, LoopConfig(keep_chunks=True)).run(cfg["steps"])
    if plot is not None:
        report.plot(plot, dims=args.plot_dims)
    res = robot.result()
    s = report.summary()
    return {
        "variant": f"{variant}@{tag}",
        "seed": seed,
        "max_reward": res["max_reward"],
        "success": res["success"],
        "reached": res["reached"],
        "steps": s["steps"],
        "time_per_step_s": s["time_per_step_s"],
        "delay_steps": s["delay_steps"]["mean"],
        "mean_ensemble_size": s["mean_ensemble_size"],
        "dropped_actions": s["dropped_actions"],
        "underruns": s["underruns"],
        "mean_abs_jerk": s["smoothness"]["mean_abs_jerk"],
        "command_steps": command_steps(report),
        "arrival_gap": arrival_gap(report),
        "wall_s": time.perf_counter() - t0,
    }


def _policy_for(cfg: dict, look: bool):
    from evaluate import Scenario

    inner = _policy(Scenario("x", "X5", "teda", X5_T1, 0.0, ""), cfg)
    return StateLookahead(inner) if look else inner


def summarize(rows: list[dict], task: str) -> dict:
    out = {}
    for name in dict.fromkeys(r["variant"] for r in rows):
        eps = [r for r in rows if r["variant"] == name]
        n = len(eps)
        out[name] = {
            "n": n,
            "seeds": [e["seed"] for e in eps],
            "success_pct": {
                lvl: 100.0 * sum(e["max_reward"] >= i + 1 for e in eps) / n for i, lvl in enumerate(REWARD_NAMES[task])
            },
            "max_rewards": [int(e["max_reward"]) for e in eps],
            "failed_after_step": [
                max((v["command"] for v in e["reached"].values()), default=0) for e in eps if not e["success"]
            ],
            "mean_abs_jerk": float(np.mean([e["mean_abs_jerk"] for e in eps])),
            "time_per_step_s": float(np.mean([e["time_per_step_s"] for e in eps])),
            "delay_steps": float(np.mean([e["delay_steps"] or 0 for e in eps])),
            "mean_ensemble_size": float(np.mean([e["mean_ensemble_size"] or 0 for e in eps])),
            "arrival_gap": _mean(e["arrival_gap"] for e in eps),
            "mean_step": {
                k: _mean(e["command_steps"][k]["mean_step"] for e in eps) for k in ("arrival", "chunk_end", "other")
            },
            "jerk_share": {
                k: _mean(e["command_steps"][k]["jerk_share"] for e in eps) for k in ("arrival", "chunk_end", "other")
            },
        }
    return out


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="transfer_cube")
    ap.add_argument("--artifact", required=True)
    ap.add_argument("--paper-artifact", default=None)
    ap.add_argument("--seed", type=int, default=2000, help="first seed (validation: 2000-...)")
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--variants", nargs="+", required=True, help="VARIANT@TAG, TAG one of paper, est, or t2 in ms")
    ap.add_argument("--m", type=float, default=1.0, help="TEDA's m (per chunk)")
    ap.add_argument("--age-m", type=float, default=0.1, help="AgeEnsemble's m (per step of observation age)")
    ap.add_argument("--fade-out", type=int, default=0)
    ap.add_argument("--smooth", type=int, default=0, help="AgeEnsemble's smoothing half-width (steps)")
    ap.add_argument("--window", type=int, default=4, help="CrossFade's window (steps)")
    ap.add_argument("--plot-dims", type=int, nargs="*", default=[1, 2, 6, 7, 8, 13])
    ap.add_argument("--data", default=None)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    latency = {"est": artifact_latency(args.artifact)}
    if args.paper_artifact:
        latency["paper"] = artifact_latency(args.paper_artifact)
    cfg = {
        "task": args.task,
        "artifact": args.artifact,
        "x5_runner": "intsim",
        "steps": args.steps,
        "render": read_render(args.data, args.task),
    }
    rows = []
    log = open(out / "episodes.jsonl", "a")
    for spec in args.variants:
        variant, _, tag = spec.partition("@")
        t2 = latency[tag] if tag in latency else float(tag) / 1e3
        for i, seed in enumerate(range(args.seed, args.seed + args.episodes)):
            slug = re.sub(r"[^A-Za-z0-9]+", "_", spec).strip("_")
            res = run(variant, tag, t2, seed, cfg, args, out / f"chunks_{slug}.png" if i == 0 else None)
            res["t2_s"] = t2
            rows.append(res)
            log.write(json.dumps(res) + "\n")
            log.flush()
            print(f"{spec} seed {seed}: max reward {res['max_reward']:.0f} ({res['wall_s']:.1f} s)", flush=True)
    summary = {"task": args.task, "latency_s": latency, "m": args.m, "age_m": args.age_m, "fade_out": args.fade_out}
    summary["window"] = args.window
    summary["variants"] = summarize(rows, args.task)
    (out / "analysis.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(summary["variants"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
