"""Where ``edgec compile -o OUT`` may write, and how an artifact replaces another.

The layout edgec owns beside ``OUT`` (and nothing else)::

    OUT -> .OUT.edgec/v-<id>        a relative symlink: the artifact readers open
    .OUT.edgec/EDGEC                marker: this directory was created by edgec
    .OUT.edgec/lock                 flock'd while a compile commits
    .OUT.edgec/v-<id>/              the current version, and the one it replaced
    .OUT.edgec/t-<id>.tmp/          a compile in progress (owner.json: pid, host, start)

Why a symlink: replacing a directory is never atomic on POSIX (rename(2) cannot put
a directory over a non-empty one), but renaming a new symlink over the old one is.
A reader opening ``OUT/program.json`` sees either the old artifact or the new one,
never neither. The replaced version is kept until the next commit, so a reader that
already resolved ``OUT`` can finish; older versions are removed by a later commit once
they have been replaced for more than a minute (``RETIRED_GRACE_S``).
An ``OUT`` that is a plain directory (written by an earlier edgec) is replaced only
when it holds nothing but artifact files; it is swapped with the symlink by
``renameat2(RENAME_EXCHANGE)`` where Linux has it, else moved aside first (a window
of a few microseconds without ``OUT``), and it becomes the kept previous version.

Rules (each refusal is one ``OptionError`` line; there is no flag around them):
``OUT`` may not be empty, ``.``, the working directory or a directory containing it,
a directory holding the model or its external data, or anything that is not an edgec
artifact: a file, a user's directory, a symlink edgec did not make. An empty
directory holds nothing to lose and is replaced. ``.OUT.edgec`` must be edgec's
(marker present) or absent. Temporary directories left by a killed compile are removed
by the next compile to the same ``OUT`` when their owner (same host) is dead.
Directories created for ``OUT``'s parents are removed again when the compile fails.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import json
import os
import re
import secrets
import shutil
import socket
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from edgec.errors import OptionError

PRODUCER = "edgec"
MARKER = "EDGEC"
LOCK = "lock"
OWNER = "owner.json"
LINK = ".edgec-link"
LOCK_TIMEOUT_S = 120.0
RETIRED = ".retired"  # in a replaced version: when it stopped being the current one
# Files an edgec artifact of any version may hold; a plain-directory OUT with
# anything else in it is a user's directory, not ours to delete.
ARTIFACT_FILES = frozenset(
    {
        "program.json",
        "report.json",
        "report.md",
        "model.onnx",
        "model.onnx.data",
        "optimized_float.onnx",
        "optimized_float.onnx.data",
        "quantized.onnx",
        "quantized.onnx.data",
        "quantization.json",
        "weights.data",
        "layers.csv",
        "trace.json",
        "segments",
        RETIRED,
    }
)
# A replaced version stays while it is the previous one, and at least this long after.
RETIRED_GRACE_S = 60.0
_VERSION = re.compile(r"v-[0-9a-f]+-[0-9]+-[0-9a-f]+(-legacy)?\Z")
_TEMP = re.compile(r"t-[0-9a-f]+-[0-9]+-[0-9a-f]+\.tmp\Z")


def versions_dir(output: Path) -> Path:
    return output.with_name(f".{output.name}.edgec")


def normalize(output: str | os.PathLike) -> Path:
    """``output`` as an absolute path with its parent resolved; refuses '' and '.'-like names."""
    text = os.fspath(output)
    if not str(text).strip():
        raise OptionError("output path is empty: give -o a new directory name")
    path = Path(os.path.abspath(text))
    if path.name in ("", ".", ".."):
        raise OptionError(f"output {text!r} names the file-system root, not an artifact directory")
    return path.parent.resolve() / path.name


def _inside(path: Path, directory: Path) -> bool:
    return path == directory or directory in path.parents


def check_output(output: Path, protected: Iterable[Path] = ()) -> None:
    """Refuse an ``output`` whose replacement could delete something edgec does not own."""
    cwd = Path.cwd().resolve()
    if any(_is_marked(d) for d in (output.parent, *output.parent.parents)):
        raise OptionError(f"output {output} is inside a directory edgec keeps artifact versions in; choose another -o")
    places = [output.resolve() if output.is_symlink() else output, output, versions_dir(output)]
    for place in places:
        if _inside(cwd, place):
            what = "the working directory" if cwd == place else f"a directory containing the working directory {cwd}"
            raise OptionError(f"output {output} is {what}; choose a new directory for the artifact")
    for item in protected:
        item = Path(item).absolute()
        for real in {item, item.resolve()}:
            for place in places:
                if real.parent == place:
                    raise OptionError(
                        f"output {output} is the directory of the model's file {real.name}; choose another -o"
                    )
                if _inside(real, place):
                    raise OptionError(f"output {output} contains the model's file {real}; choose another -o")
    output_state(output)


def output_state(output: Path) -> str:
    """'absent', 'link' (edgec's symlink), 'plain' (an earlier edgec's directory) or 'empty'."""
    if output.is_symlink():
        target = os.readlink(output)
        versions = versions_dir(output)
        name = Path(target).name
        if Path(target).parent != Path(versions.name) or not _VERSION.match(name) or not _is_marked(versions):
            raise OptionError(f"output {output} is a symlink edgec did not create (to {target}); choose another -o")
        return "link"
    if not output.exists():
        return "absent"
    if not output.is_dir():
        raise OptionError(f"output {output} exists and is not a directory; edgec replaces only its own artifacts")
    try:
        entries = sorted(os.listdir(output))
    except OSError as exc:
        raise OptionError(f"cannot read output {output}: {exc.strerror}") from None
    if not entries:
        return "empty"
    reason = _not_an_artifact(output, entries)
    if reason:
        raise OptionError(
            f"output {output} exists and is not an edgec artifact ({reason}); "
            "edgec replaces only its own artifacts: choose another -o or remove it"
        )
    return "plain"


def _not_an_artifact(directory: Path, entries: list[str]) -> str | None:
    program_file = directory / "program.json"
    if not program_file.is_file() or program_file.is_symlink():
        return "no program.json"
    try:
        program = json.loads(program_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return "program.json is not edgec's"
    from edgec.artifact import READ_FORMATS

    if (
        not isinstance(program, dict)
        or program.get("format") not in READ_FORMATS
        or not isinstance(program.get("backend"), str)
        or program.get("producer", PRODUCER) != PRODUCER
    ):
        return "program.json is not edgec's"
    named = {Path(v).parts[0] for v in _strings(program) if v and not os.path.isabs(v)}
    foreign = [e for e in entries if e not in ARTIFACT_FILES | named or (directory / e).is_symlink()]
    return f"it holds files edgec did not write: {', '.join(foreign[:3])}" if foreign else None


def _strings(value: Any) -> Iterator[str]:
    if isinstance(value, str):
        yield value
    elif isinstance(value, dict):
        for v in value.values():
            yield from _strings(v)
    elif isinstance(value, list):
        for v in value:
            yield from _strings(v)


# ------------------------------------------------------------------ the versions directory
def _is_marked(versions: Path) -> bool:
    try:
        data = json.loads((versions / MARKER).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(data, dict) and data.get("producer") == PRODUCER


def ensure_versions(output: Path) -> Path:
    """Create (or adopt, when empty) ``.OUT.edgec`` with its marker; refuse one edgec did not make."""
    versions = versions_dir(output)
    deadline = time.monotonic() + 2.0
    while True:
        with contextlib.suppress(FileExistsError):
            os.mkdir(versions)
        if versions.is_symlink() or not versions.is_dir():
            raise OptionError(f"{versions} exists and was not created by edgec; remove it or choose another -o")
        if _is_marked(versions):
            return versions
        if not os.listdir(versions):
            with contextlib.suppress(FileExistsError):
                fd = os.open(versions / MARKER, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
                with os.fdopen(fd, "w") as f:
                    f.write(json.dumps({"producer": PRODUCER, "format": 1, "output": output.name}) + "\n")
            continue
        if time.monotonic() > deadline:  # another compile may be writing the marker: wait a little
            raise OptionError(f"{versions} exists and was not created by edgec; remove it or choose another -o")
        time.sleep(0.01)


@contextlib.contextmanager
def commit_lock(output: Path) -> Iterator[Path]:
    """Hold ``.OUT.edgec/lock`` (flock); yields the versions directory."""
    deadline = time.monotonic() + LOCK_TIMEOUT_S
    while True:
        versions = ensure_versions(output)
        lock = versions / LOCK
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except FileNotFoundError:
            continue  # the directory was removed by a failing compile: create it again
        try:
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        raise OptionError(
                            f"another edgec has been committing to {output} for {LOCK_TIMEOUT_S:.0f} s; try again"
                        ) from None
                    time.sleep(0.005)
            try:
                same = os.fstat(fd).st_ino == os.stat(lock).st_ino
            except FileNotFoundError:
                same = False
            if same:
                yield versions
                return
        finally:
            os.close(fd)


def new_id() -> str:
    return f"{time.time_ns():x}-{os.getpid()}-{secrets.token_hex(3)}"


def make_temp(versions: Path) -> Path:
    """A fresh ``t-<id>.tmp`` directory holding the owner record."""
    tmp = versions / f"t-{new_id()}.tmp"
    os.mkdir(tmp)
    owner = {
        "producer": PRODUCER,
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "start": _process_start(os.getpid()),
        "created": time.time(),
    }
    (tmp / OWNER).write_text(json.dumps(owner) + "\n")
    return tmp


def _process_start(pid: int) -> str | None:
    """The kernel's start time of ``pid`` (tells a reused pid apart), None off Linux."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()
    return fields[19] if len(fields) > 19 else None


