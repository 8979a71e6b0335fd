"""The LeRobot export cache's key: the checkpoint's bytes, not where it lies or when it was written."""

from __future__ import annotations

import json
import os

from edgec.frontends.lerobot.checkpoint import read_checkpoint
from edgec.frontends.lerobot.export import checkpoint_digest

CONFIG = {
    "type": "act",
    "input_features": {"observation.state": {"type": "STATE", "shape": [2]}},
    "output_features": {"action": {"type": "ACTION", "shape": [2]}},
}


def _checkpoint(directory, weights: bytes):
    directory.mkdir()
    (directory / "config.json").write_text(json.dumps(CONFIG))
    (directory / "model.safetensors").write_bytes(weights)
    return read_checkpoint(directory)


def test_digest_follows_the_content(tmp_path):
    first = _checkpoint(tmp_path / "a", b"weights")
    same = _checkpoint(tmp_path / "b", b"weights")
    os.utime(same.path / "model.safetensors", (0, 0))
    assert checkpoint_digest(first) == checkpoint_digest(same)
    other = _checkpoint(tmp_path / "c", b"weightz")  # same size, other bytes
    assert checkpoint_digest(other) != checkpoint_digest(first)
    (other.path / "config.json").write_text(json.dumps({**CONFIG, "chunk_size": 5}))
    assert checkpoint_digest(other) != checkpoint_digest(_checkpoint(tmp_path / "d", b"weightz"))
