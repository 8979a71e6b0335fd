"""edgec: compile trained robot policies for the RDK X5 and run them in real-time control loops."""

from edgec.artifact import Artifact, load_artifact
from edgec.compiler import compile_model
from edgec.errors import EdgecError
from edgec.pipeline import Diagnostic, Pass, PassContext, PassResult

compile = compile_model  # noqa: A001 - the public name


def load(path):
    """An artifact directory -> :class:`Artifact`; a deployment directory (a Diffusion Policy's
    ``diffusion.json`` + parts) -> :class:`edgec.runtime.deployment.DiffusionDeployment`.
    Either is a policy for ``edgec.runtime.ControlLoop`` (``as_policy``)."""
    from edgec.runtime.deployment import is_deployment, load_deployment

    return load_deployment(path) if is_deployment(path) else load_artifact(path)


__all__ = [
    "Artifact",
    "Diagnostic",
    "EdgecError",
    "Pass",
    "PassContext",
    "PassResult",
    "compile",
    "compile_model",
    "load",
    "load_artifact",
]
__version__ = "0.1.0"
