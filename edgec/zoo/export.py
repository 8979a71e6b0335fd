"""The zoo's registry and ONNX export.

``ZOO[name](**overrides)`` builds a ``ModelSpec``: the torch module in eval mode with
deterministic weights, its configuration, its named inputs (deterministic example
arrays, batch 1, static shapes) and output names. ``export_onnx`` exports it with
``torch.onnx.export`` and checks the file in onnxruntime against torch.

Weights: nothing is downloaded. ``torch.manual_seed(0)``, then each architecture's own
initialisation, then biases and normalisation scales drawn near their initial values
(so no two are identical, as in a trained network), then BatchNorm running statistics
estimated on a batch of random inputs (see ``common.settle_batchnorm``). Activations
then keep a trained network's scale through the depth of the net.

Command line::

    python -m edgec.zoo.export act -o act.onnx --set image_height=240 --set image_width=320
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import os
import re
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edgec.errors import EdgecError, OptionError, UnknownNameError

try:
    import torch
    from torch import nn
except ImportError as exc:  # pragma: no cover - torch is an optional extra
    raise ImportError("edgec.zoo needs torch (the optional 'torch' extra of edgec)") from exc

from .act import ACT, ACTConfig, ACTInference, MultiheadAttention
from .common import count_params, settle_batchnorm
from .efficientnet import EfficientNet
from .mobilenetv2 import MobileNetV2
from .policies import ConditionalUnet1D, LSTMPolicy, MLPChunkPolicy
from .resnet import resnet18
from .yolov8 import YOLOv8

__all__ = [
    "ModelSpec",
    "ZOO",
    "build",
    "check_onnx",
    "example_inputs",
    "export_onnx",
    "export_spec",
    "zoo_entries",
    "zoo_names",
    "main",
]

SEED = 0


@dataclass
class ModelSpec:
    """A zoo model ready to export: module (eval), config, named example inputs."""

    name: str
    module: nn.Module
    config: Any
    inputs: dict[str, np.ndarray]  # in the order of forward's arguments
    output_names: list[str]
    description: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def input_names(self) -> list[str]:
        return list(self.inputs)

    @property
    def param_count(self) -> int:
        return count_params(self.module)

    def torch_outputs(self, inputs: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """Run the torch module (no grad) on ``inputs`` (default: the example inputs)."""
        inputs = self.inputs if inputs is None else inputs
        args = tuple(torch.from_numpy(np.ascontiguousarray(inputs[n])) for n in self.input_names)
        with torch.no_grad():
            out = self.module(*args)
        outs = out if isinstance(out, (tuple, list)) else (out,)
        return {n: o.detach().cpu().numpy() for n, o in zip(self.output_names, outs)}


# --------------------------------------------------------------------------- configs


def _dict_config(name: str, defaults: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    unknown = sorted(set(overrides) - set(defaults))
    if unknown:
        raise OptionError(
            f"unknown option(s) {', '.join(unknown)} for zoo model {name!r}; available: {', '.join(sorted(defaults))}"
        )
    cfg = dict(defaults)
    for k, v in overrides.items():
        d = defaults[k]
        if isinstance(d, tuple) and isinstance(v, (list, tuple)):
            v = tuple(v)
        elif isinstance(d, bool) != isinstance(v, bool) or (
            isinstance(d, (int, float)) and not isinstance(v, (int, float))
        ):
            raise OptionError(f"option {k!r} of zoo model {name!r} wants {type(d).__name__}, got {v!r}")
        elif isinstance(d, float):
            v = float(v)
        cfg[k] = v
    return cfg


def _act_config(name: str, base: ACTConfig, overrides: dict[str, Any]) -> ACTConfig:
    fields = {f.name for f in dataclasses.fields(ACTConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise OptionError(
            f"unknown option(s) {', '.join(unknown)} for zoo model {name!r}; available: {', '.join(sorted(fields))}"
        )
    try:
        return dataclasses.replace(base, **overrides)
    except (TypeError, ValueError) as exc:
        raise OptionError(f"zoo model {name!r}: {exc}") from exc


@dataclass(frozen=True)
class _Entry:
    description: str
    make_config: Callable[[dict[str, Any]], Any]
    make_module: Callable[[Any], nn.Module]
    input_shapes: Callable[[Any], dict[str, tuple[int, ...]]]
    output_names: tuple[str, ...]


def _act_inputs(c: ACTConfig) -> dict[str, tuple[int, ...]]:
    shapes: dict[str, tuple[int, ...]] = {"qpos": (1, c.state_dim)}
    for i in range(c.cameras):
        shapes[f"image{i}"] = (1, 3, c.image_height, c.image_width)
    return shapes


def _image(c: dict[str, Any]) -> dict[str, tuple[int, ...]]:
    return {"input": (1, 3, c["image_size"], c["image_size"])}


_CLASSIFIER = {"num_classes": 1000, "image_size": 224}

_ENTRIES: dict[str, _Entry] = {
    "act": _Entry(
        "ACT (LeRobot layout): ResNet18 trunk, 4+1 layer post-norm transformer, chunk 25, "
        "one 480x640 camera, 14-dim state; inference path (latent = zeros)",
        lambda ov: _act_config("act", ACTConfig(), ov),
        lambda c: ACTInference(ACT(c)),
        _act_inputs,
        ("actions",),
    ),
    "act_2cam": _Entry(
        "ACT with two cameras at 240x320 (shared ResNet18 trunk), otherwise the default ACT",
        lambda ov: _act_config("act_2cam", ACTConfig(cameras=2, image_height=240, image_width=320), ov),
        lambda c: ACTInference(ACT(c)),
        _act_inputs,
        ("actions",),
    ),
    "resnet18": _Entry(
        "ResNet18 ImageNet classifier (torchvision layout), 224x224",
        lambda ov: _dict_config("resnet18", _CLASSIFIER, ov),
        lambda c: resnet18(c["num_classes"]),
        _image,
        ("logits",),
    ),
    "mobilenetv2": _Entry(
        "MobileNetV2 ImageNet classifier (torchvision layout), 224x224",
        lambda ov: _dict_config("mobilenetv2", {**_CLASSIFIER, "width_mult": 1.0}, ov),
        lambda c: MobileNetV2(c["num_classes"], c["width_mult"]),
        _image,
        ("logits",),
    ),
    "efficientnet_b2": _Entry(
        "EfficientNet-B2 ImageNet classifier (torchvision layout), exported at 224x224",
        lambda ov: _dict_config("efficientnet_b2", _CLASSIFIER, ov),
        lambda c: EfficientNet(1.1, 1.2, 0.3, c["num_classes"]),
        _image,
        ("logits",),
    ),
    "yolov8n": _Entry(
        "YOLOv8n detector (Ultralytics architecture), 640x640, decoded output [1, 4+nc, 8400]",
        lambda ov: _dict_config("yolov8n", {"nc": 80, "image_size": 640}, ov),
        lambda c: YOLOv8(0.33, 0.25, 1024, c["nc"], (c["image_size"], c["image_size"])),
        lambda c: {"images": (1, 3, c["image_size"], c["image_size"])},
        ("output0",),
    ),
    "unet1d": _Entry(
        "Diffusion Policy 1D temporal UNet denoiser (FiLM on timestep + obs), horizon 16, 7-dim actions",
        lambda ov: _dict_config(
            "unet1d",
            {
                "action_dim": 7,
                "obs_dim": 20,
                "horizon": 16,
                "down_dims": (64, 128, 256),
                "step_embed_dim": 64,
                "kernel_size": 5,
                "n_groups": 8,
            },
            ov,
        ),
        lambda c: ConditionalUnet1D(**c),
        lambda c: {"sample": (1, c["horizon"], c["action_dim"]), "timestep": (1,), "obs": (1, c["obs_dim"])},
        ("noise",),
    ),
    "mlp_policy": _Entry(
        "MLP action-chunking policy with LayerNorm: obs [1, 20] -> actions [1, 10, 7]",
        lambda ov: _dict_config(
            "mlp_policy", {"obs_dim": 20, "chunk": 10, "action_dim": 7, "hidden": 256, "layers": 2}, ov
        ),
        lambda c: MLPChunkPolicy(**c),
        lambda c: {"obs": (1, c["obs_dim"])},
        ("actions",),
    ),
    "lstm_policy": _Entry(
        "LSTM policy over a 10-step observation history: obs [1, 10, 20] -> actions [1, 10, 7]",
        lambda ov: _dict_config(
            "lstm_policy",
            {"obs_dim": 20, "history": 10, "hidden": 64, "num_layers": 1, "chunk": 10, "action_dim": 7},
            ov,
        ),
        lambda c: LSTMPolicy(c["obs_dim"], c["hidden"], c["num_layers"], c["chunk"], c["action_dim"]),
        lambda c: {"obs": (1, c["history"], c["obs_dim"])},
        ("actions",),
    ),
}


def zoo_names() -> list[str]:
    return list(_ENTRIES)


def zoo_entries() -> list[tuple[str, dict[str, tuple[int, ...]], tuple[str, ...], str]]:
    """(name, input shapes, output names, description) of each bundled model, at its defaults, nothing built."""
    return [(n, e.input_shapes(e.make_config({})), e.output_names, e.description) for n, e in _ENTRIES.items()]


def _entry(name: str) -> _Entry:
    try:
        return _ENTRIES[name]
    except KeyError:
        raise UnknownNameError("zoo model", name, list(_ENTRIES)) from None


def _make_inputs(
    name: str, shapes: dict[str, tuple[int, ...]], batch: int = 1, seed: int = SEED
) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out: dict[str, np.ndarray] = {}
    for key, shape in shapes.items():
        shape = (batch, *shape[1:])
        if key == "timestep":  # a diffusion step index, as float
            out[key] = rng.integers(0, 100, size=shape).astype(np.float32)
        else:  # normalised observations / images: roughly N(0, 1)
            out[key] = rng.standard_normal(shape, dtype=np.float32)
    return out


def example_inputs(name: str, **overrides: Any) -> dict[str, np.ndarray]:
    """Deterministic example inputs (batch 1, float32) for a zoo model, by input name."""
    e = _entry(name)
    return _make_inputs(name, e.input_shapes(e.make_config(overrides)))


# --------------------------------------------------------------------------- weights


@torch.no_grad()
def _spread_affine(module: nn.Module, gen: torch.Generator) -> None:
    """Draw biases and normalisation scales near their initial values (0 and 1)."""
    norms = (nn.modules.batchnorm._BatchNorm, nn.LayerNorm, nn.GroupNorm)
    for m in module.modules():
        if isinstance(m, norms) and getattr(m, "weight", None) is not None:
            m.weight.add_(0.1 * torch.randn(m.weight.shape, generator=gen))
            m.bias.add_(0.05 * torch.randn(m.bias.shape, generator=gen))
        elif isinstance(m, (nn.Linear, nn.Conv1d, nn.Conv2d, nn.ConvTranspose1d)) and m.bias is not None:
            if m.bias.requires_grad:
                m.bias.add_(0.02 * torch.randn(m.bias.shape, generator=gen))
        elif isinstance(m, MultiheadAttention):
            m.in_proj_bias.add_(0.02 * torch.randn(m.in_proj_bias.shape, generator=gen))


def build(name: str, **overrides: Any) -> ModelSpec:
    """Build the zoo model ``name`` (eval mode, deterministic weights) and its inputs."""
    e = _entry(name)
    cfg = e.make_config(overrides)
    torch.manual_seed(SEED)
    module = e.make_module(cfg)
    _spread_affine(module, torch.Generator().manual_seed(SEED + 1))
    shapes = e.input_shapes(cfg)
    if any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in module.modules()):
        batch = _make_inputs(name, shapes, batch=1, seed=SEED + 2)
        settle_batchnorm(module, [tuple(torch.from_numpy(batch[k]) for k in shapes)])
    module.eval()
    return ModelSpec(name, module, cfg, _make_inputs(name, shapes), list(e.output_names), e.description)


def _builder(name: str) -> Callable[..., ModelSpec]:
    def make(**overrides: Any) -> ModelSpec:
        return build(name, **overrides)

    make.__name__ = f"build_{name}"
    make.__doc__ = _ENTRIES[name].description
    return make


ZOO: dict[str, Callable[..., ModelSpec]] = {n: _builder(n) for n in _ENTRIES}


# --------------------------------------------------------------------------- export

# Export is at fixed shapes on purpose: the tracer's "might not generalize" notes and the
# LSTM batch-size note say nothing new, and the TorchScript exporter's deprecation notice
# is known (exporter="dynamo" is the alternative).
_QUIET = [
    r".*legacy TorchScript-based ONNX export.*",
    r".*The feature will be removed.*",
    r".*Exporting a model to ONNX with a batch_size other than 1.*",
]


def _torch_export(spec: ModelSpec, path: Path, opset: int, exporter: str) -> None:
    args = tuple(torch.from_numpy(spec.inputs[n]) for n in spec.input_names)
    # Grad mode on: under no_grad torch's own transformer layers take a fused path that
    # does not export (the zoo's attention is explicit ops, but be safe for any module).
    with torch.enable_grad(), warnings.catch_warnings():
        for pattern in _QUIET:
            warnings.filterwarnings("ignore", message=pattern)
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        kw = dict(opset_version=opset, input_names=spec.input_names, output_names=spec.output_names)
        if exporter == "torchscript":
            torch.onnx.export(spec.module, args, str(path), dynamo=False, do_constant_folding=True, **kw)
        elif exporter == "dynamo":
            torch.onnx.export(spec.module, args, str(path), dynamo=True, external_data=False, verbose=False, **kw)
            import onnx

            got = {
                o.domain or "ai.onnx": o.version for o in onnx.load(str(path), load_external_data=False).opset_import
            }
            if got.get("ai.onnx") != opset:  # its version converter gives up silently (e.g. Mish < 18)
                raise OptionError(
                    f"{spec.name}: the dynamo exporter produced opset {got.get('ai.onnx')}, not {opset}; "
                    "ask for that opset or use exporter='torchscript'"
                )
        else:
            raise OptionError(f"unknown exporter {exporter!r}; available: dynamo, torchscript")


def check_onnx(path: str | os.PathLike, spec: ModelSpec, rtol: float = 1e-4) -> dict[str, float]:
    """Run the exported file in onnxruntime on the example inputs and compare with torch.

    Passes when ``max|ort - torch| <= rtol * max(1, max|torch|)`` for every output.
    Returns the max abs error per output; raises ``EdgecError`` otherwise.
    """
    from edgec import ir as eir

    sess = eir.session(path, spinning=False)  # a one-off run
    got = dict(zip(spec.output_names, sess.run(spec.output_names, spec.inputs)))
    want = spec.torch_outputs()
    errors = {}
    for k, ref in want.items():
        if got[k].shape != ref.shape:
            raise EdgecError(f"{spec.name}: output {k!r} has shape {got[k].shape} in onnxruntime, {ref.shape} in torch")
        err = float(np.max(np.abs(got[k].astype(np.float64) - ref))) if ref.size else 0.0
        tol = rtol * max(1.0, float(np.max(np.abs(ref))) if ref.size else 1.0)
        if not err <= tol:
            raise EdgecError(f"{spec.name}: output {k!r} differs from torch by {err:.3g} (tolerance {tol:.3g})")
        errors[k] = err
    return errors


def export_onnx(
    name: str,
    path: str | os.PathLike,
    *,
    opset: int = 17,
    check: bool = True,
    exporter: str = "torchscript",
    **config_overrides: Any,
) -> Path:
    """Export zoo model ``name`` to ``path`` (named inputs/outputs, static shapes, batch 1).

    ``config_overrides`` change the model's configuration (``ACTConfig`` fields for the
    ACT models, the keys of ``example_inputs``' configuration for the others).
    ``exporter``: ``"torchscript"`` (torch's TorchScript-based exporter, the default:
    fast and a plain graph) or ``"dynamo"`` (``torch.export``-based; its lowest opset is
    18 and lower opsets are converted down). With ``check`` the file is run in
    onnxruntime and compared with torch. The file appears only when complete.
    """
    return export_spec(build(name, **config_overrides), path, opset=opset, check=check, exporter=exporter)


def export_spec(
    spec: ModelSpec,
    path: str | os.PathLike,
    *,
    opset: int = 17,
    check: bool = True,
    exporter: str = "torchscript",
) -> Path:
    """``export_onnx`` for an already built ``ModelSpec``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        _torch_export(spec, tmp, opset, exporter)
        if check:
            check_onnx(tmp, spec)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


