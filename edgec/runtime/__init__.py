"""edgec's runtime: TEDA and other schedulers for action-chunking policies in a control loop.

    from edgec.runtime import TEDA, ControlLoop, VirtualClock
    report = ControlLoop(policy, TEDA(m=0.01), VirtualClock(predict_s=0.103)).run(400)

``policy`` is any callable ``obs -> array[k, action_dim]``, an onnxruntime session or
``.onnx`` path, a torch module, an edgec Artifact, a deployment (a Diffusion Policy:
encoder + UNet artifacts and the denoising loop run here) or a LeRobot policy object; :func:`as_policy` picks the
adapter (``CallablePolicy``, ``OnnxPolicy``, ``TorchPolicy``, ``ArtifactPolicy``), which
can also be built directly. Every command the loop sends is a finite vector of the
robot's length, and an exception that ends ``run`` is preceded by the safe action.
"""

from .blending import AgeEnsemble, CrossFade
from .clocks import Constant, Normal, Predicted, Scripted, Uniform, VirtualClock, WallClock
from .deployment import DiffusionChunkPolicy, DiffusionDeployment, load_deployment
from .diffusion import DenoisingConfig, DenoisingLoop
from .lerobot_policy import LeRobotPolicy
from .lookahead import StateLookahead, lookahead_state
from .loop import ControlLoop, LoopConfig, NullRobot, Robot
from .metrics import Fault, LoopReport, smoothness
from .policy import (
    ArtifactPolicy,
    CallablePolicy,
    OnnxPolicy,
    Policy,
    PolicyOutputError,
    PredictContext,
    Prediction,
    TorchPolicy,
    as_policy,
)
from .schedulers import (
    TEDA,
    Aggregation,
    Chunk,
    ExpWeighted,
    Latest,
    NaiveAsync,
    Scheduler,
    StepAction,
    Synchronous,
    TemporalEnsemble,
    delay_from_rates,
)

__all__ = [
    "TEDA",
    "AgeEnsemble",
    "Aggregation",
    "ArtifactPolicy",
    "CallablePolicy",
    "Chunk",
    "Constant",
    "ControlLoop",
    "CrossFade",
    "DenoisingConfig",
    "DenoisingLoop",
    "DiffusionChunkPolicy",
    "DiffusionDeployment",
    "ExpWeighted",
    "Fault",
    "LeRobotPolicy",
    "Latest",
    "LoopConfig",
    "LoopReport",
    "NaiveAsync",
    "Normal",
    "NullRobot",
    "OnnxPolicy",
    "Policy",
    "PolicyOutputError",
    "PredictContext",
    "Predicted",
    "Prediction",
    "Robot",
    "Scheduler",
    "Scripted",
    "StateLookahead",
    "StepAction",
    "Synchronous",
    "TemporalEnsemble",
    "TorchPolicy",
    "Uniform",
    "VirtualClock",
    "WallClock",
    "as_policy",
    "delay_from_rates",
    "load_deployment",
    "lookahead_state",
    "smoothness",
]
