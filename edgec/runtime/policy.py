"""Policy adapters: anything that maps an observation to an action chunk ``[k, action_dim]``.

:func:`as_policy` accepts a Python callable, an onnxruntime session or ``.onnx`` path,
a torch module, an edgec Artifact (or its directory) or an Executable, a deployment (a
Diffusion Policy's encoder + UNet, :mod:`edgec.runtime.deployment`), or a LeRobot policy
object (:mod:`edgec.runtime.lerobot_policy`). Every adapter
returns a :class:`Prediction` whose actions are checked (2-D after squeezing the batch,
finite). Policies that take the previous chunk's leftover and the delay (RTC-style)
receive them: a callable through keyword arguments ``leftover`` / ``delay``, an ONNX
model through inputs of those names.
"""

from __future__ import annotations

import inspect
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from edgec.errors import EdgecError, RuntimeConfigError

__all__ = [
    "ArtifactPolicy",
    "CallablePolicy",
    "OnnxPolicy",
    "Policy",
    "PolicyOutputError",
    "PredictContext",
    "Prediction",
    "TorchPolicy",
    "as_policy",
]


class PolicyOutputError(EdgecError):
    """A policy returned something that is not a finite ``[k, action_dim]`` chunk."""


@dataclass(frozen=True)
class PredictContext:
    """What the loop knows when it launches a prediction."""

    stamp: int  # step of the observation
    leftover: np.ndarray | None = None  # planned actions for stamp, stamp+1, ... [n, dim]
    delay: int | None = None  # steps expected to pass before the chunk arrives


@dataclass(frozen=True)
class Prediction:
    actions: np.ndarray  # [k, action_dim], float64
    predicted_latency_s: float | None = None  # the board's latency, from an x5 Artifact


def to_chunk(value: Any, source: str) -> np.ndarray:
    """Turn a policy output into a finite float64 array ``[k, action_dim]``."""
    if isinstance(value, Mapping):
        if not value:
            raise PolicyOutputError(f"{source} returned an empty mapping; expected actions")
        value = value["actions"] if "actions" in value else next(iter(value.values()))
    if hasattr(value, "detach"):  # torch tensor
        value = value.detach().cpu().numpy()
    if np.iscomplexobj(value):
        raise PolicyOutputError(f"{source} returned complex actions; expected real numbers")
    try:
        actions = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise PolicyOutputError(
            f"{source} returned {type(value).__name__}, not a numeric [k, action_dim] array ({exc})"
        ) from None
    while actions.ndim > 2 and actions.shape[0] == 1:
        actions = actions[0]
    if actions.ndim != 2 or actions.shape[0] == 0 or actions.shape[1] == 0:
        raise PolicyOutputError(
            f"{source} returned shape {tuple(np.shape(value))}; expected [k, action_dim] (or [1, k, action_dim])"
        )
    if not np.all(np.isfinite(actions)):
        raise PolicyOutputError(f"{source} returned a chunk with NaN or Inf")
    return actions


class Policy:
    """Base adapter. ``wants_context`` says whether leftover/delay should be computed."""

    wants_context: bool = False
    chunk_size: int | None = None  # when the adapter knows k before running

    def predict(self, obs: Any, context: PredictContext) -> Prediction:
        raise NotImplementedError

    def __call__(self, obs: Any) -> np.ndarray:
        return self.predict(obs, PredictContext(stamp=0)).actions


class CallablePolicy(Policy):
    """A Python callable ``obs -> array[k, action_dim]``.

    If it accepts ``leftover`` and/or ``delay`` keyword arguments it receives them.
    """

    def __init__(self, fn: Callable[..., Any]) -> None:
        self.fn = fn
        try:
            params = inspect.signature(fn).parameters
        except (TypeError, ValueError):
            params = {}
        self._kwargs = [n for n in ("leftover", "delay") if n in params]
        self.wants_context = bool(self._kwargs)
        self.name = getattr(fn, "__name__", type(fn).__name__)

    def predict(self, obs, context):
        extra = {"leftover": context.leftover, "delay": context.delay}
        out = self.fn(obs, **{n: extra[n] for n in self._kwargs})
        return Prediction(to_chunk(out, f"policy {self.name!r}"))


def _feed(obs: Any, names: list[str], ranks: dict[str, int | None], source: str) -> dict:
    """Map an observation (dict or single array) to the model's input names, batched."""
    if not isinstance(obs, Mapping):
        if len(names) != 1:
            raise RuntimeConfigError(f"{source} has inputs {names}; give the observation as a dict with those keys")
        obs = {names[0]: obs}
    missing = [n for n in names if n not in obs]
    if missing:
        raise RuntimeConfigError(
            f"{source} needs inputs {missing} that the observation lacks (observation keys: {sorted(obs)})"
        )
    feed = {}
    for name in names:
        x = np.asarray(obs[name])
        x = x.astype(np.float32) if x.dtype.kind == "f" else x
        rank = ranks.get(name)
        if rank is not None and x.ndim == rank - 1:
            x = x[None]
        feed[name] = x
    return feed


