"""The paper's three deployment scenarios on a simulated ALOHA task, same seeds for each.

    python examples/aloha/evaluate.py --task transfer_cube \
        --artifact out/aloha/transfer_cube/x5 --paper-artifact out/aloha/act-x5 \
        --episodes 25 --workers 2 --out examples/aloha/results/transfer_cube

Scenarios (every one at the demonstrations' rate, 50 Hz: a control step is t3 + t4 =
0.001 + 0.019 s of virtual time, and the physics advances in lockstep with the
:class:`~edgec.runtime.VirtualClock` through :class:`edgec.sim.robot.AlohaRobot`):

- ``PC``: the float ONNX in onnxruntime, ACT's temporal ensemble (a prediction every
  step, the loop waits for it), the PC profile of the paper's Table IV
  (t1 0.013 s observation, t2 0.012 s prediction);
- ``X5 baseline``: the int16 artifact, ``Synchronous`` (a prediction every step, its
  first action executed, the arm holding its last command while it runs), t1 0.017 s
  (Table IV) and t2 the X5 simulator's latency estimate;
- ``X5 ensemble``: the same model and latency under the PC's scheduler, ACT's temporal
  ensemble (blocking: the loop waits t1 + t2 for every prediction), i.e. the PC's
  deployment moved to the board as it is;
- ``X5 TEDA``: the same model and latency under TEDA (predictions run while the arm
  moves; the D stale actions of each chunk are dropped).

The X5 rows run twice: with the estimate for the trained model (read from ``--artifact``)
and with the estimate for the paper-size ACT (480x640, chunk 25, read from
``--paper-artifact``, an ``edgec compile --target x5`` of ``zoo:act``; ``--paper-latency``
if none). Each row says which latency it used.

The int16 model runs in the X5 integer simulator (``--x5-runner intsim``, the default:
the compiled artifact's executable, BPU segments in emulated integer arithmetic) or as
the artifact's QDQ graph (``quantized.onnx``) in onnxruntime (``--x5-runner qdq``,
faster); ``deploy.py`` shows both give the same e1.

Each episode is a job of an :mod:`edgec.sweep`: here (``--workers 1``), in worker
processes (``--workers N``) or on a Ray cluster (``--executor ray --address auto``).
Writes ``episodes.jsonl`` (one line per episode, appended as they finish, so a cut
run keeps what it did; ``--resume`` skips those), ``results.json``, ``results.md``
(Table V-like), ``success.png`` and ``chunks_<scenario>.png`` (executed actions with
each chunk's predictions, the first seed).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from edgec.sweep import add_executor_arguments

PERIOD_S = 0.02  # gym-aloha's control period (50 Hz), the demonstrations' rate
T3_S = 0.001
T4_S = PERIOD_S - T3_S
PC_T1, PC_T2 = 0.013, 0.012  # Table IV, PC
X5_T1 = 0.017  # Table IV, X5 observation
REWARD_NAMES = {
    "transfer_cube": ["touch (right)", "lifted", "touch (left)", "transferred"],
    "insertion": ["both touch", "both lifted", "peg touches socket", "inserted"],
}


@dataclass(frozen=True)
class Scenario:
    name: str
    platform: str  # PC or X5
    scheduler: str  # ensemble, synchronous, teda
    t1: float
    t2: float
    latency_source: str
    m: float | None = None  # the ensemble's weight exp(-m i); None: --m (schedulers that ensemble)

    def to_dict(self) -> dict:
        return self.__dict__.copy()


def artifact_latency(path) -> float | None:
    program = Path(path) / "program.json"
    if not program.is_file():
        return None
    ms = json.loads(program.read_text()).get("predicted_latency_ms")
    return None if ms is None else float(ms) / 1e3


def chunk_size(artifact) -> int:
    """Actions per prediction of the artifact's model (``actions`` [1, k, dim])."""
    import onnx

    model = onnx.load(str(Path(artifact) / "model.onnx"), load_external_data=False)
    return int(model.graph.output[0].type.tensor_type.shape.dim[1].dim_value)


