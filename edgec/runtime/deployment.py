"""A deployment: artifacts of one policy run together by the runtime.

A Diffusion Policy deployment directory holds ``diffusion.json`` (written last) and two
artifacts, ``encoder`` (run once per chunk) and ``unet`` (one denoising step, run N times).
:func:`load_deployment` opens it; :class:`DiffusionChunkPolicy` is the chunking policy the
control loop runs: encoder, then the denoising loop (:mod:`edgec.runtime.diffusion`) with
the UNet artifact, and a predicted board latency per chunk = encoder + N x UNet step + the
loop's CPU work.
"""

from __future__ import annotations

import json
import os
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edgec.errors import RuntimeConfigError

from .diffusion import DenoisingConfig, DenoisingLoop, Noise
from .policy import Policy, PredictContext, Prediction, to_chunk

DEPLOYMENT_FILE = "diffusion.json"
DEPLOYMENT_FORMAT = 1
DEPLOYMENT_BYTE_BUDGET = 16 << 20
PRECISIONS = ("artifact", "float")


def is_deployment(path: str | os.PathLike) -> bool:
    return Path(path, DEPLOYMENT_FILE).is_file()


@dataclass
class DiffusionDeployment:
    """A loaded deployment: its two artifacts, the loop's config and the CPU cost of the loop."""

    path: Path
    encoder: Any  # edgec Artifact
    unet: Any
    loop: DenoisingConfig
    loop_cpu_ms_per_step: float
    loop_cpu_ms_fixed: float
    info: dict[str, Any]
    _parts: dict[str, tuple[Any, Any]] = field(default_factory=dict, repr=False, compare=False)

    def policy(self, **options: Any) -> DiffusionChunkPolicy:
        """The chunking policy (options: :class:`DiffusionChunkPolicy`'s)."""
        return DiffusionChunkPolicy(self, **options)

    def parts(self, precision: str) -> tuple[Any, Any]:
        """The encoder and the UNet step of one precision, loaded once: the policies of this
        deployment share them (a paper-size UNet is gigabytes on the simulator)."""
        if precision not in PRECISIONS:
            raise RuntimeConfigError(f"precision {precision!r} is not one of {', '.join(PRECISIONS)}")
        if precision not in self._parts:
            part = _FloatPart if precision == "float" else _CompiledPart
            self._parts[precision] = (part(self.encoder), part(self.unet))
        return self._parts[precision]

    def latency_ms(self, steps: int | None = None) -> dict[str, float]:
        """The predicted board latency of one chunk, by part (ms)."""
        steps = self.loop.num_inference_steps if steps is None else steps
        encoder = float(self.encoder.program.get("predicted_latency_ms") or 0.0)
        unet = float(self.unet.program.get("predicted_latency_ms") or 0.0)
        loop = self.loop_cpu_ms_fixed + steps * self.loop_cpu_ms_per_step
        return {
            "encoder_ms": encoder,
            "unet_step_ms": unet,
            "steps": steps,
            "unet_ms": steps * unet,
            "loop_cpu_ms": loop,
            "chunk_ms": encoder + steps * unet + loop,
        }


def load_deployment(path: str | os.PathLike) -> DiffusionDeployment:
    """Open a deployment directory (``diffusion.json`` + its artifacts), every path inside it."""
    from edgec.artifact import load_artifact
    from edgec.ir.files import contained_file, read_text

    path = Path(path)
    if not is_deployment(path):
        raise RuntimeConfigError(f"{path} is not an edgec deployment (no {DEPLOYMENT_FILE})")
    file = contained_file(path, DEPLOYMENT_FILE, DEPLOYMENT_FILE, RuntimeConfigError)
    try:
        info = json.loads(read_text(file, "deployment file", DEPLOYMENT_BYTE_BUDGET, RuntimeConfigError))
    except json.JSONDecodeError as exc:
        raise RuntimeConfigError(f"{file}: not valid JSON ({exc})") from None
    if not isinstance(info, dict) or info.get("format") != DEPLOYMENT_FORMAT or info.get("kind") != "diffusion":
        raise RuntimeConfigError(f"{file}: not an edgec diffusion deployment of format {DEPLOYMENT_FORMAT}")
    parts = {}
    for part in ("encoder", "unet"):
        name = info.get("parts", {}).get(part)
        if not isinstance(name, str) or Path(name).is_absolute() or ".." in Path(name).parts:
            raise RuntimeConfigError(f"{file}: part {part!r} must name a directory inside the deployment")
        parts[part] = load_artifact(path / name)
    cpu = info.get("loop_cpu_ms", {})
    return DiffusionDeployment(
        path,
        parts["encoder"],
        parts["unet"],
        DenoisingConfig.from_dict(info.get("loop", {})),
        float(cpu.get("per_step", 0.0)),
        float(cpu.get("fixed", 0.0)),
        info,
    )


