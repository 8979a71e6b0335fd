"""The commands of examples/lerobot/README.md, run as written with smaller numbers (a smoke run
of the example: tiny random-weight checkpoints, a small dataset, short loops; from the
checkpoint to a TEDA loop). The exports go to the session's cache, which the other LeRobot
tests' identical checkpoints share (the cache is keyed by the checkpoint's bytes)."""

from __future__ import annotations

import json
import re
import runpy
import shlex
import sys
from pathlib import Path
from unittest import mock

import pytest
from lerobot_helpers import needs_lerobot

pytestmark = needs_lerobot
ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "examples" / "lerobot" / "README.md"
MARK = "tests/lerobot/test_example_smoke.py runs these commands"
# The smoke form: the README's options with smaller numbers (each must be found in the README).
SMOKE_OPTIONS = {
    "--dataset out/lerobot/data": "--dataset out/lerobot/data --episodes 2",
    "lerobot-dataset:out/lerobot/data:0-2:32": "lerobot-dataset:out/lerobot/data:0-1:8",
    "--steps 40": "--steps 12",
    "--denoise 10": "--denoise 2",
}


def readme_commands() -> list[str]:
    """The bash blocks marked as run here, continuation lines joined."""
    text, commands = README.read_text(), []
    for block in re.findall(r"<!--[^>]*" + re.escape(MARK) + r"[^>]*-->\n```bash\n(.*?)```", text, re.S):
        commands += [" ".join(c.split()) for c in block.replace("\\\n", " ").splitlines() if c.strip()]
    return commands


def smoke_commands() -> list[str]:
    commands = readme_commands()
    for option, smaller in SMOKE_OPTIONS.items():
        assert any(option in c for c in commands), f"the README has no {option!r} any more"
        commands = [c.replace(option, smaller) for c in commands]
    return commands


def run_command(command: str, capsys) -> str:
    """One command in this process (torch and LeRobot are imported once, not per command):
    ``edgec ARGS`` through the ``edgec`` entry point, ``python SCRIPT ARGS`` as the script's
    ``__main__``; returns what it printed."""
    argv = shlex.split(command, comments=True)
    capsys.readouterr()
    if argv[0] == "edgec":
        from edgec.cli import main

        with pytest.raises(SystemExit) as exit_:
            main(argv[1:])
        assert exit_.value.code == 0, f"{command}\n{capsys.readouterr().err[-2000:]}"
    else:
        assert argv[0] == "python", command
        with mock.patch.object(sys, "argv", argv[1:]):
            runpy.run_path(argv[1], run_name="__main__")
    return capsys.readouterr().out


def test_readme_commands_run_from_checkpoint_to_loop(tmp_path, monkeypatch, capsys):
    commands = smoke_commands()
    assert len(commands) == 8, commands
    (tmp_path / "examples").symlink_to(ROOT / "examples")
    monkeypatch.chdir(tmp_path)
    outputs = [run_command(command, capsys) for command in commands]
    loops = [json.loads(o.strip().splitlines()[-1]) for c, o in zip(commands, outputs) if "run_loop.py" in c]
    assert len(loops) == 3 and all(loop["exit"] == "completed" and loop["predictions"] >= 2 for loop in loops)
    report = json.loads((tmp_path / "out/lerobot/act-x5/report.json").read_text())
    assert report["bpu"]["subgraphs"] == 1 and report["transfers"]["count"] == 0
    assert (tmp_path / "out/lerobot/dp-x5/diffusion.json").is_file()
