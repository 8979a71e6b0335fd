"""The ALOHA evaluation as a sweep: the same episodes (same seeds) here, in worker processes,
on Ray, and after a resume. A tiny policy (conftest.py) and 48x64 frames keep an episode
to a few steps and well under a second."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import gym_aloha  # noqa: F401  - the sim extra must be installed
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "examples" / "aloha"))

import evaluate

from edgec.sweep import LocalExecutor, run_sweep

STEPS, SEEDS = 6, [1000, 1001]


def _jobs(tiny_policy) -> list:
    args = evaluate.argparse.Namespace(
        task="transfer_cube",
        artifact=str(tiny_policy["artifact"]),
        x5_runner="qdq",
        steps=STEPS,
        data=str(tiny_policy["data"]),
    )
    pc = evaluate.Scenario("PC", "PC", "ensemble", evaluate.PC_T1, evaluate.PC_T2, "Table IV (PC)", m=0.1)
    sync = evaluate.DIAGNOSTICS[0]
    return evaluate.episode_jobs([pc, sync], SEEDS, evaluate.episode_config(args, 0.1))


def _episodes(records: list[dict]) -> list[dict]:
    """The records without what depends on the machine (wall time) or the job's id."""
    return [{k: v for k, v in r.items() if k not in ("wall_s", "job_id")} for r in records]


@pytest.fixture(scope="module")
def here(tiny_policy, tmp_path_factory):
    return run_sweep(_jobs(tiny_policy), tmp_path_factory.mktemp("here") / "e.jsonl", progress=False)


def test_episodes_are_deterministic_and_complete(here):
    assert len(here.results) == 4 and not here.failures
    assert [(r["scenario"], r["seed"]) for r in here.records] == [
        ("PC", 1000),
        ("float sync, no latency", 1000),
        ("PC", 1001),
        ("float sync, no latency", 1001),
    ]
    assert all(r["commands"] == STEPS and r["frames"] == STEPS for r in here.records)


def test_worker_processes_give_the_same_episodes(tiny_policy, here, tmp_path):
    pooled = run_sweep(_jobs(tiny_policy), tmp_path / "e.jsonl", LocalExecutor(2), progress=False)
    assert _episodes(pooled.records) == _episodes(here.records)


def test_ray_gives_the_same_episodes(tiny_policy, here, tmp_path, ray_instance):
    from edgec.sweep.ray_executor import RayExecutor

    remote = run_sweep(_jobs(tiny_policy), tmp_path / "e.jsonl", RayExecutor(2), progress=False)
    assert _episodes(remote.records) == _episodes(here.records)
    # evaluate.py --executor ray: the instance running here, the same episodes in its file
    assert evaluate.main([*_cli(tiny_policy, tmp_path / "cli"), "--episodes", "2", "--executor", "ray"]) == 0
    lines = (tmp_path / "cli" / "episodes.jsonl").read_text().splitlines()
    assert sorted(map(json.dumps, _episodes([json.loads(line) for line in lines]))) == sorted(
        map(json.dumps, _episodes(here.records))
    )


def _cli(tiny_policy, out: Path) -> list[str]:
    common = ["--artifact", str(tiny_policy["artifact"]), "--data", str(tiny_policy["data"]), "--steps", str(STEPS)]
    return [*common, "--scenarios", "PC", "float sync", "--m", "0.1", "--x5-runner", "qdq", "--out", str(out)]


def test_evaluate_resumes_a_cut_run_with_the_same_episodes(tiny_policy, here, tmp_path):
    """evaluate.py on one seed, then on both with --resume: the first seed's episodes are kept
    (not run again), the file holds each episode once and they are the sweep's."""
    common = _cli(tiny_policy, tmp_path)
    assert evaluate.main([*common, "--episodes", "1"]) == 0
    first = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert len(first) == 2
    assert evaluate.main([*common, "--episodes", "2", "--resume"]) == 0
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert lines[:2] == first and len(lines) == 4
    records = [json.loads(line) for line in lines]
    assert len({r["job_id"] for r in records}) == 4
    assert _episodes(records) == _episodes(here.records)
    rows = json.loads((tmp_path / "results.json").read_text())["rows"]
    assert [(r["scenario"], r["episodes"]) for r in rows] == [("PC", 2), ("float sync, no latency", 2)]