def read_render(data: str | None, task: str) -> dict:
    """The demonstrations' render settings (the policy must see what it was trained on)."""
    from edgec.sim.dataset import read_meta

    path = Path(data or f"examples/aloha/data/{task}")
    if (path / "meta.json").is_file():
        return read_meta(path)["render"]
    return {"height": 240, "width": 320, "shadowsize": 1024, "offsamples": 0}


def scenarios(
    trained_s: float, paper_s: float | None, paper_source: str, only: list[str] | None = None
) -> list[Scenario]:
    out = [Scenario("PC", "PC", "ensemble", PC_T1, PC_T2, "Table IV (PC)")]
    lat = [("est", trained_s, "x5 estimate, trained model")]
    if paper_s is not None:
        lat.append(("paper", paper_s, paper_source))
    for tag, t2, source in lat:
        out.append(Scenario(f"X5 baseline @{tag}", "X5", "synchronous", X5_T1, t2, source))
        out.append(Scenario(f"X5 ensemble @{tag}", "X5", "ensemble", X5_T1, t2, source))
        out.append(Scenario(f"X5 TEDA @{tag}", "X5", "teda", X5_T1, t2, source))
    if only:
        out += extra_scenarios(paper_s, paper_source)
        out = [s for s in out + DIAGNOSTICS if any(s.name.startswith(o) or s.name == o for o in only)]
    return out


def with_m(scns: list[Scenario], m: float, overrides: list[str]) -> list[Scenario]:
    """Each ensembling scenario with its m: ``m``, or ``NAME=M`` from ``overrides``."""
    import dataclasses

    chosen: dict[str, float] = {}
    for item in overrides:
        name, sep, value = item.rpartition("=")
        if not sep or name not in {s.name for s in scns}:
            raise SystemExit(f"--m-for {item!r}: expected SCENARIO=M, SCENARIO one of {[s.name for s in scns]}")
        chosen[name] = float(value)
    return [dataclasses.replace(s, m=chosen.get(s.name, m)) if s.scheduler in ENSEMBLING else s for s in scns]


ENSEMBLING = ("ensemble", "teda", "age", "age+look")  # the schedulers that take an m

#: Not part of the comparison; run by name (``--scenarios "float sync"``) to tell what a
#: scheduler does to the policy without any latency: the float model, t1 = t2 = 0.
DIAGNOSTICS = [
    Scenario("float sync, no latency", "PC", "synchronous", 0.0, 0.0, "none (diagnostic)"),
    Scenario("float chunk, no latency", "PC", "chunk", 0.0, 0.0, "none (diagnostic)"),
    Scenario("float ensemble, no latency", "PC", "ensemble", 0.0, 0.0, "none (diagnostic)"),
]


def extra_scenarios(paper_s: float | None, paper_source: str) -> list[Scenario]:
    """Asynchronous schedulers beyond the paper's TEDA (``edgec.runtime.blending``), run by
    name (``--scenarios "X5 age+look @paper"``): ``age`` is ``AgeEnsemble(m, fade_out, smooth)``,
    ``xfade`` ``CrossFade(window)``; ``+look``: the policy gets the state expected when its
    chunk starts (``StateLookahead``) and the chunk is read as planned from there."""
    if paper_s is None:
        return []
    return [
        Scenario(f"X5 {name} @paper", "X5", name, X5_T1, paper_s, paper_source)
        for name in ("age", "age+look", "xfade", "xfade+look")
    ]


# ----------------------------------------------------------------------------- worker

_CACHE: dict = {}


def _session(path: str, qdq: bool):
    key = ("session", path)
    if key not in _CACHE:
        from edgec import ir as eir

        if qdq:  # basic optimizations only: dequantize -> float op -> quantize, as the BPU
            _CACHE[key] = eir.session(path, threads=1, optimize="basic")
        else:
            _CACHE[key] = eir.session(path, threads=1, inter_threads=1)
    return _CACHE[key]


