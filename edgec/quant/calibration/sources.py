"""Where calibration samples come from: every source yields samples one at a time, so
memory does not grow with their number.

* a ``.npz`` file: arrays keyed by input name, each either one sample (the input's own
  shape) or a stack of samples along a new leading axis (``(N, *shape)``); members are
  read sample by sample straight from the zip, never whole;
* a directory: every ``*.npz`` in it (sorted) is one sample keyed by input name; a
  sub-directory holding ``<input>.npy`` files is one sample; for a one-input model every
  ``*.npy`` is one sample;
* ``"lerobot-dataset:DIR[:EPISODES[:SAMPLES]]"``: a LeRobot dataset on disk (states from its
  parquet files, frames decoded from its videos; :mod:`edgec.quant.calibration.lerobot_dataset`);
* ``"random"``: ``random_samples`` deterministic N(0, 1) samples (timing-only compiles;
  accuracy is then unknown and not reported);
* any Python iterable of ``{input name: array}`` dicts (a list, a generator, ...).

Every sample is checked against the model: a missing input, a shape that differs, or a
NaN/Inf is a :class:`~edgec.errors.CalibrationError` naming the input and the sample.
No samples at all is an error too.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx_ir as ir

from edgec.errors import CalibrationError
from edgec.ir.files import check_array_dtype, open_regular, read_arrays
from edgec.quant.calibration.lerobot_dataset import DATASET_PREFIX as LEROBOT_DATASET

# The largest calibration file (or .npz member) read whole.
CALIBRATION_BYTE_BUDGET = 4 << 30

__all__ = [
    "InputSpec",
    "calibration_samples",
    "check_sample",
    "gaussian_samples",
    "input_specs",
    "sample_total",
]


@dataclass(frozen=True)
class InputSpec:
    """A fed input of the model: name, static shape, numpy dtype."""

    name: str
    shape: tuple[int, ...]
    dtype: np.dtype


def input_specs(model: ir.Model) -> list[InputSpec]:
    """The model's fed inputs (initializers excluded) with static shapes."""
    specs = []
    for value in model.graph.inputs:
        if value.is_initializer():
            continue
        dims = tuple(value.shape.dims) if value.shape is not None else ()
        if not all(isinstance(d, int) for d in dims):
            raise CalibrationError(
                f"input '{value.name}' has a dynamic shape {list(dims)}; calibration needs static shapes"
            )
        dtype = value.dtype.numpy() if value.dtype is not None else np.dtype(np.float32)
        specs.append(InputSpec(value.name, dims, np.dtype(dtype)))
    return specs


def calibration_samples(
    source: Any,
    specs: Sequence[InputSpec],
    *,
    random_samples: int = 8,
    seed: int = 0,
) -> Iterator[dict[str, np.ndarray]]:
    """Yield checked samples ``{input: array}`` from any source (see the module docstring)."""
    if source is None:
        raise CalibrationError("no calibration data given: pass --calib FILE.npz, a directory, or 'random'")
    if isinstance(source, str) and source == "random":
        raw: Iterable[Mapping[str, Any]] = gaussian_samples(specs, random_samples, seed)
        label = "random"
    elif isinstance(source, str) and source.startswith(LEROBOT_DATASET):
        from edgec.quant.calibration.lerobot_dataset import dataset_samples

        raw, label = dataset_samples(source, specs), source
    elif isinstance(source, (str, os.PathLike)):
        path = Path(source)
        label = str(path)
        if path.is_dir():
            raw = _directory_samples(path, specs)
        elif path.exists():  # not a directory: a FIFO or device is refused when opened
            raw = _npz_samples(path, specs)
        else:
            raise CalibrationError(f"calibration data {path} does not exist")
    elif isinstance(source, Mapping):
        raw = _mapping_samples(source, specs, "the calibration mapping")
        label = "the calibration mapping"
    elif isinstance(source, Iterable):
        raw = source
        label = "the calibration iterable"
    else:
        raise CalibrationError(
            f"calibration data of type {type(source).__name__} is not a path, 'random' or an iterable of dicts"
        )
    count = 0
    for index, sample in enumerate(raw):
        yield check_sample(sample, specs, index, label)
        count += 1
    if count == 0:
        raise CalibrationError(f"calibration set {label} is empty: no samples")


