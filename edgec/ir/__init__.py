"""edgec's layer over onnx_ir: safe loading, structural checks, saving, the one
onnxruntime session factory, output comparison and the graph helpers all of edgec uses.

- ``load``: ``load_model`` (byte budget, external data containment), ``tensor_nbytes``
- ``verify``: ``verify_structure``
- ``save``: ``save_model``, ``save_proto``, ``model_to_proto`` / ``model_to_bytes``,
  ``skeleton``, ``PROTOBUF_SAFE_BYTES``
- ``shared_data``: ``SharedWeights`` (ONNX files in one directory sharing one data file,
  each distinct tensor once), ``WeightsSummary``, ``WEIGHTS_FILE``
- ``ort``: ``session`` (every onnxruntime session), ``oracle_session`` (a QDQ model run
  exactly as written), ``run_model``, ``random_inputs``
- ``compare``: ``compare_outputs``, ``compare_models``
- ``graph``: ``is_constant`` / ``constant_array``, ``values_read``, ``Namer``,
  ``name_nodes``, ``infer_shapes`` and the other graph helpers
- ``shapes``: ``dynamic_inputs``, ``named_dims``, ``set_input_shapes``, ``static_input_shapes``, ``parse_input_shapes``
- ``jsonutil``: ``json_default``, the encoder of every JSON file edgec writes

This list of names is the package's public API; the modules hold nothing else public.
"""

from edgec.ir.compare import (
    Comparison,
    OutputComparison,
    compare_models,
    compare_outputs,
)
from edgec.ir.graph import (
    NONDETERMINISTIC_OPS,
    Namer,
    all_nodes,
    constant_array,
    constant_scope,
    dependency_graph,
    infer_shapes,
    is_constant,
    is_constant_node,
    model_tensors,
    name_nodes,
    node_label,
    quiet_onnx_ir,
    remove_unused_nodes,
    sort_topologically,
    subgraphs,
    values_read,
)
from edgec.ir.jsonutil import json_default
from edgec.ir.load import (
    DEFAULT_BYTE_BUDGET,
    check_model_file,
    load_model,
    root_cause,
    tensor_nbytes,
)
from edgec.ir.ort import (
    IN_MEMORY_MIN_BYTES,
    ModelSource,
    input_specs,
    one_line,
    oracle_session,
    ort_session,
    random_inputs,
    run_model,
    session,
)
from edgec.ir.save import (
    PROTOBUF_SAFE_BYTES,
    SKELETON_KEEP_BYTES,
    SUPPLIED_BY_NAME,
    current_umask,
    model_to_bytes,
    model_to_proto,
    proto_shell,
    save_model,
    save_proto,
    skeleton,
)
from edgec.ir.shapes import dynamic_inputs, named_dims, parse_input_shapes, set_input_shapes, static_input_shapes
from edgec.ir.shared_data import WEIGHTS_FILE, SharedWeights, WeightsSummary
from edgec.ir.verify import verify_structure

# onnx_ir logs warnings (and whole tracebacks) about the models it is given: edgec reports
# what is wrong itself, in one line.
quiet_onnx_ir()

__all__ = [
    "dynamic_inputs",
    "named_dims",
    "parse_input_shapes",
    "set_input_shapes",
    "static_input_shapes",
    "DEFAULT_BYTE_BUDGET",
    "IN_MEMORY_MIN_BYTES",
    "NONDETERMINISTIC_OPS",
    "PROTOBUF_SAFE_BYTES",
    "SKELETON_KEEP_BYTES",
    "SUPPLIED_BY_NAME",
    "WEIGHTS_FILE",
    "SharedWeights",
    "WeightsSummary",
    "Comparison",
    "ModelSource",
    "Namer",
    "OutputComparison",
    "all_nodes",
    "check_model_file",
    "compare_models",
    "compare_outputs",
    "constant_array",
    "constant_scope",
    "dependency_graph",
    "infer_shapes",
    "is_constant",
    "is_constant_node",
    "json_default",
    "load_model",
    "model_tensors",
    "model_to_bytes",
    "model_to_proto",
    "name_nodes",
    "node_label",
    "one_line",
    "oracle_session",
    "ort_session",
    "proto_shell",
    "quiet_onnx_ir",
    "input_specs",
    "random_inputs",
    "remove_unused_nodes",
    "root_cause",
    "run_model",
    "current_umask",
    "save_model",
    "save_proto",
    "session",
    "skeleton",
    "sort_topologically",
    "subgraphs",
    "tensor_nbytes",
    "values_read",
    "verify_structure",
]