def _policy(scn: Scenario, cfg: dict):
    from edgec.runtime import ArtifactPolicy, OnnxPolicy

    art = Path(cfg["artifact"])
    if scn.platform == "PC":
        return OnnxPolicy(_session(str(art / "model.onnx"), qdq=False))
    if cfg["x5_runner"] == "qdq":
        return OnnxPolicy(_session(str(art / "quantized.onnx"), qdq=True))
    key = ("intsim", str(art))
    if key not in _CACHE:
        from edgec.artifact import load_artifact

        _CACHE[key] = ArtifactPolicy(load_artifact(art).load_executable())
    return _CACHE[key]


def _robot(task: str, render: dict):
    from edgec.sim.aloha import RenderConfig
    from edgec.sim.robot import AlohaRobot

    key = ("robot", task, json.dumps(render, sort_keys=True))  # a robot per render setting
    if key not in _CACHE:
        _CACHE[key] = AlohaRobot(task, RenderConfig(**render))
    return _CACHE[key]


def run_episode(scn: Scenario, seed: int, cfg: dict, plot: str | None = None) -> dict:
    """One episode of ``scn`` from ``seed``: the robot's result plus the loop's figures."""
    from edgec.runtime import (
        TEDA,
        AgeEnsemble,
        ControlLoop,
        CrossFade,
        LoopConfig,
        StateLookahead,
        Synchronous,
        TemporalEnsemble,
        VirtualClock,
    )

    t0 = time.perf_counter()
    robot = _robot(cfg["task"], cfg["render"])
    robot.reset(seed)
    m = scn.m if scn.m is not None else cfg["m"]
    look = math.ceil((scn.t1 + scn.t2) / PERIOD_S - 1e-9) if scn.scheduler.endswith("+look") else 0
    scheduler = {
        "ensemble": lambda: TemporalEnsemble(m=m),
        "synchronous": lambda: Synchronous(),
        "chunk": lambda: Synchronous(actions_per_inference=cfg["chunk"]),
        "teda": lambda: TEDA(m=m),
        "age": lambda: AgeEnsemble(m=m, fade_out=cfg.get("fade_out", 0), smooth=cfg.get("smooth", 0)),
        "age+look": lambda: AgeEnsemble(
            m=m, fade_out=cfg.get("fade_out", 0), smooth=cfg.get("smooth", 0), lookahead=look
        ),
        "xfade": lambda: CrossFade(window=cfg.get("window", 4)),
        "xfade+look": lambda: CrossFade(window=cfg.get("window", 4), lookahead=look),
    }[scn.scheduler]()
    clock = VirtualClock(
        predict_s=scn.t2, observe_s=scn.t1, communicate_s=T3_S, execute_s=T4_S, on_advance=robot.advance
    )
    policy = StateLookahead(_policy(scn, cfg)) if look else _policy(scn, cfg)
    loop = ControlLoop(policy, scheduler, clock, robot, LoopConfig(keep_chunks=plot is not None))
    report = loop.run(cfg["steps"])
    s = report.summary()
    if plot:
        report.plot(plot, dims=cfg["plot_dims"])
    res = robot.result()
    res.update(
        {
            "scenario": scn.name,
            "m": m if scn.scheduler in ENSEMBLING else None,
            "steps": s["steps"],
            "time_per_step_s": s["time_per_step_s"],
            "t1_s": s["t1_s"],
            "t2_s": s["t2_s"],
            "t3_s": s["t3_s"],
            "t4_s": s["t4_s"],
            "predictions": s["predictions"],
            "dropped_actions": s["dropped_actions"],
            "underruns": s["underruns"],
            "mean_ensemble_size": s["mean_ensemble_size"],
            "delay_steps": s["delay_steps"],
            "mean_abs_jerk": s["smoothness"]["mean_abs_jerk"],
            "mean_abs_delta": s["smoothness"]["mean_abs_delta"],
            "faults": s["faults"],
            "wall_s": time.perf_counter() - t0,
        }
    )
    return res


