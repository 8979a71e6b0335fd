"""The Artifact: a directory a backend compiles into and loads from.

Every artifact has ``model.onnx``, ``program.json`` (what the backend needs to load
it, including which backend), ``report.json`` and ``report.md``; backends add their
own files. An artifact is written into a temporary sibling directory and renamed
into place only when complete, so a failed compile leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from edgec.errors import BackendError, OptionError

PROGRAM_FORMAT = 1


@dataclass
class Artifact:
    path: Path
    program: dict[str, Any]
    report: dict[str, Any]

    @property
    def backend_name(self) -> str:
        return self.program["backend"]

    @property
    def model_path(self) -> Path:
        return self.path / self.program.get("model", "model.onnx")

    def load_executable(self, blocked: frozenset[str] = frozenset()):
        """Open the artifact on the backend that compiled it."""
        from edgec.registry import default_registry

        return default_registry(blocked).get_backend(self.backend_name).load(self)


def load_artifact(path: str | os.PathLike) -> Artifact:
    path = Path(path)
    program_file = path / "program.json"
    if not program_file.is_file():
        raise BackendError(f"{path} is not an edgec artifact (no program.json)")
    try:
        program = json.loads(program_file.read_text())
        report_file = path / "report.json"
        report = json.loads(report_file.read_text()) if report_file.is_file() else {}
    except (OSError, json.JSONDecodeError) as exc:
        raise BackendError(f"{path}: unreadable artifact: {exc}") from exc
    if program.get("format") != PROGRAM_FORMAT or "backend" not in program:
        raise BackendError(f"{path}: program.json has format {program.get('format')!r}, expected {PROGRAM_FORMAT}")
    return Artifact(path, program, report)


def write_program(out_dir: Path, backend: str, **fields: Any) -> dict[str, Any]:
    program = {"format": PROGRAM_FORMAT, "backend": backend, "model": "model.onnx", **fields}
    (out_dir / "program.json").write_text(json.dumps(program, indent=2) + "\n")
    return program


@contextlib.contextmanager
def artifact_writer(output: str | os.PathLike, *, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary directory beside ``output``; rename it to ``output`` on success.

    On any error the temporary directory is removed and ``output`` is untouched.
    """
    output = Path(output).absolute()
    if output.exists() and not output.is_dir():
        raise OptionError(f"output {output} exists and is not a directory")
    if output.exists() and not overwrite:
        raise OptionError(f"output {output} exists")
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{output.name}.", suffix=".tmp", dir=output.parent))
    try:
        yield tmp
        if output.exists():
            old = output.with_name(f".{output.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            output.rename(old)
            tmp.rename(output)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(output)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
