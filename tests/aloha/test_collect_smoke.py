"""Smoke test of the ALOHA demonstration pipeline (gym-aloha, MuJoCo offscreen).

Never skipped: the ``sim`` extra is installed where the tests run, so a missing
gym-aloha / mujoco / dm_control is a failure, not a skip.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gym_aloha  # noqa: E402,F401  - must import: the sim extra is required here
import numpy as np  # noqa: E402

from edgec.sim import TASKS  # noqa: E402
from edgec.sim.aloha import AlohaSim, RenderConfig, object_pose  # noqa: E402
from edgec.sim.collect import collect_episode, expert_rollout  # noqa: E402
from edgec.sim.dataset import episode_indices, iter_episodes, read_episode, write_episode, write_meta  # noqa: E402
from edgec.sim.scripted import make_expert  # noqa: E402

STEPS = 4


def test_episode_shapes_and_roundtrip(tmp_path):
    render = RenderConfig(height=48, width=64)
    arrays, meta = collect_episode("transfer_cube", seed=3, steps=STEPS, render=render)
    assert arrays["qpos"].shape == (STEPS, 14) and arrays["qpos"].dtype == np.float32
    assert arrays["action"].shape == (STEPS, 14) and arrays["action"].dtype == np.float32
    assert arrays["reward"].shape == (STEPS,)
    assert arrays["image_top"].shape == (STEPS, 48, 64, 3) and arrays["image_top"].dtype == np.uint8
    assert arrays["image_top"].std() > 0  # something was rendered
    assert np.all(np.isfinite(arrays["action"]))
    assert meta["task"] == "transfer_cube" and meta["seed"] == 3
    assert meta["success"] is False  # 4 steps cannot finish the task

    write_meta(tmp_path, {"task": "transfer_cube", "fps": 50})
    write_episode(tmp_path, 0, arrays, meta)
    assert episode_indices(tmp_path) == [0]
    ep = read_episode(tmp_path, 0)
    assert ep.steps == STEPS and not ep.success
    np.testing.assert_array_equal(ep.images("top"), arrays["image_top"])
    np.testing.assert_array_equal(ep["action"], arrays["action"])
    assert list(iter_episodes(tmp_path)) == []  # failed episodes are left out by default
    assert len(list(iter_episodes(tmp_path, successful_only=False, keys=["qpos"]))) == 1


def test_seeded_and_deterministic():
    a = expert_rollout("transfer_cube", seed=5, steps=STEPS)
    b = expert_rollout("transfer_cube", seed=5, steps=STEPS)
    np.testing.assert_array_equal(a["action"], b["action"])
    assert not np.allclose(object_pose("transfer_cube", 5), object_pose("transfer_cube", 6))


def test_insertion_builds_and_steps():
    ee = AlohaSim("insertion", "ee")
    obs = ee.reset(seed=1)
    assert obs["env_state"].shape == (14,) and obs["ee_left"].shape == (3,)
    np.testing.assert_allclose(obs["env_state"][:3], object_pose("insertion", 1)[:3])
    expert = make_expert("insertion", obs)
    obs, reward = ee.step(expert(0, obs))
    assert 0 <= reward <= 4
    joint = AlohaSim("insertion", "joint")
    obs = joint.reset(seed=1)
    obs, reward = joint.step(np.concatenate([obs["qpos"][:7], obs["qpos"][7:]]))
    assert obs["qpos"].shape == (14,)
    assert set(TASKS) == {"transfer_cube", "insertion"}
