"""Run a compiled LeRobot policy (or the LeRobot policy itself) under TEDA in a control loop.

    python examples/lerobot/run_loop.py out/lerobot/act-x5 --steps 40
    python examples/lerobot/run_loop.py out/lerobot/act --steps 40          # the PC baseline
    python examples/lerobot/run_loop.py out/lerobot/dp-x5 --denoise 10 --scheduler DDIM

POLICY is what ``edgec.load`` opens (an artifact, or a Diffusion Policy deployment: the
runtime runs its denoising loop) or a LeRobot checkpoint directory (the policy object itself,
run on this PC). The loop runs on a virtual clock at 50 Hz with the X5's predicted latency
(``Predicted``; the baseline gets ``--baseline-latency``). ``--robot aloha`` drives the
MuJoCo ALOHA transfer-cube task (the ``sim`` extra; a policy with a 240x320 ``top`` camera
and 14 joints); the default robot feeds random observations of the policy's shapes.
Prints the loop's summary as JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import edgec
from edgec.runtime import TEDA, ControlLoop, Predicted, VirtualClock


class RandomRobot:
    """Observations of the given shapes (states N(0, 1), images uniform in [0, 1])."""

    def __init__(self, shapes: dict[str, tuple[int, ...]], seed: int = 0) -> None:
        self.shapes, self.rng, self.commands = shapes, np.random.default_rng(seed), 0

    def observe(self) -> dict:
        return {
            k: (self.rng.random(s, dtype=np.float32) if len(s) == 3 else self.rng.standard_normal(s).astype(np.float32))
            for k, s in self.shapes.items()
        }

    def act(self, action: np.ndarray) -> None:
        self.commands += 1


class LeRobotAloha:
    """edgec's ALOHA robot with LeRobot's feature names."""

    def __init__(self, seed: int) -> None:
        from edgec.sim.robot import AlohaRobot

        self.robot = AlohaRobot("transfer_cube")
        self.robot.reset(seed)
        self.advance, self.act, self.done = self.robot.advance, self.robot.act, self.robot.done

    def observe(self) -> dict:
        obs = self.robot.observe()
        return {"observation.state": obs["qpos"], "observation.images.top": obs["image"][0]}


def load(path: Path, args: argparse.Namespace):
    """(policy, feature shapes without the batch axis, latency model)."""
    if (path / "config.json").is_file() and (path / "model.safetensors").is_file():
        from edgec.frontends.lerobot.checkpoint import load_policy, read_checkpoint

        policy = load_policy(read_checkpoint(path))
        shapes = {k: tuple(f.shape) for k, f in policy.config.input_features.items()}
        return policy, shapes, args.baseline_latency
    loaded = edgec.load(path)
    if hasattr(loaded, "policy"):  # a Diffusion Policy deployment
        policy = loaded.policy(steps=args.denoise, scheduler=args.scheduler)
        shapes = {k: tuple(s[2:]) for k, s in policy.encoder.shapes.items()}
        return policy, shapes, Predicted()
    shapes = {k: tuple(v[1:]) for k, v in loaded.program["inputs"].items()}
    return loaded, shapes, Predicted()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("policy", type=Path)
    parser.add_argument("--steps", type=int, default=40, help="control steps")
    parser.add_argument("--robot", choices=["random", "aloha"], default="random")
    parser.add_argument("--denoise", type=int, help="denoising steps (Diffusion Policy) [default: the deployment's]")
    parser.add_argument("--scheduler", choices=["DDPM", "DDIM"], help="Diffusion Policy's scheduler")
    parser.add_argument("--baseline-latency", type=float, default=0.05, help="seconds per LeRobot chunk")
    parser.add_argument("--m", type=float, default=0.01, help="TEDA's ensemble weight")
    args = parser.parse_args()
    policy, shapes, latency = load(args.policy, args)
    robot = LeRobotAloha(seed=0) if args.robot == "aloha" else RandomRobot(shapes)
    report = ControlLoop(policy, TEDA(m=args.m), VirtualClock(predict_s=latency, execute_s=0.02), robot).run(args.steps)
    summary = report.summary()
    print(
        json.dumps({k: summary[k] for k in ("exit", "steps", "predictions", "t2_s", "delay_steps", "dropped_actions")})
    )


if __name__ == "__main__":
    main()
