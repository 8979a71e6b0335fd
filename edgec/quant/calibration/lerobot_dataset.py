"""Calibration samples from a LeRobot dataset on disk: ``lerobot-dataset:DIR[:EPISODES[:SAMPLES]]``.

The dataset is LeRobot's v2 format (``meta/info.json``, ``meta/episodes.jsonl``, one parquet
file per episode under ``data/``, one video per camera and episode under ``videos/``).
States and other vector features come from the parquet files, camera frames are decoded
from the videos with PyAV (LeRobot's ``pyav`` video backend) and given the policy's layout:
float32 in [0, 1], channels first, exactly what LeRobot's dataset hands the policy (the
normalization is in the compiled graph). ``EPISODES`` is a list such as ``0-9,12`` (default:
all); ``SAMPLES`` (default 64) frames are spread evenly over the frames of those episodes.
An input of shape [1, n, *feature] gets the n frames ending at the sampled one (the episode's
first frame repeated before its start, as LeRobot pads observation histories).

Every failure is one :class:`~edgec.errors.CalibrationError` line: a path that is not a
dataset, an episode it lacks, a model input it has no feature for, a shape that differs.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from edgec.errors import CalibrationError

DATASET_PREFIX = "lerobot-dataset:"

DEFAULT_SAMPLES = 64
META_BYTE_BUDGET = 64 << 20


@dataclass(frozen=True)
class DatasetSpec:
    root: Path
    episodes: tuple[int, ...] | None
    samples: int


def parse_spec(spec: str) -> DatasetSpec:
    """``lerobot-dataset:DIR[:EPISODES[:SAMPLES]]`` (the optional fields are read from the right,
    so DIR may hold a ':')."""
    body = spec[len(DATASET_PREFIX) :]
    fields = body.split(":")
    root, episodes, samples = body, None, DEFAULT_SAMPLES
    if len(fields) >= 3 and _is_episode_list(fields[-2]) and fields[-1].isdigit():
        root, episodes, samples = ":".join(fields[:-2]), _episodes(fields[-2], spec), int(fields[-1])
    elif len(fields) >= 2 and _is_episode_list(fields[-1]):
        root, episodes = ":".join(fields[:-1]), _episodes(fields[-1], spec)
    if not root:
        raise CalibrationError(f"{spec}: no dataset directory given (lerobot-dataset:DIR[:EPISODES[:SAMPLES]])")
    if samples < 1:
        raise CalibrationError(f"{spec}: SAMPLES must be a positive integer")
    return DatasetSpec(Path(root), episodes, samples)


def _is_episode_list(text: str) -> bool:
    return bool(text) and all(c.isdigit() or c in ",-" for c in text)


def _episodes(text: str, spec: str) -> tuple[int, ...]:
    chosen: list[int] = []
    for item in text.split(","):
        low, dash, high = item.partition("-")
        if not low.isdigit() or (dash and not high.isdigit()):
            raise CalibrationError(f"{spec}: episodes {text!r} are not a list such as 0-9,12")
        chosen += range(int(low), int(high) + 1) if dash else [int(low)]
    return tuple(dict.fromkeys(chosen))


class LeRobotDataset:
    """The metadata of a dataset directory, checked; frames read on demand."""

    def __init__(self, root: Path) -> None:
        self.root = root
        info_file = root / "meta" / "info.json"
        if not root.is_dir():
            raise CalibrationError(f"LeRobot dataset {root} does not exist or is not a directory")
        if not info_file.is_file():
            raise CalibrationError(f"{root} is not a LeRobot dataset (no meta/info.json)")
        self.info = _read_json(info_file)
        version = str(self.info.get("codebase_version", ""))
        if not version.startswith("v2"):
            raise CalibrationError(f"{root}: dataset format {version or 'unknown'} is not supported (LeRobot v2.x)")
        try:
            self.features: dict[str, Any] = dict(self.info["features"])
            self.fps = float(self.info["fps"])
            self.chunks_size = int(self.info.get("chunks_size", 1000))
            self.data_path, self.video_path = str(self.info["data_path"]), self.info.get("video_path")
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"{info_file}: missing or malformed field {exc}") from None
        self.lengths = self._episode_lengths()

    def _episode_lengths(self) -> dict[int, int]:
        file = self.root / "meta" / "episodes.jsonl"
        if not file.is_file():
            raise CalibrationError(f"{self.root} is not a LeRobot dataset (no meta/episodes.jsonl)")
        if file.stat().st_size > META_BYTE_BUDGET:
            raise CalibrationError(f"{file} is larger than {META_BYTE_BUDGET >> 20} MiB")
        lengths = {}
        for number, line in enumerate(file.read_text().splitlines(), start=1):
            if not line.strip():
                continue
            try:
                entry = json.loads(line)
                lengths[int(entry["episode_index"])] = int(entry["length"])
            except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                raise CalibrationError(f"{file}: line {number} is not an episode entry") from None
        if not lengths:
            raise CalibrationError(f"{self.root}: the dataset has no episodes")
        return lengths

    def _file(self, template: str, episode: int, **keys: str) -> Path:
        relative = template.format(episode_chunk=episode // self.chunks_size, episode_index=episode, **keys)
        path = (self.root / relative).resolve()
        if self.root.resolve() not in path.parents:
            raise CalibrationError(f"{self.root}: file {relative!r} of episode {episode} lies outside the dataset")
        if not path.is_file():
            raise CalibrationError(f"{self.root}: episode {episode} has no file {relative}")
        return path

    def vectors(self, episode: int, keys: Sequence[str]) -> dict[str, np.ndarray]:
        """The parquet columns ``keys`` of ``episode`` as [frames, *shape] float32 arrays."""
        pq = _import("pyarrow.parquet")
        path = self._file(self.data_path, episode)
        try:
            table = pq.read_table(path, columns=list(keys))
        except Exception as exc:  # pyarrow's errors: a broken or foreign file
            raise CalibrationError(f"{path}: cannot read the columns {list(keys)} ({exc})") from None
        arrays = {}
        for key in keys:
            values = np.asarray(table.column(key).to_pylist(), dtype=np.float32)
            arrays[key] = values.reshape(len(values), *self.shape(key))
        return arrays

    def frames(self, episode: int, key: str, indices: Sequence[int]) -> dict[int, np.ndarray]:
        """Frames ``indices`` of camera ``key`` in ``episode``: float32 [3, H, W] in [0, 1]."""
        av = _import("av")
        if self.video_path is None:
            raise CalibrationError(f"{self.root}: the dataset has no videos (video_path) for {key!r}")
        path = self._file(str(self.video_path), episode, video_key=key)
        wanted = {round(i / self.fps, 6): i for i in indices}
        found: dict[int, np.ndarray] = {}
        try:
            with av.open(str(path)) as container:
                stream = container.streams.video[0]
                for frame in container.decode(stream):
                    if frame.pts is None:
                        continue
                    stamp = float(frame.pts * stream.time_base)
                    index = wanted.get(round(stamp, 6))
                    if index is None:  # nearest wanted timestamp within half a frame
                        near = min(wanted, key=lambda t: abs(t - stamp))
                        index = wanted[near] if abs(near - stamp) < 0.5 / self.fps else None
                    if index is not None and index not in found:
                        found[index] = frame.to_ndarray(format="rgb24").transpose(2, 0, 1).astype(np.float32) / 255
                    if len(found) == len(wanted):
                        break
        except av.FFmpegError as exc:
            raise CalibrationError(f"{path}: cannot decode the video ({exc})") from None
        missing = sorted(set(indices) - set(found))
        if missing:
            raise CalibrationError(f"{path}: the video has no frame {missing[0]} (of {self.lengths[episode]})")
        return found

    def shape(self, key: str) -> tuple[int, ...]:
        """The feature's shape as the policy sees it (video and image features channels first)."""
        feature = self.features[key]
        shape = tuple(int(d) for d in feature["shape"])
        if feature.get("dtype") in ("video", "image") and len(shape) == 3:
            names = feature.get("names") or ["height", "width", "channels"]
            if list(names)[-1] in ("channels", "channel", "c"):
                shape = (shape[2], shape[0], shape[1])
        return shape


