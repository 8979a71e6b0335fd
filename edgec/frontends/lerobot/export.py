"""Export a LeRobot checkpoint to ONNX: ``edgec export lerobot PATH`` and ``lerobot:PATH`` specs.

ACT becomes one graph (``predict_action_chunk``); a Diffusion Policy two (its encoder and
one UNet step, see :mod:`edgec.frontends.lerobot.diffusion`) plus the loop's settings.
The exporter is torch's dynamo exporter (the normalizers are rewritten without their
data-dependent asserts, so it traces), falling back to TorchScript when dynamo fails.
Exports are kept in edgec's cache under the digest of the checkpoint's bytes, edgec's
frontend code and the exporter's versions (:func:`cached_export`).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import shutil
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edgec.errors import OptionError
from edgec.frontends.lerobot import LEROBOT_PREFIX
from edgec.frontends.lerobot.checkpoint import Checkpoint, load_policy, read_checkpoint

DIFFUSION_FILE = "diffusion.json"


@dataclass
class Exported:
    """What an export wrote: the ONNX files by part (``policy``; or ``encoder`` and ``unet``)."""

    kind: str
    files: dict[str, Path]
    exporter: dict[str, str] = field(default_factory=dict)
    loop: dict[str, Any] | None = None


def export_onnx(module: Any, inputs: dict[str, Any], output_names: list[str], path: Path) -> str:
    """``module(*inputs.values())`` to ``path`` with the inputs' names; returns the exporter used."""
    import torch

    path.parent.mkdir(parents=True, exist_ok=True)
    args, names = tuple(inputs.values()), list(inputs)
    error: Exception | None = None
    with torch.no_grad(), warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()), _quiet_logs():
        warnings.simplefilter("ignore")
        try:
            program = torch.onnx.export(
                module, args, dynamo=True, input_names=names, output_names=output_names, verbose=False
            )
            program.save(str(path), external_data=False)
            return "dynamo"
        except Exception as exc:  # any trace failure: TorchScript next
            error = exc
        try:
            torch.onnx.export(
                module, args, str(path), dynamo=False, input_names=names, output_names=output_names, opset_version=17
            )
            return "torchscript"
        except Exception as exc:
            reason = " ".join(f"{type(exc).__name__}: {exc}".split())[:300]
            first = " ".join(f"{type(error).__name__}: {error}".split())[:200]
            raise OptionError(f"cannot export the policy to ONNX: dynamo: {first}; torchscript: {reason}") from None


@contextlib.contextmanager
def _quiet_logs():
    """The exporter's and its optimizer's log lines (e.g. "Skipping constant folding") off."""
    loggers = [logging.getLogger(name) for name in ("onnxscript", "torch.onnx", "torch.export")]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        for logger, level in zip(loggers, levels):
            logger.setLevel(level)


def export_checkpoint(path: str | Path, output: str | Path) -> Exported:
    """Export the checkpoint at ``path``: ACT to the file ``output``; a Diffusion Policy into the
    directory ``output`` (``encoder.onnx``, ``unet.onnx``, ``diffusion.json``)."""
    checkpoint = read_checkpoint(path)
    policy = load_policy(checkpoint)
    output = Path(output)
    if checkpoint.type == "act":
        from edgec.frontends.lerobot.act import act_module, example_inputs

        used = export_onnx(act_module(policy), example_inputs(policy), ["action"], output)
        return Exported("act", {"policy": output}, {"policy": used})
    return export_diffusion(policy, output)


def export_diffusion(policy: Any, directory: Path) -> Exported:
    from edgec.frontends.lerobot import diffusion as dp

    check_scheduler(policy)
    directory.mkdir(parents=True, exist_ok=True)
    files = {"encoder": directory / "encoder.onnx", "unet": directory / "unet.onnx"}
    used = {
        "encoder": export_onnx(
            dp.encoder_module(policy), dp.encoder_example(policy), [dp.ENCODER_OUTPUT], files["encoder"]
        ),
        "unet": export_onnx(dp.unet_step_module(policy), dp.unet_example(policy), [dp.UNET_OUTPUT], files["unet"]),
    }
    loop = dp.loop_config(policy)
    loop["alphas_cumprod"] = policy.diffusion.noise_scheduler.alphas_cumprod.tolist()
    (directory / DIFFUSION_FILE).write_text(json.dumps({"loop": loop, "exporter": used}, indent=1) + "\n")
    return Exported("diffusion", files, used, loop)


