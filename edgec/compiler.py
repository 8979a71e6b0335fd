"""``compile``: load a model, run the target's pipeline, write an Artifact."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import threading
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import onnx_ir as ir

from edgec import ir as eir
from edgec import output_dir
from edgec.analysis import param_count
from edgec.artifact import Artifact, artifact_writer, load_artifact
from edgec.errors import BackendError, OptionError
from edgec.pipeline import (
    Instrument,
    PassContext,
    PassManager,
    PipelineResult,
    ProgressHook,
    ProgressInstrument,
    VerifyInstrument,
    insert_passes,
)
from edgec.registry import Registry, default_registry
from edgec.zoo.resolve import is_spec, resolve_model, spec_name

Progress = Callable[[str], None]


def parse_pass_options(items: Sequence[str]) -> dict[str, dict[str, str]]:
    """Turn ``["isu.strict=true", ...]`` into ``{"isu": {"strict": "true"}}``."""

    options: dict[str, dict[str, str]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        pass_name, dot, option = key.partition(".")
        if not sep or not dot or not pass_name or not option:
            raise OptionError(f"option {item!r} is not of the form PASS.OPTION=VALUE")
        options.setdefault(pass_name.strip(), {})[option.strip()] = value.strip()
    return options


def run_pipeline(
    model: ir.Model,
    ctx: PassContext,
    pass_names: Sequence[str],
    *,
    registry: Registry,
    verify: bool = False,
    progress: Progress | None = None,
) -> PipelineResult:
    passes = [registry.get_pass(name) for name in pass_names]
    for name in ctx.options:  # options for a pass that is not in the pipeline are a typo
        if name not in pass_names:
            from edgec.errors import OptionError

            raise OptionError(f"options given for pass {name!r}, which is not in the pipeline: {', '.join(pass_names)}")
    for name in ctx.disabled:
        registry.get_pass(name)  # an unknown name in --disable is an error too
    for p in passes:  # every pass's options built (and so checked) before the first pass runs
        ctx.options_for(p)
    instruments: list[Instrument] = []
    if progress is not None:
        instruments.append(ProgressInstrument(lambda n, i, t: progress(f"pass {i + 1}/{t}: {n}"), len(passes)))
    if verify:
        instruments.append(VerifyInstrument())
    return PassManager(passes, instruments).run(model, ctx)


RANDOM_CALIBRATION_WARNING = (
    "no calibration data given: calibrating on random inputs, so the accuracy is unknown "
    "(none is reported); pass calibration data (--calib) for real scales"
)


class CalibrationWarning(UserWarning):
    """Calibration falls back to random inputs."""


def compile_model(
    model: str | os.PathLike | ir.Model,
    target: str,
    output: str | os.PathLike,
    *,
    passes: Sequence[str] | None = None,
    insert: Sequence[str] = (),
    disable: Sequence[str] = (),
    options: dict[str, dict[str, Any]] | None = None,
    calibration: Any = None,
    verify: bool = False,
    byte_budget: int = eir.DEFAULT_BYTE_BUDGET,
    blocked_plugins: frozenset[str] = frozenset(),
    progress: Progress | None = None,
    pass_progress: ProgressHook | None = None,
    model_name: str | None = None,
    input_shapes: Mapping[str, Sequence[int]] | None = None,
) -> Artifact:
    """Compile ``model`` (a file, ``zoo:NAME`` or an ``ir.Model``) for ``target`` into ``output``.

    ``progress`` gets status lines, ``pass_progress`` the passes' ``ctx.report_progress``.

    The output-path rules are :mod:`edgec.output_dir`'s. Before the artifact is put in
    place the backend loads it: what the backend cannot load fails here, as a
    ``BackendError``. With a quantize pass and no ``calibration`` a
    :class:`CalibrationWarning` is issued and random inputs are used. SIGTERM during the
    compile (in the main thread, where it has its default action) removes the
    temporary directory and then exits as SIGTERM would.

    ``options`` maps a pass name, or the target's name, to its options (the target's,
    e.g. ``{"x5": {"dtype": "int8"}}``, are decided here once); ``insert`` names plugin
    passes placed into the pipeline by their ``after``/``before`` constraints.

    ``input_shapes`` fixes dynamic input dimensions (``{"obs": (1, 32)}``); without it they
    come from the calibration data, and a quantizing compile they leave dynamic fails naming the fix.
    """
    registry = default_registry(blocked_plugins)
    options = dict(options or {})
    backend = registry.get_backend(target, options.pop(target, None))
    pass_names = list(passes) if passes is not None else list(backend.default_pipeline)
    if insert:
        pass_names = insert_passes(pass_names, [registry.pass_class(n) for n in insert])
    for name in pass_names:
        registry.get_pass(name)  # fail on an unknown pass before loading anything
    quantizes = "quantize" in pass_names and "quantize" not in disable
    if calibration is not None and not (isinstance(calibration, str) and calibration == "random") and not quantizes:
        warnings.warn(
            f"calibration data given, but the pipeline ({', '.join(pass_names)}) has no quantize pass: it is not used",
            CalibrationWarning,
            stacklevel=2,
        )
    if calibration is None and quantizes:
        warnings.warn(RANDOM_CALIBRATION_WARNING, CalibrationWarning, stacklevel=2)
        calibration = "random"
    protected: list[Path] = []
    if isinstance(model, ir.Model):
        name = model_name or model.graph.name or "model"
    else:
        if is_spec(model):
            resolved = resolve_model(model, progress)
            name = model_name or spec_name(str(model), resolved)
            model = resolved
        else:
            name = model_name or Path(model).name
        protected.append(Path(model))
        output_dir.check_output(output_dir.normalize(output), protected)  # refuse before the slow load
        if progress:
            progress(f"loading {model}")
        model = eir.load_model(model, byte_budget=byte_budget)
    protected += _external_files(model)
    model_notes = _static_inputs(model, input_shapes, calibration, needs_static=quantizes)
    model_notes.append(f"exported model: {param_count(model):,} parameters (before the passes)")
    ctx = PassContext(
        target=backend,
        options=options,
        disabled=frozenset(disable),
        calibration=calibration,
        byte_budget=byte_budget,
        progress=pass_progress,
    )
    ctx.model_name = name
    with terminate_raises(), artifact_writer(output, protected=protected) as tmp:
        result = run_pipeline(model, ctx, pass_names, registry=registry, verify=verify, progress=progress)
        if progress:
            progress(f"compiling for {target}")
        report = backend.compile(result.model, ctx, result, tmp)
        report.notes += model_notes
        report.write(tmp)
        if progress:
            progress(f"loading the artifact on {target}")
        check_loads(backend, tmp)
    return load_artifact(output)


def _static_inputs(model: ir.Model, given: Any, calibration: Any, needs_static: bool) -> list[str]:
    """Fix dynamic input dimensions from ``given``, else from the calibration data; an error naming
    the fix when ``needs_static`` (calibration runs the model) and some stay dynamic."""
    if not given and not eir.dynamic_inputs(model):
        return []
    data = None if isinstance(calibration, str) and calibration == "random" else calibration
    return eir.static_input_shapes(model, given, data, required=needs_static)


def check_loads(backend: Any, directory: Path) -> None:
    """The backend opens the artifact in ``directory``; one ``BackendError`` line if it cannot."""
    try:
        backend.load(load_artifact(directory))
    except Exception as error:  # whatever the backend (or onnxruntime under it) rejects
        reason = one_line(str(error).replace(f"{directory}{os.sep}", ""))
        raise BackendError(f"the compiled artifact does not load on {backend.name}: {reason}") from error


_ORT_NOISE = (
    re.compile(r"\[ONNXRuntimeError\] : \d+ : \w+ : "),
    re.compile(r"Load model from \S+ failed:"),
    re.compile(r"/onnxruntime_src/\S+:\d+ "),
    re.compile(r"(?:\w+ )?onnxruntime::[\w:~]+\([^()]*\)( const)? "),
    re.compile(r"\S+\.cc:\d+ \w+ "),
)


def one_line(message: str) -> str:
    """``message`` on one line, without onnxruntime's C++ source locations."""
    for pattern in _ORT_NOISE:
        message = pattern.sub("", message)
    return " ".join(message.split())


