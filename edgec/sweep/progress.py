"""A sweep's progress: a bar over jobs on a terminal (stderr), one line per finished job.

The bar is :func:`edgec.progress.progress_line`, the line ``edgec compile`` draws; it is
drawn only when stderr is a terminal. Each finished job prints a line (``[elapsed s
done/total] message``) on ``log`` (default: stdout), above the bar on a
terminal, so a log file gets the lines and no bar.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

from rich.console import Console
from rich.live import Live

from edgec.progress import progress_line

__all__ = ["JobProgress"]


class JobProgress:
    """``total`` jobs, ``done`` of them finished before this run; :meth:`finished` after each job."""

    def __init__(
        self, total: int, done: int = 0, *, label: str = "sweep", enabled: bool = True, log: TextIO | None = None
    ) -> None:
        self.total, self.done, self.failed = total, done, 0
        self.label = label
        self.enabled = enabled
        self.log = log
        self._started = time.monotonic()
        self._live: Live | None = None

    def _line(self):
        note = f"{self.failed} failed" if self.failed else ""
        return progress_line(f"{self.label}: jobs", self.done, self.total, time.monotonic() - self._started, note)

    def __enter__(self) -> JobProgress:
        console = Console(stderr=True)
        if self.enabled and console.is_terminal:
            self._live = Live(self._line(), console=console, refresh_per_second=4, transient=True)
            self._live.__enter__()
        return self

    def finished(self, message: str | None, failed: bool = False) -> None:
        """One more job done (``failed``: it raised); print ``message`` about it when given."""
        self.done += 1
        self.failed += int(failed)
        if message is not None and self.enabled:
            elapsed = time.monotonic() - self._started
            print(f"[{elapsed:7.1f} s {self.done}/{self.total}] {message}", file=self.log or sys.stdout, flush=True)
        if self._live is not None:
            self._live.update(self._line())

    def __exit__(self, *exc: object) -> None:
        if self._live is not None:
            self._live.__exit__(None, None, None)
            self._live = None