class OnnxPolicy(Policy):
    """An onnxruntime session (or a path to an ``.onnx`` file).

    Observation keys are matched to input names and given a batch axis when one is
    missing; optional inputs ``leftover`` [1, k, dim] and ``delay`` [1] get the RTC
    context. The output named ``actions`` (else the first) is the chunk.
    """

    def __init__(self, session: Any) -> None:
        if isinstance(session, (str, Path)):
            from edgec import ir as eir

            session = eir.session(session)
        self.session = session
        inputs = session.get_inputs()
        self.ranks = {i.name: len(i.shape) for i in inputs}
        self.obs_names = [i.name for i in inputs if i.name not in ("leftover", "delay")]
        self.context_names = [i.name for i in inputs if i.name in ("leftover", "delay")]
        self.wants_context = bool(self.context_names)
        outputs = [o.name for o in session.get_outputs()]
        self.output = "actions" if "actions" in outputs else outputs[0]
        shape = next(o.shape for o in session.get_outputs() if o.name == self.output)
        if len(shape) >= 2 and isinstance(shape[-2], int):
            self.chunk_size = shape[-2]

    def predict(self, obs, context):
        feed = _feed(obs, self.obs_names, self.ranks, "ONNX policy")
        if "leftover" in self.context_names:
            feed["leftover"] = np.asarray(context.leftover, dtype=np.float32)[None]
        if "delay" in self.context_names:
            feed["delay"] = np.array([context.delay or 0], dtype=np.int64)
        (out,) = self.session.run([self.output], feed)
        return Prediction(to_chunk(out, "ONNX policy"))


class TorchPolicy(Policy):
    """A torch module: called under ``no_grad`` with tensors from the observation."""

    def __init__(self, module: Any) -> None:
        self.module = module.eval()

    def predict(self, obs, context):
        import torch

        def tensor(x):
            return torch.as_tensor(np.asarray(x, dtype=np.float32))

        with torch.no_grad():
            if isinstance(obs, Mapping):
                out = self.module(**{k: tensor(v)[None] for k, v in obs.items()})
            else:
                out = self.module(tensor(obs)[None])
        if isinstance(out, (tuple, list)):
            out = out[0]
        return Prediction(to_chunk(out, f"torch module {type(self.module).__name__}"))


class ArtifactPolicy(Policy):
    """An edgec Executable (from ``Artifact.load_executable()``), run on its backend.

    On the x5 simulator each result carries the board's predicted latency, which a
    :class:`~edgec.runtime.clocks.VirtualClock` can use (``Predicted``).
    """

    def __init__(self, executable: Any, output: str = "actions") -> None:
        self.executable, self.output = executable, output
        names = list(executable.input_names)
        self.obs_names = [n for n in names if n not in ("leftover", "delay")]
        self.context_names = [n for n in names if n in ("leftover", "delay")]
        self.wants_context = bool(self.context_names)
        shapes = getattr(executable, "input_shapes", None) or {}
        shapes = shapes() if callable(shapes) else shapes  # Executable.input_shapes() is a method
        self.ranks = {n: len(s) for n, s in dict(shapes).items()}
        for n in self.obs_names:  # without shapes, observations are assumed unbatched
            self.ranks.setdefault(n, None)
        self._assume_unbatched = not shapes

    def predict(self, obs, context):
        feed = _feed(obs, self.obs_names, self.ranks, "artifact")
        if self._assume_unbatched:
            feed = {k: v[None] for k, v in feed.items()}
        if "leftover" in self.context_names:
            feed["leftover"] = np.asarray(context.leftover, dtype=np.float32)[None]
        if "delay" in self.context_names:
            feed["delay"] = np.array([context.delay or 0], dtype=np.int64)
        result = self.executable.run(feed)
        outputs = result.outputs
        out = outputs[self.output] if self.output in outputs else next(iter(outputs.values()))
        return Prediction(to_chunk(out, "artifact"), getattr(result, "predicted_latency_s", None))


def as_policy(obj: Any) -> Policy:
    """Wrap any supported policy object in an adapter (a Policy is returned as is)."""
    if isinstance(obj, Policy):
        return obj
    from .deployment import DiffusionDeployment, is_deployment, load_deployment
    from .lerobot_policy import LeRobotPolicy, is_lerobot_policy

    if isinstance(obj, DiffusionDeployment):
        return obj.policy()
    if isinstance(obj, (str, Path)):
        path = Path(obj)
        if path.suffix == ".onnx":
            return OnnxPolicy(path)
        if path.is_dir() and is_deployment(path):
            return load_deployment(path).policy()
        if path.is_dir():
            from edgec.artifact import load_artifact  # type: ignore[import-not-found]

            return ArtifactPolicy(load_artifact(path).load_executable())
        raise RuntimeConfigError(f"policy path {path} is neither an .onnx file nor an artifact directory")
    if hasattr(obj, "load_executable"):
        return ArtifactPolicy(obj.load_executable())
    if hasattr(obj, "run") and hasattr(obj, "input_names"):
        return ArtifactPolicy(obj)
    if hasattr(obj, "get_inputs") and hasattr(obj, "run"):
        return OnnxPolicy(obj)
    if is_lerobot_policy(obj):
        return LeRobotPolicy(obj)
    torch = sys.modules.get("torch")  # a module instance means torch is imported
    if torch is not None and isinstance(obj, torch.nn.Module):
        return TorchPolicy(obj)
    if callable(obj):
        return CallablePolicy(obj)
    raise RuntimeConfigError(
        f"cannot use {type(obj).__name__} as a policy: give a callable obs -> [k, action_dim], "
        f"an onnxruntime session or .onnx path, a torch module, an edgec Artifact or deployment, or a LeRobot policy"
    )
