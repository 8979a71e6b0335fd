"""The results file of a sweep: one JSON object per line, written as each job finishes.

A record is the job's result with ``job_id`` added; a job that raised is recorded as
``job_id``, ``seed``, ``job_params``, ``job_error`` and ``job_traceback``. A record is
written whole (one ``write`` of the line, flushed and synced) before the sweep takes
the next outcome, so a sweep killed at any moment leaves every finished job in the file.
A last line cut short by such a kill is not a record: it is dropped when the file is
opened again and its job runs again. A job id already in the file is never written twice.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import IO, Any

from edgec.errors import EdgecError
from edgec.sweep.job import Job, Outcome

__all__ = ["ResultStore", "is_failure", "read_records"]


def is_failure(record: dict[str, Any]) -> bool:
    """Whether ``record`` is a job that raised (or whose worker died too often)."""
    return "job_error" in record


def read_records(path: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """The complete records of ``path`` by job id (a cut-short last line is left out)."""
    records: dict[str, dict[str, Any]] = {}
    text = Path(path).read_text() if Path(path).is_file() else ""
    lines = text.split("\n")
    complete = lines[:-1]  # what follows the last newline is not a whole record
    for number, line in enumerate(complete, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            raise EdgecError(f"{path}: line {number} is not JSON ({exc.msg}): not a sweep results file") from None
        if not isinstance(record, dict) or "job_id" not in record:
            raise EdgecError(
                f"{path}: line {number} has no job_id (written by something other than edgec.sweep?); "
                "move the file away or start afresh"
            )
        records.setdefault(record["job_id"], record)
    return records


class ResultStore:
    """The results file ``path`` (None: records kept in memory only), opened for appending."""

    def __init__(self, path: str | os.PathLike | None) -> None:
        self.path = Path(path) if path is not None else None
        self.records: dict[str, dict[str, Any]] = {}
        self._file: IO[str] | None = None
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.records = read_records(self.path)
        self._drop_partial_line()
        self._file = open(self.path, "a")

    def _drop_partial_line(self) -> None:
        """Cut the file after its last newline: a line without one was being written when the
        sweep stopped, and the next record would otherwise be glued to it."""
        assert self.path is not None
        if not self.path.is_file():
            return
        with open(self.path, "rb+") as f:
            data = f.read()
            end = data.rfind(b"\n") + 1
            if end < len(data):
                f.truncate(end)

    def __contains__(self, job_id: str) -> bool:
        return job_id in self.records

    def add(self, job: Job, outcome: Outcome) -> dict[str, Any] | None:
        """Write ``outcome`` of ``job``; returns the record, or None if the job was already recorded."""
        if job.id in self.records:
            return None
        if outcome.ok:
            record = {"job_id": job.id, **(outcome.result or {})}
        else:
            record = {
                "job_id": job.id,
                "seed": job.seed,
                "job_params": job.params,
                "job_error": outcome.error,
                "job_traceback": outcome.traceback,
            }
        line = json.dumps(record) + "\n"
        if self._file is not None:
            self._file.write(line)
            self._file.flush()
            os.fsync(self._file.fileno())
        self.records[job.id] = record
        return record

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
