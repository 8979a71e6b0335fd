"""Pass plugins from real distributions (dist-info on sys.path), through entry points."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import bad_models
from edgec import errors, registry
from edgec.compiler import compile_model

PLUGIN_MODULE = textwrap.dedent('''
    from dataclasses import dataclass
    from edgec.pipeline import Pass, PassResult

    @dataclass(frozen=True)
    class CountOptions:
        label: str = "nodes"

    class CountNodes(Pass):
        """Count the nodes of the model (an analysis plugin)."""
        name = "count-nodes"
        kind = "analysis"
        Options = CountOptions

        def run(self, model, ctx):
            opts = ctx.options_for(self)
            ctx.analyses["count-nodes"] = len(list(model.graph))
            return PassResult(model, False, {opts.label: len(list(model.graph))})

    class NotAPass:
        pass
''')


def make_distribution(root: Path, dist: str, entry_points: str, module: str = "edgec_test_plugin") -> Path:
    """Write ``module.py`` and a ``<dist>-0.1.dist-info`` with the given entry_points.txt into root."""
    root.mkdir(parents=True, exist_ok=True)
    (root / f"{module}.py").write_text(PLUGIN_MODULE)
    info = root / f"{dist.replace('-', '_')}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(entry_points)
    return root


@pytest.fixture
def plugin_path(tmp_path, monkeypatch):
    def install(dist: str, entry_points: str) -> Path:
        root = make_distribution(tmp_path / dist, dist, entry_points)
        monkeypatch.syspath_prepend(str(root))
        registry.reset()
        return root

    yield install
    registry.reset()


GOOD = "[edgec.passes]\ncount-nodes = edgec_test_plugin:CountNodes\n"


def test_plugin_pass_is_discovered_and_runs(plugin_path, tmp_path):
    plugin_path("edgec-test-plugin", GOOD)
    reg = registry.default_registry()
    assert "count-nodes" in reg.passes
    assert reg.info[("pass", "count-nodes")].distribution == "edgec-test-plugin"
    model = bad_models.write(bad_models.good_model(), tmp_path / "m.onnx")
    artifact = compile_model(model, "onnxruntime", tmp_path / "out", passes=["simplify", "count-nodes"],
                             options={"count-nodes": {"label": "n"}})
    record = next(p for p in artifact.report["passes"] if p["name"] == "count-nodes")
    assert record["stats"] == {"n": 2}


def test_plugin_listed_by_cli(tmp_path):
    root = make_distribution(tmp_path / "dist", "edgec-test-plugin", GOOD)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-m", "edgec.cli", "passes"], env=env, capture_output=True, text=True,
                         check=True).stdout
    line = next(line for line in out.splitlines() if "count-nodes" in line)
    assert "analysis" in line and "edgec-test-plugin" in line


def test_broken_plugin_names_its_package(plugin_path):
    plugin_path("edgec-broken-plugin", "[edgec.passes]\nbroken = edgec_no_such_module:Thing\n")
    with pytest.raises(errors.PluginError, match="edgec-broken-plugin"):
        registry.default_registry()


def test_plugin_that_is_not_a_pass(plugin_path):
    plugin_path("edgec-bad-protocol", "[edgec.passes]\nnot-a-pass = edgec_test_plugin:NotAPass\n")
    with pytest.raises(errors.PluginError, match="edgec-bad-protocol.*run"):
        registry.default_registry()


def test_duplicate_name_names_both_packages(plugin_path):
    plugin_path("edgec-dup-plugin", "[edgec.passes]\nsimplify = edgec_test_plugin:CountNodes\n")
    with pytest.raises(errors.PluginError, match="twice.*edgec.*edgec-dup-plugin"):
        registry.default_registry()


def test_blocked_plugin_is_ignored(plugin_path):
    plugin_path("edgec-broken-plugin", "[edgec.passes]\nbroken = edgec_no_such_module:Thing\n")
    reg = registry.default_registry(blocked={"broken"})
    assert "broken" not in reg.passes and "simplify" in reg.passes


def test_example_plugin_in_repository(tmp_path):
    """The example under examples/plugin works as a plugin once it is on the path."""
    example = Path(__file__).parents[1] / "examples" / "plugin"
    dist = make_distribution(tmp_path / "ex", "edgec-example-plugin",
                             "[edgec.passes]\ndrop-identity = edgec_example_plugin:DropIdentity\n",
                             module="unused_module")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(dist), str(example), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-m", "edgec.cli", "passes"], env=env, capture_output=True, text=True,
                         check=True).stdout
    assert "drop-identity" in out
