"""The X5 cost model against the public figures: the fit, its leave-one-out errors, the
constants' sensitivity, the paper's Table II, validation models and the CPU-side anchors.

Exports the zoo models (ResNet18, MobileNetV2, EfficientNet-B2 at 224x224, YOLOv8n at
640x640) and the bundled ACT (480x640, chunk 25), runs the x5 target's pipeline and costs
them: the four zoo models in int8 (the vendor model zoo's measurements are int8), ACT in
int16 with ISU (Table II, SQ + ISU) and without (SQ). The BPU constants are fitted to the
five BPU figures (:mod:`edgec.backends.x5.fit`; ACT at half weight, see
docs/x5-cost-model.md). Prints JSON:

- ``calibration``: per model measured, estimated (hardware.json's constants), error, and
  ``loo_error_pct`` (predicted by the constants fitted to the other models);
  ``loo``: median and worst; ``fit``: the grid's best constants; ``sensitivity``: per
  constant, the range it can be pinned to with the leave-one-out worst error within 5
  points (the others refitted), and ``alone`` the range with the others held at the fit;
- ``table_ii``: ACT without and with ISU against the paper;
- ``validation``: models with a measured X5 latency the fit does not use (exported by
  ``benchmarks/x5_validation_export.py``; with ``--validation DIR``), each with its band;
- ``cpu``: the CPU-op model against public Cortex-A55 measurements (ncnn on an RK3568).

``--write`` stores the bands and the op kinds the calibration covers in
``edgec/backends/x5/calibration.json`` (what report.md and the band of every artifact read).

    python benchmarks/x5_calibration.py [--cache DIR] [--validation DIR] [--write]
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from edgec import ir as eir
from edgec.backends.x5 import X5Backend
from edgec.backends.x5 import fit as x5fit
from edgec.backends.x5.backend import X5Options
from edgec.backends.x5.cost import CostModel
from edgec.backends.x5.hardware import load_hardware
from edgec.backends.x5.uncertainty import CALIBRATION_FILE, latency_band, op_label
from edgec.pipeline import Pass, PassContext, PassManager
from edgec.registry import default_registry

# docs/x5-reference-figures.md: (model, input, measured ms, dtype, passes disabled, weight in the fit)
CALIBRATION = [
    ("resnet18", "1x3x224x224", 2.95, "int8", (), 1.0),  # vendor model zoo, single thread
    ("mobilenetv2", "1x3x224x224", 1.42, "int8", (), 1.0),
    ("efficientnet_b2", "1x3x224x224", 3.31, "int8", (), 1.0),
    ("yolov8n", "1x3x640x640", 7.0, "int8", (), 1.0),
    ("act", "480x640, chunk 25", 103.0, "int16", (), 0.5),  # paper, Table II, SQ + ISU
]
# paper, Table II: ACT on the X5, SQ (int16) without and with ISU, seconds
TABLE_II = {"without_isu": 0.614, "with_isu": 0.103}
# Vendor model zoo, RDK X5, single thread (demos/classification README and ResNeXt page): not fitted.
VALIDATION = [
    ("resnext50_32x4d", "grouped 3x3, 4 channels per group", 5.89),
    ("repvgg_b1g4", "grouped 3x3, 64-160 channels per group", 7.58),
    ("repvgg_b0", "dense 3x3", 3.07),
    ("repvgg_a0", "dense 3x3", 1.85),
]
# ncnn benchmark README, "Station P2, Rockchip RK3568 (Cortex-A55 2.0GHz x 4)", fp32, ms.
# ResNet18's 3x3 convs run as Winograd in ncnn (fewer multiplies than the SGEMM the model
# costs): printed, not used for the band.
CPU_ANCHORS = [
    ("mobilenetv2", 1, 60.31, True),
    ("mobilenetv2", 4, 31.86, True),
    ("resnet18", 1, 135.88, False),
    ("resnet18", 4, 61.94, False),
]
CPU_ANCHOR_CLOCK_HZ = 2.0e9
BYTE_BUDGET = 2**30


def _export(name: str, cache: Path, **overrides: Any) -> Path:
    from edgec.zoo.export import export_onnx

    path = cache / f"{name}.onnx"
    if not path.is_file():
        export_onnx(name, path, **overrides)
    return path


def _passes(backend: X5Backend, disable: set[str]) -> list[Pass]:
    """The backend's pipeline as pass instances; a built-in pass not registered yet (no
    entry point installed) is taken from its module in edgec.passes."""
    registry = default_registry()
    passes = []
    for name in backend.default_pipeline:
        if name in disable:
            continue
        cls = registry.passes.get(name)
        if cls is None:
            module = importlib.import_module(f"edgec.passes.{name}")
            cls = next(
                c for c in vars(module).values() if isinstance(c, type) and issubclass(c, Pass) and c.name == name
            )
            print(f"note: pass {name!r} has no entry point installed; using {module.__name__}", file=sys.stderr)
        passes.append(cls())
    return passes


def compile_model(path: Path, dtype: str, disable: set[str] = frozenset()) -> tuple[Any, dict[str, Any]]:
    """Run the x5 pipeline on ``path`` and cost it: the pipeline's model, and latency and where it goes."""
    backend = X5Backend(X5Options(dtype=dtype))
    start = time.perf_counter()
    model = eir.load_model(path, byte_budget=BYTE_BUDGET)
    ctx = PassContext(target=backend, byte_budget=BYTE_BUDGET, disabled=frozenset(disable))
    result = PassManager(_passes(backend, set(disable))).run(model, ctx)
    est = backend.estimate(result.model, ctx)
    partition = ctx.partition
    return result.model, {
        "estimated_ms": round(est.latency_s * 1e3, 3),
        "band_ms": [round(v, 3) for v in (latency_band(est).low_ms, latency_band(est).high_ms)],
        "breakdown_ms": {k: round(v, 3) for k, v in est.breakdown_ms().items()},
        "bpu_subgraphs": partition.bpu_subgraphs,
        "cpu_subgraphs": partition.cpu_subgraphs,
        "transfers": len(est.transfers),
        "bpu_gmacs": round(est.bpu_macs / 1e9, 3),
        "cpu_gmacs": round(sum(o.macs for o in est.ops_on("cpu")) / 1e9, 3),
        "dtype": dtype,
        "seconds": round(time.perf_counter() - start, 2),
        "op_kinds": sorted({(o.unit, op_label(o.op_type, o.op_class)) for o in est.ops if o.bound != "free"}),
    }


