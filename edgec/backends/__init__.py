"""Compilation targets: the host reference (onnxruntime) and the X5 simulator."""

from edgec.backends.base import Backend, Executable, RunResult

__all__ = ["Backend", "Executable", "RunResult"]
