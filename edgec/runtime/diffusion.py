"""The denoising loop of a Diffusion Policy, run by the runtime between UNet calls.

LeRobot (through diffusers) runs ``conditional_sample``: a Gaussian sample [1, horizon,
action_dim], then for each timestep of the scheduler the UNet's noise prediction and one
scheduler step. :class:`DenoisingLoop` does the same in numpy, DDPM (``fixed_small``
variance, "leading" timestep spacing) and DDIM (eta 0, ``set_alpha_to_one``), with the
scheduler's own ``alphas_cumprod`` table; the number of steps is a parameter. Noise comes
from a callable ``shape -> array`` drawn in diffusers' order (the initial sample, then one
draw per DDPM step with t > 0), so a test can feed LeRobot and the loop the same noise.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from edgec.errors import RuntimeConfigError

Noise = Callable[[tuple[int, ...]], np.ndarray]
UNet = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
SCHEDULERS = ("DDPM", "DDIM")


def timestep_embedding(t: int, dim: int) -> np.ndarray:
    """LeRobot's ``DiffusionSinusoidalPosEmb`` of timestep ``t``: [1, dim] float32."""
    half = dim // 2
    scale = math.log(10000) / (half - 1)
    freqs = np.exp(np.arange(half, dtype=np.float32) * np.float32(-scale)).astype(np.float32)
    arg = np.float32(t) * freqs
    return np.concatenate([np.sin(arg), np.cos(arg)])[None].astype(np.float32)


@dataclass(frozen=True)
class DenoisingConfig:
    """The scheduler and the chunk: what ``diffusion.json`` holds (see the LeRobot frontend)."""

    scheduler: str
    alphas_cumprod: tuple[float, ...]
    num_inference_steps: int
    clip_sample: bool
    clip_sample_range: float
    prediction_type: str
    horizon: int
    n_obs_steps: int
    n_action_steps: int
    action_dim: int
    embedding_dim: int
    action_stats: Mapping[str, Any]

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DenoisingConfig:
        try:
            config = cls(**{f: data[f] for f in cls.__dataclass_fields__})
        except KeyError as exc:
            raise RuntimeConfigError(f"diffusion loop config lacks {exc.args[0]!r}") from None
        config.check_steps(config.num_inference_steps, config.scheduler)
        return config

    @property
    def num_train_timesteps(self) -> int:
        return len(self.alphas_cumprod)

    def check_steps(self, steps: int, scheduler: str) -> None:
        if scheduler not in SCHEDULERS:
            raise RuntimeConfigError(f"scheduler {scheduler!r} is not one of {', '.join(SCHEDULERS)}")
        if not isinstance(steps, int) or not 1 <= steps <= self.num_train_timesteps:
            raise RuntimeConfigError(
                f"inference steps must be an integer in 1..{self.num_train_timesteps}, not {steps}"
            )
        if self.prediction_type not in ("epsilon", "sample"):
            raise RuntimeConfigError(f"prediction type {self.prediction_type!r} is not supported (epsilon, sample)")


class DenoisingLoop:
    """``run(global_cond, unet)``: the action chunk [n_action_steps, action_dim], unnormalized."""

    def __init__(self, config: DenoisingConfig) -> None:
        self.config = config
        self.alphas = np.asarray(config.alphas_cumprod, dtype=np.float64)

    def timesteps(self, steps: int) -> list[int]:
        """diffusers' "leading" spacing: ``arange(steps) * (T // steps)``, descending."""
        ratio = self.config.num_train_timesteps // steps
        return [int(t) for t in (np.arange(steps) * ratio)[::-1]]

    def run(
        self,
        global_cond: np.ndarray,
        unet: UNet,
        *,
        steps: int | None = None,
        scheduler: str | None = None,
        noise: Noise | None = None,
        seed: int = 0,
    ) -> np.ndarray:
        config = self.config
        steps = config.num_inference_steps if steps is None else steps
        scheduler = scheduler or config.scheduler
        config.check_steps(steps, scheduler)
        if noise is None:
            rng = np.random.default_rng(seed)

            def noise(shape: tuple[int, ...]) -> np.ndarray:
                return rng.standard_normal(shape).astype(np.float32)

        shape = (1, config.horizon, config.action_dim)
        sample = np.asarray(noise(shape), dtype=np.float32).reshape(shape)
        ratio = config.num_train_timesteps // steps
        for t in self.timesteps(steps):
            output = np.asarray(unet(sample, timestep_embedding(t, config.embedding_dim), global_cond), np.float32)
            sample = self._step(scheduler, output.reshape(shape), t, t - ratio, sample, noise)
        start = config.n_obs_steps - 1
        actions = sample[0, start : start + config.n_action_steps]
        return unnormalize(actions, config.action_stats)

    def _step(self, scheduler: str, output: np.ndarray, t: int, prev: int, sample: np.ndarray, noise: Noise):
        config = self.config
        alpha_t = self.alphas[t]
        alpha_prev = self.alphas[prev] if prev >= 0 else 1.0
        if config.prediction_type == "epsilon":
            x0 = (sample - (1 - alpha_t) ** 0.5 * output) / alpha_t**0.5
            eps = output
        else:
            x0 = output
            eps = (sample - alpha_t**0.5 * x0) / (1 - alpha_t) ** 0.5
        if config.clip_sample:
            x0 = np.clip(x0, -config.clip_sample_range, config.clip_sample_range)
        if scheduler == "DDIM":
            return (alpha_prev**0.5 * x0 + (1 - alpha_prev) ** 0.5 * eps).astype(np.float32)
        beta_t = 1 - alpha_t / alpha_prev
        mean = (alpha_prev**0.5 * beta_t / (1 - alpha_t)) * x0 + (
            (1 - beta_t) ** 0.5 * (1 - alpha_prev) / (1 - alpha_t)
        ) * sample
        if t > 0:
            variance = max((1 - alpha_prev) / (1 - alpha_t) * beta_t, 1e-20)
            mean = mean + variance**0.5 * np.asarray(noise(sample.shape), dtype=np.float32).reshape(sample.shape)
        return mean.astype(np.float32)


def unnormalize(actions: np.ndarray, stats: Mapping[str, Any]) -> np.ndarray:
    """LeRobot's ``Unnormalize`` of the action feature, from the checkpoint's statistics."""
    mode = stats.get("mode", "identity")
    if mode == "identity":
        return actions.astype(np.float32)
    if mode == "min_max":
        low, high = (np.asarray(stats[k], dtype=np.float32) for k in ("min", "max"))
        return ((actions + 1) / 2 * (high - low) + low).astype(np.float32)
    if mode == "mean_std":
        mean, std = (np.asarray(stats[k], dtype=np.float32) for k in ("mean", "std"))
        return (actions * std + mean).astype(np.float32)
    raise RuntimeConfigError(f"action normalization mode {mode!r} is not supported")
