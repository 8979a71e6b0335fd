"""LeRobot policies at their default configs, from checkpoint to X5: the acceptance figures.

    python benchmarks/lerobot_policies.py --out /tmp/lerobot-bench [--only act|diffusion]
        [--observations N] [--steps 10,20,100] [--reuse]

* ACT (``ACTConfig()`` defaults; ALOHA's features: state 14, one 480x640 camera, action 14):
  the float export against ``predict_action_chunk`` (max abs over 10 inputs), then
  ``edgec compile lerobot:DIR --target x5``: BPU subgraphs, CPU ops, transfers, latency.
* Diffusion Policy (``DiffusionConfig()`` defaults, PushT-like features: state 2, one 96x96
  camera, action 2): the deployment's float loop against LeRobot's inference with the same
  noise (DDPM and DDIM), the int16 deployment's chunk error against the float loop with the
  same noise for 10, 20 and 100 steps of each scheduler, the predicted X5 latency per chunk by
  part, and a TEDA loop on the virtual clock with the predicted latency.

Random weights (LeRobot's own initialisation, random normalization statistics): the figures
are placement, latency and numerical agreement, not task success. One JSON line per figure.
Needs the ``lerobot`` extra.
"""

from __future__ import annotations

import argparse
import gc
import json
import time
from pathlib import Path

import numpy as np


def emit(**row) -> None:
    print(json.dumps(row), flush=True)


def act(out: Path, image: tuple[int, int]) -> None:
    from edgec import compile_model
    from edgec.frontends.lerobot.act import example_inputs
    from edgec.frontends.lerobot.checkpoint import load_policy, read_checkpoint
    from edgec.frontends.lerobot.export import resolve_lerobot
    from edgec.frontends.lerobot.fixtures import make_checkpoint
    from edgec.ir import session

    directory = out / "act" / "pretrained_model"
    if not (directory / "model.safetensors").exists():
        make_checkpoint("act", directory, image=image)
    start = time.perf_counter()
    onnx = resolve_lerobot(f"lerobot:{directory}")
    export_s = time.perf_counter() - start
    policy = load_policy(read_checkpoint(directory))
    ort = session(onnx)
    worst = 0.0
    for seed in range(10):
        inputs = example_inputs(policy, seed=seed)
        expected = policy.predict_action_chunk(dict(inputs)).numpy()
        got = ort.run(None, {k: v.numpy() for k, v in inputs.items()})[0]
        worst = max(worst, float(np.abs(got - expected).max()))
    emit(
        model="lerobot_act_default",
        figure="float_export_vs_predict_action_chunk",
        max_abs=worst,
        inputs=10,
        export_s=export_s,
    )
    start = time.perf_counter()
    artifact = compile_model(f"lerobot:{directory}", "x5", out / "act-x5", calibration="random")
    report = artifact.report
    emit(
        model="lerobot_act_default",
        figure="x5_compile",
        image=list(image),
        bpu_subgraphs=report["bpu"]["subgraphs"],
        cpu_ops=report["cpu"]["ops"],
        transfers=report["transfers"]["count"],
        latency_ms=report["latency_ms"],
        compile_s=time.perf_counter() - start,
    )


