"""Graph helpers every module shares: subgraphs, what a node reads, constants, naming,
dependency graphs and shape inference. One of each; the rest of edgec uses these.

What counts as a constant (``is_constant``) — a value known when compiling, which the
backend folds and the partition copies into every segment that reads it:

- an initializer, unless it is also a graph input (then it is only a default the caller
  may override at run time);
- the output of a ``Constant`` node;
- the output of a deterministic standard-domain node whose inputs are all constant
  (transitively), e.g. ``ConstantOfShape`` of a constant shape, ``Reshape`` of a weight;
- the outputs of ``Dropout`` when its inputs are constant and ``training_mode`` is absent
  or a constant false: in inference Dropout is the identity (its mask all true), so it
  folds like any deterministic op. With ``training_mode`` true or unknown it is random.

Never constant: the outputs of random ops (``RandomNormal``, ``Bernoulli``, ...), of nodes
outside the standard domain, of nodes holding subgraphs (If, Loop, Scan), and of ``Shape``
(or any op) reading a non-constant value, even when that value's shape is static: such a
node still reads a run-time tensor, so it cannot be copied on its own (``simplify`` folds
static ``Shape``s into initializers, after which they count).
"""

from __future__ import annotations

import contextlib
import contextvars
import itertools
import logging
from collections.abc import Iterable, Iterator
from typing import Any

import networkx as nx
import numpy as np
import onnx_ir as ir
from onnx_ir.passes.common import (
    RemoveUnusedNodesPass,
    TopologicalSortPass,
)

# Ops whose result is not a function of their inputs: never constant.
NONDETERMINISTIC_OPS = frozenset(
    {"RandomNormal", "RandomUniform", "RandomNormalLike", "RandomUniformLike", "Multinomial", "Bernoulli"}
)
_STANDARD_DOMAINS = ("", "ai.onnx")
_GRAPH_ATTRIBUTES = (ir.AttributeType.GRAPH, ir.AttributeType.GRAPHS)


# --------------------------------------------------------------------------- traversal


def node_label(node: ir.Node) -> str:
    """``'name' (OpType)``, or ``#index (OpType)`` for an unnamed node: how errors name a node."""
    if node.name:
        return f"{node.name!r} ({node.op_type})"  # repr: a name with a newline stays on one line
    graph = node.graph
    index = next((i for i, other in enumerate(graph) if other is node), "?") if graph is not None else "?"
    return f"#{index} ({node.op_type})"


def subgraphs(node: ir.Node) -> Iterator[ir.Graph]:
    """The graphs held in ``node``'s attributes (If branches, Loop and Scan bodies)."""
    for attr in node.attributes.values():
        if attr.is_ref():
            continue
        if attr.type == ir.AttributeType.GRAPH:
            yield attr.value
        elif attr.type == ir.AttributeType.GRAPHS:
            yield from attr.value


def values_read(node: ir.Node) -> list[ir.Value]:
    """Every value ``node`` reads, each once: its inputs, then the values its subgraphs
    capture from outside them (at any depth)."""
    seen: dict[ir.Value, None] = dict.fromkeys(v for v in node.inputs if v is not None)
    inner_graphs = list(subgraphs(node))
    if not inner_graphs:
        return list(seen)
    defined: set[ir.Value] = set()
    inner_nodes: list[ir.Node] = []
    pending = inner_graphs
    while pending:
        graph = pending.pop()
        defined.update(graph.inputs)
        defined.update(graph.initializers.values())
        for inner in graph:
            inner_nodes.append(inner)
            defined.update(inner.outputs)
            pending.extend(subgraphs(inner))
    for inner in inner_nodes:
        for value in inner.inputs:
            if value is not None and value not in defined:
                seen.setdefault(value)
    return list(seen)


def all_nodes(model: ir.Model) -> Iterator[ir.Node]:
    """Every node of the model, subgraphs and functions included."""
    yield from ir.traversal.RecursiveGraphIterator(model.graph)
    for function in model.functions.values():
        yield from ir.traversal.RecursiveGraphIterator(function)


def model_tensors(model: ir.Model) -> Iterator[ir.TensorProtocol]:
    """Every tensor of the model: initializers and tensor attributes, functions included."""
    for graph in model.graphs():
        for value in graph.initializers.values():
            if value.const_value is not None:
                yield value.const_value
    for node in all_nodes(model):
        for attr in node.attributes.values():
            if attr.is_ref() or attr.value is None:
                continue
            if attr.type == ir.AttributeType.TENSOR:
                yield attr.value
            elif attr.type == ir.AttributeType.TENSORS:
                yield from attr.value