# --------------------------------------------------------------------------- CLI


def _parse_value(text: str) -> Any:
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _parse_sets(items: list[str]) -> dict[str, Any]:
    out = {}
    for item in items:
        m = re.fullmatch(r"\s*([A-Za-z_][A-Za-z0-9_]*)\s*=(.*)", item)
        if not m:
            raise OptionError(f"--set wants key=value, got {item!r}")
        out[m.group(1)] = _parse_value(m.group(2).strip())
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m edgec.zoo.export", description="Export an edgec zoo model to ONNX.")
    p.add_argument("name", help="zoo model: " + ", ".join(_ENTRIES))
    p.add_argument("-o", "--output", required=True, help="ONNX file to write")
    p.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a configuration value (repeatable)",
    )
    p.add_argument("--opset", type=int, default=17)
    p.add_argument("--exporter", choices=("torchscript", "dynamo"), default="torchscript")
    p.add_argument("--no-check", action="store_true", help="skip the onnxruntime check")
    a = p.parse_args(argv)
    try:
        t0 = time.perf_counter()
        overrides = _parse_sets(a.sets)
        out = export_onnx(a.name, a.output, opset=a.opset, check=not a.no_check, exporter=a.exporter, **overrides)
        shapes = _entry(a.name).input_shapes(_entry(a.name).make_config(overrides))
    except EdgecError as exc:
        print(f"edgec: error: {exc}", file=sys.stderr)
        return 2
    ins = ", ".join(f"{k}{list(v)}" for k, v in shapes.items())
    print(f"{out}: {a.name} ({ins}) in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
