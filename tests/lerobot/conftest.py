"""Tiny LeRobot checkpoints and a LeRobot-format dataset, made once per session with LeRobot
itself (random weights, no download). Tests that need them skip when LeRobot is not
installed (the ``lerobot`` extra); tests of what edgec reads or refuses run without it."""

from __future__ import annotations

from pathlib import Path

import pytest

from edgec.frontends.lerobot.imports import lerobot_available

needs_lerobot = pytest.mark.skipif(
    not lerobot_available(), reason="needs the lerobot extra (pip install 'edgec[lerobot]')"
)
IMAGE = (48, 64)


@pytest.fixture(scope="session")
def act_checkpoint(tmp_path_factory) -> Path:
    from edgec.frontends.lerobot.fixtures import TINY_ACT, make_checkpoint

    return make_checkpoint("act", tmp_path_factory.mktemp("act") / "pretrained_model", image=IMAGE, **TINY_ACT)


@pytest.fixture(scope="session")
def diffusion_checkpoint(tmp_path_factory) -> Path:
    from edgec.frontends.lerobot.fixtures import TINY_DIFFUSION, make_checkpoint

    directory = tmp_path_factory.mktemp("diffusion") / "pretrained_model"
    return make_checkpoint("diffusion", directory, image=IMAGE, state_dim=2, action_dim=2, **TINY_DIFFUSION)


@pytest.fixture(scope="session")
def lerobot_dataset(tmp_path_factory) -> Path:
    """3 episodes of 12 frames (state 14, action 14, one 48x64 camera: the tiny ACT's features)
    written by LeRobot."""
    from edgec.frontends.lerobot.fixtures import make_dataset

    root = tmp_path_factory.mktemp("dataset") / "tiny"
    return make_dataset(root, episodes=3, frames=12, image=IMAGE, state_dim=14, action_dim=14)


@pytest.fixture(autouse=True)
def _edgec_cache(tmp_path_factory, monkeypatch):
    """Exports of lerobot:DIR specs go to a per-session cache, not the user's."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path_factory.getbasetemp() / "cache"))
