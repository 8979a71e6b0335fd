"""The external-model corpus: random-init models written by others, exported to ONNX as a user would.

Each :class:`CorpusModel` builds a ``torch.nn.Module`` and example inputs; :func:`export`
writes it with ``torch.onnx.export(dynamo=True)`` and falls back to the TorchScript
exporter (``dynamo=False``) when dynamo fails, recording which one was used. Exported
files are cached as ``<cache>/<name>.<exporter>.onnx``.

Models: LeRobot 0.3.2 ``ACTPolicy`` (``predict_action_chunk`` with its normalizers; state +
one camera at 480x640, the default, and 240x320, and two cameras at 240x320; each in both
exporters: TorchScript exports the policy itself, dynamo the same function with the
normalizers' arithmetic written out, as their ``assert not torch.isinf(mean).any()`` is
data-dependent and stops torch.export) and ``DiffusionPolicy`` (its RGB encoder and one
UNet denoising step); timm ``vit_tiny_patch16_224``, ``deit_tiny_patch16_224``,
``resnet18``, ``resnext26ts`` (grouped convolutions), ``convnext_atto``, ``mobilevit_xs``
and ``efficientvit_b0``; and policies built from ``torch.nn``: ``MultiheadAttention`` blocks
and an encoder-decoder ``Transformer`` (``batch_first`` False and True each) and a 1D-conv
temporal policy. No pretrained weights: every model is seeded random init. The torch-only
builders (:func:`mha_policy`, :func:`transformer_policy`, :func:`temporal_conv_policy`)
take their sizes as arguments, for small variants in tests.

Needs the ``torch`` and ``lerobot`` extras (``pip install -e .[torch,lerobot]``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edgec.frontends.lerobot.imports import define_torchvision_schemas


@dataclass
class CorpusModel:
    """A model of the corpus: ``build()`` returns ``(module, example_inputs, input_names, output_names)``."""

    name: str
    source: str
    build: Callable[[], tuple[Any, tuple[Any, ...], list[str], list[str]]]
    note: str = ""
    image_inputs: tuple[str, ...] = ()
    int_inputs: dict[str, int] = field(default_factory=dict)  # name -> exclusive upper bound
    exporters: tuple[str, ...] = ("auto",)  # the rows the benchmark measures by default
    # What dynamo exports instead of build()'s module when dynamo cannot trace that one (the same function).
    dynamo_build: Callable[[], tuple[Any, tuple[Any, ...], list[str], list[str]]] | None = None
    dynamo_note: str = ""

    def exported_module(self, exporter: str) -> str:
        """What the file exported by ``exporter`` ("dynamo" or "torchscript") holds."""
        return self.dynamo_note if exporter == "dynamo" and self.dynamo_build else self.source


@dataclass
class Exported:
    path: Path
    exporter: str  # "dynamo" or "torchscript"
    export_seconds: float
    dynamo_error: str | None = None


# ---------------------------------------------------------------------------- torch.nn


def _tokens_and_state(tokens: int, token_dim: int, state_dim: int):
    import torch

    return (torch.randn(1, tokens, token_dim), torch.randn(1, state_dim)), ["tokens", "state"], ["actions"]


def mha_policy(batch_first: bool, dim: int = 128, heads: int = 4, layers: int = 2, chunk: int = 20, tokens: int = 32):
    """Observation tokens [1, tokens, 64] and a joint state [1, 14] in, a chunk of actions
    [1, chunk, 14] out: post-norm blocks of ``nn.MultiheadAttention`` and an MLP."""
    import torch
    from torch import nn

    class Block(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.attn = nn.MultiheadAttention(dim, heads, batch_first=batch_first)
            self.norm1 = nn.LayerNorm(dim)
            self.ff = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))
            self.norm2 = nn.LayerNorm(dim)

        def forward(self, x):
            x = self.norm1(x + self.attn(x, x, x, need_weights=False)[0])
            return self.norm2(x + self.ff(x))

    class MHAPolicy(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.tokens_in = nn.Linear(64, dim)
            self.state_in = nn.Linear(14, dim)
            self.queries = nn.Parameter(torch.randn(chunk, dim) * 0.02)
            self.blocks = nn.ModuleList(Block() for _ in range(layers))
            self.head = nn.Linear(dim, 14)

        def forward(self, tokens, state):  # tokens [B, T, 64], state [B, 14]
            b = tokens.shape[0]
            x = torch.cat([self.state_in(state)[:, None], self.tokens_in(tokens), self.queries.expand(b, -1, -1)], 1)
            if not batch_first:
                x = x.transpose(0, 1)  # [S, B, D], the layout nn.MultiheadAttention expects by default
            for block in self.blocks:
                x = block(x)
            if not batch_first:
                x = x.transpose(0, 1)
            return self.head(x[:, -chunk:])

    torch.manual_seed(0)
    return (MHAPolicy().eval(), *_tokens_and_state(tokens, 64, 14))


def transformer_policy(
    batch_first: bool, dim: int = 256, heads: int = 8, layers: int = 3, chunk: int = 50, tokens: int = 64
):
    """An encoder-decoder ``nn.Transformer`` (DETR/ACT style): the encoder reads the state and
    observation tokens [1, tokens, 64], the decoder turns ``chunk`` learned queries into actions."""
    import torch
    from torch import nn

    class TransformerPolicy(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.tokens_in = nn.Linear(64, dim)
            self.state_in = nn.Linear(14, dim)
            self.queries = nn.Parameter(torch.randn(chunk, dim) * 0.02)
            self.transformer = nn.Transformer(
                dim, heads, layers, layers, dim_feedforward=4 * dim, dropout=0.0, batch_first=batch_first
            )
            self.head = nn.Linear(dim, 14)

        def forward(self, tokens, state):
            b = tokens.shape[0]
            src = torch.cat([self.state_in(state)[:, None], self.tokens_in(tokens)], 1)
            tgt = self.queries.expand(b, -1, -1)
            if not batch_first:
                src, tgt = src.transpose(0, 1), tgt.transpose(0, 1)
            out = self.transformer(src, tgt)
            if not batch_first:
                out = out.transpose(0, 1)
            return self.head(out)

    torch.manual_seed(0)
    return (TransformerPolicy().eval(), *_tokens_and_state(tokens, 64, 14))


def temporal_conv_policy(channels: int = 128, history: int = 64, chunk: int = 20, blocks: int = 4):
    """A 1D-conv (TCN) policy over a state history [1, 14, history]: dilated residual
    ``Conv1d`` + ``BatchNorm1d`` + ReLU blocks, mean over time, a Linear to [1, chunk, 14]."""
    import torch
    from torch import nn

    class Residual(nn.Module):
        def __init__(self, dilation: int) -> None:
            super().__init__()
            self.conv = nn.Conv1d(channels, channels, 3, padding=dilation, dilation=dilation)
            self.norm = nn.BatchNorm1d(channels)

        def forward(self, x):
            return torch.relu(x + self.norm(self.conv(x)))

    class TemporalConvPolicy(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.stem = nn.Conv1d(14, channels, 5, padding=2)
            self.blocks = nn.Sequential(*(Residual(2**i) for i in range(blocks)))
            self.head = nn.Linear(channels, chunk * 14)

        def forward(self, history):
            x = self.blocks(torch.relu(self.stem(history)))
            return self.head(x.mean(-1)).reshape(-1, chunk, 14)

    torch.manual_seed(0)
    model = TemporalConvPolicy()
    for module in model.modules():  # non-trivial running statistics, as after training
        if isinstance(module, nn.BatchNorm1d):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
    return model.eval(), (torch.randn(1, 14, history),), ["history"], ["actions"]


# ---------------------------------------------------------------------------- timm


def _timm(name: str, size: int = 224):
    define_torchvision_schemas()
    import timm
    import torch

    torch.manual_seed(0)
    model = timm.create_model(name, pretrained=False).eval()
    return model, (torch.rand(1, 3, size, size),), ["image"], ["logits"]


# ---------------------------------------------------------------------------- LeRobot


def _stats(features: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Identity normalization statistics (a trained checkpoint carries its dataset's)."""
    import torch

    stats = {}
    for key, ft in features.items():
        shape = (ft.shape[0], 1, 1) if len(ft.shape) == 3 else tuple(ft.shape)
        stats[key] = {
            "mean": torch.zeros(shape),
            "std": torch.ones(shape),
            "min": -torch.ones(shape),
            "max": torch.ones(shape),
        }
    return stats


