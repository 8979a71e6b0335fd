"""ACT from a LeRobot checkpoint: the export equals LeRobot's ``predict_action_chunk`` and
compiles for the x5 as one BPU subgraph."""

from __future__ import annotations

import json

import numpy as np
import pytest
from lerobot_helpers import needs_lerobot

pytestmark = needs_lerobot


def test_export_matches_predict_action_chunk(act_checkpoint):
    import onnxruntime as ort

    from edgec.frontends.lerobot.act import example_inputs
    from edgec.frontends.lerobot.checkpoint import load_policy, read_checkpoint
    from edgec.frontends.lerobot.export import cached_export

    exported = cached_export(read_checkpoint(act_checkpoint))  # the export every lerobot:DIR test shares
    assert exported.kind == "act" and exported.exporter["policy"] == "dynamo"
    session = ort.InferenceSession(str(exported.files["policy"]))
    assert [i.name for i in session.get_inputs()] == ["observation.state", "observation.images.top"]
    assert [o.name for o in session.get_outputs()] == ["action"]
    policy = load_policy(read_checkpoint(act_checkpoint))
    worst = 0.0
    for seed in range(10):
        inputs = example_inputs(policy, seed=seed)
        expected = policy.predict_action_chunk(dict(inputs)).numpy()
        got = session.run(None, {k: v.numpy() for k, v in inputs.items()})[0]
        assert got.shape == expected.shape == (1, 10, 14)
        worst = max(worst, float(np.abs(got - expected).max()))
    assert worst <= 1e-4, worst


def test_compile_lerobot_spec_places_on_one_bpu_subgraph(act_checkpoint, tmp_path, capsys):
    from edgec.cli import main

    out = tmp_path / "act-x5"
    with pytest.raises(SystemExit) as exit_:
        main(["compile", f"lerobot:{act_checkpoint}", "--target", "x5", "-o", str(out), "-q"])
    assert exit_.value.code == 0
    report = json.loads((out / "report.json").read_text())
    assert report["bpu"]["subgraphs"] == 1
    assert report["cpu"]["ops"] == 0
    assert report["transfers"]["count"] == 0
    program = json.loads((out / "program.json").read_text())
    assert sorted(program["inputs"]) == ["observation.images.top", "observation.state"]


def test_export_command_writes_the_onnx(act_checkpoint, tmp_path):
    from click.testing import CliRunner

    from edgec.cli import cli
    from edgec.frontends.lerobot.export import resolve_lerobot

    result = CliRunner().invoke(cli, ["export", "lerobot", str(act_checkpoint), "-o", str(tmp_path / "p.onnx")])
    assert result.exit_code == 0, result.output
    assert "dynamo exporter" in result.output
    assert (tmp_path / "p.onnx").read_bytes() == resolve_lerobot(f"lerobot:{act_checkpoint}").read_bytes()


def test_the_export_cache_is_keyed_by_the_checkpoints_content(act_checkpoint, tmp_path):
    """A copy of a checkpoint (another path, another mtime) is the same export; the compiled
    model is named after the directory it was given."""
    import shutil

    from edgec.frontends.lerobot.export import resolve_lerobot
    from edgec.zoo.resolve import spec_name

    copy = tmp_path / "my_act"
    shutil.copytree(act_checkpoint, copy)
    exported = resolve_lerobot(f"lerobot:{copy}")
    assert exported == resolve_lerobot(f"lerobot:{act_checkpoint}")
    assert spec_name(f"lerobot:{copy}", exported) == "my_act"


def test_lerobot_policy_object_runs_in_the_control_loop(act_checkpoint):
    from lerobot_helpers import random_observation

    from edgec.frontends.lerobot.checkpoint import load_policy, read_checkpoint
    from edgec.runtime import TEDA, ControlLoop, LeRobotPolicy, VirtualClock, as_policy

    policy = load_policy(read_checkpoint(act_checkpoint))
    adapter = as_policy(policy)
    assert isinstance(adapter, LeRobotPolicy) and adapter.chunk_size == 10

    class Robot:
        rng = np.random.default_rng(0)

        def observe(self):
            return random_observation(self.rng, 14)

        def act(self, action):
            assert action.shape == (14,) and np.isfinite(action).all()

    report = ControlLoop(policy, TEDA(m=0.01), VirtualClock(predict_s=0.05, execute_s=0.02), Robot()).run(12)
    assert report.summary()["exit"] == "completed"
    assert report.summary()["predictions"] >= 2
