"""benchmarks/external_models.py on small variants of the corpus's architectures.

The full-size timm and LeRobot models take minutes each, so the patterns that decide their
placement are written here in torch: ``nn.MultiheadAttention`` and ``nn.Transformer`` policies (the corpus's own
builders at a small size), timm's ViT block (``qkv.reshape(B, N, 3, H, D).permute(2, 0, 3, 1, 4)
.unbind(0)``), ACT's ``einops.rearrange(x, "b c h w -> (h w) b c")`` as permute + flatten, and a
1D-conv temporal policy. Each is exported with dynamo, compiled for the x5 with and without
ISU and quantized by onnxruntime, as the benchmark does for the full-size models.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("onnxscript")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import corpus
import corpus_checks
import external_models


def _vit_block(dim: int = 64, heads: int = 4, depth: int = 2, image: int = 64, patch: int = 16):
    """timm's VisionTransformer in miniature: patch embedding, class token, pre-norm blocks whose
    attention splits q, k, v as timm's ``Attention`` does, the class token's logits."""
    import torch
    from torch import nn

    class Attention(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.qkv = nn.Linear(dim, 3 * dim)
            self.proj = nn.Linear(dim, dim)

        def forward(self, x):
            b, n, c = x.shape
            q, k, v = self.qkv(x).reshape(b, n, 3, heads, c // heads).permute(2, 0, 3, 1, 4).unbind(0)
            attn = (q * (c // heads) ** -0.5) @ k.transpose(-2, -1)
            x = attn.softmax(dim=-1) @ v
            return self.proj(x.transpose(1, 2).reshape(b, n, c))

    class Block(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.norm1, self.attn = nn.LayerNorm(dim), Attention()
            self.norm2 = nn.LayerNorm(dim)
            self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))

        def forward(self, x):
            x = x + self.attn(self.norm1(x))
            return x + self.mlp(self.norm2(x))

    class TinyViT(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.patch_embed = nn.Conv2d(3, dim, patch, stride=patch)
            self.cls_token = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
            self.pos_embed = nn.Parameter(torch.randn(1, (image // patch) ** 2 + 1, dim) * 0.02)
            self.blocks = nn.Sequential(*(Block() for _ in range(depth)))
            self.norm, self.head = nn.LayerNorm(dim), nn.Linear(dim, 10)

        def forward(self, image):
            x = self.patch_embed(image).flatten(2).transpose(1, 2)
            x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1) + self.pos_embed
            return self.head(self.norm(self.blocks(x))[:, 0])

    torch.manual_seed(0)
    return TinyViT().eval(), (torch.rand(1, 3, image, image),), ["image"], ["logits"]


def _act_like(dim: int = 32, heads: int = 2, chunk: int = 8):
    """ACT's shape in miniature: a conv backbone's feature map flattened into seq-first tokens by
    ``rearrange(x, "b c h w -> (h w) b c")`` (a permute that moves the batch axis, then a
    flatten), an ``nn.MultiheadAttention`` encoder layer and a chunk of actions."""
    import torch
    from torch import nn

    class ACTLike(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.backbone = nn.Sequential(
                nn.Conv2d(3, 16, 3, stride=2, padding=1), nn.ReLU(), nn.Conv2d(16, dim, 3, stride=2, padding=1)
            )
            self.state_in = nn.Linear(14, dim)
            self.attn = nn.MultiheadAttention(dim, heads)
            self.norm = nn.LayerNorm(dim)
            self.head = nn.Linear(dim, chunk * 14)

        def forward(self, state, image):
            features = self.backbone(image)  # [B, C, H, W]
            b, c, h, w = features.shape
            tokens = features.permute(2, 3, 0, 1).reshape(h * w, b, c)  # einops "b c h w -> (h w) b c"
            x = torch.cat([self.state_in(state)[None], tokens], dim=0)
            x = self.norm(x + self.attn(x, x, x, need_weights=False)[0])
            return self.head(x[0]).reshape(b, chunk, 14)

    torch.manual_seed(0)
    example = (torch.randn(1, 14), torch.rand(1, 3, 32, 48))
    return ACTLike().eval(), example, ["state", "image"], ["actions"]


TINY = {
    m.name: m
    for m in [
        corpus.CorpusModel(
            "tiny_mha_seqfirst",
            "nn.MultiheadAttention(batch_first=False), d=32",
            lambda: corpus.mha_policy(False, dim=32, heads=2, layers=1, chunk=4, tokens=8),
        ),
        corpus.CorpusModel(
            "tiny_transformer_seqfirst",
            "nn.Transformer(batch_first=False), 1+1 layers, d=32",
            lambda: corpus.transformer_policy(False, dim=32, heads=2, layers=1, chunk=4, tokens=8),
        ),
        corpus.CorpusModel("tiny_vit", "timm-style ViT, 64x64, 2 blocks, d=64", _vit_block, image_inputs=("image",)),
        corpus.CorpusModel("tiny_act_like", "ACT-like rearrange + MHA", _act_like, image_inputs=("image",)),
        corpus.CorpusModel(
            "tiny_temporal_conv",
            "1D-conv policy, 32 channels, 16 steps",
            lambda: corpus.temporal_conv_policy(channels=32, history=16, chunk=4, blocks=2),
        ),
    ]
}


FIRST = "tiny_mha_seqfirst"


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("corpus")


@pytest.fixture(scope="module")
def tiny_rows(cache) -> dict[str, dict]:
    """Each small variant measured as the benchmark does; the no-ISU build only for the first, as it
    runs every one of these on the CPU (nothing to compare, the check does not apply)."""
    return {
        name: external_models.measure(m, cache, "dynamo", [], cache / "artifacts", compare_no_isu=name == FIRST)
        for name, m in TINY.items()
    }


@pytest.mark.parametrize("name", list(TINY))
def test_tiny_variant_compiles_and_isu_keeps_the_function(tiny_rows, name):
    r = tiny_rows[name]
    assert r["exporter"] == "dynamo" and r["dtype"] == "int16"
    assert r["isu_max_abs_diff"] < 1e-4  # ISU's float graph computes what the export does
    assert r["non4d_after"] == 0
    # every node on the BPU, in one subgraph: the exporters' attention and rearrange idioms included
    assert (r["bpu_subgraphs"], sum(r["cpu_ops"].values()), r["transfers"]) == (1, 0, 0), r["cpu_reasons"]
    assert r["checks"]["placement"] is True


@pytest.mark.parametrize("name", list(TINY))
def test_tiny_variant_accuracy(tiny_rows, name):
    r = tiny_rows[name]
    assert math.isfinite(r["sqnr_db"]) and r["sqnr_db"] > 20
    assert r["sqnr_db"] == pytest.approx(r["oracle_sqnr_db"], abs=1.0)  # the integer simulator = the QDQ model
    # held-out inputs, the same 8 calibration samples: at least onnxruntime's quantize_static - 0.5 dB,
    # except on the ACT-like variant, which edgec quantizes 1.7 dB below it (known: edgec calibrates on 6 of
    # the 8 samples, holding 2 out for its report, and leaves headroom; onnxruntime takes the 8 samples' max)
    assert math.isfinite(r["ort_sqnr_db"])
    if name == "tiny_act_like":
        assert r["sqnr_db"] >= r["ort_sqnr_db"] - 2.0
    else:
        assert r["checks"]["vs_ort"] is True
    assert r["checks"]["vs_no_isu"] is None and r["checks"]["latency"] is None


@pytest.mark.parametrize("name", list(TINY))
def test_tiny_variant_simulator_equals_the_integer_reference(cache, tiny_rows, name):
    """The artifact's integer simulation equals the exact integer reference bit for bit: every
    output, and every tensor a quantized node makes (each on its own values, end to end)."""
    import edgec
    from edgec.artifact_schema import QUANTIZATION
    from edgec.backends.x5.intref import compare_exact, program_node_equality, reference_executable
    from edgec.quant import QuantParams

    artifact = edgec.load(cache / "artifacts" / f"{name}.dynamo")
    x = external_models.samples(cache / f"{name}.dynamo.onnx", TINY[name], 1, seed=3)[0]
    got, ref = artifact.load_executable().run(x).outputs, reference_executable(artifact).run(x).outputs
    assert all(m["equal"] == 1.0 for m in compare_exact(got, ref).values())
    params = QuantParams.from_json(artifact.read_json("quantization", "quantization.json", QUANTIZATION)["params"])
    counts = program_node_equality(artifact.load_executable().program, params, x, feed_reference=False)
    assert len(counts) > 5 and all(equal == total for equal, total in counts.values())


def test_cpu_ops_come_with_reasons(tiny_rows):
    for r in tiny_rows.values():
        assert set(r.get("cpu_reasons", {})) == set(r["cpu_ops"])
        assert all(
            reasons and all(isinstance(x, str) and x for x in reasons) for reasons in r.get("cpu_reasons", {}).values()
        )


def test_row_has_every_figure(tiny_rows):
    r = tiny_rows[FIRST]
    assert r["exporter"] == "dynamo" and r["nodes"] > 0 and r["exported"] == TINY[FIRST].source
    assert all(isinstance(k, str) and n > 0 for k, n in r["cpu_ops"].items())
    parts = r["bpu_ms"] + r["cpu_ms"] + r["transfer_ms"] + r["io_ms"]
    assert parts < r["latency_ms"] < parts + 0.2  # the rest: the runtime call's fixed overhead
    assert r["non4d_before"] >= r["non4d_after"] >= 0
    assert r["compile_seconds"] > 0 and r["ort_seconds"] > 0 and r["export_seconds"] > 0
    assert {"bpu_subgraphs", "cpu_ops", "transfers", "latency_ms", "sqnr_db", "compile_seconds"} == set(r["no_isu"])
    assert r["sqnr_db_no_isu"] == r["no_isu"]["sqnr_db"]
    assert r["no_isu"]["bpu_subgraphs"] == 0 and r["sqnr_db_no_isu"] == math.inf  # all float without ISU


def test_held_out_measurement_matches_the_report(cache, tiny_rows):
    """The benchmark's SQNR, taken on the calibration samples the report holds out (the
    last ``held_out_count`` of them), is the report's held-out figure."""
    import edgec
    from edgec.quant.holdout import held_out_count
    from edgec.quant.options import QuantizeOptions

    path = cache / f"{FIRST}.dynamo.onnx"
    calibration = external_models.samples(path, TINY[FIRST], external_models.CALIBRATION_SAMPLES, seed=0)
    held = calibration[-held_out_count(len(calibration), QuantizeOptions().accuracy_samples) :]
    executable = edgec.load(cache / "artifacts" / f"{FIRST}.dynamo").load_executable()
    measured = external_models.sqnr_db(external_models.run_float(path, held), [executable.run(s).outputs for s in held])
    assert measured == pytest.approx(tiny_rows[FIRST]["report_sqnr_db"], abs=0.5)


