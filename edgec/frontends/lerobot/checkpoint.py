"""Reading a LeRobot ``pretrained_model/`` directory: ``config.json`` + ``model.safetensors``."""

from __future__ import annotations

import contextlib
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from edgec.errors import OptionError
from edgec.frontends.lerobot.imports import require_lerobot

SUPPORTED = ("act", "diffusion")
CONFIG_BYTE_BUDGET = 1 << 20


@dataclass(frozen=True)
class Checkpoint:
    """What ``config.json`` says before anything is built: the policy type and its features."""

    path: Path
    type: str
    config: dict[str, Any]

    @property
    def image_keys(self) -> list[str]:
        return [k for k, f in self.input_features.items() if f.get("type") == "VISUAL"]

    @property
    def input_features(self) -> dict[str, dict[str, Any]]:
        return dict(self.config.get("input_features") or {})

    @property
    def output_features(self) -> dict[str, dict[str, Any]]:
        return dict(self.config.get("output_features") or {})


def read_checkpoint(path: str | Path) -> Checkpoint:
    """The checkpoint's type and config, checked: one-line ``OptionError`` for what is wrong."""
    path = Path(path)
    if not path.is_dir():
        raise OptionError(f"LeRobot checkpoint {path} is not a directory (expected config.json + model.safetensors)")
    config_file, weights = path / "config.json", path / "model.safetensors"
    for file in (config_file, weights):
        if not file.is_file():
            raise OptionError(f"LeRobot checkpoint {path} has no {file.name}")
    if config_file.stat().st_size > CONFIG_BYTE_BUDGET:
        raise OptionError(f"{config_file} is larger than {CONFIG_BYTE_BUDGET >> 20} MiB: not a policy config")
    try:
        config = json.loads(config_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise OptionError(f"{config_file}: not valid JSON ({exc})") from None
    if not isinstance(config, dict):
        raise OptionError(f"{config_file}: a JSON object expected")
    kind = config.get("type")
    if kind not in SUPPORTED:
        raise OptionError(f"{config_file}: policy type {kind!r} is not supported; supported: {', '.join(SUPPORTED)}")
    features = config.get("input_features") or {}
    if "observation.state" not in features:
        raise OptionError(f"{config_file}: the policy has no 'observation.state' input feature")
    if "action" not in (config.get("output_features") or {}):
        raise OptionError(f"{config_file}: the policy has no 'action' output feature")
    return Checkpoint(path, kind, config)


def load_policy(checkpoint: Checkpoint) -> Any:
    """LeRobot's policy built from the checkpoint's config with its weights (strictly: every
    tensor of the network must be in ``model.safetensors``), in eval mode, on the CPU."""
    require_lerobot()
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    quiet = io.StringIO()
    try:
        with contextlib.redirect_stdout(quiet):
            config = PreTrainedConfig.from_pretrained(str(checkpoint.path))
            config.device = "cpu"
            if hasattr(config, "pretrained_backbone_weights"):
                config.pretrained_backbone_weights = None  # the checkpoint holds the backbone: no download
            policy = get_policy_class(checkpoint.type).from_pretrained(str(checkpoint.path), config=config, strict=True)
    except (RuntimeError, ValueError, KeyError, TypeError, OSError) as exc:
        reason = " ".join(str(exc).split())[:300]
        raise OptionError(f"LeRobot checkpoint {checkpoint.path} does not load: {reason}") from None
    policy = policy.eval()
    check_statistics(policy, checkpoint.path)
    return policy


def check_statistics(policy: Any, path: Path) -> None:
    """Every normalization statistic is finite (LeRobot initialises them to inf; a checkpoint
    saved without its dataset's statistics keeps the infs)."""
    for name, tensor in policy.state_dict().items():
        if ".buffer_" in name and not bool(tensor.isfinite().all()):
            stat = name.split(".buffer_", 1)[1]
            raise OptionError(
                f"LeRobot checkpoint {path}: normalization statistic {stat} is not finite "
                f"(the policy was saved without its dataset's statistics)"
            )