def check_sample(sample: Any, specs: Sequence[InputSpec], index: int, label: str) -> dict[str, np.ndarray]:
    """One sample checked against the model's inputs: names, shapes, finite values."""
    if not isinstance(sample, Mapping):
        raise CalibrationError(f"{label}: sample {index} is a {type(sample).__name__}, not a dict of input arrays")
    checked = {}
    for spec in specs:
        if spec.name not in sample:
            given = ", ".join(map(str, sample)) or "none"
            raise CalibrationError(f"{label}: sample {index} has no input '{spec.name}' (it has: {given})")
        array = np.asarray(sample[spec.name])
        if tuple(array.shape) != spec.shape:
            raise CalibrationError(
                f"{label}: sample {index}: input '{spec.name}' has shape {list(array.shape)}, "
                f"the model expects {list(spec.shape)}"
            )
        if array.dtype.kind == "c":
            raise CalibrationError(f"{label}: sample {index}: input '{spec.name}' is complex ({array.dtype})")
        if array.dtype.kind in "fc":
            bad = ~np.isfinite(array)
            if bad.any():
                nan, inf = int(np.isnan(array).sum()), int(np.isinf(array).sum())
                raise CalibrationError(
                    f"{label}: sample {index}: input '{spec.name}' has {nan} NaN and {inf} Inf values"
                )
        checked[spec.name] = np.ascontiguousarray(array.astype(spec.dtype, copy=False))
    return checked


