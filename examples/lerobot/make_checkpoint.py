"""Write a LeRobot checkpoint with random weights (and, optionally, a LeRobot-format dataset).

    python examples/lerobot/make_checkpoint.py act out/lerobot/act --tiny --dataset out/lerobot/data

What you would have after ``lerobot/scripts/train.py``: ``DIR/config.json`` and
``DIR/model.safetensors`` (normalization statistics inside), written by LeRobot's
``save_pretrained``. ``--tiny`` shrinks the network (seconds to compile); without it the
config is LeRobot's default. ``--dataset`` writes episodes with the policy's features
(random states and smooth random frames, videos encoded by LeRobot) for ``--calib``.
ACT gets ALOHA's features (state 14, camera ``top``, action 14), Diffusion Policy PushT's
(state 2, action 2).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from edgec.frontends.lerobot.fixtures import TINY_ACT, TINY_DIFFUSION, make_checkpoint, make_dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("kind", choices=["act", "diffusion"])
    parser.add_argument("out", type=Path)
    parser.add_argument("--tiny", action="store_true", help="a small network (tests, smoke runs)")
    parser.add_argument(
        "--image", default=None, help="camera HxW [default: 48x64 with --tiny, else 240x320 (ACT) / 96x96]"
    )
    parser.add_argument("--dataset", type=Path, help="also write a LeRobot-format dataset here")
    parser.add_argument("--episodes", type=int, default=3)
    args = parser.parse_args()
    dims = 14 if args.kind == "act" else 2
    default = "48x64" if args.tiny else ("240x320" if args.kind == "act" else "96x96")
    image = tuple(int(v) for v in (args.image or default).split("x"))
    overrides = (TINY_ACT if args.kind == "act" else TINY_DIFFUSION) if args.tiny else {}
    make_checkpoint(args.kind, args.out, image=image, state_dim=dims, action_dim=dims, **overrides)
    print(f"checkpoint: {args.out}")
    if args.dataset is not None:
        make_dataset(args.dataset, episodes=args.episodes, frames=12, image=image, state_dim=dims, action_dim=dims)
        print(f"dataset: {args.dataset}")


if __name__ == "__main__":
    main()