class _FloatPart:
    """A part's float graph (``optimized_float.onnx``, else ``model.onnx``) in onnxruntime."""

    def __init__(self, artifact: Any) -> None:
        from edgec import ir as eir

        field = "optimized_float" if artifact.has_file("optimized_float") else "model"
        self.session = eir.session(artifact.file(field, "model.onnx"))
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.shapes = {i.name: tuple(i.shape) for i in self.session.get_inputs()}

    def __call__(self, feed: dict[str, np.ndarray]) -> np.ndarray:
        return self.session.run(None, feed)[0]


class _CompiledPart:
    def __init__(self, artifact: Any) -> None:
        self.executable = artifact.load_executable()
        self.input_names = list(self.executable.input_names)
        self.shapes = dict(self.executable.input_shapes())

    def __call__(self, feed: dict[str, np.ndarray]) -> np.ndarray:
        return next(iter(self.executable.run(feed).outputs.values()))


class DiffusionChunkPolicy(Policy):
    """Encoder + denoising loop over the UNet artifact: an action chunk [n_action_steps, dim].

    The encoder reads ``n_obs_steps`` observations. An observation whose arrays carry that
    history axis ([n_obs_steps, ...]) is used as it is; a single observation is appended to
    the history this policy keeps (the first one repeated, as LeRobot fills its queues).

    ``precision`` 'artifact' runs the compiled parts on their backend (int16 on the x5
    simulator), 'float' their float graphs in onnxruntime. ``steps``/``scheduler`` override
    the deployment's loop (DDPM or DDIM, 1..num_train_timesteps steps). Noise is drawn from
    ``noise(shape)`` when given (e.g. torch's generator, to reproduce LeRobot's draws), else
    from a numpy generator seeded with ``seed``.
    """

    def __init__(
        self,
        deployment: DiffusionDeployment,
        *,
        steps: int | None = None,
        scheduler: str | None = None,
        precision: str = "artifact",
        seed: int = 0,
        noise: Noise | None = None,
    ) -> None:
        self.deployment, self.config = deployment, deployment.loop
        self.steps = self.config.num_inference_steps if steps is None else steps
        self.scheduler = scheduler or self.config.scheduler
        self.config.check_steps(self.steps, self.scheduler)
        self.encoder, self.unet = deployment.parts(precision)
        self.loop = DenoisingLoop(self.config)
        rng = np.random.default_rng(seed)
        self.noise = noise or (lambda shape: rng.standard_normal(shape).astype(np.float32))
        self.chunk_size = self.config.n_action_steps
        self.history: dict[str, deque] = {}
        self.latency = deployment.latency_ms(self.steps) if precision == "artifact" else None

    def reset(self) -> None:
        self.history.clear()

    def encoder_feed(self, obs: Any) -> dict[str, np.ndarray]:
        if not isinstance(obs, dict):
            raise RuntimeConfigError(f"the diffusion policy needs a dict observation with {self.encoder.input_names}")
        feed = {}
        for name in self.encoder.input_names:
            if name not in obs:
                raise RuntimeConfigError(f"the observation lacks {name!r} (it has {sorted(obs)})")
            shape = self.encoder.shapes[name]  # [1, n_obs, *feature]
            x = np.asarray(obs[name], dtype=np.float32)
            if x.shape == tuple(shape):
                feed[name] = x
            elif x.shape == tuple(shape[1:]):
                feed[name] = x[None]
            elif x.shape == tuple(shape[2:]):
                queue = self.history.setdefault(name, deque(maxlen=shape[1]))
                while len(queue) < shape[1] - 1:
                    queue.append(x)
                queue.append(x)
                feed[name] = np.stack(list(queue))[None]
            else:
                raise RuntimeConfigError(f"observation {name!r} has shape {list(x.shape)}; expected {list(shape[2:])}")
        return feed

    def predict(self, obs: Any, context: PredictContext) -> Prediction:
        global_cond = self.encoder(self.encoder_feed(obs))

        def unet(sample: np.ndarray, embedding: np.ndarray, cond: np.ndarray) -> np.ndarray:
            return self.unet({"sample": sample, "timestep_embedding": embedding, "global_cond": cond})

        actions = self.loop.run(global_cond, unet, steps=self.steps, scheduler=self.scheduler, noise=self.noise)
        latency = self.latency["chunk_ms"] / 1e3 if self.latency else None
        return Prediction(to_chunk(actions, "diffusion policy"), latency)
