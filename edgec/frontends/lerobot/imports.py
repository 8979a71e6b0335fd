"""Importing LeRobot (and torchvision under it) beside the torch edgec runs with."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

from edgec.errors import OptionError

_SCHEMA_LIBRARY: Any = None
INSTALL_HINT = "pip install 'edgec[lerobot]'"


def require_lerobot() -> None:
    """Make ``import lerobot`` work, or raise one line saying how to install it."""
    for module in ("torch", "lerobot"):
        if importlib.util.find_spec(module) is None:
            raise OptionError(f"LeRobot policies need {module}: {INSTALL_HINT}")
    define_torchvision_schemas()


def lerobot_available() -> bool:
    return all(importlib.util.find_spec(m) is not None for m in ("torch", "torchvision", "lerobot"))


def define_torchvision_schemas() -> None:
    """Define the ``torchvision::nms``/``qnms`` schemas before torchvision is imported.

    A torchvision wheel built for another torch fails to load its C++ ops, and its import then
    stops at ``operator torchvision::nms does not exist`` (its meta registrations need the
    schema). Defining the two schemas lets the Python side import; nms is never called here.
    Does nothing when the real ops load.
    """
    global _SCHEMA_LIBRARY
    import torch

    if _SCHEMA_LIBRARY is not None:
        return
    _load_torchvision_ops()
    try:
        torch._C._dispatch_find_schema_or_throw("torchvision::nms", "")
        return
    except RuntimeError:
        pass
    library = torch.library.Library("torchvision", "FRAGMENT")
    for name in ("nms", "qnms"):
        library.define(f"{name}(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    _SCHEMA_LIBRARY = library  # dropping the library removes the schemas


def _load_torchvision_ops() -> None:
    """Load torchvision's op libraries as its import would, when they load on this torch (a
    matching build then registers the real ``nms``, and defining it again would abort)."""
    import torch

    spec = importlib.util.find_spec("torchvision")
    if spec is None or not spec.submodule_search_locations:
        return
    for folder in spec.submodule_search_locations:
        for library in sorted(Path(folder).glob("_C*.so")) + sorted(Path(folder).glob("_C*.pyd")):
            try:
                torch.ops.load_library(str(library))
            except (OSError, RuntimeError):
                continue
