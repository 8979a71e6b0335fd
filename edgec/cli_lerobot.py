"""The LeRobot commands: ``edgec export lerobot PATH -o OUT`` and the Diffusion Policy side of
``edgec compile lerobot:DIR`` (a deployment of two artifacts; ACT compiles as one model)."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import click

DEPLOYMENT_OPTIONS = "diffusion"  # --set diffusion.steps=N --set diffusion.scheduler=DDIM


@click.group()
def export() -> None:
    """Export a policy written for another framework to ONNX."""


@export.command("lerobot")
@click.argument("path", type=click.Path(path_type=Path))
@click.option(
    "--output",
    "-o",
    type=click.Path(path_type=Path),
    default=Path("policy.onnx"),
    show_default=True,
    help="ACT: the ONNX file; Diffusion Policy: a directory (encoder.onnx, unet.onnx, diffusion.json).",
)
def export_lerobot(path: Path, output: Path) -> None:
    """Export the LeRobot checkpoint PATH (config.json + model.safetensors; act or diffusion).

    The export is kept in edgec's cache (by the checkpoint's content), where `edgec compile
    lerobot:PATH` finds it."""
    from edgec.frontends.lerobot.checkpoint import read_checkpoint
    from edgec.frontends.lerobot.export import cached_export, copy_export

    exported = cached_export(read_checkpoint(path), status=lambda message: click.echo(message, err=True))
    for part, file in copy_export(exported, output).items():
        click.echo(f"{part}: {file} ({exported.exporter[part]} exporter)")


def is_deployment_spec(model: str) -> bool:
    """``lerobot:DIR`` naming a policy that compiles to a deployment (Diffusion Policy)."""
    from edgec.frontends.lerobot import is_lerobot

    if not is_lerobot(model):
        return False
    from edgec.frontends.lerobot.export import checkpoint_of

    return checkpoint_of(model).type == "diffusion"


def compile_deployment(
    model: str, target: str, output: str | None, calib: str | None, options: dict[str, Any], status: Any, **kwargs: Any
) -> None:
    """Compile a Diffusion Policy checkpoint into a deployment directory and print its latency by part."""
    from edgec.cli import _print_warning, console
    from edgec.compiler import CalibrationWarning
    from edgec.errors import OptionError
    from edgec.frontends.lerobot.deploy import compile_diffusion
    from edgec.frontends.lerobot.export import checkpoint_of

    loop = options.pop(DEPLOYMENT_OPTIONS, {})
    unknown = set(loop) - {"steps", "scheduler"}
    if unknown:
        raise OptionError(f"unknown diffusion option(s) {', '.join(sorted(unknown))}: steps, scheduler")
    try:
        steps = int(loop["steps"]) if "steps" in loop else None
    except ValueError:
        raise OptionError(f"diffusion.steps={loop['steps']!r} is not an integer") from None
    scheduler = loop.get("scheduler", "").upper() or None
    if output is None:
        output = str(Path("out") / f"{checkpoint_of(model).path.resolve().name}-{target}")
    with warnings.catch_warnings():
        warnings.simplefilter("always", CalibrationWarning)
        warnings.showwarning = _print_warning
        info = compile_diffusion(
            model,
            target,
            output,
            calibration=calib,
            options=options,
            progress=status,
            steps=steps,
            scheduler=scheduler,
            **kwargs,
        )
    latency = info["latency_ms"]
    console.print(
        f"deployment {output}: chunk {latency['chunk_ms']:.2f} ms = encoder {latency['encoder_ms']:.2f} ms + "
        f"{latency['steps']} x UNet step {latency['unet_step_ms']:.2f} ms + loop CPU {latency['loop_cpu_ms']:.2f} ms "
        f"({info['loop']['scheduler']})"
    )
