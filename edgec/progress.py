"""The one progress line edgec draws: a label, a bar, ``done/total`` and the time elapsed.

``edgec compile``'s status line (calibration, latency runs) and :mod:`edgec.sweep`'s bar
over jobs are both this line, so a long step looks the same wherever it runs.
"""

from __future__ import annotations

from rich.progress_bar import ProgressBar
from rich.table import Table

__all__ = ["progress_line"]


def progress_line(label: str, done: int, total: int | None, elapsed_s: float, note: str = "") -> Table:
    """``label``, a 30-column bar (pulsing while ``total`` is unknown), ``done/total``, ``m:ss``
    and ``note`` (e.g. how many jobs failed), as one renderable row."""
    elapsed = int(elapsed_s)
    line = Table.grid(padding=(0, 1))
    cells = [
        label,
        ProgressBar(total=total, completed=done, width=30, pulse=total is None),
        f"{done}/{total if total is not None else '?'}",
        f"{elapsed // 60}:{elapsed % 60:02d}",
    ]
    line.add_row(*cells, *([note] if note else []))
    return line