def dataset_samples(spec: str, specs: Sequence[Any]) -> Iterator[dict[str, np.ndarray]]:
    """Samples ``{input: array}`` for the model inputs ``specs`` (edgec's InputSpec) from ``spec``."""
    parsed = parse_spec(spec)
    dataset = LeRobotDataset(parsed.root)
    plan = _input_plan(dataset, specs, spec)
    episodes = parsed.episodes if parsed.episodes is not None else tuple(sorted(dataset.lengths))
    absent = [e for e in episodes if e not in dataset.lengths]
    if absent:
        raise CalibrationError(f"{spec}: the dataset has no episode {absent[0]} (it has {len(dataset.lengths)})")
    frames = [(e, i) for e in episodes for i in range(dataset.lengths[e])]
    if not frames:
        raise CalibrationError(f"{spec}: the chosen episodes have no frames")
    picked = np.linspace(0, len(frames) - 1, min(parsed.samples, len(frames))).round().astype(int)
    by_episode: dict[int, list[int]] = {}
    for k in dict.fromkeys(picked.tolist()):
        episode, index = frames[k]
        by_episode.setdefault(episode, []).append(index)
    vector_keys = [k for k, (kind, _) in plan.items() if kind == "vector"]
    for episode, indices in by_episode.items():
        vectors = dataset.vectors(episode, vector_keys) if vector_keys else {}
        for key, array in vectors.items():
            if len(array) < dataset.lengths[episode]:
                raise CalibrationError(
                    f"{spec}: episode {episode} has {len(array)} rows of {key!r}, not {dataset.lengths[episode]}"
                )
        windows = {i: _window(i, plan) for i in indices}
        decoded = {
            key: dataset.frames(episode, key, sorted({j for w in windows.values() for j in w[key]}))
            for key, (kind, _) in plan.items()
            if kind == "video"
        }
        for index in indices:
            sample = {}
            for key, (kind, history) in plan.items():
                rows = windows[index][key]
                stack = np.stack([vectors[key][j] if kind == "vector" else decoded[key][j] for j in rows])
                sample[key] = stack[None] if history else stack
            yield sample


