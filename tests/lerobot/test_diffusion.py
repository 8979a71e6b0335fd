"""Diffusion Policy from a LeRobot checkpoint: a deployment of two artifacts whose float loop
equals LeRobot's inference with the same noise, run by the runtime as a chunking policy."""

from __future__ import annotations

import json

import numpy as np
import pytest
from lerobot_helpers import needs_lerobot, random_observation

pytestmark = needs_lerobot


@pytest.fixture(scope="module")
def deployment(diffusion_checkpoint, tmp_path_factory):
    from edgec.frontends.lerobot.deploy import compile_diffusion

    out = tmp_path_factory.mktemp("deploy") / "dp-x5"
    compile_diffusion(f"lerobot:{diffusion_checkpoint}", "x5", out, calibration="random")
    return out


def _scheduler(policy, kind):
    from lerobot.policies.diffusion.modeling_diffusion import _make_noise_scheduler

    c = policy.config
    return _make_noise_scheduler(
        kind,
        num_train_timesteps=c.num_train_timesteps,
        beta_start=c.beta_start,
        beta_end=c.beta_end,
        beta_schedule=c.beta_schedule,
        clip_sample=c.clip_sample,
        clip_sample_range=c.clip_sample_range,
        prediction_type=c.prediction_type,
    )


@pytest.mark.parametrize("scheduler", ["DDPM", "DDIM"])
def test_float_deployment_equals_lerobot_with_the_same_noise(diffusion_checkpoint, deployment, scheduler):
    import torch

    import edgec
    from edgec.frontends.lerobot.checkpoint import load_policy, read_checkpoint
    from edgec.runtime import LeRobotPolicy

    policy = load_policy(read_checkpoint(diffusion_checkpoint))
    policy.diffusion.noise_scheduler = _scheduler(policy, scheduler)
    baseline = LeRobotPolicy(policy)
    noise = lambda shape: torch.randn(shape).numpy()  # noqa: E731 - LeRobot's draws, in its order
    ours = edgec.load(deployment).policy(precision="float", scheduler=scheduler, noise=noise)
    rng = np.random.default_rng(1)
    worst = 0.0
    for seed in range(10):
        obs = random_observation(rng, 2)
        torch.manual_seed(seed)
        expected = baseline(obs)
        torch.manual_seed(seed)
        got = ours(obs)
        assert got.shape == expected.shape == (4, 2)
        worst = max(worst, float(np.abs(got - expected).max()))
        baseline.reset()
        ours.reset()
    assert worst <= 1e-4, worst


def test_deployment_parts_place_fully_and_latency_adds_up(deployment):
    import edgec

    info = json.loads((deployment / "diffusion.json").read_text())
    for part in ("encoder", "unet"):
        report = json.loads((deployment / part / "report.json").read_text())
        assert report["bpu"]["subgraphs"] == 1 and report["transfers"]["count"] == 0, part
    latency = edgec.load(deployment).latency_ms(steps=20)
    assert latency["chunk_ms"] == pytest.approx(
        latency["encoder_ms"] + 20 * latency["unet_step_ms"] + latency["loop_cpu_ms"]
    )
    assert latency["loop_cpu_ms"] > 0 and info["latency_ms"]["steps"] == 10


def test_int16_chunk_error_against_the_float_loop(deployment):
    import edgec

    dep = edgec.load(deployment)
    obs = random_observation(np.random.default_rng(2), 2)
    for scheduler in ("DDIM", "DDPM"):
        chunks = {p: dep.policy(steps=4, scheduler=scheduler, precision=p, seed=3)(obs) for p in ("float", "artifact")}
        error = float(np.abs(chunks["artifact"] - chunks["float"]).max())
        scale = float(np.abs(chunks["float"]).max())
        assert np.isfinite(error) and error < 0.05 * max(scale, 1.0), (scheduler, error, scale)


def test_policies_of_a_deployment_share_its_loaded_parts(deployment):
    import edgec

    dep = edgec.load(deployment)
    first, other = dep.policy(steps=2), dep.policy(steps=3, scheduler="DDIM")
    assert first.unet is other.unet and first.encoder is other.encoder
    assert dep.policy(precision="float").unet is not first.unet


def test_teda_runs_the_deployment_with_its_predicted_latency(deployment):
    import edgec
    from edgec.runtime import TEDA, ControlLoop, Predicted, VirtualClock

    dep = edgec.load(deployment)

    class Robot:
        rng = np.random.default_rng(0)

        def observe(self):
            return random_observation(self.rng, 2)

        def act(self, action):
            assert action.shape == (2,) and np.isfinite(action).all()

    policy = dep.policy(steps=2, scheduler="DDIM")
    report = ControlLoop(policy, TEDA(m=0.01), VirtualClock(predict_s=Predicted(), execute_s=0.02), Robot()).run(6)
    summary = report.summary()
    assert summary["exit"] == "completed" and summary["predictions"] >= 2
    assert summary["t2_s"] == pytest.approx(dep.latency_ms(steps=2)["chunk_ms"] / 1e3)


def test_compile_command_writes_a_deployment(diffusion_checkpoint, tmp_path, capsys):
    from edgec.cli import main

    out = tmp_path / "dp"
    args = ["compile", f"lerobot:{diffusion_checkpoint}", "-o", str(out), "-q", "--set", "diffusion.steps=5"]
    with pytest.raises(SystemExit) as exit_:
        main([*args, "--set", "diffusion.scheduler=ddim"])
    assert exit_.value.code == 0
    assert "5 x UNet step" in capsys.readouterr().out
    info = json.loads((out / "diffusion.json").read_text())
    assert info["loop"]["num_inference_steps"] == 5 and info["loop"]["scheduler"] == "DDIM"
    with pytest.raises(SystemExit) as exit_:
        main([*args, "--set", "diffusion.steps=500"])
    assert exit_.value.code == 2
    assert "inference steps must be an integer in 1..100" in capsys.readouterr().err
