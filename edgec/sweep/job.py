"""A sweep's unit of work: a pure function of its parameters and a seed, with a stable id.

A :class:`Job` names an importable function, JSON parameters and a seed; its id is a hash
of the three, so the same job has the same id in every run and on every machine, and a
results file can say which jobs are done. :func:`run_job` is what a worker runs: the call,
its result as a JSON object, or the error it raised (a job that raises is a result too).
"""

from __future__ import annotations

import hashlib
import importlib
import json
import sys
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edgec.errors import OptionError

__all__ = ["RESERVED_PREFIX", "Job", "Outcome", "function_name", "importable", "job_id", "run_job"]

#: Keys the sweep adds to a record (``job_id``, ``job_error``, ...); a result may not use them.
RESERVED_PREFIX = "job_"


def importable(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn``, or for a function of a script run as ``__main__``, the same function imported
    under the script's module name, so that workers (spawned processes, Ray) import it by
    name, keep its module's caches between jobs, and every run gives the job the same id."""
    if getattr(fn, "__module__", None) != "__main__":
        return fn
    main_file = getattr(sys.modules["__main__"], "__file__", None)
    if not main_file:
        raise OptionError(f"job function {fn.__qualname__}: defined in an interactive session; put it in a module")
    script = Path(main_file).resolve()
    if str(script.parent) not in sys.path:
        sys.path.insert(0, str(script.parent))
    module = importlib.import_module(script.stem)
    found = getattr(module, fn.__qualname__, None)
    if not callable(found):
        raise OptionError(f"job function {fn.__qualname__}: not found in {script} as a module-level name")
    return found


def function_name(fn: Callable[..., Any]) -> str:
    """``module:qualname``: how a job names its function in its id."""
    return f"{fn.__module__}:{fn.__qualname__}"


def _canonical(value: Any) -> str:
    try:
        return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=True)
    except TypeError as exc:
        raise OptionError(f"job parameters must be JSON (numbers, strings, lists, dicts): {exc}") from None


def job_id(fn: Callable[..., Any], params: Mapping[str, Any], seed: int) -> str:
    """A stable id: the first 16 hex digits of the SHA-256 of the function's name, the
    parameters (canonical JSON) and the seed."""
    text = _canonical({"fn": function_name(fn), "params": params, "seed": seed})
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Job:
    """``fn(seed=seed, **params)``; ``fn`` a module-level function, ``params`` JSON values."""

    fn: Callable[..., Mapping[str, Any]]
    params: Mapping[str, Any]
    seed: int = 0
    id: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        fn = importable(self.fn)
        object.__setattr__(self, "fn", fn)
        object.__setattr__(self, "params", dict(self.params))
        if not self.id:
            object.__setattr__(self, "id", job_id(fn, self.params, int(self.seed)))


@dataclass
class Outcome:
    """What a job gave: its result (a JSON object) or the error it raised, and how long it took."""

    job_id: str
    result: dict[str, Any] | None = None
    error: str | None = None
    traceback: str | None = None
    seconds: float = 0.0
    attempts: int = 1

    @property
    def ok(self) -> bool:
        return self.error is None


def _as_record(job: Job, value: Any) -> dict[str, Any]:
    result = dict(value) if isinstance(value, Mapping) else {"value": value}
    reserved = sorted(k for k in result if str(k).startswith(RESERVED_PREFIX))
    if reserved:
        raise ValueError(f"the result of {function_name(job.fn)} uses the sweep's reserved keys {reserved}")
    json.dumps(result)  # a result that cannot be written is the job's error, found here
    return result


def run_job(job: Job) -> Outcome:
    """Run ``job`` here. An exception it raises is its outcome, not this function's."""
    t0 = time.perf_counter()
    try:
        result = _as_record(job, job.fn(seed=job.seed, **job.params))
    except Exception as exc:  # the job's failure is recorded; the sweep goes on
        return Outcome(
            job.id,
            error=f"{type(exc).__name__}: {exc}",
            traceback=traceback.format_exc(),
            seconds=time.perf_counter() - t0,
        )
    return Outcome(job.id, result=result, seconds=time.perf_counter() - t0)
