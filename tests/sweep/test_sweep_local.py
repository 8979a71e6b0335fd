"""edgec.sweep with the local executor: records, resume, raising jobs, dying workers, threads."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import sweep_jobs
from sweep_jobs import die_always, die_once, draw, environment, fail_on, jobs

from edgec.errors import EdgecError
from edgec.sweep import Job, LocalExecutor, job_id, read_records, run_sweep

HERE = Path(__file__).resolve().parent


def _lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _without_ids(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "job_id"} for r in records]


def test_job_ids_are_stable_and_name_function_params_and_seed():
    a = Job(draw, {"x": 1}, seed=3)
    assert a.id == Job(draw, {"x": 1}, seed=3).id == job_id(draw, {"x": 1}, 3)
    assert len({a.id, Job(draw, {"x": 2}, 3).id, Job(draw, {"x": 1}, 4).id, Job(fail_on, {"x": 1}, 3).id}) == 4
    # the same id from another process (a resumed run, another machine)
    code = "import sweep_jobs as s; from edgec.sweep import Job; print(Job(s.draw, {'x': 1}, seed=3).id)"
    out = subprocess.run([sys.executable, "-c", code], cwd=HERE, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == a.id
    with pytest.raises(EdgecError, match="JSON"):
        Job(draw, {"x": object()})


def test_records_stream_to_the_file_in_job_order(tmp_path):
    path = tmp_path / "results.jsonl"
    result = run_sweep(jobs(draw, 5), path, progress=False)
    assert result.ran == 5 and result.skipped == 0 and not result.failures
    lines = _lines(path)
    assert [r["job_id"] for r in lines] == [j.id for j in jobs(draw, 5)]
    assert _without_ids(lines) == [draw(x, 100 + x) for x in range(5)]
    assert result.records == lines


def test_resume_runs_only_what_is_missing(tmp_path):
    path = tmp_path / "results.jsonl"
    run_sweep(jobs(draw, 3), path, progress=False)
    again = run_sweep(jobs(draw, 5), path, progress=False)
    assert again.skipped == 3 and again.ran == 2
    assert [r["job_id"] for r in _lines(path)] == [j.id for j in jobs(draw, 5)]
    assert run_sweep(jobs(draw, 5), path, progress=False).ran == 0


def test_a_line_cut_short_is_dropped_and_its_job_runs_again(tmp_path):
    path = tmp_path / "results.jsonl"
    run_sweep(jobs(draw, 2), path, progress=False)
    third = jobs(draw, 3)[2]
    with open(path, "a") as f:
        f.write(json.dumps({"job_id": third.id, "x": 2})[:20])  # a kill in the middle of a write
    result = run_sweep(jobs(draw, 3), path, progress=False)
    assert result.ran == 1
    lines = _lines(path)
    assert [r["job_id"] for r in lines] == [j.id for j in jobs(draw, 3)] and lines[2]["sum"] == draw(2, 102)["sum"]


def test_a_file_that_is_not_a_sweep_is_refused(tmp_path):
    path = tmp_path / "episodes.jsonl"
    path.write_text(json.dumps({"scenario": "PC", "seed": 1000}) + "\n")
    with pytest.raises(EdgecError, match="no job_id"):
        run_sweep(jobs(draw, 1), path, progress=False)


def test_interrupted_sweep_resumes_with_the_same_records(tmp_path):
    """Kill a sweep's process after two jobs, resume it: the records of an uninterrupted run,
    each once."""
    path = tmp_path / "results.jsonl"
    child = subprocess.Popen([sys.executable, str(HERE / "sweep_jobs.py"), str(path), "6", "0.3"], cwd=HERE)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not path.exists() or len(path.read_text().splitlines()) < 2):
        time.sleep(0.05)
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    cut = len(read_records(path))
    assert 2 <= cut < 6
    result = run_sweep(jobs(sweep_jobs.slow_draw, 6, delay=0.0), path, progress=False)
    full = run_sweep(jobs(sweep_jobs.slow_draw, 6, delay=0.0), tmp_path / "full.jsonl", progress=False)
    assert result.skipped == 0  # delay is a parameter: another delay, other jobs
    resumed = run_sweep(jobs(sweep_jobs.slow_draw, 6, delay=0.3), path, progress=False)
    assert resumed.skipped == cut and resumed.ran == 6 - cut
    ids = [r["job_id"] for r in _lines(path)]
    assert len(ids) == len(set(ids)) == 12
    assert sorted(map(json.dumps, _without_ids(resumed.records))) == sorted(map(json.dumps, _without_ids(full.records)))
    assert result.records == full.records


def test_a_raising_job_is_recorded_and_the_sweep_goes_on(tmp_path):
    path = tmp_path / "results.jsonl"
    result = run_sweep(jobs(fail_on, 4, bad=1), path, progress=False)
    assert result.ran == 4 and len(result.failures) == 1 and len(result.results) == 3
    failure = result.failures[0]
    assert failure["seed"] == 101 and failure["job_params"] == {"x": 1, "bad": 1}
    assert failure["job_error"] == "ValueError: x = 1 is the bad one" and "fail_on" in failure["job_traceback"]
    assert run_sweep(jobs(fail_on, 4, bad=1), path, progress=False).ran == 0  # recorded: not run again


def test_a_pool_gives_the_same_records_and_each_worker_its_share_of_the_threads(tmp_path):
    here = run_sweep(jobs(draw, 6), tmp_path / "here.jsonl", progress=False)
    todo = jobs(draw, 6) + jobs(environment, 2)
    before = dict(os.environ)
    pooled = run_sweep(todo, tmp_path / "pool.jsonl", LocalExecutor(2, threads=1), progress=False)
    assert pooled.records[:6] == here.records  # in the jobs' order, whatever order they finished in
    for r in pooled.records[6:]:
        assert r["pid"] != os.getpid()
        assert r["OMP_NUM_THREADS"] == r["EDGEC_THREADS"] == r["OPENBLAS_NUM_THREADS"] == r["LP_NUM_THREADS"] == "1"
        assert r["MUJOCO_GL"] == os.environ.get("MUJOCO_GL", "egl")
    assert dict(os.environ) == before  # this process's environment is left as it was


def test_a_worker_killed_mid_job_has_its_job_run_again(tmp_path):
    """A job kills its pool worker on its first attempt: every job recorded once, right."""
    path = tmp_path / "results.jsonl"
    markers = tmp_path / "markers"
    markers.mkdir()
    todo = jobs(die_once, 6, markers=str(markers), kill=[1])
    result = run_sweep(todo, path, LocalExecutor(2), progress=False)
    assert [p.name for p in markers.iterdir()] == ["killed-1"]
    assert not result.failures and result.retried >= 1
    assert [r["job_id"] for r in _lines(path)].count(todo[1].id) == 1
    assert sorted(r["job_id"] for r in _lines(path)) == sorted(j.id for j in todo)
    assert _without_ids(result.records) == [draw(x, 100 + x) for x in range(6)]


def test_a_job_whose_worker_always_dies_is_recorded_as_failed(tmp_path):
    executor = LocalExecutor(1, max_retries=1, processes=True)
    result = run_sweep(jobs(die_always, 1) + jobs(draw, 2)[1:], None, executor, progress=False)
    assert [r["job_error"] for r in result.failures] == ["WorkerDied: the worker running it died 2 times"]
    assert len(result.results) == 1


def test_the_progress_line_is_edgecs(capsys):
    """The bar is edgec.progress.progress_line (edgec compile's): label, bar, count, time, note;
    off a terminal only the per-job lines print."""
    from rich.console import Console

    from edgec.progress import progress_line

    console = Console(record=True, width=100, force_terminal=False, file=io.StringIO())
    console.print(progress_line("sweep: jobs", 3, 8, 65.2, "1 failed"))
    text = console.export_text()
    assert "sweep: jobs" in text and "3/8" in text and "1:05" in text and "1 failed" in text
    run_sweep(jobs(fail_on, 2, bad=1), None, describe=lambda r: f"x {r['x']}")
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and lines[0].endswith("1/2] x 0") and "2/2] job " in lines[1] and "ValueError" in lines[1]
