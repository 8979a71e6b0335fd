"""Diffusion Policy as two graphs and a loop.

* the **encoder** (run once per chunk): the observation history, normalized, through the RGB
  encoder(s) into the global conditioning vector; inputs ``observation.state``
  [1, n_obs_steps, state_dim], ``observation.images.<camera>`` [1, n_obs_steps, 3, H, W]
  (floats in [0, 1]), output ``global_cond``;
* the **UNet step** (run N times): ``sample`` [1, horizon, action_dim], ``timestep_embedding``
  [1, diffusion_step_embed_dim] (the sinusoidal embedding of the timestep, computed by the
  loop on the CPU: sin/cos of a few hundred numbers, exact in float, where the BPU would need
  an int16 sine of arguments up to 1e3), ``global_cond`` -> ``noise`` (the UNet's prediction);
* the **loop** (:mod:`edgec.runtime.diffusion`): DDPM or DDIM steps between UNet calls, then
  the action slice and the unnormalization, on the CPU.

:func:`loop_config` is what the runtime needs to run the loop as LeRobot does.
"""

from __future__ import annotations

from typing import Any

from edgec.frontends.lerobot.act import OBS_ENV, OBS_STATE
from edgec.frontends.lerobot.normalize import normalize, statistics

ENCODER_OUTPUT = "global_cond"
UNET_INPUTS = ("sample", "timestep_embedding", "global_cond")
UNET_OUTPUT = "noise"


def encoder_input_names(policy: Any) -> list[str]:
    config = policy.config
    names = [OBS_STATE, *config.image_features]
    if config.env_state_feature:
        names.append(OBS_ENV)
    return names


def encoder_module(policy: Any) -> Any:
    """``(*observations) -> global_cond``: LeRobot's normalization and
    ``DiffusionModel._prepare_global_conditioning``."""
    import torch

    names = encoder_input_names(policy)
    images = list(policy.config.image_features)

    class DiffusionEncoder(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.policy = policy

        def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
            batch = {n: normalize(self.policy.normalize_inputs, n, x) for n, x in zip(names, inputs)}
            if images:
                batch["observation.images"] = torch.stack([batch[k] for k in images], dim=-4)
            return self.policy.diffusion._prepare_global_conditioning(batch)

    return DiffusionEncoder().eval()


def unet_step_module(policy: Any) -> Any:
    """``(sample, timestep_embedding, global_cond) -> noise``: LeRobot's
    ``DiffusionConditionalUnet1d.forward`` with the sinusoidal embedding given as an input."""
    import torch

    unet = policy.diffusion.unet

    class UNetStep(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.unet = unet
            self.time_mlp = torch.nn.Sequential(*list(unet.diffusion_step_encoder)[1:])

        def forward(self, sample: torch.Tensor, embedding: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
            x = sample.transpose(1, 2)
            feature = torch.cat([self.time_mlp(embedding), global_cond], dim=-1)
            skips = []
            for resnet, resnet2, downsample in self.unet.down_modules:
                x = resnet2(resnet(x, feature), feature)
                skips.append(x)
                x = downsample(x)
            for module in self.unet.mid_modules:
                x = module(x, feature)
            for resnet, resnet2, upsample in self.unet.up_modules:
                x = torch.cat((x, skips.pop()), dim=1)
                x = upsample(resnet2(resnet(x, feature), feature))
            return self.unet.final_conv(x).transpose(1, 2)

    return UNetStep().eval()


def global_cond_dim(policy: Any) -> int:
    unet = policy.diffusion.unet
    return unet.down_modules[0][0].cond_encoder[-1].in_features - policy.config.diffusion_step_embed_dim


def encoder_example(policy: Any, seed: int = 0) -> dict[str, Any]:
    import torch

    generator = torch.Generator().manual_seed(seed)
    config, inputs = policy.config, {}
    for name in encoder_input_names(policy):
        shape = (1, config.n_obs_steps, *config.input_features[name].shape)
        random = torch.rand if name in config.image_features else torch.randn
        inputs[name] = random(shape, generator=generator)
    return inputs


def unet_example(policy: Any, seed: int = 0) -> dict[str, Any]:
    import torch

    generator = torch.Generator().manual_seed(seed)
    config = policy.config
    action_dim = config.output_features["action"].shape[0]
    return {
        "sample": torch.randn((1, config.horizon, action_dim), generator=generator),
        "timestep_embedding": torch.randn((1, config.diffusion_step_embed_dim), generator=generator),
        "global_cond": torch.randn((1, global_cond_dim(policy)), generator=generator),
    }


def loop_config(policy: Any) -> dict[str, Any]:
    """The denoising loop as LeRobot runs it: the scheduler's settings, the slice of the horizon
    that is returned, and the action statistics for the unnormalization."""
    config = policy.config
    scheduler = policy.diffusion.noise_scheduler.config
    return {
        "scheduler": config.noise_scheduler_type,
        "num_train_timesteps": int(scheduler.num_train_timesteps),
        "num_inference_steps": int(policy.diffusion.num_inference_steps),
        "beta_start": float(scheduler.beta_start),
        "beta_end": float(scheduler.beta_end),
        "beta_schedule": str(scheduler.beta_schedule),
        "clip_sample": bool(scheduler.clip_sample),
        "clip_sample_range": float(scheduler.clip_sample_range),
        "prediction_type": str(scheduler.prediction_type),
        "horizon": int(config.horizon),
        "n_obs_steps": int(config.n_obs_steps),
        "n_action_steps": int(config.n_action_steps),
        "action_dim": int(config.output_features["action"].shape[0]),
        "embedding_dim": int(config.diffusion_step_embed_dim),
        "action_stats": statistics(policy.unnormalize_outputs, "action"),
    }