def dependency_graph(nodes: Iterable[ir.Node]) -> nx.DiGraph:
    """The data dependencies among ``nodes``: an edge producer -> reader for every value
    one of them reads (subgraph captures included) that another of them produces."""
    deps = nx.DiGraph()
    members = list(nodes)
    deps.add_nodes_from(members)
    member_set = set(members)
    for node in members:
        for value in values_read(node):
            producer = value.producer()
            if producer in member_set:
                deps.add_edge(producer, node)
    return deps


# --------------------------------------------------------------------------- constants

_CONSTANT_MEMO: contextvars.ContextVar[dict[ir.Node, bool] | None] = contextvars.ContextVar(
    "edgec_constants", default=None
)


@contextlib.contextmanager
def constant_scope() -> Iterator[None]:
    """Remember which nodes are constant while the graph does not change (faster repeated asks)."""
    token = _CONSTANT_MEMO.set({})
    try:
        yield
    finally:
        _CONSTANT_MEMO.reset(token)


def _is_source_constant(value: ir.Value) -> bool:
    """A constant that needs no node: an initializer the caller cannot override."""
    return (value.const_value is not None or value.is_initializer()) and not value.is_graph_input()


def _foldable(node: ir.Node) -> bool:
    """Whether ``node`` is deterministic given constant inputs (its inputs still to be checked)."""
    if node.domain not in _STANDARD_DOMAINS or node.op_type in NONDETERMINISTIC_OPS:
        return False
    if any(a.type in _GRAPH_ATTRIBUTES for a in node.attributes.values()):
        return False
    if node.op_type == "Dropout":
        training = node.inputs[2] if len(node.inputs) > 2 else None
        if training is not None:
            flag = constant_array(training)
            return flag is not None and not bool(np.asarray(flag).any())
        return True
    if all(v is None for v in node.inputs):
        return node.op_type == "Constant"
    return True


def is_constant_node(node: ir.Node) -> bool:
    """Whether ``node`` computes a compile-time constant (see the module docstring)."""
    memo = _CONSTANT_MEMO.get()
    if memo is None:
        memo = {}
    stack = [node]
    waiting: set[ir.Node] = set()  # nodes whose producers are being decided: met again, a cycle
    while stack:  # iterative: constant chains can be long
        current = stack[-1]
        if current in memo:
            stack.pop()
            continue
        if not _foldable(current):
            memo[current] = False
            stack.pop()
            continue
        pending, constant = [], True
        for value in current.inputs:
            if value is None or _is_source_constant(value):
                continue
            producer = value.producer()
            if producer is None:  # a graph input, or a value captured from outside
                constant = False
                break
            known = memo.get(producer)
            if known is None and producer in waiting:  # a cycle is never constant
                constant = False
                break
            if known is None:
                pending.append(producer)
            elif not known:
                constant = False
                break
        if not constant or not pending:
            memo[current] = constant
            waiting.discard(current)
            stack.pop()
        else:
            waiting.add(current)
            stack.extend(pending)
    return memo[node]


def is_constant(value: ir.Value | None) -> bool:
    """Whether ``value`` is known when compiling (see the module docstring); None is not."""
    if value is None:
        return False
    if _is_source_constant(value):
        return True
    producer = value.producer()
    return producer is not None and is_constant_node(producer)


_CONSTANT_ATTRIBUTES = {
    "value_float": np.float32,
    "value_int": np.int64,
    "value_floats": np.float32,
    "value_ints": np.int64,
}


def constant_array(value: ir.Value | None) -> np.ndarray | None:
    """The value of ``value`` as an array when it is known without computing an op: an
    initializer (not a graph input), a ``Constant`` node's output, or that passed through
    ``Identity`` or an inference ``Dropout``. None otherwise, including constants computed
    by other ops (``is_constant`` says whether those fold; ``simplify`` folds them)."""
    while value is not None:
        if _is_source_constant(value):
            tensor = value.const_value
            return None if tensor is None else np.asarray(tensor.numpy())
        producer = value.producer()
        if producer is None:
            return None
        if producer.op_type == "Constant" and producer.domain in _STANDARD_DOMAINS:
            return _constant_node_array(producer)
        passes_through = producer.op_type == "Identity" or (
            producer.op_type == "Dropout" and value.index() == 0 and _foldable(producer)
        )
        if not passes_through or producer.domain not in _STANDARD_DOMAINS:
            return None
        value = producer.inputs[0] if producer.inputs else None
    return None


def _constant_node_array(node: ir.Node) -> np.ndarray | None:
    attr = node.attributes.get("value")
    if attr is not None and not attr.is_ref() and attr.type == ir.AttributeType.TENSOR:
        return np.asarray(attr.as_tensor().numpy())
    for name, dtype in _CONSTANT_ATTRIBUTES.items():
        attr = node.attributes.get(name)
        if attr is not None and not attr.is_ref():
            return np.asarray(attr.value, dtype=dtype)
    return None


# --------------------------------------------------------------------------- naming


