"""edgec.sweep's Ray executor on a local 2-CPU instance: the local executor's records, worker
deaths retried, raising jobs recorded. Skipped where Ray is not installed."""

from __future__ import annotations

import json
import os

import pytest
from sweep_jobs import die_once, draw, environment, fail_on, jobs

from edgec.sweep import run_sweep
from edgec.sweep.ray_executor import RayExecutor

pytest.importorskip("ray")


def test_ray_gives_the_local_records(tmp_path, ray_instance):
    local = run_sweep(jobs(draw, 6), tmp_path / "local.jsonl", progress=False)
    remote = run_sweep(jobs(draw, 6), tmp_path / "ray.jsonl", RayExecutor(2), progress=False)
    assert remote.records == local.records
    assert (tmp_path / "ray.jsonl").read_text().count("\n") == 6


def test_a_killed_ray_worker_loses_and_duplicates_no_job(tmp_path, ray_instance):
    """Two jobs kill their Ray worker process on the first attempt: Ray runs them again."""
    markers = tmp_path / "markers"
    markers.mkdir()
    path = tmp_path / "results.jsonl"
    todo = jobs(die_once, 6, markers=str(markers), kill=[1, 4])
    result = run_sweep(todo, path, RayExecutor(2), progress=False)
    assert sorted(p.name for p in markers.iterdir()) == ["killed-1", "killed-4"]
    assert not result.failures
    ids = [json.loads(line)["job_id"] for line in path.read_text().splitlines()]
    assert sorted(ids) == sorted(j.id for j in todo) and len(ids) == len(set(ids))
    assert [{k: v for k, v in r.items() if k != "job_id"} for r in result.records] == [
        draw(x, 100 + x) for x in range(6)
    ]
    # the sweep, resumed, has nothing left to do
    assert run_sweep(todo, path, RayExecutor(2), progress=False).ran == 0


def test_a_raising_ray_job_is_recorded(tmp_path, ray_instance):
    result = run_sweep(jobs(fail_on, 3, bad=2), tmp_path / "r.jsonl", RayExecutor(2), progress=False)
    assert [f["job_error"] for f in result.failures] == ["ValueError: x = 2 is the bad one"]
    assert len(result.results) == 2


def test_ray_workers_get_the_thread_settings(ray_instance):
    result = run_sweep(jobs(environment, 2), None, RayExecutor(2), progress=False)
    for r in result.records:
        assert r["pid"] != os.getpid()
        assert r["OMP_NUM_THREADS"] == r["EDGEC_THREADS"] == r["OPENBLAS_NUM_THREADS"] == r["LP_NUM_THREADS"] == "1"
        assert r["MUJOCO_GL"] == os.environ.get("MUJOCO_GL", "egl")