def _features(height: int, width: int, state_dim: int = 14, action_dim: int = 14, cameras: tuple[str, ...] = ("top",)):
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))}
    for camera in cameras:
        inputs[f"observation.images.{camera}"] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, height, width))
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))}
    return inputs, outputs


def _act_policy(height: int, width: int, cameras: tuple[str, ...]):
    define_torchvision_schemas()
    import torch
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    inputs, outputs = _features(height, width, cameras=cameras)
    config = ACTConfig(input_features=inputs, output_features=outputs, device="cpu", pretrained_backbone_weights=None)
    torch.manual_seed(0)
    policy = ACTPolicy(config, dataset_stats=_stats({**inputs, **outputs})).eval()
    images = [f"observation.images.{camera}" for camera in cameras]
    example = (torch.randn(1, 14), *(torch.rand(1, 3, height, width) for _ in cameras))
    return policy, images, example


def _lerobot_act(height: int, width: int, cameras: tuple[str, ...] = ("top",)):
    """``ACTPolicy.predict_action_chunk`` on one state and each camera's image: [1, 100, 14] actions."""
    import torch

    policy, images, example = _act_policy(height, width, cameras)

    class ACTChunk(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.policy = policy

        def forward(self, state, *frames):
            return self.policy.predict_action_chunk({"observation.state": state, **dict(zip(images, frames))})

    return ACTChunk().eval(), example, ["observation.state", *images], ["actions"]


def _normalized(module: Any, batch: dict[str, Any], inverse: bool) -> dict[str, Any]:
    """LeRobot's ``Normalize`` (``inverse``: ``Unnormalize``) arithmetic on its own buffers, without
    its data-dependent ``assert not torch.isinf(...).any()`` checks, which stop torch.export."""
    from lerobot.configs.types import NormalizationMode

    batch = dict(batch)
    for key, ft in module.features.items():
        mode = module.norm_map.get(ft.type, NormalizationMode.IDENTITY)
        if key not in batch or mode is NormalizationMode.IDENTITY:
            continue
        stats, x = getattr(module, "buffer_" + key.replace(".", "_")), batch[key]
        if mode is NormalizationMode.MEAN_STD:
            mean, std = stats["mean"], stats["std"]
            batch[key] = x * std + mean if inverse else (x - mean) / (std + 1e-8)
        elif mode is NormalizationMode.MIN_MAX:
            low, high = stats["min"], stats["max"]
            batch[key] = (x + 1) / 2 * (high - low) + low if inverse else (x - low) / (high - low + 1e-8) * 2 - 1
        else:
            raise ValueError(mode)
    return batch


def _lerobot_act_unchecked(height: int, width: int, cameras: tuple[str, ...] = ("top",)):
    """The same ``predict_action_chunk`` with the normalizers written out by :func:`_normalized`
    (what dynamo exports); checked here to give the policy's own outputs."""
    import torch
    from lerobot.constants import ACTION, OBS_IMAGES

    policy, images, example = _act_policy(height, width, cameras)

    class ACTChunkUnchecked(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.policy = policy

        def forward(self, state, *frames):
            batch = _normalized(
                self.policy.normalize_inputs, {"observation.state": state, **dict(zip(images, frames))}, False
            )
            batch[OBS_IMAGES] = [batch[key] for key in images]
            actions = self.policy.model(batch)[0]
            return _normalized(self.policy.unnormalize_outputs, {ACTION: actions}, True)[ACTION]

    module = ACTChunkUnchecked().eval()
    with torch.no_grad():
        expected = policy.predict_action_chunk({"observation.state": example[0], **dict(zip(images, example[1:]))})
        torch.testing.assert_close(module(*example), expected, rtol=0, atol=0)
    return module, example, ["observation.state", *images], ["actions"]


def _diffusion_policy(height: int, width: int):
    define_torchvision_schemas()
    import torch
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    inputs, outputs = _features(height, width, state_dim=2, action_dim=2)
    config = DiffusionConfig(input_features=inputs, output_features=outputs, device="cpu")
    torch.manual_seed(0)
    return DiffusionPolicy(config, dataset_stats=_stats({**inputs, **outputs})).eval(), config


def _diffusion_encoder(height: int, width: int):
    """The RGB encoder (center crop, ResNet18 with GroupNorm, SpatialSoftmax, Linear) on one image.

    The whole observation path (normalize + ``_prepare_global_conditioning``) exports with
    neither exporter: dynamo stops at the normalizer's ``assert not torch.isinf(min).any()``
    (data-dependent), TorchScript at torchvision's ``center_crop`` (``round`` of a traced Tensor).
    """
    import torch

    policy, _ = _diffusion_policy(height, width)
    example = (torch.rand(1, 3, height, width),)
    return policy.diffusion.rgb_encoder.eval(), example, ["image"], ["features"]


def _diffusion_unet(height: int, width: int):
    import torch

    policy, config = _diffusion_policy(height, width)
    unet = policy.diffusion.unet
    cond_dim = unet.down_modules[0][0].cond_encoder[-1].in_features - config.diffusion_step_embed_dim

    class Step(torch.nn.Module):
        """One denoising step: the UNet's noise prediction for (sample, timestep, global_cond)."""

        def __init__(self) -> None:
            super().__init__()
            self.unet = unet

        def forward(self, sample, timestep, global_cond):
            return self.unet(sample, timestep, global_cond=global_cond)

    example = (torch.randn(1, config.horizon, 2), torch.tensor([10], dtype=torch.int64), torch.randn(1, cond_dim))
    return Step().eval(), example, ["sample", "timestep", "global_cond"], ["noise"]


# ---------------------------------------------------------------------------- the corpus

_IMG = ("image",)
_TOP = ("observation.images.top",)
_TOP_WRIST = ("observation.images.top", "observation.images.wrist")
_BOTH = ("torchscript", "dynamo")
_UNCHECKED = "ACTPolicy.predict_action_chunk with the normalizers' arithmetic written out (no isinf asserts)"


def _act(name: str, height: int, width: int, cameras: tuple[str, ...]) -> CorpusModel:
    """LeRobot ACT in both exporters: TorchScript exports the policy itself, dynamo (which stops at
    the normalizers' data-dependent asserts) the same function without the asserts."""
    views = f"{len(cameras)} camera{'s' if len(cameras) > 1 else ''}"
    return CorpusModel(
        name,
        f"LeRobot 0.3.2 ACTPolicy default config, {views} {height}x{width}",
        lambda: _lerobot_act(height, width, cameras),
        image_inputs=tuple(f"observation.images.{c}" for c in cameras),
        exporters=_BOTH,
        dynamo_build=lambda: _lerobot_act_unchecked(height, width, cameras),
        dynamo_note=f"LeRobot 0.3.2 {_UNCHECKED}, {views} {height}x{width}",
    )


MODELS: dict[str, CorpusModel] = {
    m.name: m
    for m in [
        CorpusModel("mha_policy_seqfirst", "torch.nn.MultiheadAttention(batch_first=False)", lambda: mha_policy(False)),
        CorpusModel("mha_policy_batchfirst", "torch.nn.MultiheadAttention(batch_first=True)", lambda: mha_policy(True)),
        CorpusModel(
            "transformer_policy_seqfirst",
            "torch.nn.Transformer(batch_first=False) encoder-decoder, 3+3 layers, d=256",
            lambda: transformer_policy(False),
        ),
        CorpusModel(
            "transformer_policy_batchfirst",
            "torch.nn.Transformer(batch_first=True) encoder-decoder, 3+3 layers, d=256",
            lambda: transformer_policy(True),
        ),
        CorpusModel(
            "temporal_conv_policy",
            "1D-conv (TCN) policy: dilated Conv1d+BatchNorm1d over a 64-step state history",
            temporal_conv_policy,
        ),
        CorpusModel(
            "timm_vit_tiny", "timm vit_tiny_patch16_224", lambda: _timm("vit_tiny_patch16_224"), image_inputs=_IMG
        ),
        CorpusModel(
            "timm_deit_tiny", "timm deit_tiny_patch16_224", lambda: _timm("deit_tiny_patch16_224"), image_inputs=_IMG
        ),
        CorpusModel("timm_resnet18", "timm resnet18", lambda: _timm("resnet18"), image_inputs=_IMG),
        CorpusModel(
            "timm_resnext26ts", "timm resnext26ts (grouped convs)", lambda: _timm("resnext26ts"), image_inputs=_IMG
        ),
        CorpusModel(
            "timm_convnext_atto",
            "timm convnext_atto (LayerNorm over NHWC, depthwise 7x7)",
            lambda: _timm("convnext_atto"),
            image_inputs=_IMG,
        ),
        CorpusModel(
            "timm_mobilevit_xs",
            "timm mobilevit_xs (conv + transformer over unfolded patches), 256x256",
            lambda: _timm("mobilevit_xs", 256),
            image_inputs=_IMG,
        ),
        CorpusModel(
            "timm_efficientvit_b0",
            "timm efficientvit_b0 (MIT, ReLU linear attention)",
            lambda: _timm("efficientvit_b0"),
            image_inputs=_IMG,
        ),
        CorpusModel(
            "lerobot_diffusion_encoder_96",
            "LeRobot 0.3.2 DiffusionPolicy RGB encoder, 96x96 -> crop 84",
            lambda: _diffusion_encoder(96, 96),
            image_inputs=_IMG,
        ),
        CorpusModel(
            "lerobot_diffusion_unet_step",
            "LeRobot 0.3.2 DiffusionPolicy UNet, one denoising step",
            lambda: _diffusion_unet(96, 96),
            int_inputs={"timestep": 100},
        ),
        _act("lerobot_act_240x320", 240, 320, ("top",)),
        _act("lerobot_act_2cam_240x320", 240, 320, ("top", "wrist")),
        _act("lerobot_act_480x640", 480, 640, ("top",)),
    ]
}


def _summary(exc: Exception) -> str:
    """One line for an exporter failure: the exception summary torch.onnx prints, and where."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    picked = lines[:1]
    if "## Exception summary" in lines:
        picked = lines[lines.index("## Exception summary") + 1 :][:1]
        calls = [i for i, line in enumerate(lines) if line.startswith("The following call raised this error")]
        if calls:
            picked += lines[calls[0] + 1 : calls[0] + 3]
    return f"{type(exc).__name__}: " + " | ".join(picked)[:400]


def export(model: CorpusModel, cache: Path, exporter: str = "auto") -> Exported:
    """Export ``model`` to ONNX under ``cache`` (reused when present).

    ``exporter``: ``dynamo``, ``torchscript`` or ``auto`` (dynamo, then TorchScript if it fails).
    """
    define_torchvision_schemas()  # before anything (timm, lerobot, the exporter) imports torchvision
    import torch

    cache.mkdir(parents=True, exist_ok=True)
    order = ["dynamo", "torchscript"] if exporter == "auto" else [exporter]
    for kind in order:
        path = cache / f"{model.name}.{kind}.onnx"
        meta = path.with_suffix(".json")
        if path.exists() and meta.exists():
            info = json.loads(meta.read_text())
            return Exported(path, kind, info["export_seconds"], info.get("dynamo_error"))
    built: dict[bool, tuple[Any, tuple[Any, ...], list[str], list[str]]] = {}
    dynamo_error: str | None = None
    for kind in order:
        path = cache / f"{model.name}.{kind}.onnx"
        own = kind == "dynamo" and model.dynamo_build is not None
        if own not in built:
            built[own] = model.dynamo_build() if own else model.build()
        module, example, input_names, output_names = built[own]
        start = time.perf_counter()
        try:
            with torch.no_grad():
                if kind == "dynamo":
                    program = torch.onnx.export(
                        module,
                        example,
                        dynamo=True,
                        input_names=input_names,
                        output_names=output_names,
                        external_data=False,
                    )
                    program.save(str(path), external_data=False)
                else:
                    torch.onnx.export(
                        module,
                        example,
                        str(path),
                        dynamo=False,
                        input_names=input_names,
                        output_names=output_names,
                        opset_version=17,
                    )
        except Exception as exc:
            if kind != "dynamo" or len(order) == 1:
                raise
            dynamo_error = _summary(exc)
            continue
        seconds = time.perf_counter() - start
        path.with_suffix(".json").write_text(json.dumps({"export_seconds": seconds, "dynamo_error": dynamo_error}))
        return Exported(path, kind, seconds, dynamo_error)
    raise RuntimeError(f"{model.name}: no exporter succeeded")
