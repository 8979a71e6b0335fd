"""One external-data file shared by several ONNX files in one directory.

An artifact holds several graphs over the same weights (the float model, its segments, the
QDQ model). :class:`SharedWeights` writes each of them as a standard ONNX file whose
tensors of ``min_bytes`` or more live in one data file beside it (ONNX's external data:
``location``, ``offset``, ``length``), every distinct tensor -- by its bytes -- stored
once. onnx, onnxruntime and :func:`edgec.ir.load_model` open each file as they open any
model with external data. ONNX resolves a location against the model file's directory and
refuses ``..``, so the data file and the models that share it sit in one directory.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import onnx
from onnx import numpy_helper

WEIGHTS_FILE = "weights.data"
# Smaller tensors (shapes, axes, scalars) stay inline: a few copies of them cost less than
# the external-data entries would.
SHARED_MIN_BYTES = 1024
_DATA_FIELDS = ("raw_data", "float_data", "int32_data", "int64_data", "double_data", "uint64_data")
_ALIGNMENT = 64  # each tensor starts on a 64-byte boundary (memory-mapped arrays stay aligned)


@dataclass(frozen=True)
class WeightsSummary:
    """What a :class:`SharedWeights` wrote: program.json's ``weights`` entry."""

    file: str
    bytes: int  # the data file's size
    tensors: int  # distinct tensors stored
    references: int  # external tensors in the ONNX files that point into it

    def to_json(self) -> dict[str, Any]:
        return {"file": self.file, "bytes": self.bytes, "tensors": self.tensors, "references": self.references}


class SharedWeights:
    """Writes ONNX files into ``directory`` that share the data file ``directory/name``."""

    def __init__(self, directory: str | os.PathLike, name: str = WEIGHTS_FILE, min_bytes: int = SHARED_MIN_BYTES):
        self.directory = Path(directory)
        self.name = name
        self.min_bytes = min_bytes
        self._file: IO[bytes] | None = None
        self._size = 0
        self._stored: dict[bytes, tuple[int, int]] = {}  # sha256 of the bytes -> (offset, length)
        self._references = 0

    def __enter__(self) -> SharedWeights:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def save(self, proto: onnx.ModelProto, file_name: str) -> Path:
        """Write ``proto`` to ``directory/file_name`` (a name, not a path) with its large tensors
        in the shared data file; ``proto`` is left unchanged. Returns the path written."""
        if Path(file_name).name != file_name:
            raise ValueError(f"{file_name!r}: a model sharing {self.name} lies beside it (a file name, not a path)")
        out = onnx.ModelProto()
        out.CopyFrom(proto)
        for tensor in _tensors(out):
            self._externalize(tensor)
        path = self.directory / file_name
        path.write_bytes(out.SerializeToString())
        return path

    def _externalize(self, tensor: onnx.TensorProto) -> None:
        if tensor.data_location == onnx.TensorProto.EXTERNAL:
            raise ValueError(f"tensor {tensor.name!r} already refers to external data; save models with data inline")
        if tensor.data_type in (onnx.TensorProto.STRING, onnx.TensorProto.UNDEFINED):
            return
        if not tensor.HasField("raw_data"):
            if tensor.ByteSize() < self.min_bytes:
                return
            raw = numpy_helper.from_array(numpy_helper.to_array(tensor)).raw_data  # typed fields -> raw bytes
        else:
            raw = tensor.raw_data
        if len(raw) < self.min_bytes:
            return
        offset, length = self._put(raw)
        for field in _DATA_FIELDS:
            tensor.ClearField(field)
        tensor.data_location = onnx.TensorProto.EXTERNAL
        for key, value in (("location", self.name), ("offset", str(offset)), ("length", str(length))):
            tensor.external_data.add(key=key, value=value)
        self._references += 1

    def _put(self, raw: bytes) -> tuple[int, int]:
        key = hashlib.sha256(raw).digest()
        if key in self._stored:
            return self._stored[key]
        if self._file is None:
            self._file = (self.directory / self.name).open("wb")  # mode 0666 less the umask
        padding = -self._size % _ALIGNMENT
        self._file.write(b"\0" * padding + raw)
        self._stored[key] = (self._size + padding, len(raw))
        self._size += padding + len(raw)
        return self._stored[key]

    def close(self) -> WeightsSummary:
        """Close the data file; return what was written (call once every model is saved)."""
        if self._file is not None:
            self._file.close()
        return self.summary()

    def summary(self) -> WeightsSummary:
        return WeightsSummary(self.name, self._size, len(self._stored), self._references)

    @property
    def written(self) -> bool:
        """Whether any tensor went to the data file (a model of small tensors writes none)."""
        return bool(self._stored)


def _tensors(model: onnx.ModelProto):
    """Every TensorProto of ``model``: initializers and tensor attributes, in subgraphs and functions too."""
    yield from _graph_tensors(model.graph)
    for function in model.functions:
        for node in function.node:
            yield from _node_tensors(node)


def _graph_tensors(graph: onnx.GraphProto):
    yield from graph.initializer
    for node in graph.node:
        yield from _node_tensors(node)


def _node_tensors(node: onnx.NodeProto):
    for attr in node.attribute:
        if attr.HasField("t"):
            yield attr.t
        yield from attr.tensors
        if attr.HasField("g"):
            yield from _graph_tensors(attr.g)
        for graph in attr.graphs:
            yield from _graph_tensors(graph)
