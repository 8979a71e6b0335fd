"""The executor options every sweeping script takes: ``--executor``, ``--workers``, ``--address``."""

from __future__ import annotations

import argparse

from edgec.errors import OptionError

__all__ = ["EXECUTORS", "add_executor_arguments", "executor_from_args", "make_executor"]

EXECUTORS = ("local", "ray")


def make_executor(name: str = "local", workers: int | None = 1, *, address: str | None = None, cpus_per_job: float = 1):
    """``local`` (``workers`` processes; one: here) or ``ray`` (``address``: None starts a local
    instance of ``workers`` CPUs, ``auto`` or ``HOST:PORT`` joins a cluster)."""
    if name == "local":
        if address is not None:
            raise OptionError("--address is for --executor ray")
        from edgec.sweep.local import LocalExecutor

        return LocalExecutor(workers or 1)
    if name == "ray":
        from edgec.sweep.ray_executor import RayExecutor

        return RayExecutor(workers, address=address, cpus_per_job=cpus_per_job)
    raise OptionError(f"unknown executor {name!r}; available: {', '.join(EXECUTORS)}")


def add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    """``--executor``, ``--workers``, ``--address``, ``--cpus-per-job`` on ``parser``."""
    group = parser.add_argument_group("executor (edgec.sweep)")
    group.add_argument("--executor", choices=EXECUTORS, default="local", help="where jobs run (default: local)")
    group.add_argument(
        "--workers",
        type=int,
        default=None,
        help="jobs at a time (local: processes, default 1: here; ray: default as many as the CPUs allow)",
    )
    group.add_argument(
        "--address", default=None, help="ray: auto or HOST:PORT of a cluster (default: a local instance)"
    )
    group.add_argument("--cpus-per-job", type=float, default=1, help="ray: CPUs each job reserves (and its threads)")


def executor_from_args(args: argparse.Namespace):
    """The executor :func:`add_executor_arguments`' options name."""
    return make_executor(args.executor, args.workers, address=args.address, cpus_per_job=args.cpus_per_job)
