"""The local executor: jobs in this process, or in worker processes of this machine.

One worker runs the jobs here, one after the other (nothing to start). More run them in
``spawn``-started worker processes, one job at a time each, each worker with ``cores //
workers`` threads (:mod:`edgec.sweep.threads`) and keeping its module-level caches
(sessions, simulators) from job to job. A worker that dies mid-job (killed, out of
memory, a crash in native code) is replaced, and its job runs again, up to
``max_retries`` times, as Ray's task retries do; past that the job is recorded as
failed. The other workers go on with their jobs.
"""

from __future__ import annotations

import multiprocessing as mp
import pickle
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any

from edgec.errors import OptionError
from edgec.sweep.job import Job, Outcome, run_job
from edgec.sweep.threads import apply_worker_threads, patched_environ, threads_per_worker, worker_env

__all__ = ["LocalExecutor"]


def _worker_main(conn: Connection, threads: int) -> None:
    """A worker process: run each job received, send back its outcome; stop at None."""
    apply_worker_threads(threads)
    try:
        while (job := conn.recv()) is not None:
            conn.send(run_job(job))
    except (EOFError, KeyboardInterrupt):  # the sweep stopped
        pass


@dataclass
class _Worker:
    process: Any
    conn: Connection
    job: Job | None = None


class LocalExecutor:
    """``workers`` at a time on this machine; ``processes``: worker processes even for one."""

    name = "local"

    def __init__(
        self, workers: int = 1, *, max_retries: int = 3, threads: int | None = None, processes: bool | None = None
    ) -> None:
        if workers < 1 or max_retries < 0:
            raise OptionError(f"local executor: workers {workers} must be >= 1 and max_retries {max_retries} >= 0")
        self.workers = workers
        self.max_retries = max_retries
        self.threads = threads or threads_per_worker(workers)
        self.processes = workers > 1 if processes is None else processes

    def run(self, jobs: Sequence[Job]) -> Iterator[Outcome]:
        """Each job's outcome as it finishes (in this process: in order)."""
        if not self.processes:
            for job in jobs:
                yield run_job(job)
            return
        yield from self._in_workers(jobs)

    def _start_worker(self) -> _Worker:
        context = mp.get_context("spawn")
        parent, child = context.Pipe()
        process = context.Process(target=_worker_main, args=(child, self.threads), daemon=True)
        with patched_environ(worker_env(self.threads)):  # the worker inherits them before it imports
            process.start()
        child.close()
        return _Worker(process, parent)

    def _in_workers(self, jobs: Sequence[Job]) -> Iterator[Outcome]:
        queue = deque(jobs)
        attempts = {job.id: 0 for job in jobs}
        workers: list[_Worker] = []
        try:
            while queue or any(w.job for w in workers):
                while queue and len(workers) < self.workers:
                    workers.append(self._start_worker())
                for worker in workers:  # hand out jobs
                    if worker.job is None and queue:
                        job = queue.popleft()
                        try:
                            worker.conn.send(job)
                        except (pickle.PicklingError, TypeError, AttributeError) as exc:
                            yield Outcome(job.id, error=f"the job cannot be sent to a worker: {exc}")
                            continue
                        except OSError:  # the worker is gone: the loop below replaces it
                            queue.appendleft(job)
                            continue
                        worker.job = job
                        attempts[job.id] += 1
                busy = [w for w in workers if w.job is not None]
                ready = set(wait([w.conn for w in busy] + [w.process.sentinel for w in busy]))
                for worker in busy:
                    job = worker.job
                    assert job is not None
                    if worker.conn in ready or worker.conn.poll():
                        try:
                            outcome = worker.conn.recv()
                        except (EOFError, OSError):
                            outcome = None
                        if outcome is not None:
                            worker.job = None
                            outcome.attempts = attempts[job.id]
                            yield outcome
                            continue
                    if worker.process.sentinel in ready or not worker.process.is_alive():
                        workers.remove(worker)  # it died with the job: again (first), or failed
                        worker.conn.close()
                        if attempts[job.id] > self.max_retries:
                            error = f"WorkerDied: the worker running it died {attempts[job.id]} times"
                            yield Outcome(job.id, error=error, attempts=attempts[job.id])
                        else:
                            queue.appendleft(job)
        finally:
            self._stop(workers)

    @staticmethod
    def _stop(workers: list[_Worker]) -> None:
        for worker in workers:
            try:
                worker.conn.send(None)
            except OSError:
                pass
        for worker in workers:
            worker.process.join(timeout=5)
            if worker.process.is_alive():  # still in a job (the sweep was interrupted)
                worker.process.terminate()
                worker.process.join(timeout=5)
            worker.conn.close()

    def close(self) -> None:
        """Nothing outlives :meth:`run` (a pool is shut down when its jobs are done)."""

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