def _owner_dead(owner: Any) -> bool:
    if not isinstance(owner, dict) or owner.get("producer") != PRODUCER:
        return False
    pid, host = owner.get("pid"), owner.get("host")
    if host != socket.gethostname() or not isinstance(pid, int) or pid <= 0:
        return False  # another machine's compile (a shared file system): not ours to judge
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        pass
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state == "Z" or (owner.get("start") is not None and _process_start(pid) != owner.get("start"))


def remove_stale(versions: Path) -> list[Path]:
    """Remove temporary directories whose owning compile is dead; call under the lock."""
    removed = []
    for entry in versions.iterdir():
        if not _TEMP.match(entry.name) or entry.is_symlink() or not entry.is_dir():
            continue
        try:
            owner = json.loads((entry / OWNER).read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            continue
        if _owner_dead(owner):
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry)
    return removed


# ------------------------------------------------------------------ commit
def commit(tmp: Path, output: Path, versions: Path) -> None:
    """Make ``tmp`` the artifact at ``output`` (call under :func:`commit_lock`)."""
    state = output_state(output)  # again: OUT may have changed while the compile ran
    previous = Path(os.readlink(output)).name if state == "link" else None
    version = versions / f"v-{tmp.name[2:-4]}"
    (tmp / OWNER).unlink()
    os.rename(tmp, version)
    link = version / LINK
    os.symlink(f"{versions.name}/{version.name}", link)
    if state in ("absent", "link"):
        os.rename(link, output)  # atomic: readers see the old artifact or the new one
    else:
        legacy = versions / f"v-{new_id()}-legacy"
        if _exchange(link, output):
            os.rename(link, legacy)  # ``link`` now names the former directory
        else:
            os.rename(output, legacy)
            os.rename(link, output)
        previous = legacy.name
        if state == "empty":
            shutil.rmtree(legacy, ignore_errors=True)
            previous = None
    if previous is not None and (versions / previous).is_dir():
        (versions / previous / RETIRED).touch()  # when it stopped being the current version
    keep = {version.name, previous}
    now = time.time()
    for entry in versions.iterdir():
        if not _VERSION.match(entry.name) or entry.name in keep or entry.is_symlink():
            continue
        try:
            retired = (entry / RETIRED).stat().st_mtime
        except OSError:
            retired = 0.0
        if now - retired > RETIRED_GRACE_S:  # a reader that resolved it long ago is done with it
            shutil.rmtree(entry, ignore_errors=True)


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2); False where that is not available."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
        return False
    raise OSError(code, os.strerror(code), str(b))


def discard(tmp: Path | None, output: Path, created: list[Path]) -> None:
    """After a failed compile: remove ``tmp``, an otherwise empty ``.OUT.edgec`` and the parents made."""
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)
    versions = versions_dir(output)
    with contextlib.suppress(OSError, OptionError):
        if versions.is_dir() and not versions.is_symlink() and _is_marked(versions):
            with commit_lock(output) as held:
                if set(os.listdir(held)) <= {MARKER, LOCK} and not output.is_symlink():
                    (held / MARKER).unlink()
                    (held / LOCK).unlink()
                    os.rmdir(held)
    for directory in reversed(created):
        with contextlib.suppress(OSError):
            os.rmdir(directory)


def make_parents(directory: Path) -> list[Path]:
    """``mkdir -p directory``; return the directories it created, outermost first."""
    missing = []
    for parent in [directory, *directory.parents]:
        if parent.exists() or parent.is_symlink():
            break
        missing.append(parent)
    created = []
    for parent in reversed(missing):
        try:
            os.mkdir(parent)
            created.append(parent)
        except FileExistsError:
            if not parent.is_dir():
                raise
    return created
