"""``zoo:NAME`` model specs: a bundled reference model, exported from torch once and cached.

Used by the CLI and by :func:`edgec.compile` alike.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from pathlib import Path

from edgec.errors import OptionError

ZOO_PREFIX = "zoo:"
LEROBOT_PREFIX = "lerobot:"  # a LeRobot checkpoint directory (edgec.frontends.lerobot)


def is_zoo(spec: str | os.PathLike) -> bool:
    return isinstance(spec, str) and spec.startswith(ZOO_PREFIX)


def is_spec(spec: str | os.PathLike) -> bool:
    """``zoo:NAME`` or ``lerobot:PATH``: a model edgec exports itself before compiling."""
    return is_zoo(spec) or (isinstance(spec, str) and spec.startswith(LEROBOT_PREFIX))


def spec_name(spec: str, path: Path) -> str:
    """The model's name for a spec resolved to ``path``: the zoo name, a LeRobot checkpoint's
    directory name, else the file's stem."""
    if is_zoo(spec):
        return zoo_name(spec)
    if spec.startswith(LEROBOT_PREFIX):
        return Path(spec[len(LEROBOT_PREFIX) :]).resolve().name or path.stem
    return path.stem


def zoo_name(spec: str) -> str:
    return spec[len(ZOO_PREFIX) :]


def zoo_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "edgec" / "zoo"


def resolve_model(spec: str | os.PathLike, status: Callable[[str], None] | None = None) -> Path:
    """A file path as given (it must exist), ``zoo:NAME``: the cached export of a bundled model,
    or ``lerobot:PATH``: the cached export of a LeRobot ACT checkpoint."""
    if isinstance(spec, str) and spec.startswith(LEROBOT_PREFIX):
        from edgec.frontends.lerobot.export import resolve_lerobot

        return resolve_lerobot(spec, status)
    if not is_zoo(spec):
        path = Path(spec)
        if not path.exists():
            raise OptionError(f"model file {os.fspath(spec)} does not exist")
        return path
    name = zoo_name(str(spec))
    try:
        from edgec.zoo.export import ZOO, export_onnx
    except ImportError as exc:
        raise OptionError(f"the bundled models need torch: pip install 'edgec[torch]' ({exc})") from None
    if name not in ZOO:
        raise OptionError(f"unknown bundled model {name!r}; available (edgec models): {', '.join(sorted(ZOO))}")
    path = zoo_cache_dir() / f"{name}-{_zoo_digest()}.onnx"  # a new export when the zoo's code changes
    if not path.exists():
        if status is not None:
            status(f"exporting the bundled model {name!r} from torch to {path}")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            export_onnx(name, tmp)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
    return path


def _zoo_digest() -> str:
    digest = hashlib.sha1()
    for source in sorted(Path(__file__).parent.glob("*.py")):
        if source.name == Path(__file__).name:
            continue  # resolving does not change what is exported
        digest.update(source.read_bytes())
    return digest.hexdigest()[:12]
