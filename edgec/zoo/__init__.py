"""Reference models in torch and their ONNX export (needs the optional ``torch`` extra).

``edgec.zoo.export`` holds the registry: ``ZOO[name](**overrides) -> ModelSpec``,
``export_onnx(name, path, **overrides)`` and ``example_inputs(name, **overrides)``.
Command line: ``python -m edgec.zoo.export NAME -o FILE [--set key=value ...]``.

Importing this package does not import torch; the names below load on first use.
"""

from __future__ import annotations

__all__ = ["ZOO", "ModelSpec", "build", "check_onnx", "example_inputs", "export_onnx", "export_spec", "zoo_names"]


def __getattr__(name: str):
    if name in __all__:
        from . import export

        return getattr(export, name)
    raise AttributeError(f"module 'edgec.zoo' has no attribute {name!r}")