def gaussian_samples(specs: Sequence[InputSpec], count: int, seed: int) -> Iterator[dict[str, np.ndarray]]:
    """``count`` deterministic samples: N(0, 1) floats, random booleans, integers in [0, 4)."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        sample = {}
        for spec in specs:
            if spec.dtype.kind == "f":
                sample[spec.name] = rng.standard_normal(spec.shape, dtype=np.float32).astype(spec.dtype)
            elif spec.dtype == np.bool_:
                sample[spec.name] = rng.integers(0, 2, size=spec.shape).astype(np.bool_)
            else:
                sample[spec.name] = rng.integers(0, 4, size=spec.shape).astype(spec.dtype)
        yield sample


def _sample_count(name: str, shape: tuple[int, ...], specs: Sequence[InputSpec], label: str) -> int | None:
    """How many samples an array of ``shape`` holds for input ``name`` (None: one, unstacked)."""
    spec = next((s for s in specs if s.name == name), None)
    if spec is None:
        return None
    if tuple(shape) == spec.shape:
        return None
    if len(shape) == len(spec.shape) + 1 and tuple(shape[1:]) == spec.shape:
        return int(shape[0])
    raise CalibrationError(
        f"{label}: input '{name}' has shape {list(shape)}, the model expects {list(spec.shape)} "
        f"(one sample) or [N, {', '.join(map(str, spec.shape))}] (N samples)"
    )


def _mapping_samples(
    data: Mapping[str, Any], specs: Sequence[InputSpec], label: str
) -> Iterator[dict[str, np.ndarray]]:
    arrays = {k: np.asarray(v) for k, v in data.items()}
    counts = {k: _sample_count(k, a.shape, specs, label) for k, a in arrays.items()}
    yield from _split_stacked(arrays, counts, label)


def _split_stacked(
    arrays: Mapping[str, Any], counts: Mapping[str, int | None], label: str
) -> Iterator[dict[str, np.ndarray]]:
    stacked = {k: n for k, n in counts.items() if n is not None}
    if not stacked:
        if arrays:
            yield {k: np.asarray(v) for k, v in arrays.items()}
        return
    numbers = set(stacked.values())
    if len(numbers) > 1:
        raise CalibrationError(f"{label}: inputs hold different numbers of samples: {dict(stacked)}")
    for i in range(numbers.pop()):
        yield {k: (arrays[k][i] if counts.get(k) is not None else arrays[k]) for k in arrays}


class _NpyMember:
    """A .npy member of a zip read one leading-axis slice at a time."""

    def __init__(self, archive: zipfile.ZipFile, member: str) -> None:
        self.stream = archive.open(member)
        version = np.lib.format.read_magic(self.stream)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read_header(self.stream)
        self.shape, self.dtype, self.fortran = tuple(shape), np.dtype(dtype), fortran
        self.where = f"{archive.filename}: array {member!r}"
        check_array_dtype(self.dtype, f"array {member!r}", ValueError)  # the caller names the file

    def read(self, shape: tuple[int, ...]) -> np.ndarray:
        count = int(np.prod(shape, dtype=np.int64))
        data = self.stream.read(count * self.dtype.itemsize)
        if len(data) != count * self.dtype.itemsize:
            raise CalibrationError(f"{self.where} is truncated in the calibration archive")
        return np.frombuffer(data, dtype=self.dtype).reshape(shape).copy()

    def read_all(self) -> np.ndarray:
        if self.fortran:
            data = self.read(tuple(reversed(self.shape)))
            return np.ascontiguousarray(data.T)
        return self.read(self.shape)


def _npz_samples(path: Path, specs: Sequence[InputSpec]) -> Iterator[dict[str, np.ndarray]]:
    label = str(path)
    stream = open_regular(path, "calibration file", CalibrationError)
    try:
        archive = zipfile.ZipFile(stream)
    except (OSError, zipfile.BadZipFile) as exc:
        stream.close()
        raise CalibrationError(f"{label}: not a readable .npz file ({exc})") from None
    with stream, archive:
        members = {m[:-4]: m for m in archive.namelist() if m.endswith(".npy")}
        try:
            readers = {k: _NpyMember(archive, members[k]) for k in (s.name for s in specs) if k in members}
        except (ValueError, OSError, zipfile.BadZipFile) as exc:
            raise CalibrationError(f"{label}: cannot read its arrays ({exc})") from None
        counts = {k: _sample_count(k, r.shape, specs, label) for k, r in readers.items()}
        stacked = {k: n for k, n in counts.items() if n is not None}
        if len(set(stacked.values())) > 1:
            raise CalibrationError(f"{label}: inputs hold different numbers of samples: {stacked}")
        fixed = {k: r.read_all() for k, r in readers.items() if counts[k] is None or r.fortran}
        if not stacked:
            if members:  # one sample; a missing input is reported by check_sample
                yield {**dict.fromkeys(members), **fixed}
            return
        for i in range(next(iter(stacked.values()))):
            sample = {}
            for k, r in readers.items():
                if counts[k] is None:
                    sample[k] = fixed[k]
                elif r.fortran:
                    sample[k] = fixed[k][i]
                else:
                    sample[k] = r.read(r.shape[1:])
            yield sample


def _load_npz_whole(path: Path) -> dict[str, np.ndarray]:
    return read_arrays(path, CALIBRATION_BYTE_BUDGET, what="calibration file", error=CalibrationError)


def _load_npy(path: Path) -> np.ndarray:
    arrays = read_arrays(path, CALIBRATION_BYTE_BUDGET, what="calibration file", error=CalibrationError)
    if list(arrays) != [""]:
        raise CalibrationError(f"calibration file {path}: an .npz archive, not a .npy array")
    return arrays[""]


def _directory_samples(path: Path, specs: Sequence[InputSpec]) -> Iterator[dict[str, np.ndarray]]:
    entries = sorted(path.iterdir())
    npz = [e for e in entries if e.suffix == ".npz" and e.is_file()]
    subdirs = [e for e in entries if e.is_dir() and any(e.glob("*.npy"))]
    npy = [e for e in entries if e.suffix == ".npy" and e.is_file()]
    if npy and len(specs) != 1 and not npz and not subdirs:
        raise CalibrationError(
            f"{path}: loose .npy files are samples only for a one-input model; this model has inputs "
            f"{', '.join(s.name for s in specs)}: use one .npz per sample or one sub-directory of <input>.npy per sample"
        )
    for file in npz:
        yield _load_npz_whole(file)
    for sub in subdirs:
        yield {f.stem: _load_npy(f) for f in sorted(sub.glob("*.npy"))}
    if len(specs) == 1 and not npz and not subdirs:
        for file in npy:
            yield {specs[0].name: _load_npy(file)}


def sample_total(source: Any, specs: Sequence[InputSpec], random_samples: int = 8) -> int | None:
    """How many samples ``source`` will yield, when that is known without reading the data:
    ``"random"``, a sized iterable (a list, a tuple), an ``.npz`` (from its array headers)
    or a directory (from its entries); None otherwise or when the source is malformed
    (reading it then raises the error)."""
    if isinstance(source, str) and source == "random":
        return random_samples
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        try:
            return _directory_total(path, specs) if path.is_dir() else _npz_total(path, specs)
        except (CalibrationError, OSError, ValueError, zipfile.BadZipFile):
            return None
    if hasattr(source, "__len__") and not isinstance(source, Mapping):
        return len(source)
    return None


def _npz_total(path: Path, specs: Sequence[InputSpec]) -> int | None:
    # never blocks: a FIFO or device is refused here (and reported when the samples are read)
    with open_regular(path, "calibration file", CalibrationError) as stream, zipfile.ZipFile(stream) as archive:
        members = {m[:-4]: m for m in archive.namelist() if m.endswith(".npy")}
        shapes = {s.name: _NpyMember(archive, members[s.name]).shape for s in specs if s.name in members}
    counts = {_sample_count(k, shape, specs, str(path)) for k, shape in shapes.items()} - {None}
    if len(counts) > 1:
        return None
    return counts.pop() if counts else (1 if members else None)


def _directory_total(path: Path, specs: Sequence[InputSpec]) -> int | None:
    entries = sorted(path.iterdir())
    npz = sum(1 for e in entries if e.suffix == ".npz" and e.is_file())
    subdirs = sum(1 for e in entries if e.is_dir() and any(e.glob("*.npy")))
    npy = sum(1 for e in entries if e.suffix == ".npy" and e.is_file())
    if npz or subdirs:
        return npz + subdirs
    return npy if len(specs) == 1 and npy else None
