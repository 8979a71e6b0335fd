"""The commands of examples/lerobot/README.md, run as written (a smoke run of the example:
tiny random-weight checkpoints, from the checkpoint to a TEDA loop)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

from lerobot_helpers import needs_lerobot

pytestmark = needs_lerobot
ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "examples" / "lerobot" / "README.md"
MARK = "tests/lerobot/test_example_smoke.py runs these commands"


def readme_commands() -> list[str]:
    """The bash blocks marked as run here, continuation lines joined."""
    text, commands = README.read_text(), []
    for block in re.findall(r"<!--[^>]*" + re.escape(MARK) + r"[^>]*-->\n```bash\n(.*?)```", text, re.S):
        commands += [c.strip() for c in block.replace("\\\n", " ").splitlines() if c.strip()]
    return commands


def test_readme_commands_run_from_checkpoint_to_loop(tmp_path):
    commands = readme_commands()
    assert len(commands) == 8, commands
    (tmp_path / "examples").symlink_to(ROOT / "examples")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    if shutil.which("edgec", path=str(Path(sys.executable).parent)) is None:  # edgec not installed: the module
        (bin_dir / "edgec").write_text(f'#!/bin/sh\nexec "{sys.executable}" -m edgec.cli "$@"\n')
        (bin_dir / "edgec").chmod(0o755)
    (bin_dir / "python").write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')  # this venv's interpreter
    (bin_dir / "python").chmod(0o755)
    env = {
        **os.environ,
        "PATH": f"{bin_dir}{os.pathsep}{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
        "PYTHONPATH": str(ROOT),
    }
    outputs = []
    for command in commands:
        done = subprocess.run(command, shell=True, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, f"{command}\n{done.stderr[-2000:]}"
        outputs.append(done.stdout)
    loops = [json.loads(o.strip().splitlines()[-1]) for c, o in zip(commands, outputs) if "run_loop.py" in c]
    assert len(loops) == 3 and all(loop["exit"] == "completed" and loop["predictions"] >= 2 for loop in loops)
    report = json.loads((tmp_path / "out/lerobot/act-x5/report.json").read_text())
    assert report["bpu"]["subgraphs"] == 1 and report["transfers"]["count"] == 0
    assert (tmp_path / "out/lerobot/dp-x5/diffusion.json").is_file()