def estimate(path: Path, dtype: str, disable: set[str] = frozenset()) -> dict[str, Any]:
    """Latency and where it goes (see :func:`compile_model`)."""
    return compile_model(path, dtype, disable)[1]


def _pct(estimated: float, measured: float) -> float:
    return round(100 * (estimated - measured) / measured, 1)


def _sensitivity(models: list[x5fit.Features], grid: x5fit.Grid, fitted: dict[str, float]) -> list[dict[str, Any]]:
    """Both readings of each constant's sensitivity (see the module docstring)."""
    rows = []
    worst = max(abs(100 * (m.at(fitted) / m.measured_s - 1)) for m in models)
    for s in x5fit.sensitivity(models, grid, fitted):
        values = grid.values(s.constant)
        ok = []
        for v in values:
            point = {**fitted, s.constant: float(v)}
            ok.append(max(abs(100 * (m.at(point) / m.measured_s - 1)) for m in models) <= worst + 5)
        centre = int(min(range(len(values)), key=lambda i: abs(values[i] - fitted[s.constant])))
        lo = hi = centre
        while lo > 0 and ok[lo - 1]:
            lo -= 1
        while hi < len(values) - 1 and ok[hi + 1]:
            hi += 1
        rows.append(
            {
                "constant": s.constant,
                "fitted": s.fitted,
                "loo_range": [s.low, s.high],
                "loo_range_at_grid_edge": [s.low_is_grid_edge, s.high_is_grid_edge],
                "alone_range": [float(values[lo]), float(values[hi])],
            }
        )
    return rows


