"""`edgec evaluate` prints the paper's e0/e1 for an int16 x5 artifact on a dataset."""

from __future__ import annotations

import json

import numpy as np
import pytest

from edgec import ir as eir
from edgec.cli import main


def test_evaluate_prints_e0_e1(zoo_model, tmp_path, capsys):
    path = zoo_model("mlp_policy")
    model = eir.load_model(path)
    rng = np.random.default_rng(0)
    (name,) = [v.name for v in model.graph.inputs]
    shape = list(model.graph.inputs[0].shape.dims)
    x = rng.standard_normal([6, *shape]).astype(np.float32)  # a leading sample axis
    np.savez(tmp_path / "calib.npz", **{name: x})
    out = tmp_path / "mlp"
    with pytest.raises(SystemExit) as info:
        main(["compile", str(path), "-t", "x5", "-o", str(out), "--calib", str(tmp_path / "calib.npz"), "-q"])
    assert info.value.code == 0
    y = np.stack([eir.run_model(model, {name: x[i]})["actions"] for i in range(6)])
    truth = y + 0.05 * rng.standard_normal(y.shape).astype(np.float32)  # demonstrations are noisy
    np.savez(tmp_path / "data.npz", **{name: x, "actions": truth})
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:
        main(["evaluate", str(out), "--data", str(tmp_path / "data.npz"), "--json"])
    assert info.value.code == 0
    report = json.loads(capsys.readouterr().out)
    (actions,) = [o for o in report["outputs"] if o["name"] == "actions"]
    assert actions["e0"] > 0 and 0.99 <= actions["accuracy"] <= 1.01
