"""Random-weight LeRobot checkpoints (for tests, examples and benchmarks; no download).

``make_checkpoint("act", DIR, cameras=("top",), image=(48, 64), state_dim=14, ...)`` builds
LeRobot's own policy from a config with random weights and random normalization statistics
and saves it as LeRobot does (``save_pretrained``: ``config.json`` + ``model.safetensors``).
``TINY_ACT`` / ``TINY_DIFFUSION`` are configs small enough for tests.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from edgec.frontends.lerobot.imports import require_lerobot

TINY_ACT = {
    "dim_model": 32,
    "n_heads": 2,
    "dim_feedforward": 64,
    "n_encoder_layers": 1,
    "n_decoder_layers": 1,
    "n_vae_encoder_layers": 1,
    "latent_dim": 8,
    "chunk_size": 10,
    "n_action_steps": 10,
}
TINY_DIFFUSION = {
    "down_dims": (32, 64),
    "diffusion_step_embed_dim": 32,
    "spatial_softmax_num_keypoints": 8,
    "n_groups": 4,
    "kernel_size": 3,
    "horizon": 8,
    "n_action_steps": 4,
    "drop_n_last_frames": 3,
    "crop_shape": (40, 40),
    "num_inference_steps": 10,
}


def features(cameras: tuple[str, ...], image: tuple[int, int], state_dim: int, action_dim: int) -> tuple[dict, dict]:
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))}
    for camera in cameras:
        inputs[f"observation.images.{camera}"] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, *image))
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))}
    return inputs, outputs


def random_stats(features: dict[str, Any], seed: int = 0) -> dict[str, dict[str, Any]]:
    """Plausible statistics: means near 0, stds and ranges near 1 (images: per channel)."""
    import torch

    generator = torch.Generator().manual_seed(seed)
    stats = {}
    for key, feature in features.items():
        shape = (feature.shape[0], 1, 1) if len(feature.shape) == 3 else tuple(feature.shape)
        mean = 0.1 * torch.randn(shape, generator=generator)
        std = 0.5 + torch.rand(shape, generator=generator)
        stats[key] = {"mean": mean, "std": std, "min": mean - 2 * std, "max": mean + 2 * std}
    return stats


def make_policy(
    kind: str,
    cameras: tuple[str, ...] = ("top",),
    image: tuple[int, int] = (48, 64),
    state_dim: int = 14,
    action_dim: int = 14,
    seed: int = 0,
    **overrides: Any,
) -> Any:
    """LeRobot's ``act`` or ``diffusion`` policy with random weights (``overrides``: config fields)."""
    require_lerobot()
    import torch

    inputs, outputs = features(cameras, image, state_dim, action_dim)
    if kind == "act":
        from lerobot.policies.act.configuration_act import ACTConfig as Config
        from lerobot.policies.act.modeling_act import ACTPolicy as Policy

        overrides.setdefault("pretrained_backbone_weights", None)
    elif kind == "diffusion":
        from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig as Config
        from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy as Policy
    else:
        raise ValueError(f"unknown policy kind {kind!r}")
    config = Config(input_features=inputs, output_features=outputs, device="cpu", **overrides)
    torch.manual_seed(seed)
    return Policy(config, dataset_stats=random_stats({**inputs, **outputs}, seed)).eval()


def make_checkpoint(kind: str, directory: str | Path, **kwargs: Any) -> Path:
    """Save :func:`make_policy`'s policy to ``directory`` as LeRobot does; returns the directory."""
    policy = make_policy(kind, **kwargs)
    directory = Path(directory)
    policy.save_pretrained(directory)
    return directory


def make_dataset(
    root: str | Path,
    episodes: int = 3,
    frames: int = 12,
    image: tuple[int, int] = (48, 64),
    state_dim: int = 2,
    action_dim: int = 2,
    cameras: tuple[str, ...] = ("top",),
    fps: int = 10,
    seed: int = 0,
) -> Path:
    """A dataset in LeRobot's format written by LeRobot (``LeRobotDataset.create``, videos
    encoded as LeRobot encodes them): random states, actions and frames."""
    require_lerobot()
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (state_dim,), "names": None},
        "action": {"dtype": "float32", "shape": (action_dim,), "names": None},
    }
    for camera in cameras:
        features[f"observation.images.{camera}"] = {
            "dtype": "video",
            "shape": (*image, 3),
            "names": ["height", "width", "channels"],
        }
    dataset = LeRobotDataset.create("local/edgec", fps=fps, root=Path(root), features=features, use_videos=True)
    for episode in range(episodes):
        for index in range(frames):
            rng = np.random.default_rng([seed, episode, index])
            frame = {
                "observation.state": rng.standard_normal(state_dim).astype(np.float32),
                "action": rng.standard_normal(action_dim).astype(np.float32),
            }
            for number, camera in enumerate(cameras):
                frame[f"observation.images.{camera}"] = synthetic_frame(seed, episode, index, image, number)
            dataset.add_frame(frame, task="random")
        dataset.save_episode()
    return Path(root)


def synthetic_frame(seed: int, episode: int, index: int, image: tuple[int, int], camera: int = 0):
    """The frame :func:`make_dataset` writes (uint8 [H, W, 3]): a smooth colour gradient, which a
    video codec keeps within a few grey levels."""
    import numpy as np

    rng = np.random.default_rng([seed, episode, index, 1 + camera])
    ramp = np.linspace(0, 1, image[1])[None, :, None] * rng.uniform(0.2, 1.0, 3)[None, None, :]
    return (255 * np.broadcast_to(ramp, (*image, 3))).astype(np.uint8)
