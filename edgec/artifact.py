"""The Artifact: a directory a backend compiles into and loads from.

Every artifact has ``model.onnx``, ``program.json`` (what the backend needs to load
it, including which backend), ``report.json`` and ``report.md``; backends add their
own files. An artifact whose ONNX files share weights keeps them in one data file at its
root (program.json's ``weights``: file and size; :class:`edgec.ir.SharedWeights`), each
distinct tensor once. Format 2 is that layout; format 1 (an earlier edgec: every ONNX file
self-contained, segments in ``segments/``) is still read. An artifact is written into a temporary directory and put in place only
when complete, so a failed compile leaves nothing behind; where ``-o`` may write and
how an artifact replaces another is in :mod:`edgec.output_dir`.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from edgec import output_dir
from edgec.artifact_schema import PROGRAM, PROGRAM_PATH_FIELDS, REPORT, Field, validate
from edgec.errors import BackendError, OptionError
from edgec.ir.files import contained_file, read_text
from edgec.output_dir import PRODUCER

PROGRAM_FORMAT = 2  # written; format 1 (self-contained ONNX files, segments/) is read too
READ_FORMATS = (1, 2)


# program.json, report.json and quantization.json are small; refuse anything much larger.
JSON_BYTE_BUDGET = 64 << 20


@dataclass
class Artifact:
    """A loaded artifact: ``program`` and ``report`` are checked against
    :mod:`edgec.artifact_schema`, and every path ``program`` names lies inside ``path``."""

    path: Path
    program: dict[str, Any]
    report: dict[str, Any]

    @property
    def backend_name(self) -> str:
        return self.program["backend"]

    @property
    def model_path(self) -> Path:
        return self.file("model", "model.onnx")

    def file(self, field: str, default: str | None = None) -> Path:
        """The artifact file that program.json's ``field`` names (``default`` when absent),
        checked to lie inside the artifact and to be a regular file."""
        relative = self.program.get(field) or default
        return contained_file(self.path, relative, f"program.json field {field!r}", BackendError)

    def has_file(self, field: str) -> bool:
        return bool(self.program.get(field))

    def read_json(self, field: str, default: str, schema: Mapping[str, Field]) -> dict[str, Any]:
        """The JSON file program.json's ``field`` names, read safely and checked against ``schema``."""
        path = self.file(field, default)
        return validate(_read_json(path), schema, str(path))

    def load_executable(self, blocked: frozenset[str] = frozenset()):
        """Open the artifact on the backend that compiled it."""
        from edgec.registry import default_registry

        return default_registry(blocked).get_backend(self.backend_name).load(self)


def _read_json(path: Path) -> Any:
    text = read_text(path, "artifact file", JSON_BYTE_BUDGET, BackendError)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise BackendError(f"{path}: not valid JSON ({exc})") from None
    except RecursionError:
        raise BackendError(f"{path}: JSON nested too deeply") from None


def load_artifact(path: str | os.PathLike) -> Artifact:
    """Open an artifact directory: program.json and report.json parsed and validated,
    every path program.json names (model, segments, quantization, ...) contained.

    The path is resolved once (``-o`` is a symlink to the current version), so every file
    comes from the same version even while a compile replaces it.
    """
    path = Path(path)
    if not path.is_symlink():
        return _load_version(path)
    for _ in range(10):
        version = path.resolve()
        try:
            return _load_version(version)
        except BackendError:
            if version.is_dir():
                raise
            # the version was removed by a newer compile while it was read: read the newer one
    return _load_version(path.resolve())


def _load_version(path: Path) -> Artifact:
    if not path.is_dir():
        raise BackendError(f"{path} is not an edgec artifact (not a directory)")
    if not os.path.lexists(path / "program.json"):
        raise BackendError(f"{path} is not an edgec artifact (no program.json)")
    program_file = contained_file(path, "program.json", "program.json", BackendError)
    program = _read_json(program_file)
    if isinstance(program, dict) and program.get("format") not in READ_FORMATS:
        raise BackendError(
            f"{program_file}: format {program.get('format')!r}; this edgec reads formats "
            f"{', '.join(map(str, READ_FORMATS))} (a newer edgec wrote it, or it was changed: compile the model again)"
        )
    program = validate(program, PROGRAM, str(program_file))
    report: dict[str, Any] = {}
    if os.path.lexists(path / "report.json"):
        report_file = contained_file(path, "report.json", "report.json", BackendError)
        report = validate(_read_json(report_file), REPORT, str(report_file))
    art = Artifact(path, program, report)
    art.model_path  # noqa: B018 -- every artifact has its model
    for field in PROGRAM_PATH_FIELDS:
        if art.has_file(field):
            art.file(field)
    for i, entry in enumerate(program.get("segments", ())):
        contained_file(path, entry["file"], f"program.json field 'segments[{i}].file'", BackendError)
    if program.get("weights") is not None:
        _check_weights(path, program["weights"])
    return art


def _check_weights(path: Path, weights: Mapping[str, Any]) -> None:
    """The shared data file is there and whole (each tensor's bounds are checked when a model loads)."""
    data = contained_file(path, weights["file"], "program.json field 'weights.file'", BackendError)
    size = data.stat().st_size
    if size != weights["bytes"]:
        raise BackendError(
            f"{data}: {size} bytes, program.json says {weights['bytes']}: the artifact's shared weights "
            "are incomplete or were changed (copy the whole artifact again, or compile again)"
        )


def write_program(out_dir: Path, backend: str, **fields: Any) -> dict[str, Any]:
    """Write ``program.json``; ``producer`` marks it as edgec's (see :mod:`edgec.output_dir`)."""
    program = {"format": PROGRAM_FORMAT, "producer": PRODUCER, "backend": backend, "model": "model.onnx", **fields}
    (out_dir / "program.json").write_text(json.dumps(program, indent=2) + "\n")
    return program


@contextlib.contextmanager
def artifact_writer(output: str | os.PathLike, *, protected: Iterable[Path] = ()) -> Iterator[Path]:
    """Yield a temporary directory for a new artifact; make it ``output`` when the block succeeds.

    ``output`` becomes a symlink to a version directory in ``.OUTPUT.edgec/``, replaced
    by an atomic rename, so readers always find an artifact there; the rules on what
    may be replaced (never a user's files, the working directory, or a directory
    holding one of the ``protected`` paths: the model and its external data) are in
    :mod:`edgec.output_dir`. Every refusal is an ``OptionError``. On any error,
    KeyboardInterrupt and SystemExit included, the temporary directory and the
    parents created for ``output`` are removed and ``output`` is untouched.
    """
    out = output_dir.normalize(output)
    protected = list(protected)
    output_dir.check_output(out, protected)
    created: list[Path] = []
    tmp: Path | None = None
    try:
        try:
            created = output_dir.make_parents(out.parent)
            with output_dir.commit_lock(out) as versions:
                output_dir.remove_stale(versions)
                tmp = output_dir.make_temp(versions)
        except OSError as exc:
            raise OptionError(f"cannot write the artifact {out}: {_reason(exc)}") from None
        yield tmp
        try:
            with output_dir.commit_lock(out) as versions:
                output_dir.check_output(out, protected)
                output_dir.commit(tmp, out, versions)
        except OSError as exc:
            raise OptionError(f"cannot commit the artifact {out}: {_reason(exc)}") from None
    except BaseException:
        output_dir.discard(tmp, out, created)
        raise


def _reason(exc: OSError) -> str:
    where = f" ({exc.filename})" if exc.filename else ""
    return f"{exc.strerror or exc}{where}"