def episode_job(scenario: dict, cfg: dict, plot: str | None = None, seed: int = 0) -> dict:
    """One episode as an :mod:`edgec.sweep` job: a function of the scenario, the config and
    the seed only (a worker keeps its sessions and simulator between episodes)."""
    return run_episode(Scenario(**scenario), seed, cfg, plot)


def episode_jobs(scns: list[Scenario], seeds: list[int], cfg: dict, plot_dir: Path | None = None) -> list:
    """One job per (seed, scenario), seed-major (a cut run still compares the scenarios on the
    same seeds); with ``plot_dir``, the first seed's episodes also plot their chunks there."""
    from edgec.sweep import Job

    jobs = []
    for seed in seeds:
        for scn in scns:
            slug = re.sub(r"[^A-Za-z0-9]+", "_", scn.name).strip("_")
            plot = str(plot_dir / f"chunks_{slug}.png") if plot_dir is not None and seed == seeds[0] else None
            jobs.append(Job(episode_job, {"scenario": scn.to_dict(), "cfg": cfg, "plot": plot}, seed))
    return jobs


def run_episodes(jobs: list, args: argparse.Namespace, path: Path, label) -> list[dict]:
    """Run ``jobs`` on the executor of ``args`` (``--executor``, ``--workers``, ``--address``),
    recording each episode in the JSON-lines file ``path`` as it finishes (``--resume``: the
    episodes already there are kept and not run again) and printing ``label(result)``;
    returns the episodes that ran to the end (a failed one is recorded with its error)."""
    from edgec.sweep import executor_from_args, run_sweep

    if not args.resume and path.exists():
        path.unlink()
    with executor_from_args(args) as executor:
        sweep = run_sweep(jobs, path, executor, describe=label)
    print(
        f"{sweep.ran} episodes run, {sweep.skipped} already in {path.name}, {len(sweep.failures)} failed, "
        f"{sweep.retried} run again after a worker died; {sweep.seconds:.1f} s ({executor.name} executor)",
        flush=True,
    )
    for failure in sweep.failures:
        print(f"  failed: {failure['job_params']['scenario']['name']} seed {failure['seed']}: {failure['job_error']}")
    return sweep.results


def describe_episode(res: dict) -> str:
    return (
        f"{res['scenario']:<18} seed {res['seed']}: max reward {res['max_reward']:.0f}, "
        f"{res['steps']} steps, {res['wall_s']:.1f} s"
    )


# ----------------------------------------------------------------------------- summary


def summarize(episodes: list[dict], scns: list[Scenario], task: str) -> list[dict]:
    rows = []
    for scn in scns:
        eps = [e for e in episodes if e["scenario"] == scn.name]
        if not eps:
            continue
        n = len(eps)
        success = [100.0 * sum(e["max_reward"] >= lvl for e in eps) / n for lvl in range(1, 5)]
        done = [e for e in eps if e["success"]]
        rows.append(
            {
                "scenario": scn.name,
                "platform": scn.platform,
                "scheduler": scn.scheduler,
                "t1_s": scn.t1,
                "t2_s": scn.t2,
                "latency_source": scn.latency_source,
                "m": scn.m,
                "episodes": n,
                "seeds": sorted(e["seed"] for e in eps),
                "success_pct": dict(zip(REWARD_NAMES[task], success)),
                "completion_time_s": float(np.mean([e["reached"]["4"]["time_s"] for e in done])) if done else None,
                "completion_steps": float(np.mean([e["reached"]["4"]["command"] for e in done])) if done else None,
                "mean_abs_jerk": float(np.mean([e["mean_abs_jerk"] for e in eps])),
                "time_per_step_s": float(np.mean([e["time_per_step_s"] for e in eps])),
                "predictions_per_episode": float(np.mean([e["predictions"] for e in eps])),
                "dropped_per_episode": float(np.mean([e["dropped_actions"] for e in eps])),
                "delay_steps_mean": float(np.mean([e["delay_steps"]["mean"] for e in eps])),
                "wall_s_per_episode": float(np.mean([e["wall_s"] for e in eps])),
                "max_reward_counts": [sum(int(e["max_reward"]) == lvl for e in eps) for lvl in range(5)],
            }
        )
    return rows


