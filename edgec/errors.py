"""Every user-facing failure of edgec is an ``EdgecError``.

The CLI prints ``edgec: error: <message>`` and exits 2 for any of these; anything
else is a bug in edgec and shows a traceback.
"""

from __future__ import annotations


class EdgecError(Exception):
    """Base class of the errors a user can cause and fix."""


class ModelLoadError(EdgecError):
    """The model file cannot be read or is not a valid ONNX model."""


class UnsafeModelError(ModelLoadError):
    """The model refers to data outside its directory or past a file's end."""


class BudgetExceededError(EdgecError):
    """A tensor or a constant would allocate more than the configured byte budget."""


class GraphStructureError(EdgecError):
    """The graph is malformed: order, names, dangling inputs, cycles."""


class OptionError(EdgecError):
    """An option given to a pass, a backend or the CLI is invalid."""


class UnknownNameError(EdgecError):
    """A pass, target or pipeline name that is not registered."""

    def __init__(self, kind: str, name: str, candidates: list[str]) -> None:
        self.kind, self.name, self.candidates = kind, name, sorted(candidates)
        listing = ", ".join(self.candidates) or "none"
        super().__init__(f"unknown {kind} {name!r}; available: {listing}")


class PluginError(EdgecError):
    """A plugin found through entry points is broken, duplicated or blocked."""


class PassError(EdgecError):
    """A pass failed; the message names it and the passes run before it."""

    def __init__(self, pass_name: str, already_run: list[str], cause: BaseException) -> None:
        self.pass_name, self.already_run, self.cause = pass_name, list(already_run), cause
        before = ", ".join(already_run) if already_run else "none"
        super().__init__(f"pass {pass_name!r} failed (after: {before}): {cause}")


class VerificationError(EdgecError):
    """A transform pass changed the model's outputs (found by --verify)."""


class CalibrationError(EdgecError):
    """Calibration data is missing, empty, malformed or not finite."""


class BackendError(EdgecError):
    """A backend cannot compile, load or run an artifact."""


class RuntimeConfigError(EdgecError):
    """A control loop or scheduler configuration that cannot work."""