def calibrate(cache: Path) -> tuple[dict[str, Any], list[x5fit.Features]]:
    hw = load_hardware()
    grid = x5fit.Grid()
    rows, feats = [], []
    for name, shape, measured, dtype, disable, weight in CALIBRATION:
        model, est = compile_model(_export(name, cache), dtype, set(disable))
        f = x5fit.features(name, model, measured / 1e3, hw, dtype, grid)
        f.weight = weight
        feats.append(f)
        rows.append({"model": name, "input": shape, "measured_ms": measured, "weight": weight, **est})
    loo = x5fit.leave_one_out(feats, grid)
    best = x5fit.fit(feats, grid)
    for row in rows:
        row["error_pct"] = _pct(row["estimated_ms"], row["measured_ms"])
        row["loo_error_pct"] = round(loo.errors_pct[row["model"]], 1)
        row["loo_constants"] = loo.constants[row["model"]]
    current = x5fit.constants_of(hw)
    out = {
        "calibration": rows,
        "max_abs_error_pct": max(abs(r["error_pct"]) for r in rows),
        "loo": {"median_abs_pct": round(loo.median_abs_pct, 1), "worst_abs_pct": round(loo.worst_abs_pct, 1)},
        "fit": {"constants": best.constants, "rms_log_error": round(best.rms_log_error, 4)},
        "hardware_json": current,
        "sensitivity": _sensitivity(feats, grid, current),
    }
    return out, feats