def markdown(rows: list[dict], task: str) -> str:
    names = REWARD_NAMES[task]
    head = (
        ["scenario", "t2 (s)", "latency from", "m", "n"]
        + [f"{i + 1}: {n}" for i, n in enumerate(names)]
        + ["completion (s)", "completion (steps)", "mean abs jerk", "time/step (s)"]
    )
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        ct = "-" if r["completion_time_s"] is None else f"{r['completion_time_s']:.2f}"
        cs = "-" if r["completion_steps"] is None else f"{r['completion_steps']:.0f}"
        cells = [
            r["scenario"],
            f"{r['t2_s']:.4f}",
            r["latency_source"],
            "-" if r["m"] is None else f"{r['m']:g}",
            str(r["episodes"]),
        ]
        cells += [f"{v:.0f}" for v in r["success_pct"].values()]
        cells += [ct, cs, f"{r['mean_abs_jerk']:.2e}", f"{r['time_per_step_s']:.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "| scenario | t1 + t2 (s) | predictions / episode | dropped actions / episode | "
        "D (steps, mean) | wall s / episode |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['scenario']} | {r['t1_s'] + r['t2_s']:.4f} | {r['predictions_per_episode']:.0f} | "
            f"{r['dropped_per_episode']:.0f} | {r['delay_steps_mean']:.1f} | {r['wall_s_per_episode']:.1f} |"
        )
    lines += ["", "| scenario | max reward 0 | 1 | 2 | 3 | 4 |", "|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['scenario']} | " + " | ".join(str(c) for c in r["max_reward_counts"]) + " |")
    return "\n".join(lines) + "\n"


