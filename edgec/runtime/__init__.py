"""edgec's runtime: TEDA and other schedulers for action-chunking policies in a control loop.

    from edgec.runtime import TEDA, ControlLoop, VirtualClock
    report = ControlLoop(policy, TEDA(m=0.01), VirtualClock(predict_s=0.103)).run(400)

``policy`` is any callable ``obs -> array[k, action_dim]``, an onnxruntime session or
``.onnx`` path, a torch module, or an edgec Artifact.
"""

from .clocks import Constant, Normal, Predicted, Scripted, Uniform, VirtualClock, WallClock
from .loop import ControlLoop, LoopConfig, NullRobot, Robot
from .metrics import Fault, LoopReport, smoothness
from .policy import Policy, PolicyOutputError, PredictContext, Prediction, as_policy
from .schedulers import (
    TEDA,
    Aggregation,
    Chunk,
    ExpWeighted,
    Latest,
    NaiveAsync,
    Scheduler,
    Synchronous,
    TemporalEnsemble,
    delay_from_rates,
)
from .table4 import TABLE_IV_PROFILES, TimingProfile, table_iv

__all__ = [
    "TEDA",
    "Aggregation",
    "Chunk",
    "Constant",
    "ControlLoop",
    "ExpWeighted",
    "Fault",
    "Latest",
    "LoopConfig",
    "LoopReport",
    "NaiveAsync",
    "Normal",
    "NullRobot",
    "Policy",
    "PolicyOutputError",
    "PredictContext",
    "Predicted",
    "Prediction",
    "Robot",
    "Scheduler",
    "Scripted",
    "Synchronous",
    "TABLE_IV_PROFILES",
    "TemporalEnsemble",
    "TimingProfile",
    "Uniform",
    "VirtualClock",
    "WallClock",
    "as_policy",
    "delay_from_rates",
    "smoothness",
    "table_iv",
]
