"""edgec.quant: progress through the pass context, one home for the dtypes, its layer, its size."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
from quant_models import as_ir, mlp_model, samples

import edgec.quant
from edgec.passes.quantize import Quantize
from edgec.pipeline import PassContext, PassManager
from edgec.quant import QuantParams, element_bytes, numpy_type, proto_type, qmax, qrange

QUANT = Path(edgec.quant.__file__).parent
# edgec.sweep (the job executor the sensitivity search runs its workers on) is in the ir layer:
# it imports only edgec.errors and edgec.progress (pyproject.toml's import-linter layers).
ALLOWED = ("edgec.errors", "edgec.ir", "edgec.sweep", "edgec.quant")


def test_calibration_progress_goes_through_the_context():
    proto = mlp_model()
    calls = []
    ctx = PassContext(
        calibration=samples(proto, 5),
        options={"quantize": {"accuracy_samples": "1"}},
        progress=lambda what, done, total: calls.append((what, done, total)),
    )
    PassManager([Quantize()]).run(as_ir(proto), ctx)
    # of 5 samples the last is held out for the accuracy figures: 4 calibrate
    assert calls == [("calibrating", i, 4) for i in range(5)]
    # "random" knows its count before it starts; progress=false reports nothing
    calls.clear()
    ctx = PassContext(
        calibration="random",
        options={"quantize": {"accuracy_samples": "0", "random_samples": "3"}},
        progress=lambda what, done, total: calls.append((what, done, total)),
    )
    PassManager([Quantize()]).run(as_ir(proto), ctx)
    assert calls[-1] == ("calibrating", 3, 3)
    calls.clear()
    ctx = PassContext(
        calibration="random",
        options={"quantize": {"accuracy_samples": "0", "progress": "false"}},
        progress=lambda what, done, total: calls.append((what, done, total)),
    )
    PassManager([Quantize()]).run(as_ir(proto), ctx)
    assert calls == []


def test_files_and_directories_give_their_sample_count_up_front(tmp_path):
    from edgec.quant.calibration import input_specs, sample_total

    proto = mlp_model()
    specs = input_specs(as_ir(proto))
    data = samples(proto, 4)
    stacked = {k: np.stack([d[k] for d in data]) for k in data[0]}
    np.savez(tmp_path / "stack.npz", **stacked)
    np.savez(tmp_path / "one.npz", **data[0])
    (tmp_path / "dir").mkdir()
    for i, d in enumerate(data[:3]):
        np.savez(tmp_path / "dir" / f"{i}.npz", **d)
    assert sample_total(tmp_path / "stack.npz", specs) == 4
    assert sample_total(str(tmp_path / "one.npz"), specs) == 1
    assert sample_total(tmp_path / "dir", specs) == 3
    assert sample_total(tmp_path / "missing.npz", specs) is None
    assert sample_total(iter(data), specs) is None
    calls = []
    ctx = PassContext(
        calibration=str(tmp_path / "stack.npz"),
        options={"quantize": {"accuracy_samples": "0"}},
        progress=lambda what, done, total: calls.append((what, done, total)),
    )
    PassManager([Quantize()]).run(as_ir(proto), ctx)
    assert calls == [("calibrating", i, 4) for i in range(5)]


def test_dtypes_are_the_types_onnx_and_numpy_use():
    import onnx

    for name, np_type, onnx_type in (
        ("int8", np.int8, onnx.TensorProto.INT8),
        ("int16", np.int16, onnx.TensorProto.INT16),
    ):
        info = np.iinfo(np_type)
        assert qrange(name) == (info.min, info.max) and qmax(name) == info.max
        assert numpy_type(name) is np_type and proto_type(name) == onnx_type
        assert element_bytes(name) == np.dtype(np_type).itemsize
    with pytest.raises(ValueError, match="int4"):
        qmax("int4")
    with pytest.raises(ValueError, match="unsupported quantized type"):
        QuantParams("", "max", 1, {}, {})


def _edgec_imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            if node.module == "edgec":
                names |= {f"edgec.{a.name}" for a in node.names}
    return {n for n in names if n == "edgec" or n.startswith("edgec.")}


@pytest.mark.parametrize("path", sorted(QUANT.rglob("*.py")), ids=lambda p: str(p.relative_to(QUANT)))
def test_quant_imports_only_errors_and_ir_and_stays_small(path):
    bad = {n for n in _edgec_imports(path) - {"edgec"} if not any(n == a or n.startswith(a + ".") for a in ALLOWED)}
    assert not bad, f"{path.name} imports {sorted(bad)}: edgec.quant may import only {', '.join(ALLOWED)}"
    assert len(path.read_text().splitlines()) <= 600
