"""Sensitivity-driven mixed precision (``quantize.sensitivity``): lower int16 nodes to int8,
least sensitive first, while the output cosine stays at or above a threshold.

Scoring each node alone in int8 is one QDQ model and one onnxruntime run per node, each
independent of the others: with ``quantize.sensitivity_workers=N`` they are the jobs of an
:mod:`edgec.sweep` on the local executor, ``N`` worker processes that read the search's
inputs once from a temporary file (the scores are the same as in this process).
"""

from __future__ import annotations

import pickle
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx

from edgec.errors import EdgecError
from edgec.quant.agreement import output_agreement
from edgec.quant.calibration.run import CalibrationStats
from edgec.quant.graph import GraphView
from edgec.quant.options import QuantizeOptions
from edgec.quant.params import QuantParams
from edgec.quant.plan import plan_quantization
from edgec.quant.qdq import build_qdq, upgrade_opset
from edgec.quant.scales import choose_scales

__all__ = ["int8_node_score", "lower_to_int8"]


@dataclass
class _Search:
    """What scoring a set of int8 nodes needs (picklable: a worker rebuilds the graph views)."""

    proto: onnx.ModelProto
    stats: CalibrationStats
    method: str
    opts: QuantizeOptions
    overrides: Mapping[str, str]
    units: Mapping[str, str] | None
    float_ref: Sequence[Mapping[str, np.ndarray]]
    samples: Sequence[Mapping[str, np.ndarray]]
    g: GraphView | None = None
    qdq_args: Mapping[str, Any] | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "g": None, "qdq_args": None}

    def params_for(self, int8: Iterable[str]) -> QuantParams:
        if self.g is None:
            self.g = GraphView.of(self.proto)
            self.qdq_args = {"upgraded": upgrade_opset(self.proto), "graph_view": self.g}
        over = dict(self.overrides)
        over.update({n: "int8" for n in int8})
        nodes, tens, _ = plan_quantization(self.g, self.units, self.opts.dtype, over)
        opts = self.opts
        return choose_scales(
            self.g,
            nodes,
            tens,
            self.stats,
            self.method,
            dtype=opts.dtype,
            percentile=opts.percentile,
            bias_overflow=opts.bias_overflow,
        )

    def cosine(self, params: QuantParams) -> float:
        qdq = build_qdq(self.proto, params, **(self.qdq_args or {}))[0]
        return output_agreement(self.float_ref, qdq, self.samples)[0]


_LOADED: dict[str, _Search] = {}


def int8_node_score(search: str, node: str, seed: int = 0) -> dict[str, Any]:
    """One job of a parallel search: the output cosine with ``node`` alone in int8 (the search's
    inputs read from the file ``search`` once per worker)."""
    if search not in _LOADED:
        _LOADED.clear()
        _LOADED[search] = pickle.loads(Path(search).read_bytes())
    found = _LOADED[search]
    return {"node": node, "cosine": found.cosine(found.params_for([node]))}


def _single_scores(search: _Search, candidates: list[str], workers: int) -> dict[str, float]:
    if workers <= 1 or len(candidates) < 2:
        return {n: search.cosine(search.params_for([n])) for n in candidates}
    from edgec.sweep import Job, LocalExecutor, run_sweep

    with tempfile.TemporaryDirectory(prefix="edgec-sensitivity-") as tmp:
        path = Path(tmp) / "search.pkl"
        path.write_bytes(pickle.dumps(search))
        jobs = [Job(int8_node_score, {"search": str(path), "node": n}) for n in candidates]
        sweep = run_sweep(jobs, None, LocalExecutor(min(workers, len(candidates))), progress=False)
    for failure in sweep.failures:  # a worker out of memory is the machine's; anything else, a bug
        if failure["job_error"].startswith("WorkerDied"):
            raise EdgecError(f"sensitivity search: {failure['job_error']}; try fewer quantize.sensitivity_workers")
        raise RuntimeError(f"sensitivity search: {failure['job_error']}\n{failure['job_traceback']}")
    return {r["node"]: r["cosine"] for r in sweep.records}


def lower_to_int8(
    proto: onnx.ModelProto,
    g: GraphView,
    params: QuantParams,
    stats: CalibrationStats,
    method: str,
    opts: QuantizeOptions,
    overrides: Mapping[str, str],
    units: Mapping[str, str] | None,
    float_ref: Sequence[Mapping[str, np.ndarray]],
    samples: Sequence[Mapping[str, np.ndarray]],
    qdq_args: Mapping[str, Any],
) -> tuple[QuantParams, list[str], dict[str, float]]:
    """Lower nodes to int8, least sensitive first, while the output cosine stays above
    ``opts.sensitivity_min_cosine`` on ``samples`` (held out of calibration when there are
    enough; ``float_ref`` is the float model's outputs on them).

    Each candidate (every non-passthrough node not overridden) is first scored alone in
    int8; then they are added in order of that score, each kept only if the model's
    output cosine stays at or above the threshold. Returns the parameters, the int8
    nodes and the single-node scores (``"int8:NODE"``)."""
    candidates = [n for n, nq in params.nodes.items() if nq.kind != "passthrough" and n not in overrides]
    search = _Search(proto, stats, method, opts, overrides, units, float_ref, samples, g, qdq_args)
    single = _single_scores(search, candidates, opts.sensitivity_workers)
    order = sorted(candidates, key=lambda n: -single[n])
    chosen: list[str] = []
    best = params
    for n in order:
        if single[n] < opts.sensitivity_min_cosine:
            break
        trial = search.params_for(chosen + [n])
        cos = search.cosine(trial)
        if cos >= opts.sensitivity_min_cosine:
            chosen.append(n)
            best = trial
    int8 = [n for n, nq in best.nodes.items() if nq.dtype == "int8"]
    return best, int8, {f"int8:{n}": c for n, c in single.items()}
