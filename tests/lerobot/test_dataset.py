"""``--calib lerobot-dataset:DIR[:EPISODES[:SAMPLES]]`` on a dataset LeRobot wrote."""

from __future__ import annotations

import json

import numpy as np
import pytest
from lerobot_helpers import IMAGE, needs_lerobot

from edgec.errors import CalibrationError
from edgec.quant.calibration.lerobot_dataset import parse_spec
from edgec.quant.calibration.sources import InputSpec, calibration_samples

F32 = np.dtype(np.float32)
ACT_INPUTS = [InputSpec("observation.state", (1, 14), F32), InputSpec("observation.images.top", (1, 3, *IMAGE), F32)]


def test_spec_fields_are_read_from_the_right(tmp_path):
    assert parse_spec("lerobot-dataset:/data/pusht").episodes is None
    spec = parse_spec("lerobot-dataset:/data/a:b:0-2,5:16")
    assert (str(spec.root), spec.episodes, spec.samples) == ("/data/a:b", (0, 1, 2, 5), 16)
    assert parse_spec("lerobot-dataset:/d:3").episodes == (3,)
    with pytest.raises(CalibrationError, match="no dataset directory"):
        parse_spec("lerobot-dataset:")


def test_not_a_dataset_is_one_line(tmp_path):
    for spec, message in [
        (f"lerobot-dataset:{tmp_path / 'absent'}", "does not exist"),
        (f"lerobot-dataset:{tmp_path}", "no meta/info.json"),
    ]:
        with pytest.raises(CalibrationError, match=message) as error:
            list(calibration_samples(spec, ACT_INPUTS))
        assert "\n" not in str(error.value)


@needs_lerobot
def test_samples_are_the_datasets_states_and_frames(lerobot_dataset):
    """States as LeRobot stores them; frames as written, within the video codec's loss."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from edgec.frontends.lerobot.fixtures import synthetic_frame

    samples = list(calibration_samples(f"lerobot-dataset:{lerobot_dataset}:0-2:6", ACT_INPUTS))
    assert len(samples) == 6
    rows = LeRobotDataset("local/edgec", root=lerobot_dataset).hf_dataset
    picked = np.linspace(0, 35, 6).round().astype(int)  # 6 of the 3 x 12 frames, evenly spread
    for sample, index in zip(samples, picked):
        np.testing.assert_array_equal(sample["observation.state"][0], rows[int(index)]["observation.state"].numpy())
        written = synthetic_frame(0, int(index) // 12, int(index) % 12, IMAGE).transpose(2, 0, 1) / 255
        assert sample["observation.images.top"].shape == (1, 3, *IMAGE)
        assert sample["observation.images.top"].dtype == np.float32
        assert np.abs(sample["observation.images.top"][0] - written).mean() < 3 / 255


@needs_lerobot
def test_observation_history_repeats_the_first_frame(lerobot_dataset):
    specs = [InputSpec("observation.state", (1, 2, 14), F32)]
    first = next(iter(calibration_samples(f"lerobot-dataset:{lerobot_dataset}:1:1", specs)))
    np.testing.assert_array_equal(first["observation.state"][0, 0], first["observation.state"][0, 1])


@needs_lerobot
@pytest.mark.parametrize(
    ("suffix", "specs", "message"),
    [
        (":9", ACT_INPUTS, "has no episode 9"),
        ("", [InputSpec("observation.images.wrist", (1, 3, *IMAGE), F32)], "no feature 'observation.images.wrist'"),
        (
            "",
            [InputSpec("observation.state", (1, 2), F32)],
            r"has shape \[14\] in the dataset; the model input is \[1, 2\]",
        ),
        ("", [InputSpec("observation.images.top", (1, 3, 96, 96), F32)], r"has shape \[3, 48, 64\]"),
        (":0-x", ACT_INPUTS, "does not exist"),  # not an episode list: part of the path
    ],
)
def test_bad_requests_are_one_line(lerobot_dataset, suffix, specs, message):
    with pytest.raises(CalibrationError, match=message) as error:
        list(calibration_samples(f"lerobot-dataset:{lerobot_dataset}{suffix}", specs))
    assert "\n" not in str(error.value)


@needs_lerobot
def test_compile_calibrates_on_the_dataset(act_checkpoint, lerobot_dataset, tmp_path):
    from edgec.cli import main

    out = tmp_path / "act-x5"
    with pytest.raises(SystemExit) as exit_:
        main(
            [
                "compile",
                f"lerobot:{act_checkpoint}",
                "-o",
                str(out),
                "-q",
                "--calib",
                f"lerobot-dataset:{lerobot_dataset}:0-2:12",
            ]
        )
    assert exit_.value.code == 0
    quantization = json.loads((out / "report.json").read_text())["quantization"]
    assert quantization["calibration"] != "random" and quantization["samples"] >= 8


@needs_lerobot
def test_diffusion_compile_refuses_a_dataset_of_other_shapes(diffusion_checkpoint, lerobot_dataset, tmp_path, capsys):
    from edgec.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(
            [
                "compile",
                f"lerobot:{diffusion_checkpoint}",
                "-o",
                str(tmp_path / "dp"),
                "-q",
                "--calib",
                f"lerobot-dataset:{lerobot_dataset}",
            ]
        )
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "edgec: error:" in err and "the model input is [1, 2, 2]" in err and "\n" not in err
