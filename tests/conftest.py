"""Fixtures shared by the whole suite."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def zoo_model(tmp_path_factory):
    """``zoo_model(name, **overrides)``: the zoo model exported once per session."""
    from edgec.zoo import export

    cache: dict[tuple, Path] = {}

    def get(name: str, **overrides) -> Path:
        key = (name, tuple(sorted(overrides.items())))
        if key not in cache:
            tag = "_".join([name, *(f"{k}{v}" for k, v in sorted(overrides.items()))])
            path = tmp_path_factory.mktemp("zoo") / f"{tag}.onnx"
            cache[key] = export.export_onnx(name, path, check=False, **overrides)
        return cache[key]

    return get