def check_scheduler(policy: Any) -> None:
    """The runtime's loop implements diffusers' defaults that LeRobot uses; refuse others."""
    config = policy.diffusion.noise_scheduler.config
    expected = {"timestep_spacing": "leading", "steps_offset": 0, "thresholding": False}
    if policy.config.noise_scheduler_type == "DDPM":
        expected["variance_type"] = "fixed_small"
    else:
        expected["set_alpha_to_one"] = True
    for key, value in expected.items():
        if key in config and config[key] != value:
            raise OptionError(f"diffusion scheduler setting {key}={config[key]!r} is not supported (only {value!r})")


# ------------------------------------------------------------------ the export cache
EXPORT_RECORD = "export.json"
DIGEST_PACKAGES = ("torch", "onnxscript", "lerobot")  # what else decides the exported graph


def checkpoint_of(spec: str) -> Checkpoint:
    return read_checkpoint(spec[len(LEROBOT_PREFIX) :])


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "edgec" / "lerobot"


def checkpoint_digest(checkpoint: Checkpoint) -> str:
    """What the export depends on: the checkpoint's bytes (not its path or mtime, so a copied or
    re-made identical checkpoint is the same export), this frontend's code, the exporter's versions."""
    from importlib import metadata

    digest = hashlib.sha1()
    for file in (checkpoint.path / "config.json", checkpoint.path / "model.safetensors"):
        with file.open("rb") as stream:
            for block in iter(lambda: stream.read(1 << 20), b""):
                digest.update(block)
    for source in sorted(Path(__file__).parent.glob("*.py")):
        digest.update(source.read_bytes())
    for package in DIGEST_PACKAGES:
        with contextlib.suppress(metadata.PackageNotFoundError):
            digest.update(f"{package}=={metadata.version(package)}".encode())
    return digest.hexdigest()[:16]


def cached_export(checkpoint: Checkpoint, status: Any = None) -> Exported:
    """The checkpoint's export in edgec's cache, exported when missing: the one export that
    ``lerobot:PATH`` specs, ``edgec export lerobot`` and Diffusion Policy deployments share.
    ACT: ``<digest>/policy.onnx``; Diffusion Policy: ``<digest>/diffusion/``."""
    directory = cache_dir() / checkpoint_digest(checkpoint)
    record = directory / EXPORT_RECORD
    if not record.exists():
        if status is not None:
            status(f"exporting the LeRobot {checkpoint.type} policy {checkpoint.path} to {directory}")
        name = "policy.onnx" if checkpoint.type == "act" else "diffusion"
        tmp = directory.with_name(f".{directory.name}.{os.getpid()}.tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            exported = export_checkpoint(checkpoint.path, tmp / name)
            files = {part: str(file.relative_to(tmp)) for part, file in exported.files.items()}
            meta = {"kind": exported.kind, "files": files, "exporter": exported.exporter}
            (tmp / EXPORT_RECORD).write_text(json.dumps(meta, indent=1) + "\n")
            if not record.exists():  # else another process finished first
                shutil.rmtree(directory, ignore_errors=True)  # a partial entry of an interrupted export
                try:
                    os.replace(tmp, directory)
                except OSError:
                    if not record.exists():  # not another process's complete entry
                        raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    meta = json.loads(record.read_text())
    files = {part: directory / file for part, file in meta["files"].items()}
    loop = None
    if meta["kind"] == "diffusion":
        loop = json.loads((files["encoder"].parent / DIFFUSION_FILE).read_text())["loop"]
    return Exported(meta["kind"], files, meta["exporter"], loop)


def copy_export(exported: Exported, output: str | Path) -> dict[str, Path]:
    """Write a cached export where :func:`export_checkpoint` would have: ACT to the file
    ``output``, a Diffusion Policy's files into the directory ``output``."""
    output = Path(output)
    if exported.kind == "act":
        copies = {exported.files["policy"]: output}
    else:
        meta = exported.files["encoder"].parent / DIFFUSION_FILE
        copies = {file: output / file.name for file in [*exported.files.values(), meta]}
    for source, target in copies.items():
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
        shutil.copyfile(source, tmp)
        os.replace(tmp, target)
    return {part: copies[file] for part, file in exported.files.items()}


def resolve_lerobot(spec: str, status: Any = None) -> Path:
    """``lerobot:PATH`` -> the cached ONNX export of an ACT checkpoint (exported when missing;
    the compiled model is named after the checkpoint's directory: ``spec_name``)."""
    checkpoint = checkpoint_of(spec)
    if checkpoint.type != "act":
        raise OptionError(
            f"{checkpoint.path} is a {checkpoint.type} policy: it compiles to a deployment of several "
            f"artifacts with `edgec compile {spec} -o DIR`, not to one ONNX file"
        )
    return cached_export(checkpoint, status).files["policy"]
