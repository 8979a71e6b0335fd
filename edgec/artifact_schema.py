"""The shapes of program.json, report.json and quantization.json, checked on load.

A schema is a table ``field -> check``; a check returns ``None`` for a good value
or a short description of what is wrong. :func:`validate` walks a table and raises a
one-line ``BackendError`` naming the file and the field (``segments[0].file``), so a
tampered or truncated artifact fails before anything runs. Numbers must be finite
(JSON ``NaN`` and ``Infinity`` parse in Python); scales must also be positive.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from edgec.errors import BackendError

Check = Callable[[Any], "str | None"]


@dataclass(frozen=True)
class Field:
    check: Check
    required: bool = False


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _type_name(value: Any) -> str:
    return "null" if value is None else type(value).__name__


def string(value: Any) -> str | None:
    return None if isinstance(value, str) else f"must be a string, got {_type_name(value)} {_describe(value)}"


def nonempty_string(value: Any) -> str | None:
    return string(value) or (None if value else "must not be empty")


def boolean(value: Any) -> str | None:
    return None if isinstance(value, bool) else f"must be true or false, got {_describe(value)}"


def integer(minimum: int | None = None) -> Check:
    def check(value: Any) -> str | None:
        if isinstance(value, bool) or not isinstance(value, int):
            return f"must be an integer, got {_type_name(value)} {_describe(value)}"
        if minimum is not None and value < minimum:
            return f"must be at least {minimum}, got {value}"
        return None

    return check


def number(minimum: float | None = None, positive: bool = False) -> Check:
    """A finite JSON number (not a bool), at least ``minimum``, above 0 when ``positive``."""

    def check(value: Any) -> str | None:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return f"must be a number, got {_type_name(value)} {_describe(value)}"
        if not math.isfinite(value):
            return f"must be finite, got {value}"
        if positive and value <= 0:
            return f"must be positive, got {value}"
        if minimum is not None and value < minimum:
            return f"must be at least {minimum}, got {value}"
        return None

    return check


def optional(check: Check) -> Check:
    return lambda value: None if value is None else check(value)


def list_of(item: Check) -> Check:
    def check(value: Any) -> str | None:
        if not isinstance(value, list):
            return f"must be a list, got {_type_name(value)} {_describe(value)}"
        for i, element in enumerate(value):
            problem = item(element)
            if problem is not None:
                return _nested(f"[{i}]", problem)
        return None

    return check


def map_of(item: Check) -> Check:
    def check(value: Any) -> str | None:
        if not isinstance(value, dict):
            return f"must be an object, got {_type_name(value)} {_describe(value)}"
        for key, element in value.items():
            problem = item(element)
            if problem is not None:
                return _nested(f"[{key!r}]", problem)
        return None

    return check


def record(fields: Mapping[str, Field], *, closed: bool = False) -> Check:
    """An object with these fields; ``closed`` refuses fields not in the table."""

    def check(value: Any) -> str | None:
        if not isinstance(value, dict):
            return f"must be an object, got {_type_name(value)} {_describe(value)}"
        return _problem(value, fields, closed)

    return check


def _nested(prefix: str, problem: str) -> str:
    # "[0]" + ".file must ..." or "[0]" + " must ..."
    return prefix + (problem if problem.startswith((".", "[")) else " " + problem)


def _problem(value: Mapping[str, Any], fields: Mapping[str, Field], closed: bool) -> str | None:
    for name, spec in fields.items():
        if name not in value:
            if spec.required:
                return f".{name} is missing"
            continue
        problem = spec.check(value[name])
        if problem is not None:
            return _nested(f".{name}", problem)
    if closed:
        unknown = [k for k in value if k not in fields]
        if unknown:
            return f" has an unknown field {unknown[0]!r}"
    return None


def validate(data: Any, fields: Mapping[str, Field], label: str, *, closed: bool = False) -> dict[str, Any]:
    """``data`` if it is an object matching ``fields``; else a one-line BackendError."""
    if not isinstance(data, dict):
        raise BackendError(f"{label} must hold a JSON object, not {_type_name(data)} {_describe(data)}")
    problem = _problem(data, fields, closed)
    if problem is not None:
        raise BackendError(f"{label}: {problem.lstrip('.').lstrip()}")
    return data


# --------------------------------------------------------------------------- the tables

shape = list_of(integer(minimum=-1))
shapes = map_of(shape)
names = list_of(string)

SEGMENT = record(
    {
        "index": Field(integer(minimum=0), required=True),
        "unit": Field(nonempty_string, required=True),
        "file": Field(nonempty_string, required=True),
        "nodes": Field(names),
        "inputs": Field(names),
        "outputs": Field(names),
    }
)

# The data file the artifact's ONNX files share (edgec.ir.SharedWeights).
WEIGHTS = record(
    {
        "file": Field(nonempty_string, required=True),
        "bytes": Field(integer(minimum=0), required=True),
        "tensors": Field(integer(minimum=0)),
        "references": Field(integer(minimum=0)),
    }
)

# Fields holding a path inside the artifact (each checked for containment on load).
PROGRAM_PATH_FIELDS = ("model", "optimized_float", "quantized_model", "quantization")

PROGRAM: dict[str, Field] = {
    "format": Field(integer(), required=True),
    "backend": Field(nonempty_string, required=True),
    "model": Field(nonempty_string),
    "inputs": Field(shapes),
    "outputs": Field(shapes),
    "segments": Field(list_of(SEGMENT)),
    "dtype": Field(string),
    "execution": Field(string),
    "predicted_latency_ms": Field(optional(number(minimum=0.0))),
    "optimized_float": Field(optional(nonempty_string)),
    "quantized_model": Field(optional(nonempty_string)),
    "quantization": Field(optional(nonempty_string)),
    "weights": Field(optional(WEIGHTS)),
}

_SECTION = optional(map_of(lambda v: None))  # an object of anything (printed as is)
_PASS = record(
    {
        "name": Field(string, required=True),
        "seconds": Field(number(minimum=0.0), required=True),
        "modified": Field(boolean),
        "stats": Field(optional(map_of(lambda v: None))),
        "skipped": Field(boolean),
    }
)

REPORT: dict[str, Field] = {
    "target": Field(string),
    "model": Field(string),
    "latency_ms": Field(optional(number(minimum=0.0))),
    "latency_band": Field(_SECTION),
    "fps": Field(optional(number(minimum=0.0))),
    "bpu": Field(_SECTION),
    "cpu": Field(_SECTION),
    "transfers": Field(_SECTION),
    "ddr_bytes": Field(optional(integer(minimum=0))),
    "isu": Field(_SECTION),
    "quantization": Field(_SECTION),
    "passes": Field(list_of(_PASS)),
    "inputs": Field(shapes),
    "outputs": Field(shapes),
    "host": Field(_SECTION),
    "notes": Field(names),
    "diagnostics": Field(list_of(record({}))),
}

scale = number(positive=True)

_TENSOR_QUANT = record(
    {
        "scale": Field(scale, required=True),
        "dtype": Field(nonempty_string, required=True),
        "alias": Field(string),
    },
    closed=False,
)

_NODE_QUANT = record(
    {
        "op": Field(nonempty_string, required=True),
        "kind": Field(
            lambda v: (
                None
                if v in ("integer", "passthrough", "float")
                else f"must be 'integer', 'passthrough' or 'float', got {_describe(v)}"
            ),
            required=True,
        ),
        "dtype": Field(nonempty_string, required=True),
        "inputs": Field(names, required=True),
        "outputs": Field(names, required=True),
        "fused": Field(names),
        "weight": Field(
            optional(
                record(
                    {
                        "input": Field(integer(minimum=0), required=True),
                        "axis": Field(optional(integer())),
                        "scales": Field(list_of(scale), required=True),
                        "name": Field(string),
                    }
                )
            )
        ),
        "bias": Field(optional(record({"input": Field(integer(minimum=0), required=True), "name": Field(string)}))),
        "consts": Field(map_of(scale)),
    },
    closed=True,
)  # QuantParams.from_json builds NodeQuant(**entry)

QUANT_PARAMS = record(
    {
        "dtype": Field(nonempty_string, required=True),
        "method": Field(string, required=True),
        "samples": Field(integer(minimum=0), required=True),
        "tensors": Field(map_of(_TENSOR_QUANT), required=True),
        "nodes": Field(map_of(_NODE_QUANT), required=True),
        "fallbacks": Field(names),
    }
)

QUANTIZATION: dict[str, Field] = {"params": Field(QUANT_PARAMS, required=True)}