def validate(directory: Path, calibration_rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    rows = []
    for name, kind, measured in VALIDATION:
        path = directory / f"{name}.onnx"
        if not path.is_file():
            rows.append({"model": name, "skipped": f"{path} not found (benchmarks/x5_validation_export.py)"})
            continue
        _, est = compile_model(path, "int8")
        low, high = est["band_ms"]
        est.pop("op_kinds")
        rows.append(
            {
                "model": name,
                "convs": kind,
                "measured_ms": measured,
                **est,
                "error_pct": _pct(est["estimated_ms"], measured),
                "within_band": low <= measured <= high,
            }
        )
    return rows


def cpu_anchors(cache: Path) -> dict[str, Any]:
    """The zoo models with every node on the CPU, at the anchor board's clock."""
    hw = load_hardware()
    rows = []
    for name, threads, measured, comparable in CPU_ANCHORS:
        model = eir.load_model(_export(name, cache), byte_budget=BYTE_BUDGET)
        eir.infer_shapes(model)
        cpu = dict(hw["cpu"])
        cpu.update(clock_hz=CPU_ANCHOR_CLOCK_HZ, threads=threads)
        if threads == 1:
            cpu["thread_efficiency"] = 1.0
        est = CostModel(hw.with_overrides(cpu=cpu), "int8").estimate(model, {n.name: "cpu" for n in model.graph})
        ms = est.cpu_s * 1e3
        rows.append(
            {
                "model": name,
                "threads": threads,
                "measured_ms": measured,
                "estimated_ms": round(ms, 2),
                "error_pct": _pct(ms, measured),
                "comparable": comparable,
                "op_kinds": sorted({op_label(o.op_type, o.op_class) for o in est.ops if o.bound != "free"}),
            }
        )
    used = [abs(r["error_pct"]) for r in rows if r["comparable"]]
    return {"anchors": rows, "band_pct": math.ceil(max(used))}


def table_ii(cache: Path, with_isu: dict[str, Any]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    _, without = compile_model(_export("act", cache), "int16", {"isu"})
    rows = []
    for label, est in (("without_isu", without), ("with_isu", with_isu)):
        est = {k: v for k, v in est.items() if k not in ("op_kinds", "model", "input", "measured_ms", "weight")}
        est = {k: v for k, v in est.items() if not k.startswith(("loo_", "error_"))}
        paper = TABLE_II[label]
        rows.append(
            {
                "model": "act 480x640 chunk 25",
                "method": label,
                "paper_s": paper,
                "estimated_s": round(est["estimated_ms"] / 1e3, 4),
                "error_pct": _pct(est["estimated_ms"] / 1e3, paper),
                **est,
            }
        )
    return rows, without


def calibration_json(out: dict[str, Any], without_isu: dict[str, Any]) -> dict[str, Any]:
    """What edgec/backends/x5/calibration.json holds (see edgec.backends.x5.uncertainty)."""
    rows = out["calibration"]
    int8 = [abs(r["loo_error_pct"]) for r in rows if r["dtype"] == "int8"]
    other = [abs(r["loo_error_pct"]) for r in rows if r["dtype"] != "int8"]
    bpu_kinds = sorted({k for r in rows for unit, k in r["op_kinds"] if unit == "bpu"})
    cpu_kinds = {k for unit, k in without_isu["op_kinds"] if unit == "cpu"}
    cpu_kinds |= {k for r in out["cpu"]["anchors"] for k in r["op_kinds"]}
    band = math.ceil(max(int8))
    return {
        "_doc": "Written by benchmarks/x5_calibration.py --write: the bands on an X5 estimate and the op kinds "
        "the calibration figures cover (edgec/backends/x5/uncertainty.py, docs/x5-cost-model.md).",
        "constants": out["hardware_json"],
        "bpu": {
            "dtype": "int8",
            "band_pct": band,
            "basis_fit": "the worst leave-one-out error of the int8 calibration models",
            "band_pct_other_dtype": math.ceil(max(other + [band])),
            "basis_other": "the int16 ACT's leave-one-out error, predicted from the int8 models",
            "loo_errors_pct": {r["model"]: r["loo_error_pct"] for r in rows},
            "errors_pct": {r["model"]: r["error_pct"] for r in rows},
            "op_types": bpu_kinds,
        },
        "cpu": {
            "band_pct": out["cpu"]["band_pct"],
            "basis": "the worst error on ncnn's Cortex-A55 MobileNetV2 figures",
            "errors_pct": {f"{r['model']} {r['threads']}T": r["error_pct"] for r in out["cpu"]["anchors"]},
            "op_types": sorted(cpu_kinds),
        },
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", type=Path, help="directory for the exported ONNX files (kept between runs)")
    p.add_argument("--validation", type=Path, help="directory of benchmarks/x5_validation_export.py's ONNX files")
    p.add_argument("--write", action="store_true", help=f"write {CALIBRATION_FILE.name} beside the cost model")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        cache = args.cache or Path(tmp)
        cache.mkdir(parents=True, exist_ok=True)
        out, _ = calibrate(cache)
        act = next(r for r in out["calibration"] if r["model"] == "act")
        out["table_ii"], without = table_ii(cache, act)
        out["act_isu_ratio"] = round(out["table_ii"][0]["estimated_ms"] / out["table_ii"][1]["estimated_ms"], 2)
        out["paper_isu_ratio"] = round(TABLE_II["without_isu"] / TABLE_II["with_isu"], 2)
        out["cpu"] = cpu_anchors(cache)
        if args.write:
            CALIBRATION_FILE.write_text(json.dumps(calibration_json(out, without), indent=2) + "\n")
            from edgec.backends.x5.uncertainty import load_calibration

            load_calibration.cache_clear()
        if args.validation:
            out["validation"] = validate(args.validation, out["calibration"])
    for row in out["calibration"]:
        row.pop("op_kinds", None)
    for row in out["cpu"]["anchors"]:
        row.pop("op_kinds", None)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