def _input_plan(dataset: LeRobotDataset, specs: Sequence[Any], spec: str) -> dict[str, tuple[str, int | None]]:
    """For each model input: 'vector' or 'video', and its history length (None: one frame)."""
    plan: dict[str, tuple[str, int | None]] = {}
    for input_spec in specs:
        name, shape = input_spec.name, tuple(input_spec.shape)
        if name not in dataset.features:
            have = ", ".join(k for k in dataset.features if k.startswith(("observation", "action")))
            raise CalibrationError(f"{spec}: the dataset has no feature {name!r} for the model input (it has: {have})")
        feature = dataset.shape(name)
        if shape == (1, *feature):
            history = None
        elif len(shape) == len(feature) + 2 and shape[0] == 1 and shape[2:] == feature:
            history = shape[1]
        else:
            raise CalibrationError(
                f"{spec}: feature {name!r} has shape {list(feature)} in the dataset; the model input is {list(shape)}"
            )
        kind = dataset.features[name].get("dtype")
        if kind == "image":
            raise CalibrationError(f"{spec}: feature {name!r} is stored as images; only video features are read")
        plan[name] = ("video" if kind == "video" else "vector", history)
    return plan


def _window(index: int, plan: dict[str, tuple[str, int | None]]) -> dict[str, list[int]]:
    return {key: [max(0, index - k) for k in reversed(range(history or 1))] for key, (_, history) in plan.items()}


def _read_json(path: Path) -> dict[str, Any]:
    if path.stat().st_size > META_BYTE_BUDGET:
        raise CalibrationError(f"{path} is larger than {META_BYTE_BUDGET >> 20} MiB")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise CalibrationError(f"{path}: a JSON object expected")
    return data


def _import(module: str) -> Any:
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise CalibrationError(
            f"reading a LeRobot dataset needs {module.split('.')[0]}: pip install 'edgec[lerobot]'"
        ) from None
