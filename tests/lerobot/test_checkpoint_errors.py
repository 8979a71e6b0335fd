"""What edgec refuses in a LeRobot checkpoint directory, before LeRobot is imported: one line."""

from __future__ import annotations

import json

import pytest

from edgec.errors import OptionError
from edgec.frontends.lerobot.checkpoint import read_checkpoint


def _checkpoint(tmp_path, config):
    (tmp_path / "config.json").write_text(json.dumps(config) if isinstance(config, dict) else config)
    (tmp_path / "model.safetensors").write_bytes(b"")
    return tmp_path


GOOD = {
    "type": "act",
    "input_features": {"observation.state": {"type": "STATE", "shape": [2]}},
    "output_features": {"action": {"type": "ACTION", "shape": [2]}},
}


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({**GOOD, "type": "pi0"}, "policy type 'pi0' is not supported"),
        ("{not json", "not valid JSON"),
        ({**GOOD, "input_features": {}}, "no 'observation.state' input feature"),
        ({**GOOD, "output_features": {}}, "no 'action' output feature"),
    ],
)
def test_bad_config_is_one_line(tmp_path, config, message):
    with pytest.raises(OptionError, match=message) as error:
        read_checkpoint(_checkpoint(tmp_path, config))
    assert "\n" not in str(error.value)


def test_missing_files_and_paths(tmp_path):
    with pytest.raises(OptionError, match="is not a directory"):
        read_checkpoint(tmp_path / "absent")
    (tmp_path / "config.json").write_text(json.dumps(GOOD))
    with pytest.raises(OptionError, match="has no model.safetensors"):
        read_checkpoint(tmp_path)


def test_cli_error_for_a_bad_spec(tmp_path, capsys):
    from edgec.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["compile", f"lerobot:{tmp_path / 'absent'}", "-o", str(tmp_path / "out")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("edgec: error: LeRobot checkpoint") and "\n" not in err
