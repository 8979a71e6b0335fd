"""Helpers of the LeRobot tests (imported as ``from lerobot_helpers import ...``)."""

from __future__ import annotations

import numpy as np
import pytest

from edgec.frontends.lerobot.imports import lerobot_available

needs_lerobot = pytest.mark.skipif(
    not lerobot_available(), reason="needs the lerobot extra (pip install 'edgec[lerobot]')"
)
IMAGE = (48, 64)


def random_observation(rng: np.random.Generator, state_dim: int, image: tuple[int, int] = IMAGE) -> dict:
    return {
        "observation.state": rng.standard_normal(state_dim).astype(np.float32),
        "observation.images.top": rng.random((3, *image), dtype=np.float32),
    }
