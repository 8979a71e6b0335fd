"""Sweeps: many independent jobs (episodes, compiles), locally or on a Ray cluster.

A :class:`Job` is a pure function of its parameters and seed, with a stable id.
:func:`run_sweep` runs the jobs a JSON-lines results file does not hold yet on an
executor and appends each record as its job finishes, so a sweep that stops resumes
where it was; a job that raises is recorded with its error and the sweep goes on; a
worker that dies mid-job has its job run again. Executors:

- :class:`LocalExecutor` (the default): here, or a pool of worker processes; nothing to
  install or start;
- :class:`RayExecutor` (``--executor ray``, ``--address auto|HOST:PORT``): Ray tasks, on a
  local instance or a cluster; needs the ``cluster`` extra, imported only when used.

Scripts take the options with :func:`add_executor_arguments` / :func:`executor_from_args`.
"""

from edgec.sweep.job import Job, Outcome, job_id, run_job
from edgec.sweep.local import LocalExecutor
from edgec.sweep.options import EXECUTORS, add_executor_arguments, executor_from_args, make_executor
from edgec.sweep.ray_executor import RayExecutor  # imports Ray only when one starts
from edgec.sweep.run import Executor, SweepResult, run_sweep
from edgec.sweep.store import ResultStore, is_failure, read_records
from edgec.sweep.threads import threads_per_worker, worker_env

__all__ = [
    "EXECUTORS",
    "Executor",
    "Job",
    "LocalExecutor",
    "Outcome",
    "RayExecutor",
    "ResultStore",
    "SweepResult",
    "add_executor_arguments",
    "executor_from_args",
    "is_failure",
    "job_id",
    "make_executor",
    "read_records",
    "run_job",
    "run_sweep",
    "threads_per_worker",
    "worker_env",
]
