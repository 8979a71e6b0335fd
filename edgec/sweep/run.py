"""Run a sweep: the jobs not yet in the results file, on an executor, recorded as they finish."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, TextIO

from edgec.sweep.job import Job, Outcome
from edgec.sweep.progress import JobProgress
from edgec.sweep.store import ResultStore, is_failure

__all__ = ["Executor", "SweepResult", "run_sweep"]


class Executor(Protocol):
    """Runs jobs somewhere and yields each one's outcome once, as it finishes."""

    name: str

    def run(self, jobs: Sequence[Job]) -> Iterator[Outcome]: ...

    def close(self) -> None: ...


@dataclass
class SweepResult:
    """Every job's record in the order of the jobs (those found in the file included)."""

    records: list[dict[str, Any]]
    ran: int  # jobs run by this call
    skipped: int  # jobs already in the file
    seconds: float
    retried: int = 0  # jobs run more than once because a worker died
    failures: list[dict[str, Any]] = field(default_factory=list)

    @property
    def results(self) -> list[dict[str, Any]]:
        """The records of the jobs that succeeded."""
        return [r for r in self.records if not is_failure(r)]


def _unique(jobs: Iterable[Job]) -> list[Job]:
    seen: dict[str, Job] = {}
    for job in jobs:
        seen.setdefault(job.id, job)
    return list(seen.values())


def run_sweep(
    jobs: Iterable[Job],
    path: str | os.PathLike | None,
    executor: Executor | None = None,
    *,
    describe: Callable[[dict[str, Any]], str] | None = None,
    on_record: Callable[[dict[str, Any]], None] | None = None,
    progress: bool = True,
    log: TextIO | None = None,
    label: str = "sweep",
) -> SweepResult:
    """Run the ``jobs`` not recorded in the JSON-lines file ``path`` yet (None: no file) on
    ``executor`` (default: the local executor, one job at a time here), appending each
    record as its job finishes, then calling ``on_record(record)``. ``describe(record)``
    is the line printed on ``log`` (default: stdout) for a job that succeeded; a failed
    job's line is its error. ``progress=False``: no bar and no lines. Jobs with the same
    id are one job."""
    from edgec.sweep.local import LocalExecutor

    executor = executor or LocalExecutor()
    todo_all = _unique(jobs)
    t0 = time.perf_counter()
    retried = 0
    with ResultStore(path) as store:
        todo = [job for job in todo_all if job.id not in store]
        by_id = {job.id: job for job in todo}
        skipped = len(todo_all) - len(todo)
        with JobProgress(len(todo_all), skipped, label=label, enabled=progress, log=log) as bar:
            for outcome in executor.run(todo):
                job = by_id[outcome.job_id]
                record = store.add(job, outcome)
                if record is None:
                    continue
                retried += int(outcome.attempts > 1)
                if on_record is not None:
                    on_record(record)
                if is_failure(record):
                    bar.finished(f"job {job.id} (seed {job.seed}) failed: {outcome.error}", failed=True)
                else:
                    bar.finished(describe(record) if describe else f"job {job.id} (seed {job.seed}) done")
        records = [store.records[job.id] for job in todo_all if job.id in store.records]
    return SweepResult(
        records=records,
        ran=sum(job.id in store.records for job in todo),
        skipped=skipped,
        seconds=time.perf_counter() - t0,
        retried=retried,
        failures=[r for r in records if is_failure(r)],
    )
