"""The ``edgec`` command line.

Every user error prints one line ``edgec: error: ...`` on stderr and exits 2; a
traceback appears only with ``--debug``.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import warnings
from pathlib import Path
from typing import Any

import click
import numpy as np
from rich.console import Console
from rich.table import Table

from edgec.cli_info import models, passes, targets
from edgec.cli_lerobot import compile_deployment, export, is_deployment_spec
from edgec.errors import EdgecError, OptionError
from edgec.zoo.resolve import ZOO_PREFIX, resolve_model

# Not a terminal (a file, a pipe): lines as long as they need, so node names and paths
# are never broken across lines; rich would otherwise wrap at 80 columns.
_UNWRAPPED = 100_000
console = Console(width=None if sys.stdout.isatty() else _UNWRAPPED)
err_console = Console(stderr=True, width=None if sys.stderr.isatty() else _UNWRAPPED)

DEFAULT_MODEL = "zoo:act"

INPUT_SHAPE = click.option(
    "--input-shape",
    "input_shape",
    multiple=True,
    metavar="NAME=D1,D2,...",
    help="Compile a dynamic input for this static shape (repeatable); default: the calibration data's.",
)


class ByteBudget(click.ParamType):
    """A byte budget in GiB: a finite number above zero (nan, inf, 0 and negatives refused)."""

    name = "GiB"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        try:
            gib = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number of GiB", param, ctx)
        if not math.isfinite(gib) or gib <= 0 or gib * 2**30 < 1:
            self.fail(f"{value!r} must be a finite number of GiB above zero", param, ctx)
        return int(gib * 2**30)


BYTE_BUDGET = ByteBudget()
DEFAULT_BYTE_BUDGET_GIB = "4"


def quiet_library_logs(debug: bool) -> None:
    """Our one-line errors only: onnx_ir's logger and onnxruntime's C++ log stay quiet unless --debug."""
    import logging

    if debug:
        return
    logging.getLogger("onnx_ir").setLevel(logging.CRITICAL + 1)
    logging.getLogger("onnxscript").setLevel(logging.CRITICAL + 1)
    try:
        import onnxruntime

        onnxruntime.set_default_logger_severity(4)  # fatal only
    except ImportError:
        pass


class _Status:
    """A one-line progress display on stderr (a spinner on a terminal, plain lines otherwise);
    :meth:`progress` (a pass's ``ctx.report_progress``) adds a bar to the line on a terminal."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self._status = None
        self._message = ""
        self._started: dict[str, float] = {}

    def __enter__(self) -> _Status:
        if self.enabled and err_console.is_terminal:
            self._status = err_console.status("starting")
            self._status.__enter__()
        return self

    def __call__(self, message: str) -> None:
        if not self.enabled:
            return
        self._message = message
        if self._status is not None:
            self._status.update(message)
        else:
            err_console.print(f"[dim]edgec: {message}[/dim]", highlight=False)

    def progress(self, what: str, done: int, total: int | None) -> None:
        """``what`` (e.g. "calibrating"): ``done`` of ``total`` steps, as a bar with the count
        and the time elapsed."""
        if self._status is None:
            return
        import time

        from edgec.progress import progress_line

        now = time.monotonic()
        if done == 0 or what not in self._started:
            self._started[what] = now
        self._status.update(progress_line(f"{self._message}: {what}", done, total, now - self._started[what]))

    def __exit__(self, *exc) -> None:
        if self._status is not None:
            self._status.__exit__(*exc)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--debug", is_flag=True, help="Show tracebacks for errors.")
@click.option(
    "--block-plugin", "blocked", multiple=True, metavar="NAME", help="Ignore the pass or backend plugin NAME."
)
@click.version_option(package_name="edgec")
@click.pass_context
def cli(ctx: click.Context, debug: bool, blocked: tuple[str, ...]) -> None:
    """edgec: compile robot policies for the RDK X5 and run them in control loops."""
    ctx.obj = {"debug": debug, "blocked": frozenset(blocked)}
    quiet_library_logs(debug)


def _registry(ctx: click.Context):
    from edgec.registry import default_registry

    return default_registry(ctx.obj["blocked"])


def _split(values: tuple[str, ...]) -> list[str]:
    return [v.strip() for item in values for v in item.split(",") if v.strip()]


def _options(settings: tuple[str, ...], target: str, dtype: str | None) -> dict[str, dict[str, Any]]:
    """``--set`` items by pass (or target) name, with ``--dtype`` as the target's ``dtype``."""
    from edgec.compiler import parse_pass_options

    options: dict[str, dict[str, Any]] = parse_pass_options(settings)
    if dtype is not None:
        given = options.get(target, {}).get("dtype")
        if given is not None and given != dtype:
            raise OptionError(f"--dtype {dtype} contradicts --set {target}.dtype={given}")
        options.setdefault(target, {})["dtype"] = dtype
    return options


@cli.command()
@click.argument("model", required=False, default=DEFAULT_MODEL)
@click.option("--target", "-t", default="x5", show_default=True, help="Backend to compile for (see `edgec targets`).")
@click.option(
    "--output", "-o", help="Artifact directory [default: out/<model>-<target>]; replaces only an edgec artifact."
)
@click.option("--passes", "passes", help="Comma-separated pipeline replacing the target's default.")
@click.option(
    "--insert",
    multiple=True,
    metavar="PASS",
    help="Add a plugin pass to the pipeline, placed by its after/before constraints (repeatable).",
)
@click.option(
    "--disable", multiple=True, metavar="PASS", help="Skip a pass of the pipeline (repeatable or comma-separated)."
)
@click.option(
    "--set",
    "settings",
    multiple=True,
    metavar="PASS.OPTION=VALUE",
    help="A pass option (see `edgec passes`), or a target option (x5.dtype=int8; see `edgec targets`).",
)
@click.option("--dtype", type=click.Choice(["int8", "int16"]), help="The target's quantization dtype (x5.dtype).")
@click.option(
    "--calib", help="Calibration data: FILE.npz, a sample directory, lerobot-dataset:DIR[:EPISODES], 'random'."
)
@INPUT_SHAPE
@click.option("--run-on-cpu", multiple=True, metavar="NODE", help="Force a node onto the CPU (x5).")
@click.option("--run-on-bpu", multiple=True, metavar="NODE", help="Force a node onto the BPU (x5).")
@click.option("--dtype-override", multiple=True, metavar="NODE=DTYPE", help="Per-node quantization dtype (x5).")
@click.option("--verify", is_flag=True, help="Check after every transform pass that the outputs are unchanged.")
@click.option(
    "--byte-budget",
    type=BYTE_BUDGET,
    default=DEFAULT_BYTE_BUDGET_GIB,
    show_default=True,
    help="Largest allocation allowed, GiB.",
)
@click.option("--quiet", "-q", is_flag=True, help="No progress display.")
@click.pass_context
def compile(
    ctx: click.Context,
    model: str,
    target: str,
    output: str | None,
    passes: str | None,
    insert: tuple[str, ...],
    disable: tuple[str, ...],
    settings: tuple[str, ...],
    dtype: str | None,
    calib: str | None,
    input_shape: tuple[str, ...],
    run_on_cpu: tuple[str, ...],
    run_on_bpu: tuple[str, ...],
    dtype_override: tuple[str, ...],
    verify: bool,
    byte_budget: int,
    quiet: bool,
) -> None:
    """Compile MODEL (an ONNX file, zoo:NAME (see `edgec models`) or lerobot:DIR; default: the bundled ACT) into an artifact."""
    from edgec.compiler import CalibrationWarning, compile_model
    from edgec.ir.shapes import parse_input_shapes
    from edgec.summary import summary_table

    registry = _registry(ctx)
    options: dict[str, dict[str, Any]] = _options(settings, target, dtype)
    registry.get_backend(target, options.get(target))  # unknown target or option: fail first
    for key, values in (("run_on_cpu", run_on_cpu), ("run_on_bpu", run_on_bpu)):
        if values:
            options.setdefault("partition", {})[key] = ",".join(_split(values))
    if dtype_override:
        options.setdefault("quantize", {})["dtype_override"] = ",".join(_split(dtype_override))
    pass_list = _split((passes,)) if passes else None
    if is_deployment_spec(model):  # a Diffusion Policy: two artifacts and the loop
        with _Status(not quiet) as status:
            return compile_deployment(model, target, output, calib, options, status, byte_budget=byte_budget)
    with _Status(not quiet) as status, warnings.catch_warnings():
        warnings.simplefilter("always", CalibrationWarning)
        warnings.showwarning = _print_warning
        path = resolve_model(model, status)
        stem = Path(model[len(ZOO_PREFIX) :] if model.startswith(ZOO_PREFIX) else path.stem).name
        output = str(Path("out") / f"{stem}-{target}") if output is None else output
        artifact = compile_model(
            path,
            target,
            output,
            passes=pass_list,
            insert=_split(insert),
            disable=_split(disable),
            options=options,
            calibration=calib,
            verify=verify,
            byte_budget=byte_budget,
            blocked_plugins=ctx.obj["blocked"],
            progress=status,
            pass_progress=status.progress,
            model_name=stem,
            input_shapes=parse_input_shapes(input_shape),
        )
    console.print(summary_table(artifact, Path(output)))
    console.print(f"report: {Path(output) / 'report.md'}")


def _print_warning(message, category, filename, lineno, file=None, line=None) -> None:
    err_console.print(f"edgec: warning: {message}", highlight=False, soft_wrap=True)


@cli.command()
@click.argument("model", required=False, default=DEFAULT_MODEL)
@click.option("--target", "-t", default="x5", show_default=True, help="Backend to check for (see `edgec targets`).")
@click.option(
    "--disable",
    multiple=True,
    metavar="PASS",
    help="Skip a pass of the check pipeline (repeatable or comma-separated).",
)
@click.option(
    "--set", "settings", multiple=True, metavar="PASS.OPTION=VALUE", help="A pass option (see `edgec passes`)."
)
@click.option("--dtype", type=click.Choice(["int8", "int16"]), help="The target's quantization dtype (x5.dtype).")
@click.option("--run-on-cpu", multiple=True, metavar="NODE", help="Force a node onto the CPU (x5).")
@click.option("--run-on-bpu", multiple=True, metavar="NODE", help="Force a node onto the BPU (x5).")
@INPUT_SHAPE
@click.option("--json", "as_json", is_flag=True, help="Print the placement as JSON (nodes, counts, decisions).")
@click.pass_context
def check(
    ctx: click.Context,
    model: str,
    target: str,
    disable: tuple[str, ...],
    settings: tuple[str, ...],
    dtype: str | None,
    run_on_cpu: tuple[str, ...],
    run_on_bpu: tuple[str, ...],
    input_shape: tuple[str, ...],
    as_json: bool,
) -> None:
    """Show where each node of MODEL runs on TARGET, and why."""
    from edgec.compiler import check_model
    from edgec.ir.shapes import parse_input_shapes

    options: dict[str, dict[str, Any]] = _options(settings, target, dtype)
    for key, values in (("run_on_cpu", run_on_cpu), ("run_on_bpu", run_on_bpu)):
        if values:
            options.setdefault("partition", {})[key] = ",".join(_split(values))
    with _Status() as status:
        table = check_model(
            model,
            target,
            options=options,
            disable=_split(disable),
            blocked_plugins=ctx.obj["blocked"],
            progress=status,
            input_shapes=parse_input_shapes(input_shape),
        )
    if as_json:
        click.echo(json.dumps(table.to_dict(), indent=2))
    else:
        console.print(table)


@cli.command()
@click.argument("model", required=False, default=DEFAULT_MODEL)
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@click.pass_context
def inspect(ctx: click.Context, model: str, as_json: bool) -> None:
    """Summarise MODEL (a file, zoo:NAME, or an artifact directory: its model.onnx): inputs/outputs,
    op histogram, tensor ranks, parameters, MACs."""
    from edgec import analysis
    from edgec import ir as eir
    from edgec.artifact import load_artifact

    with _Status() as status:
        path = resolve_model(model, status)
        if path.is_dir():
            path = load_artifact(path).model_path
        loaded = eir.infer_shapes(eir.load_model(path))
        summary = analysis.model_summary(loaded)
    if as_json:
        click.echo(json.dumps(summary, indent=2))
        return
    io = Table(title="inputs and outputs")
    for col in ("kind", "name", "dtype", "shape"):
        io.add_column(col)
    for kind in ("input", "output"):
        for v in summary[kind + "s"]:
            shape = "?" if v["shape"] is None else " x ".join(map(str, v["shape"])) or "scalar"
            io.add_row(kind, v["name"], v["dtype"] or "?", shape)
    console.print(io)
    hist = Table(title="operators")
    hist.add_column("op")
    hist.add_column("count", justify="right")
    for op, n in summary["operators"].items():
        hist.add_row(op, str(n))
    console.print(hist)
    console.print("tensor ranks: " + ", ".join(f"rank {r}: {n}" for r, n in summary["tensor_ranks"].items()))
    console.print(f"parameters: {summary['parameters']:,}")
    console.print(f"MACs: {summary['macs']:,} per {summary['macs_per']}")


_BUDGET_HELP = "Largest input or dataset file to read, GiB."


@cli.command()
@click.argument("artifact", type=click.Path(path_type=Path))
@click.option(
    "--inputs",
    "inputs_file",
    type=click.Path(path_type=Path),
    help=".npz of inputs keyed by name [default: deterministic random].",
)
@click.option(
    "--save", type=click.Path(path_type=Path), help="Write the outputs to this .npz (its directory must exist)."
)
@click.option("--runs", type=click.IntRange(0), default=0, help="Also measure the host latency over this many runs.")
@click.option("--threads", type=click.IntRange(1), help="x5 simulator threads (sets EDGEC_THREADS) [default: all].")
@click.option("--byte-budget", type=BYTE_BUDGET, default=DEFAULT_BYTE_BUDGET_GIB, show_default=True, help=_BUDGET_HELP)
@click.pass_context
def run(
    ctx: click.Context,
    artifact: Path,
    inputs_file: Path | None,
    save: Path | None,
    runs: int,
    threads: int | None,
    byte_budget: int,
) -> None:
    """Run a compiled ARTIFACT on its backend and summarise the outputs."""
    from edgec.artifact import load_artifact
    from edgec.backends.base import check_inputs, measure_latency
    from edgec.run_inputs import synthetic_inputs

    if save is not None:
        _check_save_path(save)
    if threads is not None:
        os.environ["EDGEC_THREADS"] = str(threads)
    art = load_artifact(artifact)
    exe = art.load_executable(ctx.obj["blocked"])
    shapes, dtypes = exe.input_shapes(), exe.input_dtypes()
    if inputs_file is not None:
        inputs = load_npz(inputs_file, byte_budget, what="--inputs file")
        if list(inputs) == [""] and len(shapes) == 1:  # a .npy for a one-input model
            inputs = {next(iter(shapes)): inputs[""]}
        check_inputs(inputs, shapes, dtypes, error=OptionError, label=f"--inputs {inputs_file}")
    else:
        inputs = synthetic_inputs(shapes, dtypes)
    with _Status(err_console.is_terminal) as status:  # progress on a terminal; stderr stays for errors
        status("first run")
        result = exe.run(inputs)
        if runs:
            status(f"timing {runs} runs")
            latency = measure_latency(exe, inputs, runs=runs, progress=lambda d, t: status.progress("runs", d, t))
    table = Table(title=f"{art.report.get('model', artifact.name)} on {art.backend_name}")
    for col in ("output", "shape", "dtype", "min", "max", "mean"):
        table.add_column(col)
    for name, value in result.outputs.items():
        table.add_row(name, str(list(value.shape)), str(value.dtype), *_summary(value))
    console.print(table)
    execution = getattr(exe, "execution", None) or art.program.get("execution")
    if execution:  # e.g. the x5 simulator: BPU segments in emulated integer arithmetic
        console.print(f"executed on the host: {execution}", highlight=False, soft_wrap=True)
    console.print(f"host time: {result.host_seconds * 1e3:.2f} ms")
    if runs:
        console.print(
            f"host latency over {latency['runs']} runs: median {latency['median_ms']:.2f} ms, "
            f"min {latency['min_ms']:.2f} ms"
        )
    if result.predicted_latency_s is not None:
        console.print(f"predicted latency on {art.backend_name}: {result.predicted_latency_s * 1e3:.2f} ms")
    if save is not None:
        try:
            np.savez(save, **result.outputs)
        except OSError as exc:
            raise OptionError(f"--save {save}: cannot write: {exc.strerror or exc}") from None


def _summary(value: np.ndarray) -> tuple[str, str, str]:
    """min, max and mean of an output; '-' where they do not exist (empty, string)."""
    if value.size == 0 or value.dtype.kind not in "biuf":
        return "-", "-", "-"
    as_float = value.astype(np.float64)
    return f"{as_float.min():.4g}", f"{as_float.max():.4g}", f"{as_float.mean():.4g}"


def _check_save_path(save: Path) -> None:
    """--save writes a file into an existing directory; edgec does not create directories for it."""
    parent = save.parent if str(save.parent) else Path(".")
    if not parent.is_dir():
        raise OptionError(f"--save {save}: the directory {parent} does not exist")
    if save.is_dir():
        raise OptionError(f"--save {save} is a directory; give a file name such as {save / 'outputs.npz'}")


@cli.command()
@click.argument("artifact", type=click.Path(path_type=Path))
@click.option(
    "--data",
    "data_path",
    type=click.Path(path_type=Path),
    required=True,
    help=".npz of inputs and ground-truth outputs keyed by name (a leading sample axis is allowed).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option("--byte-budget", type=BYTE_BUDGET, default=DEFAULT_BYTE_BUDGET_GIB, show_default=True, help=_BUDGET_HELP)
def evaluate(artifact: Path, data_path: Path, as_json: bool, byte_budget: int) -> None:
    """Accuracy of a compiled ARTIFACT on a dataset: the paper's e0/e1 and the output cosine."""

    from edgec.accuracy import evaluate_artifact

    report = evaluate_artifact(artifact, data_path, byte_budget=byte_budget)
    if as_json:
        console.print_json(json.dumps(report.to_dict(), default=str))
        return
    table = Table(title=f"{artifact.name}: {report.samples} samples ({report.runner})")
    for col in ("output", "e0", "e1", "e0/e1", "cosine", "SQNR dB"):
        table.add_column(col)
    for o in report.outputs:
        table.add_row(
            o.name,
            f"{o.e0:.4g}",
            f"{o.e1:.4g}",
            f"{o.accuracy:.4f}",
            f"{o.cosine:.6f}",
            "inf" if o.sqnr_db is None else f"{o.sqnr_db:.1f}",
        )
    console.print(table)
    console.print(report.summary())


@cli.command("export-oe")
@click.argument("artifact", type=click.Path(path_type=Path))
@click.option(
    "--output", "-o", type=click.Path(path_type=Path), required=True, help="New (or empty) directory to write."
)
@click.option("--calib", help="Calibration data for the converter: FILE.npz or a directory of samples.")
@click.option("--prefix", help="output_model_file_prefix [default: the model's name].")
def export_oe(artifact: Path, output: Path, calib: str | None, prefix: str | None) -> None:
    """Write an x5 ARTIFACT as a project for the vendor's converter (hb_mapper makertbin, march bayes-e)."""
    from edgec.backends.x5.export_oe import export_oe as export

    result = export(artifact, output, calib, prefix=prefix)
    console.print(
        f"wrote {result.path}: config.yaml, model.onnx, {result.samples} calibration samples, "
        f"{len(result.int16_nodes)} int16 nodes in node_info",
        soft_wrap=True,
        highlight=False,
    )
    for note in result.notes:
        console.print(f"note: {note}", soft_wrap=True, highlight=False, markup=False)
    console.print(
        f"next, in the OpenExplorer docker: cd {result.path} && "
        "hb_mapper makertbin --config config.yaml --model-type onnx",
        soft_wrap=True,
        highlight=False,
    )


def load_npz(path: Path, byte_budget: int = 4 << 30, what: str = "array file") -> dict[str, np.ndarray]:
    """The arrays of an .npz (or .npy, key ""), read by :func:`edgec.ir.files.read_arrays`."""
    from edgec.ir.files import read_arrays

    return read_arrays(path, byte_budget, what=what, error=OptionError)


for _command in (passes, targets, models, export):
    cli.add_command(_command)


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    debug = "--debug" in args
    try:
        code = cli.main(args=args, prog_name="edgec", standalone_mode=False)
    except SystemExit as exc:  # compile_model turns SIGTERM into SystemExit(143) after cleaning up
        if exc.code == 128 + signal.SIGTERM:
            err_console.print("edgec: terminated", highlight=False)
        raise
    except click.exceptions.Exit as exc:
        code = exc.exit_code
    except click.exceptions.Abort:
        err_console.print("edgec: aborted", highlight=False)
        code = 1
    except click.ClickException as exc:
        _fail(exc.format_message())
    except EdgecError as exc:
        if debug:
            raise
        _fail(str(exc))
    sys.exit(code if isinstance(code, int) else 0)


def _fail(message: str) -> None:
    one_line = " ".join(message.split())
    print(f"edgec: error: {one_line}", file=sys.stderr)
    sys.exit(2)


if __name__ == "__main__":
    main()
