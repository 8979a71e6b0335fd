"""A real x5 Artifact drives the control loop, with the simulator's predicted latency."""

from __future__ import annotations

import numpy as np

from edgec import ir as eir
from edgec.compiler import compile_model
from edgec.runtime import TEDA, ControlLoop, Predicted, Synchronous, VirtualClock, as_policy


class FixedObservation:
    def __init__(self, obs: np.ndarray) -> None:
        self.obs, self.commands = obs, []

    def observe(self):
        return self.obs

    def act(self, action):
        self.commands.append(np.array(action))


def test_x5_artifact_policy_in_a_virtual_loop(zoo_model, tmp_path):
    path = zoo_model("mlp_policy")
    artifact = compile_model(path, "x5", tmp_path / "mlp", calibration="random")
    policy = as_policy(artifact)
    (name,) = policy.obs_names
    obs = eir.random_inputs(eir.load_model(path))[name][0]  # an unbatched observation
    chunk = policy(obs)
    assert chunk.ndim == 2 and chunk.shape[0] > 1
    predicted_s = artifact.report["latency_ms"] / 1e3
    for scheduler in (TEDA(m=0.01), Synchronous()):
        robot = FixedObservation(obs)
        clock = VirtualClock(predict_s=Predicted(fallback=1.0), execute_s=0.02)
        report = ControlLoop(policy, scheduler, clock, robot=robot).run(30)
        assert not report.faults
        assert len(robot.commands) == 30 and np.isfinite(robot.commands).all()
        t2 = [p.t2_s for p in report.predictions if p.t2_s is not None]
        assert t2 and np.allclose(t2, predicted_s)  # the board latency, not the fallback