def diffusion(out: Path, observations: int, steps_list: tuple[int, ...], reuse: bool) -> None:
    import torch

    import edgec
    from edgec.frontends.lerobot.checkpoint import load_policy, read_checkpoint
    from edgec.frontends.lerobot.deploy import compile_diffusion
    from edgec.frontends.lerobot.fixtures import make_checkpoint
    from edgec.runtime import TEDA, ControlLoop, LeRobotPolicy, Predicted, VirtualClock

    directory = out / "diffusion" / "pretrained_model"
    if not (directory / "model.safetensors").exists():
        make_checkpoint("diffusion", directory, image=(96, 96), state_dim=2, action_dim=2)
    spec, deployment = f"lerobot:{directory}", out / "diffusion-x5"
    if not (reuse and (deployment / "diffusion.json").is_file()):
        start = time.perf_counter()
        compile_diffusion(spec, "x5", deployment, calibration="random")
        emit(model="lerobot_diffusion_default", figure="x5_compile", compile_s=time.perf_counter() - start)
    dep = edgec.load(deployment)
    for part in ("encoder", "unet"):
        report = dep.encoder.report if part == "encoder" else dep.unet.report
        emit(
            model="lerobot_diffusion_default",
            figure=f"{part}_placement",
            bpu_subgraphs=report["bpu"]["subgraphs"],
            cpu_ops=report["cpu"]["ops"],
            transfers=report["transfers"]["count"],
            latency_ms=report["latency_ms"],
        )
    policy = load_policy(read_checkpoint(directory))
    rng = np.random.default_rng(0)
    obs = [
        {
            "observation.state": rng.standard_normal(2).astype(np.float32),
            "observation.images.top": rng.random((3, 96, 96), dtype=np.float32),
        }
        for _ in range(observations)
    ]

    def torch_noise(shape):
        return torch.randn(shape).numpy()

    from lerobot.policies.diffusion.modeling_diffusion import _make_noise_scheduler

    c = policy.config
    for scheduler in ("DDPM", "DDIM"):
        policy.diffusion.noise_scheduler = _make_noise_scheduler(
            scheduler,
            num_train_timesteps=c.num_train_timesteps,
            beta_start=c.beta_start,
            beta_end=c.beta_end,
            beta_schedule=c.beta_schedule,
            clip_sample=c.clip_sample,
            clip_sample_range=c.clip_sample_range,
            prediction_type=c.prediction_type,
        )
        baseline = LeRobotPolicy(policy)
        ours = dep.policy(precision="float", scheduler=scheduler, noise=torch_noise)
        worst = 0.0
        for seed, o in enumerate(obs):
            torch.manual_seed(seed)
            expected = baseline(o)
            torch.manual_seed(seed)
            worst = max(worst, float(np.abs(ours(o) - expected).max()))
            baseline.reset()
            ours.reset()
        emit(
            model="lerobot_diffusion_default",
            figure="float_deployment_vs_lerobot",
            scheduler=scheduler,
            steps=dep.loop.num_inference_steps,
            max_abs=worst,
            observations=len(obs),
        )
    del policy, baseline  # LeRobot's copy of the weights: the simulator needs the memory
    gc.collect()
    for steps in steps_list:
        for scheduler in ("DDIM", "DDPM"):
            errors, scales, start = [], [], time.perf_counter()
            for seed, o in enumerate(obs):
                chunks = {}
                for precision in ("float", "artifact"):
                    chunks[precision] = dep.policy(steps=steps, scheduler=scheduler, precision=precision, seed=seed)(o)
                errors.append(float(np.abs(chunks["artifact"] - chunks["float"]).max()))
                scales.append(float(np.abs(chunks["float"]).max()))
            emit(
                model="lerobot_diffusion_default",
                figure="int16_chunk_error_vs_float",
                scheduler=scheduler,
                steps=steps,
                max_abs=max(errors),
                mean_max_abs=float(np.mean(errors)),
                float_chunk_max_abs=max(scales),
                observations=len(obs),
                latency_ms=dep.latency_ms(steps),
                host_s=time.perf_counter() - start,
            )

    class Robot:
        def observe(self):
            return obs[0]

        def act(self, action):
            assert np.isfinite(action).all()

    loop_policy = dep.policy(steps=10, scheduler="DDIM")
    report = ControlLoop(loop_policy, TEDA(m=0.01), VirtualClock(predict_s=Predicted(), execute_s=0.1), Robot()).run(20)
    summary = report.summary()
    emit(
        model="lerobot_diffusion_default",
        figure="teda_loop",
        steps=10,
        scheduler="DDIM",
        exit=summary["exit"],
        predictions=summary["predictions"],
        t2_s=summary["t2_s"],
        delay_steps=summary["delay_steps"],
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("/tmp/edgec-lerobot-bench"))
    parser.add_argument("--only", choices=["act", "diffusion"])
    parser.add_argument("--act-image", default="480x640", help="ACT camera HxW")
    parser.add_argument("--observations", type=int, default=2, help="observations per Diffusion figure")
    parser.add_argument("--steps", default="10,20,100", help="denoising steps of the int16 chunk-error figures")
    parser.add_argument("--reuse", action="store_true", help="keep a Diffusion deployment already in OUT")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.only in (None, "act"):
        height, width = (int(v) for v in args.act_image.split("x"))
        act(args.out, (height, width))
    if args.only in (None, "diffusion"):
        diffusion(args.out, args.observations, tuple(int(v) for v in args.steps.split(",")), args.reuse)


if __name__ == "__main__":
    main()
