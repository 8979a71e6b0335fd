"""Small models in ONNX text for the X5 tests."""

from __future__ import annotations

import numpy as np
import onnx
import onnx_ir as ir
from onnx import numpy_helper

from edgec import ir as eir

HEADER = '<ir_version: 8, opset_import: ["" : 17]>'


def model_from_text(text: str, seed: int = 0, name_by_output: bool = True) -> ir.Model:
    """Parse a model in ONNX text syntax and infer its shapes.

    An initializer written with fewer values than its shape (``float[4,3] w = {0.1}``)
    is filled with deterministic random values (integers keep the values given when
    they fill the shape). With ``name_by_output`` each node is named after its first
    output, so tests can refer to nodes by the value they compute.
    """
    proto = onnx.parser.parse_model(text)
    rng = np.random.default_rng(seed)
    for i, t in enumerate(proto.graph.initializer):
        size = int(np.prod(t.dims)) if t.dims else 1
        stored = len(t.float_data) + len(t.int64_data) + len(t.int32_data) + len(t.double_data)
        if not t.raw_data and stored != size:
            dtype = onnx.helper.tensor_dtype_to_np_dtype(t.data_type)
            values = (rng.standard_normal(tuple(t.dims)) * 0.3).astype(dtype)
            proto.graph.initializer[i].CopyFrom(numpy_helper.from_array(values, t.name))
    if all(o.type.HasField("tensor_type") for o in proto.graph.output):
        onnx.checker.check_model(proto)
    model = eir.infer_shapes(ir.serde.deserialize_model(proto))
    if name_by_output:
        for n in model.graph:
            n.name = n.outputs[0].name
    return model


def node(model: ir.Model, name: str) -> ir.Node:
    for n in model.graph:
        if n.name == name:
            return n
    raise KeyError(name)
