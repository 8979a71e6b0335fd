"""``edgec compile lerobot:DIR`` for a Diffusion Policy: a deployment of two artifacts.

The encoder is calibrated on the observations given (``--calib``); the UNet step on what it
sees in the float denoising loop run on those observations (its ``sample`` at every step,
the timestep embeddings, the encoder's ``global_cond``), so its scales cover the whole
trajectory from pure noise to the final sample. ``diffusion.json`` is written last: it names
the parts, the loop's settings, the loop's CPU cost on the target and the predicted latency
of a chunk by part.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from edgec.errors import OptionError
from edgec.frontends.lerobot.export import DIFFUSION_FILE, Exported, cached_export, checkpoint_of

Progress = Callable[[str], None]
UNET_CALIBRATION_SAMPLES = 32
DEPLOYMENT_FORMAT = 1
# CPU ops of the loop, on [1, horizon, action_dim] unless noted: per step the x0 estimate (3),
# clip (1), posterior mean (3), noise draw and scale (3) and the timestep embedding (4 on
# embedding_dim / 2); once per chunk the slice and the unnormalization (3).
STEP_OPS, EMBEDDING_OPS, FIXED_OPS = 10, 4, 3


def exported_diffusion(spec: str, progress: Progress | None = None) -> Exported:
    """The cached export of a Diffusion Policy checkpoint (exported when missing)."""
    return cached_export(checkpoint_of(spec), progress)


def check_deployment_output(output: Path) -> None:
    """A new, empty or earlier deployment directory; never a user's files."""
    if output.is_symlink() or (output.exists() and not output.is_dir()):
        raise OptionError(f"output {output} is not a directory edgec can write a deployment into")
    if output.is_dir():
        entries = {e.name for e in output.iterdir()}
        ours = {DIFFUSION_FILE, "encoder", "unet", ".encoder.edgec", ".unet.edgec"}
        if entries and (DIFFUSION_FILE not in entries or entries - ours):
            raise OptionError(f"output {output} exists and is not an edgec deployment; choose another -o or remove it")


def compile_diffusion(
    spec: str,
    target: str,
    output: str | os.PathLike,
    *,
    calibration: Any = None,
    options: dict[str, dict[str, Any]] | None = None,
    progress: Progress | None = None,
    steps: int | None = None,
    scheduler: str | None = None,
    **compile_options: Any,
) -> dict[str, Any]:
    """Compile the encoder and the UNet step of ``spec``'s Diffusion Policy into ``output``;
    returns ``diffusion.json``'s content. ``steps``/``scheduler`` set the loop's defaults."""
    from edgec.compiler import CalibrationWarning, compile_model
    from edgec.runtime.diffusion import DenoisingConfig

    output = Path(output)
    check_deployment_output(output)
    exported = exported_diffusion(spec, progress)
    loop = dict(exported.loop or {})
    if steps is not None:
        loop["num_inference_steps"] = steps
    if scheduler is not None:
        loop["scheduler"] = scheduler
    config = DenoisingConfig.from_dict(loop)
    output.mkdir(parents=True, exist_ok=True)
    if calibration is None:
        warnings.warn(
            "no calibration data given: calibrating the encoder on random inputs and the UNet on the loop "
            "they drive, so the accuracy is unknown; pass --calib lerobot-dataset:DIR",
            CalibrationWarning,
            stacklevel=2,
        )
        calibration = "random"
    common = {"options": options, "progress": progress, **compile_options}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)  # said once above for both parts
        encoder = compile_model(
            exported.files["encoder"],
            target,
            output / "encoder",
            calibration=calibration,
            model_name="encoder",
            **common,
        )
        if progress:
            progress("running the float denoising loop for the UNet's calibration samples")
        unet_samples = list(unet_calibration(exported, config, calibration))
        unet = compile_model(
            exported.files["unet"], target, output / "unet", calibration=unet_samples, model_name="unet", **common
        )
    cpu = loop_cpu_ms(target, config)
    info = {
        "format": DEPLOYMENT_FORMAT,
        "producer": "edgec",
        "kind": "diffusion",
        "checkpoint": str(checkpoint_of(spec).path.resolve()),
        "target": target,
        "parts": {"encoder": "encoder", "unet": "unet"},
        "exporter": exported.exporter,
        "loop": loop,
        "loop_cpu_ms": cpu,
        "calibration": {
            "encoder": str(calibration) if isinstance(calibration, str) else "given",
            "unet": len(unet_samples),
        },
    }
    encoder_ms = float(encoder.program.get("predicted_latency_ms") or 0.0)
    unet_ms = float(unet.program.get("predicted_latency_ms") or 0.0)
    n = config.num_inference_steps
    info["latency_ms"] = {
        "encoder_ms": encoder_ms,
        "unet_step_ms": unet_ms,
        "steps": n,
        "unet_ms": n * unet_ms,
        "loop_cpu_ms": cpu["fixed"] + n * cpu["per_step"],
        "chunk_ms": encoder_ms + n * unet_ms + cpu["fixed"] + n * cpu["per_step"],
    }
    tmp = output / f".{DIFFUSION_FILE}.tmp"
    tmp.write_text(json.dumps(info, indent=1) + "\n")
    os.replace(tmp, output / DIFFUSION_FILE)
    return info


