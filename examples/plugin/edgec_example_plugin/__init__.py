"""An example edgec pass plugin: removes Identity nodes whose output is not a graph output."""

from __future__ import annotations

from dataclasses import dataclass

import onnx_ir as ir

from edgec.pipeline import Pass, PassContext, PassResult


@dataclass(frozen=True)
class DropIdentityOptions:
    keep_graph_outputs: bool = True


class DropIdentity(Pass):
    """Remove Identity nodes, rewiring their consumers to the Identity's input."""

    name = "drop-identity"
    kind = "transform"
    Options = DropIdentityOptions

    def run(self, model: ir.Model, ctx: PassContext) -> PassResult:
        ctx.options_for(self)
        graph_outputs = set(id(v) for v in model.graph.outputs)
        removed = 0
        for node in list(model.graph):
            if node.op_type != "Identity" or id(node.outputs[0]) in graph_outputs:
                continue
            ir.convenience.replace_all_uses_with(node.outputs[0], node.inputs[0])
            model.graph.remove(node, safe=True)
            removed += 1
        return PassResult(model, removed > 0, {"removed": removed})
