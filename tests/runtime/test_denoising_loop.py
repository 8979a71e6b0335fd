"""The runtime's denoising loop (DDPM, DDIM) on its own; tests/lerobot checks it against
LeRobot and diffusers with the same noise."""

from __future__ import annotations

import numpy as np
import pytest

from edgec.errors import RuntimeConfigError
from edgec.runtime.diffusion import DenoisingConfig, DenoisingLoop, timestep_embedding, unnormalize


def _config(**changes) -> DenoisingConfig:
    steps = np.linspace(1e-4, 0.02, 100)
    base = {
        "scheduler": "DDIM",
        "alphas_cumprod": tuple(np.cumprod(1 - steps).tolist()),
        "num_inference_steps": 10,
        "clip_sample": False,
        "clip_sample_range": 1.0,
        "prediction_type": "epsilon",
        "horizon": 8,
        "n_obs_steps": 2,
        "n_action_steps": 4,
        "action_dim": 2,
        "embedding_dim": 16,
        "action_stats": {"mode": "identity"},
    }
    return DenoisingConfig.from_dict({**base, **changes})


def test_leading_timesteps():
    loop = DenoisingLoop(_config())
    assert loop.timesteps(10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    assert loop.timesteps(3) == [66, 33, 0]


@pytest.mark.parametrize("scheduler", ["DDIM", "DDPM"])
def test_an_oracle_unet_denoises_to_its_target(scheduler):
    """A UNet that predicts the exact noise of a fixed x0 brings DDIM to x0 exactly, DDPM to
    within its last step's small variance."""
    config = _config()
    loop = DenoisingLoop(config)
    target = np.random.default_rng(0).uniform(-0.5, 0.5, (1, 8, 2)).astype(np.float32)
    alphas = np.asarray(config.alphas_cumprod)
    timesteps = iter(loop.timesteps(10))

    def oracle(sample, embedding, cond):
        a = alphas[next(timesteps)]
        return (sample - a**0.5 * target) / (1 - a) ** 0.5

    chunk = loop.run(np.zeros((1, 4), np.float32), oracle, scheduler=scheduler, seed=1)
    np.testing.assert_allclose(chunk, target[0, 1:5], atol=1e-4 if scheduler == "DDIM" else 0.05)


def test_embedding_is_lerobots_sinusoid():
    emb = timestep_embedding(0, 16)
    assert emb.shape == (1, 16) and emb.dtype == np.float32
    np.testing.assert_array_equal(emb[0, :8], 0.0)
    np.testing.assert_array_equal(emb[0, 8:], 1.0)


def test_bad_settings_are_refused():
    with pytest.raises(RuntimeConfigError, match="1..100"):
        DenoisingLoop(_config()).run(np.zeros((1, 4), np.float32), lambda *a: a[0], steps=101)
    with pytest.raises(RuntimeConfigError, match="scheduler 'PNDM'"):
        _config(scheduler="PNDM")
    with pytest.raises(RuntimeConfigError, match="lacks 'alphas_cumprod'"):
        DenoisingConfig.from_dict({"scheduler": "DDIM"})


def test_unnormalize_modes():
    x = np.array([[-1.0, 1.0]], np.float32)
    np.testing.assert_allclose(unnormalize(x, {"mode": "min_max", "min": [0, 0], "max": [2, 4]}), [[0, 4]])
    np.testing.assert_allclose(unnormalize(x, {"mode": "mean_std", "mean": [1, 1], "std": [2, 2]}), [[-1, 3]])
