"""The one onnxruntime session factory, and running a model in it.

Every session edgec opens comes from :func:`session`: the CPU execution provider,
onnxruntime's own logging off (its multi-line C++ messages never reach the user),
errors reduced to one line in an ``EdgecError``, and large initializers handed over
as arrays (``add_external_initializers``) instead of being serialized into the model.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np
import onnx
import onnx_ir as ir
import onnxruntime as ort

from edgec.errors import BackendError, BudgetExceededError, EdgecError, ModelLoadError
from edgec.ir.load import DEFAULT_BYTE_BUDGET, check_model_file, tensor_nbytes
from edgec.ir.save import SUPPLIED_BY_NAME, model_to_bytes, proto_shell

ModelSource = ir.Model | onnx.ModelProto | bytes | str | os.PathLike
# Initializers at least this large are handed to onnxruntime as arrays instead of being
# serialized into the model (which costs two full copies of the weights).
IN_MEMORY_MIN_BYTES = 1 << 14
# onnxruntime's FATAL level: nothing below a crash is logged by onnxruntime itself.
_LOG_SEVERITY = 4
_OPTIMIZATION = {
    True: ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    False: ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "none": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
}
_ARRAY_TYPES = frozenset(
    {
        ir.DataType.FLOAT,
        ir.DataType.DOUBLE,
        ir.DataType.FLOAT16,
        ir.DataType.INT8,
        ir.DataType.INT16,
        ir.DataType.INT32,
        ir.DataType.INT64,
        ir.DataType.UINT8,
        ir.DataType.UINT16,
        ir.DataType.UINT32,
        ir.DataType.UINT64,
        ir.DataType.BOOL,
    }
)
# The oracle's session config: no QDQ transformers (see oracle_session).
ORACLE_CONFIG = {"session.disable_quant_qdq": "1"}
_ORT_PREFIX = re.compile(r"^\[ONNXRuntimeError\]\s*:\s*\d+\s*:\s*\w+\s*:\s*")

ort.set_default_logger_severity(_LOG_SEVERITY)


def one_line(error: BaseException) -> str:
    """``error``'s message on one line, without onnxruntime's ``[ONNXRuntimeError] : N : CODE :``."""
    text = " ".join(part.strip() for part in str(error).splitlines() if part.strip())
    return _ORT_PREFIX.sub("", re.sub(r"\s+", " ", text)) or type(error).__name__


def session(
    model: ModelSource,
    *,
    threads: int | None = None,
    inter_threads: int | None = None,
    optimize: bool | Literal["all", "basic", "none"] = True,
    initializers: Mapping[str, np.ndarray] | None = None,
    spinning: bool = True,
    label: str | None = None,
    error: type[EdgecError] = ModelLoadError,
    byte_budget: int = DEFAULT_BYTE_BUDGET,
    config: Mapping[str, str] | None = None,
    mem_pattern: bool = True,
) -> ort.InferenceSession:
    """An onnxruntime session on the CPU execution provider.

    ``model`` is an IR model, a ModelProto, serialized bytes or a path; a path is first
    checked like ``load_model`` (byte budget, external data containment), then opened by
    onnxruntime directly. ``threads`` / ``inter_threads`` set the intra- / inter-op thread
    counts; ``optimize`` is True (all graph optimizations), ``"basic"`` or False (none);
    a QDQ model is run with :func:`oracle_session`, never with optimizations;
    ``spinning=False`` stops idle threads spinning (a one-off run). ``initializers`` are
    arrays for initializers the model declares as external tensors (the caller keeps them
    alive); large initializers of an IR model or a ModelProto are handed over that way
    too. ``config`` holds further session config entries (``session.disable_quant_qdq``,
    ...). ``mem_pattern=False`` turns off onnxruntime's memory pattern planning, whose first
    run grows faster than the graph when it holds tens of thousands of small tensors. A
    model onnxruntime refuses raises ``error`` with one line naming ``label``.
    """
    options = ort.SessionOptions()
    options.log_severity_level = _LOG_SEVERITY
    options.graph_optimization_level = _OPTIMIZATION[optimize]
    if threads is not None:
        options.intra_op_num_threads = threads
    if inter_threads is not None:
        options.inter_op_num_threads = inter_threads
    options.enable_mem_pattern = mem_pattern
    if not spinning:
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    for key, value in (config or {}).items():
        options.add_session_config_entry(key, value)
    arrays = dict(initializers or {})
    if isinstance(model, ir.Model):
        source: bytes | str = _bytes_supplying(model, arrays)
    elif isinstance(model, onnx.ModelProto):
        source = _proto_supplying(model, arrays)
    elif isinstance(model, (bytes, bytearray, memoryview)):
        source = bytes(model)
    else:
        check_model_file(model, byte_budget)
        source = os.fspath(model)
    if label is None:
        label = source if isinstance(source, str) else "the model"
    if arrays:
        ort_values = [ort.OrtValue.ortvalue_from_numpy(np.ascontiguousarray(a)) for a in arrays.values()]
        options.add_external_initializers(list(arrays), ort_values)
    try:
        result = ort.InferenceSession(source, sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as failure:  # onnxruntime raises its own exception types
        raise error(f"{label}: onnxruntime cannot load it: {one_line(failure)}") from failure
    # onnxruntime may use the arrays' memory directly: keep them alive with the session.
    result._edgec_supplied_initializers = (arrays, ort_values) if arrays else ()  # type: ignore[attr-defined]
    return result


# The name the factory had first; the same function.
ort_session = session


def oracle_session(model: ModelSource, **options: Any) -> ort.InferenceSession:
    """A session that runs a QDQ model (``quantized.onnx``) exactly as written: each
    ``DequantizeLinear`` -> the float op -> ``QuantizeLinear``, no fused or re-quantized
    kernels.

    onnxruntime's optimizer, already at its basic level, replaces
    ``DequantizeLinear -> op -> QuantizeLinear`` groups by integer kernels: a
    ConvTranspose or Conv whose weight is float then has that weight quantized by
    onnxruntime itself (int8, per tensor), tens of output steps away from the model's
    meaning. So graph optimizations are off (``ORT_DISABLE_ALL``) and the QDQ
    transformers disabled besides (``session.disable_quant_qdq``). ``options`` are
    :func:`session`'s, but ``optimize``.
    """
    if "optimize" in options:
        raise TypeError("oracle_session runs without graph optimizations: no 'optimize' option")
    config = {**options.pop("config", {}), **ORACLE_CONFIG}
    return session(model, optimize="none", config=config, **options)


def _suppliable(tensor: ir.TensorProtocol | None) -> bool:
    return (
        tensor is not None
        and tensor.dtype in _ARRAY_TYPES
        and tensor.nbytes >= IN_MEMORY_MIN_BYTES
        and not (isinstance(tensor, ir.ExternalTensor) and tensor.location == SUPPLIED_BY_NAME)
    )


def _bytes_supplying(model: ir.Model, arrays: dict[str, np.ndarray]) -> bytes:
    """The serialized model with its large main-graph initializers left out of the bytes:
    their arrays (memory-mapped ones stay mapped) go into ``arrays`` by name."""
    supplied = [(v, v.const_value) for v in model.graph.initializers.values() if _suppliable(v.const_value)]
    try:
        for value, tensor in supplied:
            arrays[value.name] = tensor.numpy()
            value.const_value = ir.ExternalTensor(
                SUPPLIED_BY_NAME, offset=None, length=None, dtype=tensor.dtype, shape=tensor.shape, name=tensor.name
            )
        return model_to_bytes(model)
    finally:
        for value, tensor in supplied:
            value.const_value = tensor


def _proto_supplying(proto: onnx.ModelProto, arrays: dict[str, np.ndarray]) -> bytes:
    """The serialized proto with its large raw-data main-graph initializers declared external:
    their arrays (views of the proto's bytes, not copies) go into ``arrays`` by name."""
    shell = proto_shell(proto)
    for tensor in proto.graph.initializer:
        dtype = ir.DataType(tensor.data_type)
        if (
            tensor.data_location == onnx.TensorProto.EXTERNAL
            or dtype not in _ARRAY_TYPES
            or len(tensor.raw_data) < IN_MEMORY_MIN_BYTES
        ):
            shell.graph.initializer.append(tensor)
            continue
        array = np.frombuffer(tensor.raw_data, dtype=dtype.numpy()).reshape(tuple(tensor.dims))
        arrays[tensor.name] = array
        ref = shell.graph.initializer.add(name=tensor.name, data_type=tensor.data_type, dims=tensor.dims)
        ref.data_location = onnx.TensorProto.EXTERNAL
        for key, value in (("location", SUPPLIED_BY_NAME), ("offset", "0"), ("length", str(array.nbytes))):
            ref.external_data.add(key=key, value=value)
    return shell.SerializeToString()


_ORT_TYPES: dict[str, np.dtype] = {
    f"tensor({name})": np.dtype(dtype)
    for name, dtype in {
        "float": np.float32,
        "double": np.float64,
        "float16": np.float16,
        "int8": np.int8,
        "int16": np.int16,
        "int32": np.int32,
        "int64": np.int64,
        "uint8": np.uint8,
        "uint16": np.uint16,
        "uint32": np.uint32,
        "uint64": np.uint64,
        "bool": np.bool_,
        "string": np.object_,
    }.items()
}


def input_specs(model_or_session: Any) -> list[tuple[str, tuple[int, ...], np.dtype]]:
    """(name, concrete shape, numpy dtype) of each input to feed; dynamic dims become 1."""
    specs = []
    if isinstance(model_or_session, ort.InferenceSession):
        for arg in model_or_session.get_inputs():
            if arg.type not in _ORT_TYPES:
                raise EdgecError(f"cannot make a random value for input '{arg.name}' of type {arg.type}")
            shape = tuple(d if isinstance(d, int) and d >= 0 else 1 for d in arg.shape)
            specs.append((arg.name, shape, _ORT_TYPES[arg.type]))
        return specs
    graph = model_or_session.graph
    for value in graph.inputs:
        if value.is_initializer():
            continue  # ir_version < 4 lists initializers as inputs; they are not fed
        if not isinstance(value.type, ir.TensorType):
            raise EdgecError(f"cannot make a random value for input '{value.name}' of type {value.type}")
        dims = value.shape.dims if value.shape is not None else ()
        shape = tuple(d if isinstance(d, int) and d >= 0 else 1 for d in dims)
        dtype = np.dtype(np.object_) if value.dtype == ir.DataType.STRING else value.dtype.numpy()
        specs.append((value.name, shape, dtype))
    return specs


def random_inputs(
    model_or_session: ir.Model | ort.InferenceSession | str | os.PathLike, *, seed: int = 0
) -> dict[str, np.ndarray]:
    """Deterministic random inputs: floats ~N(0, 1), integers in [0, 4), random bools.

    Dynamic dimensions are 1. The same model gives the same arrays whether it is
    passed as an IR model or as a session.
    """
    if isinstance(model_or_session, (str, os.PathLike)):
        model_or_session = session(model_or_session)
    rng = np.random.default_rng(seed)
    inputs = {}
    for name, shape, dtype in input_specs(model_or_session):
        if dtype.kind != "O" and tensor_nbytes(shape, dtype) > DEFAULT_BYTE_BUDGET:
            raise BudgetExceededError(
                f"input '{name}' of shape {list(shape)} needs {tensor_nbytes(shape, dtype)} bytes, "
                f"over the byte budget of {DEFAULT_BYTE_BUDGET}"
            )
        if dtype == np.bool_:
            array = rng.integers(0, 2, size=shape).astype(np.bool_)
        elif dtype.kind in "iu":
            array = rng.integers(0, 4, size=shape).astype(dtype)
        elif dtype.kind == "O":
            array = np.full(shape, "a", dtype=np.object_)
        else:
            array = rng.standard_normal(shape, dtype=np.float32).astype(dtype)
        inputs[name] = array
    return inputs


def run_model(model: ir.Model | ort.InferenceSession, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Run the model in onnxruntime (CPU); return its outputs by name. A failed run
    raises ``BackendError`` with onnxruntime's message on one line."""
    opened = model if isinstance(model, ort.InferenceSession) else session(model)
    names = [arg.name for arg in opened.get_outputs()]
    try:
        results = opened.run(names, dict(inputs))
    except Exception as failure:  # onnxruntime raises its own exception types
        raise BackendError(f"onnxruntime cannot run the model: {one_line(failure)}") from failure
    return dict(zip(names, results, strict=True))
