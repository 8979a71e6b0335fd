"""Bad input: a specific EdgecError from the API; from the CLI exit 2, one line, nothing left behind."""

from __future__ import annotations

import bad_models
import pytest

from edgec import errors
from edgec.cli import main
from edgec.compiler import compile_model

MODEL_CASES = {
    "truncated": (bad_models.truncated, errors.ModelLoadError),
    "not_onnx": (bad_models.not_onnx, errors.ModelLoadError),
    "external_dotdot": (bad_models.dotdot_external, errors.UnsafeModelError),
    "external_absolute": (bad_models.absolute_external, errors.UnsafeModelError),
    "external_symlink": (bad_models.symlink_external, errors.UnsafeModelError),
    "external_offset": (bad_models.offset_past_end, errors.UnsafeModelError),
    "huge_constant_of_shape": (bad_models.huge_constant_of_shape, errors.BudgetExceededError),
    "duplicate_outputs": (bad_models.duplicate_outputs, errors.GraphStructureError),
    "dangling_input": (bad_models.dangling_input, errors.GraphStructureError),
    "cycle": (bad_models.cycle, errors.GraphStructureError),
}


def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exit_info:
        main(args)
    captured = capsys.readouterr()
    return exit_info.value.code, captured.out, captured.err


def _model_dir(tmp_path):
    d = tmp_path / "model"
    d.mkdir()
    return d


def _assert_nothing_left(tmp_path):
    leftovers = [p.name for p in tmp_path.iterdir() if p.name == "out" or p.name.startswith(".out.")]
    assert leftovers == []


@pytest.mark.parametrize("case", sorted(MODEL_CASES))
def test_bad_model_api_error(case, tmp_path):
    build, error = MODEL_CASES[case]
    path = build(_model_dir(tmp_path))
    with pytest.raises(error) as info:
        compile_model(path, "onnxruntime", tmp_path / "out")
    assert type(info.value) is error or isinstance(info.value.__cause__, error) or isinstance(info.value, error)
    _assert_nothing_left(tmp_path)


@pytest.mark.parametrize("case", sorted(MODEL_CASES))
def test_bad_model_cli_exit_2(case, tmp_path, capsys):
    build, _ = MODEL_CASES[case]
    path = build(_model_dir(tmp_path))
    code, _, err = run_cli(["compile", str(path), "--target", "onnxruntime", "-o", str(tmp_path / "out"), "-q"], capsys)
    assert code == 2
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("edgec: error: "), err
    assert "Traceback" not in err
    _assert_nothing_left(tmp_path)


def test_huge_constant_names_the_node(tmp_path):
    path = bad_models.huge_constant_of_shape(_model_dir(tmp_path))
    with pytest.raises(errors.EdgecError, match="huge"):
        compile_model(path, "onnxruntime", tmp_path / "out")


def test_cycle_is_reported_as_cycle(tmp_path):
    path = bad_models.cycle(_model_dir(tmp_path))
    with pytest.raises(errors.GraphStructureError, match="cycle"):
        compile_model(path, "onnxruntime", tmp_path / "out")


def test_unknown_target(tmp_path, capsys):
    path = bad_models.write(bad_models.good_model(), tmp_path / "m.onnx")
    with pytest.raises(errors.UnknownNameError, match="unknown target 'nope'.*onnxruntime"):
        compile_model(path, "nope", tmp_path / "out")
    code, _, err = run_cli(["compile", str(path), "--target", "nope", "-o", str(tmp_path / "out")], capsys)
    assert code == 2 and err.startswith("edgec: error: unknown target 'nope'")
    _assert_nothing_left(tmp_path)


def test_unknown_pass(tmp_path, capsys):
    path = bad_models.write(bad_models.good_model(), tmp_path / "m.onnx")
    with pytest.raises(errors.UnknownNameError, match="unknown pass 'nosuchpass'"):
        compile_model(path, "onnxruntime", tmp_path / "out", passes=["simplify", "nosuchpass"])
    code, _, err = run_cli(
        ["compile", str(path), "-t", "onnxruntime", "--passes", "simplify,nosuchpass", "-o", str(tmp_path / "out")],
        capsys,
    )
    assert code == 2 and "unknown pass 'nosuchpass'" in err and len(err.strip().splitlines()) == 1
    _assert_nothing_left(tmp_path)


def test_debug_shows_traceback(tmp_path):
    path = bad_models.not_onnx(_model_dir(tmp_path))
    with pytest.raises(errors.ModelLoadError):
        main(["--debug", "compile", str(path), "-t", "onnxruntime", "-o", str(tmp_path / "out"), "-q"])


def test_good_model_compiles_and_runs(tmp_path, capsys):
    path = bad_models.write(bad_models.good_model(), tmp_path / "m.onnx")
    out = tmp_path / "out"
    code, stdout, _ = run_cli(["compile", str(path), "-t", "onnxruntime", "-o", str(out), "-q"], capsys)
    assert code == 0, stdout
    assert {"model.onnx", "program.json", "report.json", "report.md"} <= {p.name for p in out.iterdir()}
    code, stdout, _ = run_cli(["run", str(out)], capsys)
    assert code == 0 and "host time" in stdout


def test_output_to_a_file_is_not_wrapped_at_80_columns(tmp_path):
    """``edgec check > file`` keeps each placement row on one line (rich wraps at 80 off a terminal)."""
    import subprocess
    import sys

    import onnx
    from onnx import TensorProto, helper

    name = "a_node_name_long_enough_that_an_80_column_table_would_have_to_break_it_over_lines"
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 4, 4])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3, 4, 4])
    graph = helper.make_graph([helper.make_node("Relu", ["x"], ["y"], name=name)], "g", [x], [y])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), tmp_path / "m.onnx")
    out = subprocess.run(
        [sys.executable, "-m", "edgec.cli", "check", str(tmp_path / "m.onnx"), "-t", "x5"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert any(name in line for line in out.splitlines()), out


def test_blocking_a_plugin_that_does_not_exist_is_an_error(capsys):
    from edgec.cli import main

    with pytest.raises(SystemExit) as info:
        main(["--block-plugin", "nosuch", "passes"])
    err = capsys.readouterr().err
    assert info.value.code == 2 and "unknown plugin to block 'nosuch'" in err and "simplify" in err


def test_calibration_data_for_a_pipeline_that_does_not_quantize_warns(tmp_path):
    import numpy as np
    import onnx
    from onnx import TensorProto, helper

    import edgec
    from edgec.compiler import CalibrationWarning

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4])
    graph = helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "g", [x], [y])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), tmp_path / "m.onnx")
    samples = [{"x": np.zeros((1, 4), np.float32)}]
    with pytest.warns(CalibrationWarning, match="no quantize pass"):
        edgec.compile(tmp_path / "m.onnx", target="onnxruntime", output=tmp_path / "out", calibration=samples)


def test_models_lists_every_bundled_model_with_its_inputs(capsys):
    from edgec.zoo.export import zoo_names

    code, out, _ = run_cli(["models"], capsys)
    assert code == 0
    for name in zoo_names():
        assert f"zoo:{name}" in out
    assert "qpos [1, 14]" in out and "image0 [1, 3, 480, 640]" in out