def plot_success(rows: list[dict], task: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = REWARD_NAMES[task]
    fig, ax = plt.subplots(figsize=(10, 3.4))
    width = 0.8 / max(len(rows), 1)
    for i, r in enumerate(rows):
        x = np.arange(len(names)) + (i - (len(rows) - 1) / 2) * width
        ax.bar(x, list(r["success_pct"].values()), width, label=f"{r['scenario']} (t2 {r['t2_s']:.3f} s)")
    ax.set_xticks(np.arange(len(names)), [f"{i + 1}: {n}" for i, n in enumerate(names)])
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{task}: subtasks reached, {rows[0]['episodes'] if rows else 0} episodes per scenario")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ----------------------------------------------------------------------------- main


def add_episode_args(ap: argparse.ArgumentParser, *, seed: int, episodes: int, steps: int) -> None:
    """The options every script that runs episodes takes (with its own defaults)."""
    ap.add_argument("--task", default="transfer_cube")
    ap.add_argument("--artifact", required=True, help="x5 artifact of the trained policy (deploy.py)")
    ap.add_argument("--seed", type=int, default=seed, help="first seed (demonstrations: 0-49)")
    ap.add_argument("--episodes", type=int, default=episodes)
    ap.add_argument("--steps", type=int, default=steps, help="control steps per episode")
    ap.add_argument("--x5-runner", choices=("qdq", "intsim"), default="intsim")
    ap.add_argument(
        "--data",
        default=None,
        help="the demonstrations (their meta.json gives the render settings; default examples/aloha/data/TASK)",
    )
    ap.add_argument("--resume", action="store_true", help="keep the episodes of OUT/episodes.jsonl, run the rest")
    add_executor_arguments(ap)
    ap.add_argument("--out", required=True)


def episode_config(args: argparse.Namespace, m: float, plot_dims: list[int] | None = None) -> dict:
    """What :func:`run_episode` needs besides the scenario and the seed (paths absolute: a
    worker of another executor may run elsewhere)."""
    return {
        "task": args.task,
        "artifact": str(Path(args.artifact).resolve()),
        "x5_runner": args.x5_runner,
        "steps": args.steps,
        "m": m,
        "render": read_render(args.data, args.task),
        "plot_dims": plot_dims or [],
        "chunk": chunk_size(args.artifact),
        "fade_out": getattr(args, "fade_out", 0),
        "smooth": getattr(args, "smooth", 0),
        "window": getattr(args, "window", 4),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_episode_args(ap, seed=1000, episodes=25, steps=300)
    ap.add_argument("--paper-artifact", default=None, help="x5 artifact of zoo:act (its latency)")
    ap.add_argument(
        "--paper-latency",
        type=float,
        default=None,
        help="latency of the paper-size ACT when there is no --paper-artifact",
    )
    ap.add_argument("--m", type=float, default=0.01, help="ensemble weight exp(-m i)")
    ap.add_argument(
        "--m-for",
        action="append",
        default=[],
        metavar="SCENARIO=M",
        help="another m for one scenario (its full name), e.g. 'X5 TEDA @paper=1.0'",
    )
    ap.add_argument(
        "--scenarios", nargs="*", default=None, help="run only these (name prefixes; also the diagnostics, DIAGNOSTICS)"
    )
    ap.add_argument(
        "--plot-dims",
        type=int,
        nargs="*",
        default=[7, 8, 9, 13],
        help="action dims in the chunk plots (default: right arm waist, shoulder, elbow, gripper)",
    )
    ap.add_argument("--fade-out", type=int, default=0, help="AgeEnsemble's fade-out (steps; scenarios 'X5 age...')")
    ap.add_argument("--smooth", type=int, default=0, help="AgeEnsemble's smoothing half-width (steps)")
    ap.add_argument("--window", type=int, default=4, help="CrossFade's window (steps; scenarios 'X5 xfade...')")
    args = ap.parse_args(argv)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    trained_s = artifact_latency(args.artifact)
    if trained_s is None:
        raise SystemExit(f"{args.artifact}: no predicted_latency_ms in program.json (compile for x5)")
    paper_s, paper_source = None, ""
    if args.paper_artifact:
        paper_s = artifact_latency(args.paper_artifact)
        paper_source = f"x5 estimate, zoo:act ({Path(args.paper_artifact).name})"
    if paper_s is None and args.paper_latency is not None:
        paper_s, paper_source = args.paper_latency, "given (--paper-latency)"
    scns = with_m(scenarios(trained_s, paper_s, paper_source, args.scenarios), args.m, args.m_for)
    cfg = episode_config(args, args.m, args.plot_dims)
    seeds = list(range(args.seed, args.seed + args.episodes))
    jobs = episode_jobs(scns, seeds, cfg, out.resolve())
    print(
        f"{len(jobs)} episodes ({len(scns)} scenarios x {len(seeds)} seeds); "
        f"trained-model latency {trained_s:.4f} s, paper-size {paper_s}",
        flush=True,
    )
    t0 = time.perf_counter()
    done = run_episodes(jobs, args, out / "episodes.jsonl", describe_episode)
    rows = summarize(done, scns, args.task)
    result = {
        "task": args.task,
        "artifact": str(args.artifact),
        "x5_runner": args.x5_runner,
        "period_s": PERIOD_S,
        "t3_s": T3_S,
        "t4_s": T4_S,
        "steps": args.steps,
        "m": args.m,
        "seeds": seeds,
        "render": cfg["render"],
        "scenarios": [s.to_dict() for s in scns],
        "rows": rows,
        "wall_s": time.perf_counter() - t0,  # this invocation (a --resume: only its part)
        "episodes_wall_s": float(sum(e["wall_s"] for e in done)),  # every episode, summed over workers
    }
    (out / "results.json").write_text(json.dumps(result, indent=1) + "\n")
    (out / "results.md").write_text(markdown(rows, args.task))
    if rows:
        plot_success(rows, args.task, out / "success.png")
    print(markdown(rows, args.task))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