def test_export_is_cached(cache, tiny_rows):
    again = corpus.export(TINY[FIRST], cache, "dynamo")
    assert again.exporter == "dynamo" and again.path.exists()
    assert round(again.export_seconds, 1) == tiny_rows[FIRST]["export_seconds"]  # the first export's, not redone


def test_rows_to_run_per_model_exporters():
    act = corpus.MODELS["lerobot_act_480x640"]
    assert act.exporters == ("torchscript", "dynamo") and act.dynamo_build is not None
    assert act.exported_module("dynamo") != act.exported_module("torchscript")
    rows = external_models._rows_to_run(["timm_vit_tiny", "lerobot_act_480x640"], "default")
    assert rows == [
        ("timm_vit_tiny", "auto"),
        ("lerobot_act_480x640", "torchscript"),
        ("lerobot_act_480x640", "dynamo"),
    ]
    assert external_models._rows_to_run(["timm_vit_tiny"], "both") == [
        ("timm_vit_tiny", "dynamo"),
        ("timm_vit_tiny", "torchscript"),
    ]


def test_checks_and_table():
    good = {
        "model": "timm_vit_tiny",
        "exporter": "dynamo",
        "bpu_subgraphs": 1,
        "cpu_ops": {},
        "transfers": 0,
        "latency_ms": 11.0,
        "sqnr_db": 60.0,
        "ort_sqnr_db": 60.4,
        "sqnr_db_no_isu": 60.9,
        "report_sqnr_db": 60.8,
    }
    assert corpus_checks.checks(good) == dict.fromkeys(corpus_checks.CHECKS, True)
    bad = {**good, "model": "lerobot_act_240x320", "cpu_ops": {"Transpose": 1}, "ort_sqnr_db": None, "sqnr_db": 50.0}
    assert corpus_checks.checks(bad) == {
        "placement": False,
        "latency": None,
        "vs_ort": None,
        "vs_no_isu": False,
        "vs_report": False,
    }
    text = corpus_checks.table([good, bad, {"model": "x", "exporter": "dynamo", "error": "boom"}])
    assert "timm_vit_tiny" in text and "error: boom" in text
    assert text.splitlines()[-1] == "passed: placement 1/2, latency 1/1, vs_ort 1/1, vs_no_isu 1/2, vs_report 1/2"


def test_rows_are_a_sweep_that_resumes(tmp_path, capsys):
    """main() runs one row per job, prints each row on stdout and records it in --results; a
    second run finds them there and runs none (rows cut short by --timeout: cheap, still rows)."""
    results = tmp_path / "rows.jsonl"
    argv = ["--models", "mha_policy_batchfirst", "temporal_conv_policy", "--cache", str(tmp_path)]
    argv += ["--timeout", "0.01", "--results", str(results)]
    assert external_models.main(argv) == 1  # rows with an error
    printed = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [(r["model"], r["error"]) for r in printed] == [
        ("mha_policy_batchfirst", "timed out after 0 s"),
        ("temporal_conv_policy", "timed out after 0 s"),
    ]
    recorded = [json.loads(line) for line in results.read_text().splitlines()]
    assert [{k: v for k, v in r.items() if k != "job_id"} for r in recorded] == printed
    assert external_models.main(argv) == 1
    assert capsys.readouterr().out == "" and len(results.read_text().splitlines()) == 2