class Namer:
    """Hands out names not yet taken: ``base``, else ``base_1``, ``base_2``, ..."""

    def __init__(self, taken: Iterable[str] = ()) -> None:
        self.taken: set[str] = set(taken)

    def __contains__(self, name: str) -> bool:
        return name in self.taken

    def take(self, name: str) -> None:
        """Mark ``name`` as used."""
        self.taken.add(name)

    def fresh(self, base: str) -> str:
        """A name not taken, built from ``base``; it is taken from now on."""
        name = base
        for k in itertools.count(1):
            if name not in self.taken:
                break
            name = f"{base}_{k}"
        self.taken.add(name)
        return name


def name_nodes(graph: ir.Graph) -> int:
    """Give every top-level node of ``graph`` a unique name (an unnamed one ``OpType_index``,
    a repeated one ``name_k``); return how many were renamed. Names already unique stay."""
    namer = Namer()
    renamed = 0
    for index, node in enumerate(graph):
        if node.name and node.name not in namer:
            namer.take(node.name)
            continue
        node.name = namer.fresh(node.name or f"{node.op_type}_{index}")
        renamed += 1
    return renamed


# --------------------------------------------------------------------------- passes


def remove_unused_nodes(model: ir.Model) -> bool:
    """Remove nodes whose outputs nothing reads (onnx_ir's pass); return whether any went."""
    return RemoveUnusedNodesPass()(model).modified


def sort_topologically(model: ir.Model) -> ir.Model:
    """Sort every graph's nodes so each comes after what it reads (onnx_ir's pass); in place."""
    return TopologicalSortPass()(model).model


def quiet_onnx_ir() -> None:
    """Keep onnx_ir's log records (a failed shape inference logs a whole traceback) off the
    terminal unless the application configured logging: an error edgec reports is one line."""
    logger = logging.getLogger("onnx_ir")
    if not any(isinstance(h, logging.NullHandler) for h in logger.handlers):
        logger.addHandler(logging.NullHandler())


def infer_shapes(model: ir.Model) -> ir.Model:
    """Run onnx shape inference (data propagation on, not strict) and write the inferred
    types and shapes back onto the IR values. Returns ``model`` (updated in place); when
    inference fails the model is returned unchanged.

    onnx_ir's ShapeInferencePass does the same, but declares each initializer a graph
    input after a membership test on the input list: quadratic in the initializers. Here
    the test is a set's, and the weights' data is left out of the serialized model."""
    import onnx

    try:
        proto = _without_large_initializers(model)
        inferred = onnx.shape_inference.infer_shapes(proto, check_type=False, strict_mode=False, data_prop=True)
    except Exception:  # shape inference is best effort
        logging.getLogger("onnx_ir").debug("shape inference failed: the model is left unchanged", exc_info=True)
        return model
    _merge_inferred(model, ir.serde.deserialize_model(inferred))
    return model


# Initializers larger than this are declared as inputs (type and shape, no data) for shape inference.
_INFERENCE_KEEP_BYTES = 1000


def _without_large_initializers(model: ir.Model) -> Any:
    """``model`` serialized with every initializer also a graph input and the data of the
    large ones left out (as onnx_ir's ``call_onnx_api``); ``model`` is left as it was."""
    graph = model.graph
    values = tuple(graph.initializers.values())
    tensors = {v.name: v.const_value for v in values}
    count = len(graph.inputs)
    present = set(graph.inputs)
    try:
        for value in values:
            tensor = value.const_value
            if tensor is not None:
                if value.shape is None:
                    value.shape = tensor.shape
                if value.dtype is None:
                    value.dtype = tensor.dtype
            if value not in present:
                graph.inputs.append(value)
                present.add(value)
            if tensor is None or tensor.nbytes > _INFERENCE_KEEP_BYTES:
                value.const_value = None
                graph.initializers.pop(value.name)
        return ir.serde.serialize_model(model)
    finally:
        for value in values:
            value.const_value = tensors[value.name]
            if value.name not in graph.initializers:
                if value.const_value is not None:
                    graph.register_initializer(value)
                else:
                    graph.initializers.add(value)
        inputs = graph.inputs[:count]
        graph.inputs.clear()
        graph.inputs.extend(inputs)


def _merge_inferred(model: ir.Model, inferred: ir.Model) -> None:
    """Copy the shapes and types of ``inferred`` onto ``model``'s values of the same names."""
    for original, found in zip(model.graphs(), inferred.graphs(), strict=False):
        known = ir.convenience.create_value_mapping(found)
        for name, value in ir.convenience.create_value_mapping(original).items():
            other = known.get(name)
            if other is None:
                continue
            if other.shape is not None and value.shape != other.shape:
                value.shape = other.shape
            if value.type is None and other.type is not None:
                value.type = other.type
            elif other.dtype is not None and value.dtype != other.dtype:
                value.dtype = other.dtype
