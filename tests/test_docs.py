"""Every code block of README.md and the example READMEs runs as written.

Blocks run in order, one README at a time, each in its own process (so each block
imports what it uses) in one scratch directory per README (so a block may use the files
an earlier block of the same README made). ``python`` blocks run with this checkout's
interpreter, ``sh``/``bash`` blocks in bash with the interpreter's ``bin/`` (``edgec``) on
the PATH. A block the test must not run (training, MuJoCo, the paper-size ACT) is
preceded by ``<!-- docs-test: skip (REASON) -->``; the skipped blocks are listed in
``EXPECTED_SKIPS``, so none is skipped silently. Blocks in ``text``/``toml`` are data,
not commands; a block with no language is an error (say what it is).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
READMES = ["README.md", *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "examples").glob("*/README.md"))]
RUN = {"python": "python", "sh": "sh", "bash": "sh"}
DATA = {"text", "toml"}
SKIP = re.compile(r"<!--\s*docs-test:\s*skip\s*\((?P<reason>[^)]*)\)\s*-->")
FENCE = re.compile(r"^```(?P<lang>[\w-]*)\s*$")

# (README, first line of the block) for every block marked skip.
EXPECTED_SKIPS = {
    (
        "README.md",
        'python3 -m venv .venv && . .venv/bin/activate && pip install torch==2.13.0 && pip install -e ".[torch,sim,dev,lerobot]" torch==2.13.0 && edgec compile --target x5 -o out/act-x5',
    ),
    ("README.md", ". .venv/bin/activate && python -m pytest"),
    ("README.md", "edgec compile MODEL.onnx --target x5 -o OUT      # compile; OUT/report.md says where the time goes"),
    ("README.md", "import edgec"),
    ("README.md", "cd out/act-small-oe && hb_mapper makertbin --config config.yaml --model-type onnx"),
    (
        "examples/aloha/README.md",
        "MUJOCO_GL=egl nice -n 10 python examples/aloha/collect.py --task transfer_cube --episodes 50 \\",
    ),
    ("examples/aloha/README.md", "from edgec.sim.dataset import iter_episodes, read_meta"),
    ("examples/aloha/README.md", "import numpy as np"),
    (
        "examples/aloha/README.md",
        "OMP_WAIT_POLICY=PASSIVE python examples/aloha/train.py --data examples/aloha/data/transfer_cube \\",
    ),
    (
        "examples/aloha/README.md",
        "python examples/aloha/deploy.py --weights examples/aloha/weights/transfer_cube.pt \\",
    ),
    (
        "examples/aloha/README.md",
        '# the ensemble\'s m, per scenario, on validation seeds 2000-2007 (section "Choosing m")',
    ),
    (
        "examples/aloha/README.md",
        'A="--task transfer_cube --artifact out/aloha/transfer_cube/x5 --paper-artifact out/aloha/act-x5"',
    ),
    (
        "examples/aloha/README.md",
        "python examples/aloha/evaluate.py --task transfer_cube --artifact out/aloha/transfer_cube/x5 \\",
    ),
    (
        "examples/aloha/README.md",
        "python examples/aloha/latency_sweep.py --task transfer_cube --artifact out/aloha/transfer_cube/x5 \\",
    ),
    ("examples/plugin/README.md", "pip install -e examples/plugin"),
    ("README.md", "edgec export lerobot DIR -o policy.onnx                        # ACT: the ONNX alone"),
    (
        "README.md",
        "python examples/aloha/evaluate.py --task transfer_cube --artifact /shared/out/aloha/transfer_cube/x5 \\",
    ),
    (
        "examples/lerobot/README.md",
        "python examples/lerobot/make_checkpoint.py act out/lerobot/act --tiny --dataset out/lerobot/data",
    ),
    (
        "examples/lerobot/README.md",
        "edgec export lerobot out/lerobot/act -o out/lerobot/act.onnx          # the ONNX alone",
    ),
    (
        "examples/lerobot/README.md",
        "edgec compile lerobot:out/lerobot/dp --target x5 -o out/lerobot/dp-x5 --set diffusion.scheduler=DDIM",
    ),
    ("examples/lerobot/README.md", "import edgec"),
}


@dataclass(frozen=True)
class Block:
    readme: str
    line: int  # 1-based line of the opening fence
    lang: str
    code: str
    skip: str | None  # the reason, when marked skip

    @property
    def first_line(self) -> str:
        return self.code.splitlines()[0] if self.code else ""


def blocks(readme: str) -> list[Block]:
    """The fenced code blocks of ``readme``, with the skip mark of the line before each."""
    lines = (ROOT / readme).read_text().splitlines()
    found: list[Block] = []
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        end = next((j for j in range(i + 1, len(lines)) if lines[j].startswith("```")), None)
        assert end is not None, f"{readme}:{i + 1}: code block never closed"
        prev = next((lines[j] for j in range(i - 1, -1, -1) if lines[j].strip()), "")
        mark = SKIP.search(prev)
        found.append(
            Block(readme, i + 1, m["lang"], "\n".join(lines[i + 1 : end]) + "\n", mark["reason"] if mark else None)
        )
        i = end + 1
    return found


ALL = [b for r in READMES for b in blocks(r)]


def test_every_block_is_known_and_the_skips_are_exactly_the_expected_ones():
    for b in ALL:
        assert b.lang, f"{b.readme}:{b.line}: a code block with no language (python, sh, text, toml ...)"
        assert b.lang in RUN or b.lang in DATA, f"{b.readme}:{b.line}: unknown block language {b.lang!r}"
        if b.skip is not None:
            assert b.skip.strip(), f"{b.readme}:{b.line}: a skip mark needs a reason"
    skipped = {(b.readme, b.first_line) for b in ALL if b.skip is not None}
    assert skipped == EXPECTED_SKIPS
    for b in ALL:  # a skipped block is not run, but it must still parse
        if b.skip is not None and RUN.get(b.lang) == "python":
            compile(b.code, f"{b.readme}:{b.line}", "exec")
        elif b.skip is not None and RUN.get(b.lang) == "sh":
            proc = subprocess.run(["bash", "-n", "-c", b.code], capture_output=True, text=True)
            assert proc.returncode == 0, f"{b.readme}:{b.line}: {proc.stderr}"
    run = [b for b in ALL if b.skip is None and b.lang in RUN]
    assert len(run) >= 6, [(b.readme, b.line) for b in run]
    # an indented block would escape the test: every example README's commands are fenced
    for readme in READMES:
        text = (ROOT / readme).read_text()
        assert not re.search(r"\n\n    (pip|edgec|python) ", text), f"{readme}: an indented code block"


def _env(tmp: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    env["XDG_CACHE_HOME"] = str(tmp / "cache")  # zoo exports go to the scratch directory
    env["PYTHONWARNINGS"] = "default"
    env.pop("COLUMNS", None)
    return env


def run_block(block: Block, cwd: Path) -> subprocess.CompletedProcess:
    if RUN[block.lang] == "python":
        cmd = [sys.executable, "-c", block.code]
    else:
        cmd = ["bash", "-euo", "pipefail", "-c", block.code]
    return subprocess.run(cmd, cwd=cwd, env=_env(cwd), capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("readme", READMES)
def test_blocks_run_as_written(readme, tmp_path):
    (tmp_path / "out").mkdir()
    ran = 0
    for block in blocks(readme):
        if block.skip is not None or block.lang not in RUN:
            continue
        proc = run_block(block, tmp_path)
        assert proc.returncode == 0, (
            f"{readme}:{block.line} ({block.lang}) failed with {proc.returncode}:\n"
            f"{block.code}\n--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-3000:]}"
        )
        assert len(proc.stdout) < 64_000, f"{readme}:{block.line} prints {len(proc.stdout)} characters"
        ran += 1
    if readme == "README.md":
        assert ran >= 6


def test_readme_lists_every_benchmark_and_example_script():
    """Every script with a ``__main__`` under benchmarks/ and examples/ is named in README.md."""
    readme = (ROOT / "README.md").read_text()
    scripts = [
        p
        for d in ("benchmarks", "examples")
        for p in sorted((ROOT / d).rglob("*.py"))
        if 'if __name__ == "__main__"' in p.read_text()
    ]
    assert len(scripts) >= 15
    missing = [
        str(p.relative_to(ROOT))
        for p in scripts
        if str(p.relative_to(ROOT)) not in readme and f"`{p.name}`" not in readme
    ]
    assert not missing, f"README.md does not list {missing}"


def test_the_paper_is_named_and_linked():
    readme = " ".join((ROOT / "README.md").read_text().split())
    uses = [m.start() for m in re.finditer(r"\b[Tt]he paper(?![-\w])", readme)]
    assert len(uses) >= 3
    first = uses[0]
    title = "Bridging the Resource Gap: Deploying Advanced Imitation Learning Models onto Affordable Embedded Platforms"
    assert title in readme and "https://arxiv.org/abs/2411.11406" in readme
    assert readme.index(title) < first  # named before it is first called "the paper"
    for doc in ("docs/x5-cost-model.md", "docs/x5-reference-figures.md"):
        for target in re.findall(r"\]\(([^)#:]+\.md)\)", (ROOT / doc).read_text()):
            assert (ROOT / "docs" / target).is_file(), f"{doc} links {target}, which is not in docs/"
    assert "reference/x5.md" not in (ROOT / "docs/x5-cost-model.md").read_text()
