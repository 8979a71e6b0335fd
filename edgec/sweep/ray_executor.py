"""The Ray executor: each job a Ray task, on a local instance or a cluster (``--executor ray``).

``address`` None starts a local instance with ``workers`` CPUs (nothing to set up);
``"auto"`` joins the cluster this machine belongs to (``ray start --head`` / ``ray start
--address``), ``HOST:PORT`` (or ``ray://HOST:10001``) a given one. An instance that is
already running in this process (``ray.init`` by the caller) is used as it is and left
running. Each task reserves ``cpus_per_job`` CPUs and gets as many threads
(:mod:`edgec.sweep.threads`); ``workers`` (None: no limit) bounds the jobs in flight.

A job that raises returns its error (the task itself succeeds). A worker process that
dies mid-job (killed, out of memory) is a system failure: Ray runs the task again, up to
``max_retries`` times; past that the job is recorded as failed. The job functions are
imported by name on the workers: their modules' folders go on the workers'
``PYTHONPATH`` (the same paths on every node: a shared checkout, or the same one).

Ray is imported only here, when a Ray executor starts: edgec runs without it.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from edgec.errors import EdgecError, OptionError
from edgec.sweep.job import Job, Outcome, run_job
from edgec.sweep.threads import apply_worker_threads, worker_env

__all__ = ["RayExecutor", "import_ray"]


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise EdgecError('the Ray executor needs Ray: pip install "edgec[cluster]" (or "ray>=2.60")') from None
    return ray


def _task(job: Job, threads: int) -> Outcome:
    """What a Ray worker runs: the job, with its thread counts set."""
    apply_worker_threads(threads)
    return run_job(job)


def module_roots(jobs: Sequence[Job]) -> list[str]:
    """The folders from which the job functions' modules import (``a.b`` in ``/x/a/b.py``: ``/x``)."""
    roots: list[str] = []
    for job in jobs:
        module = sys.modules.get(job.fn.__module__)
        file = getattr(module, "__file__", None)
        if not file:
            continue
        root = Path(file).resolve().parents[job.fn.__module__.count(".")]
        if str(root) not in roots:
            roots.append(str(root))
    return roots


class RayExecutor:
    """Jobs as Ray tasks (see the module docstring for ``address``, ``workers``, retries)."""

    name = "ray"

    def __init__(
        self,
        workers: int | None = None,
        *,
        address: str | None = None,
        cpus_per_job: float = 1,
        max_retries: int = 3,
    ) -> None:
        if (workers is not None and workers < 1) or cpus_per_job <= 0 or max_retries < 0:
            raise OptionError("ray executor: workers >= 1, cpus_per_job > 0 and max_retries >= 0")
        self.workers, self.address = workers, address
        self.cpus_per_job, self.max_retries = cpus_per_job, max_retries
        self.threads = max(1, int(cpus_per_job))
        self._ray: Any = None
        self._started = False

    def _connect(self) -> Any:
        if self._ray is not None:
            return self._ray
        ray = import_ray()
        if not ray.is_initialized():
            local = self.address is None
            cpus = self.workers * self.cpus_per_job if local and self.workers else None
            ray.init(
                address=self.address,
                num_cpus=None if cpus is None else max(1, int(round(cpus))),
                include_dashboard=False,
                log_to_driver=True,
                configure_logging=False,
            )
            self._started = True
        self._ray = ray
        return ray

    def run(self, jobs: Sequence[Job]) -> Iterator[Outcome]:
        """Each job's outcome as it finishes."""
        if not jobs:
            return
        ray = self._connect()
        env = worker_env(self.threads)
        path = os.pathsep.join([*module_roots(jobs), *filter(None, [os.environ.get("PYTHONPATH")])])
        if path:
            env["PYTHONPATH"] = path
        task = ray.remote(_task).options(
            num_cpus=self.cpus_per_job,
            max_retries=self.max_retries,
            retry_exceptions=False,
            runtime_env={"env_vars": env},
        )
        pending = list(jobs)
        limit = self.workers or len(pending)
        flying: dict[Any, Job] = {}
        try:
            while pending or flying:
                while pending and len(flying) < limit:
                    job = pending.pop(0)
                    flying[task.remote(job, self.threads)] = job
                ready, _ = ray.wait(list(flying), num_returns=1)
                for ref in ready:
                    job = flying.pop(ref)
                    try:
                        yield ray.get(ref)
                    except ray.exceptions.RayError as exc:  # its worker died past the retries, or Ray failed it
                        first = (str(exc).strip().splitlines() or [""])[0]
                        yield Outcome(
                            job.id, error=f"{type(exc).__name__}: {first[:500]}", attempts=self.max_retries + 1
                        )
        finally:
            for ref in flying:
                ray.cancel(ref, force=True)

    def close(self) -> None:
        if self._started and self._ray is not None:
            self._ray.shutdown()
        self._ray, self._started = None, False

    def __enter__(self) -> RayExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
