"""LeRobot policies (``act``, ``diffusion``) from a ``pretrained_model/`` directory.

The networks are built by LeRobot itself (the ``lerobot`` extra) from the checkpoint's
``config.json`` and loaded with its ``model.safetensors``, so the export is LeRobot's own
code on its own weights; only the normalizers are replaced (by the same arithmetic on the
same statistics, without the data-dependent asserts that stop ``torch.export``). Modules:
``checkpoint`` (reading the directory), ``act`` and ``diffusion`` (the exported graphs),
``export`` (``lerobot:PATH`` specs),
``deploy`` (a Diffusion Policy as a deployment of two artifacts). LeRobot-format datasets
are a calibration source: :mod:`edgec.quant.calibration.lerobot_dataset`.
"""

LEROBOT_PREFIX = "lerobot:"


def is_lerobot(spec: object) -> bool:
    return isinstance(spec, str) and spec.startswith(LEROBOT_PREFIX)