def _external_files(model: ir.Model) -> list[Path]:
    """The files ``model``'s external tensors live in (protected from ``-o``)."""
    tensors = [v.const_value for g in model.graphs() for v in g.initializers.values() if v.const_value is not None]
    for node in model.graph.all_nodes():
        for attr in node.attributes.values():
            if not attr.is_ref() and attr.type == ir.AttributeType.TENSOR and attr.value is not None:
                tensors.append(attr.value)
    files = {Path(t.base_dir) / t.location for t in tensors if isinstance(t, ir.ExternalTensor)}
    return sorted(files)


@contextlib.contextmanager
def terminate_raises() -> Iterator[None]:
    """Turn SIGTERM into ``SystemExit(143)`` while the block runs, so cleanups run first.

    Only in the main thread and only where SIGTERM has its default action (a
    program's own handler is left alone).
    """
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) != signal.SIG_DFL:
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def check_model(
    model: str | os.PathLike | ir.Model,
    target: str,
    *,
    options: dict[str, dict[str, Any]] | None = None,
    disable: Sequence[str] = (),
    byte_budget: int = eir.DEFAULT_BYTE_BUDGET,
    blocked_plugins: frozenset[str] = frozenset(),
    progress: Progress | None = None,
    input_shapes: Mapping[str, Sequence[int]] | None = None,
) -> Any:
    """Where each node of ``model`` runs on ``target`` and why (what ``edgec check`` prints):
    the target's check pipeline, then its placement table."""
    registry = default_registry(blocked_plugins)
    options = dict(options or {})
    backend = registry.get_backend(target, options.pop(target, None))
    if backend.accelerator is None:
        raise OptionError(f"target {target!r} has no placement check: it runs every node on the host")
    if not isinstance(model, ir.Model):
        model = eir.load_model(resolve_model(model, progress), byte_budget=byte_budget)
    _static_inputs(model, input_shapes, None, needs_static=False)
    ctx = PassContext(target=backend, options=options, disabled=frozenset(disable))
    result = run_pipeline(model, ctx, backend.check_pipeline, registry=registry, progress=progress)
    return backend.check(result.model, ctx)
