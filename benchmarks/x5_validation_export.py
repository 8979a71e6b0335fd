"""Export the X5 cost model's validation models (timm, random weights) to ONNX.

Models the vendor's RDK model zoo gives a measured X5 latency for, beside the calibration
set, with the convolution kinds it lacks: ResNeXt-50 32x4d (grouped, 4 channels per group),
RepVGG-B1g4 (grouped, 64-160 channels per group), RepVGG-B0 and -A0 (dense). RepVGG is
exported re-parameterized, as deployed (one 3x3 conv per block). Runs in an environment with
timm (the LeRobot/timm venv); ``benchmarks/x5_calibration.py --validation DIR`` costs them.

    python benchmarks/x5_validation_export.py --out /tmp/x5-validation
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

MODELS = ("resnext50_32x4d", "repvgg_b1g4", "repvgg_b0", "repvgg_a0")


def export(name: str, out: Path) -> Path:
    from corpus import define_torchvision_schemas

    define_torchvision_schemas()
    import timm
    import torch
    from timm.utils.model import reparameterize_model

    torch.manual_seed(0)
    model = reparameterize_model(timm.create_model(name, pretrained=False).eval())
    path = out / f"{name}.onnx"
    torch.onnx.export(model, (torch.rand(1, 3, 224, 224),), str(path), input_names=["image"], dynamo=False)
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--models", nargs="*", default=list(MODELS))
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.models:
        if not (args.out / f"{name}.onnx").is_file():
            print(export(name, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