def observation_samples(exported: Exported, calibration: Any) -> Iterator[dict[str, np.ndarray]]:
    """The encoder's calibration samples (the same source the encoder was calibrated on)."""
    from edgec import ir as eir
    from edgec.quant.calibration.sources import calibration_samples, input_specs

    specs = input_specs(eir.load_model(exported.files["encoder"]))
    yield from calibration_samples(calibration, specs)


def unet_calibration(exported: Exported, config: Any, calibration: Any) -> Iterator[dict[str, np.ndarray]]:
    """UNet inputs seen by the float loop on the calibration observations, spread over the steps
    and observations, :data:`UNET_CALIBRATION_SAMPLES` at most."""
    from edgec import ir as eir
    from edgec.runtime.diffusion import DenoisingLoop

    encoder, unet = eir.session(exported.files["encoder"]), eir.session(exported.files["unet"])
    seen: list[dict[str, np.ndarray]] = []

    def recording_unet(sample: np.ndarray, embedding: np.ndarray, cond: np.ndarray) -> np.ndarray:
        feed = {"sample": sample, "timestep_embedding": embedding, "global_cond": cond}
        seen.append(feed)
        return unet.run(None, feed)[0]

    loop = DenoisingLoop(config)
    for index, observation in enumerate(observation_samples(exported, calibration)):
        global_cond = encoder.run(None, observation)[0]
        loop.run(global_cond, recording_unet, seed=index)
        if len(seen) >= 4 * UNET_CALIBRATION_SAMPLES:
            break
    picked = np.linspace(0, len(seen) - 1, min(UNET_CALIBRATION_SAMPLES, len(seen))).round().astype(int)
    for i in sorted(set(picked.tolist())):
        yield seen[i]


def loop_cpu_ms(target: str, config: Any) -> dict[str, float]:
    """The loop's CPU work on the target, costed with its CPU constants like any CPU op:
    per op max(compute, memory) + the dispatch overhead."""
    if target != "x5":
        return {"per_step": 0.0, "fixed": 0.0}
    from edgec.backends.x5.hardware import load_hardware

    cpu = load_hardware()["cpu"]
    rate = cpu["clock_hz"] * cpu["vector_flops_per_cycle"]  # one thread: the loop is not parallelised

    def op_s(elements: int, flops: float = 1.0) -> float:
        return max(flops * elements / rate, 8 * elements / cpu["memory_bandwidth_bytes_per_s"]) + cpu["op_overhead_s"]

    chunk = config.horizon * config.action_dim
    half = config.embedding_dim // 2
    step = STEP_OPS * op_s(chunk) + EMBEDDING_OPS * op_s(half, cpu["flops_per_element"]["other"])
    fixed = FIXED_OPS * op_s(config.n_action_steps * config.action_dim)
    return {"per_step": step * 1e3, "fixed": fixed * 1e3}
