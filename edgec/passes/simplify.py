"""simplify: constant folding and shape simplification with onnxsim, then the canonical
forms of :mod:`edgec.passes.canonical` (exporter idioms rewritten into ops the target runs)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx
import onnx_ir as ir

from edgec import ir as eir
from edgec.errors import BudgetExceededError, GraphStructureError
from edgec.passes.canonical import canonicalize
from edgec.pipeline import Diagnostic, Pass, PassContext, PassResult

# Ops whose output size is set by a data input: folding them allocates that much.
_SIZE_FROM_DATA = {"ConstantOfShape", "Expand", "Tile", "Range", "Resize", "Upsample", "Pad"}


# onnxsim would turn a rank-3 MatMul + Add into Reshape -> 2D Gemm -> Reshape. That changes
# tensor ranks, which is the ISU pass's job, not simplify's: keep them unless asked.
_GEMM_FUSIONS = ["fuse_matmul_add_bias_into_gemm", "fuse_matmul_add_bias_into_gemm_batched"]
# onnxsim passes that look each candidate's constant up by a linear search of the
# initializers (quadratic on large graphs): skipped when the graph offers them nothing
# to rewrite (_idle_passes), which leaves the result as it was.
_UNIT_PASS = "eliminate_nop_with_unit"  # x + 0, x * 1, ...: needs a constant of zeros or ones
_LAYER_NORM_PASS = "fuse_layer_norm"  # the ReduceMean pattern of a LayerNormalization
# Ops onnxsim folds to constants without all their inputs being constant.
_SHAPE_OPS = {"Shape", "Size"}
# onnxsim refuses a folding threshold of 2 GB or more.
_MAX_FOLD_BYTES = 2**31 - 2**20


@dataclass(frozen=True)
class SimplifyOptions:
    constant_folding: bool = True
    fuse_bn: bool = True
    fuse_gemm: bool = False
    canonicalize: bool = True


class Simplify(Pass):
    """Fold constants and simplify shapes with onnxsim, then rewrite exporter idioms into
    their canonical forms (``canonicalize``: constant-index Gathers as Slices, Concats of a
    tensor's own slices as the tensor, shape-only chains as one Reshape), keeping outputs the same.

        Before folding, every tensor's inferred size is checked against the byte budget,
        so a model that asks for a huge constant (a ConstantOfShape of 2^44 floats) is an
        error, not an out-of-memory.
    """

    name = "simplify"
    kind = "transform"
    Options = SimplifyOptions

    def run(self, model: ir.Model, ctx: PassContext) -> PassResult:
        import onnxsim

        opts: SimplifyOptions = ctx.options_for(self)
        # onnxsim reads external data relative to the working directory: give it the data itself.
        proto = ir.to_proto(ir.external_data.load_to_model(model))
        # Before IR version 4 every initializer had to be a graph input too; onnx_ir writes
        # initializers apart, so state the version that allows that.
        proto.ir_version = max(proto.ir_version, 4)
        inferred = onnx.shape_inference.infer_shapes(eir.skeleton(proto), strict_mode=False, data_prop=True)
        _check_sizes(inferred, ctx.byte_budget)
        _check_reshapes(inferred)
        _check_if_conditions(inferred)
        del inferred
        nodes_before = _count_nodes(proto.graph)
        diagnostics: list[Diagnostic] = []
        try:
            simplified, _ = onnxsim.simplify(
                proto,
                check_n=0,
                skip_fuse_bn=not opts.fuse_bn,
                skip_constant_folding=not opts.constant_folding,
                skipped_optimizers=([] if opts.fuse_gemm else list(_GEMM_FUSIONS)) + _idle_passes(proto),
                tensor_size_threshold=f"{max(1, min(ctx.byte_budget, _MAX_FOLD_BYTES) // 2**20)}MB",
            )
        except Exception as exc:  # onnxsim rejects some valid models: keep the model as it was
            diagnostics.append(Diagnostic("warning", f"onnxsim could not simplify the model: {exc}", self.name))
            stats: dict = {"nodes_before": nodes_before, "onnxsim_failed": True}
            modified = _canonical_forms(model, opts, stats)
            stats["nodes_after"] = len(model.graph)
            return PassResult(model, modified, stats, diagnostics)
        _restore_io(proto, simplified)
        new_model = eir.infer_shapes(ir.serde.deserialize_model(simplified))
        stats = {"nodes_before": nodes_before}
        _canonical_forms(new_model, opts, stats)
        stats["nodes_after"] = len(new_model.graph)
        return PassResult(new_model, True, stats, diagnostics)


def _idle_passes(proto: onnx.ModelProto) -> list[str]:
    """The quadratic onnxsim passes that cannot apply to ``proto``, in one linear scan.

    ``fuse_layer_norm`` needs a ReduceMean. ``eliminate_nop_with_unit`` needs a constant
    of all zeros or all ones; constant folding can make one, so the pass is kept when any
    node would fold (its inputs all constant, or a Shape / Size)."""
    nodes = _all_nodes(proto.graph)
    idle = [] if any(n.op_type == "ReduceMean" for n in nodes) else [_LAYER_NORM_PASS]
    constants = {t.name for t in proto.graph.initializer}
    tensors = list(proto.graph.initializer)
    for n in nodes:
        if n.op_type == "Constant":
            constants.update(n.output)
            tensors += [a.t for a in n.attribute if a.name == "value"]
            if any(a.name != "value" for a in n.attribute):  # value_float(s), value_int(s): treat as a unit
                return idle
    if len(nodes) != len(proto.graph.node):  # subgraphs hold constants of their own: keep the pass
        return idle
    if any(n.op_type in _SHAPE_OPS or (n.input and all(x in constants for x in n.input if x)) for n in nodes):
        return idle
    if any(_is_unit(t) for t in tensors):
        return idle
    return [*idle, _UNIT_PASS]


def _all_nodes(graph: onnx.GraphProto) -> list[onnx.NodeProto]:
    """The nodes of ``graph`` and of its subgraphs."""
    nodes = []
    for node in graph.node:
        nodes.append(node)
        for attr in node.attribute:
            for sub in [attr.g] if attr.HasField("g") else list(attr.graphs):
                nodes += _all_nodes(sub)
    return nodes


def _is_unit(tensor: onnx.TensorProto) -> bool:
    """Whether ``tensor`` holds only zeros or only ones (an unreadable one counts as a unit)."""
    try:
        array = onnx.numpy_helper.to_array(tensor)
    except Exception:  # external data not loaded, an odd type: assume the pass may apply
        return True
    if array.dtype.kind not in "biuf":
        return False
    return bool(array.size) and (not np.any(array) or bool(np.all(array == 1)))


def _canonical_forms(model: ir.Model, opts: SimplifyOptions, stats: dict) -> bool:
    """Run the canonical rules (unless disabled); record how often each applied."""
    if not opts.canonicalize:
        return False
    counts = canonicalize(model)
    stats["canonical"] = dict(sorted(counts.items()))
    if counts:
        eir.infer_shapes(model)
    return bool(counts)


def _count_nodes(graph: onnx.GraphProto) -> int:
    return len(graph.node)


def _check_sizes(proto: onnx.ModelProto, budget: int) -> None:
    """Raise if any value with a known static shape would exceed the byte budget."""
    producers = {out: node for node in proto.graph.node for out in node.output}
    infos = list(proto.graph.input) + list(proto.graph.value_info) + list(proto.graph.output)  # onnxsim feeds inputs
    for info in infos:
        tensor_type = info.type.tensor_type
        if not tensor_type.HasField("shape"):
            continue
        dims = [d.dim_value if d.HasField("dim_value") else None for d in tensor_type.shape.dim]
        if any(d is None for d in dims):
            continue
        itemsize = _itemsize(tensor_type.elem_type)
        nbytes = int(np.prod(dims, dtype=object)) * itemsize if dims else itemsize
        if nbytes > budget:
            node = producers.get(info.name)
            who = f"node {node.name!r} ({node.op_type})" if node is not None else f"value {info.name!r}"
            raise BudgetExceededError(
                f"{who} would produce a tensor {info.name!r} of shape {dims} ({nbytes / 2**30:.3g} GiB), "
                f"over the byte budget of {budget / 2**30:.3g} GiB"
            )
    # Shape inference may leave the output of a size-from-data op unshaped; check those constants too.
    constants = {t.name: t for t in proto.graph.initializer}
    for node in proto.graph.node:
        if node.op_type == "Constant":
            for attr in node.attribute:
                if attr.name == "value":
                    constants[node.output[0]] = attr.t
    for node in proto.graph.node:
        if node.op_type != "ConstantOfShape" or not node.input or node.input[0] not in constants:
            continue
        shape = onnx.numpy_helper.to_array(constants[node.input[0]]).astype(object)
        nbytes = int(np.prod(shape)) * 4 if shape.size else 4
        if nbytes > budget:
            raise BudgetExceededError(
                f"node {node.name!r} (ConstantOfShape) would allocate shape {list(shape)} "
                f"({nbytes / 2**30:.3g} GiB), over the byte budget of {budget / 2**30:.3g} GiB"
            )


def _check_reshapes(proto: onnx.ModelProto) -> None:
    """A Reshape of a static shape to a constant one must keep the element count
    (onnxsim takes minutes over a large input that cannot be reshaped)."""
    shapes = {}
    for info in [*proto.graph.input, *proto.graph.value_info]:
        dims = info.type.tensor_type.shape.dim
        if info.type.tensor_type.HasField("shape") and all(d.HasField("dim_value") for d in dims):
            shapes[info.name] = [d.dim_value for d in dims]
    constants = {t.name: t for t in proto.graph.initializer}
    for node in proto.graph.node:
        if node.op_type != "Reshape" or node.domain not in ("", "ai.onnx") or len(node.input) < 2:
            continue
        if node.input[0] not in shapes or node.input[1] not in constants:
            continue
        try:
            target = [int(v) for v in onnx.numpy_helper.to_array(constants[node.input[1]]).reshape(-1)]
        except Exception:  # no data in the skeleton, or not integers: leave it to onnxsim
            continue
        count = int(np.prod(shapes[node.input[0]], dtype=object))
        known = int(np.prod([d for d in target if d != -1], dtype=object))
        if 0 in target or target.count(-1) > 1:
            continue
        if (-1 in target and (known == 0 or count % known)) or (-1 not in target and known != count):
            raise GraphStructureError(
                f"node {node.name!r} (Reshape) cannot reshape a tensor of shape {shapes[node.input[0]]} "
                f"({count} elements) to {target}"
            )


def _check_if_conditions(proto: onnx.ModelProto) -> None:
    """An If's condition must be a bool tensor of one element (onnxsim crashes folding
    one on anything else)."""
    types = {t.name: (t.data_type, list(t.dims)) for t in proto.graph.initializer}
    for info in [*proto.graph.input, *proto.graph.value_info, *proto.graph.output]:
        tensor_type = info.type.tensor_type
        dims = tensor_type.shape.dim if tensor_type.HasField("shape") else None
        known = dims is not None and all(d.HasField("dim_value") for d in dims)
        types.setdefault(info.name, (tensor_type.elem_type, [d.dim_value for d in dims] if known else None))
    for node in proto.graph.node:
        if node.op_type != "If" or node.domain not in ("", "ai.onnx") or not node.input:
            continue
        elem_type, dims = types.get(node.input[0], (0, None))
        numel = int(np.prod(dims, dtype=object)) if dims is not None else None
        if (elem_type and elem_type != onnx.TensorProto.BOOL) or (numel is not None and numel != 1):
            kind = onnx.TensorProto.DataType.Name(elem_type) if elem_type else "unknown"
            raise GraphStructureError(
                f"node {node.name!r} (If): its condition {node.input[0]!r} is a {kind} tensor of shape {dims}; "
                "it must be a bool tensor of one element"
            )


def _itemsize(elem_type: int) -> int:
    try:
        return np.dtype(onnx.helper.tensor_dtype_to_np_dtype(elem_type)).itemsize
    except Exception:
        return 1


def _restore_io(original: onnx.ModelProto, simplified: onnx.ModelProto) -> None:
    """onnxsim may drop unused inputs or rename nothing; keep the graph's I/O declared as before."""
    names = [i.name for i in simplified.graph.input]
    if names != [i.name for i in original.graph.input]:
        kept = {i.name for i in simplified.graph.input}
        initializers = {t.name for t in original.graph.initializer}
        # An input that was also an initializer was a default, folded away: it stays gone.
        missing = [i for i in original.graph.input if i.name not in kept and i.name not in initializers]
        simplified.graph.input.extend(missing)
        order = {i.name: n for n, i in enumerate(original.graph.input)}
        inputs = sorted(simplified.graph.input, key=lambda i: order.get(i.name, len(order)))
        del simplified.graph.input[:]
        simplified.graph.input.extend(inputs)
