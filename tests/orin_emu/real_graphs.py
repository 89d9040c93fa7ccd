"""Real model graphs built here from their library definitions, with random weights (no
downloads), exported with torch.onnx.export.

Both exporters users' graphs come from are exercised: the vision and audio models go through
the TorchScript exporter (``dynamo=False``: what most published ONNX model zoos used, and 3-5x
faster to export here), the text models through the dynamo exporter (saved weightless; the
TorchScript one cannot export GPT-2's ``aten::diff`` nor BERT's keyword inputs).

Each entry builds a model at two sizes: ``standard`` (the published configuration at its usual
input, batch 1: what benchmarks/bench_real_graphs.py prices) and ``small`` (fewer layers and
channels, a small input, the same operator set: what tests/orin_emu/test_real_graphs.py
traces). The vision and detection models come from transformers (ResNet, MobileNetV2,
EfficientNet, ViT, DETR) and MobileNetV3-Large is defined here from its paper: torchvision's
only wheels for torch 2.13 here are CUDA builds that do not load beside the CPU torch the
project installs.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SIZES = ("small", "standard")


@dataclass(frozen=True)
class RealGraph:
    """One model: a builder of (module, example inputs) per size, and what its input is."""

    name: str
    build: Callable[[str], tuple[Any, tuple]]
    input: str  # the standard input, for tables
    dynamo: bool = False  # which torch.onnx exporter


def _image(size: str, standard: int = 224, small: int = 64):
    import torch

    side = standard if size == "standard" else small
    return (torch.randn(1, 3, side, side),)


def _tokens(size: str, standard: int = 128, small: int = 16):
    import torch

    return (torch.ones(1, standard if size == "standard" else small, dtype=torch.long),)


def _resnet(layer_type: str, depths: list[int]) -> Callable[[str], tuple[Any, tuple]]:
    def build(size: str):
        import transformers as t

        small = size != "standard"
        cfg = t.ResNetConfig(
            layer_type=layer_type,
            depths=[1, 1, 1, 1] if small else depths,
            hidden_sizes=[64, 128, 256, 512] if layer_type == "basic" else [256, 512, 1024, 2048],
        )
        return t.ResNetForImageClassification(cfg), _image(size)

    return build


def _mobilenet_v2(size: str):
    import transformers as t

    cfg = t.MobileNetV2Config(depth_multiplier=1.0 if size == "standard" else 0.35)
    return t.MobileNetV2ForImageClassification(cfg), _image(size)


# MobileNetV3-Large's blocks (Howard et al. 2019, Table 1; torchvision's table): kernel,
# expansion, output channels, squeeze-excite, hard-swish (else ReLU), stride
MOBILENET_V3_LARGE = (
    (3, 16, 16, False, False, 1), (3, 64, 24, False, False, 2), (3, 72, 24, False, False, 1),
    (5, 72, 40, True, False, 2), (5, 120, 40, True, False, 1), (5, 120, 40, True, False, 1),
    (3, 240, 80, False, True, 2), (3, 200, 80, False, True, 1), (3, 184, 80, False, True, 1),
    (3, 184, 80, False, True, 1), (3, 480, 112, True, True, 1), (3, 672, 112, True, True, 1),
    (5, 672, 160, True, True, 2), (5, 960, 160, True, True, 1), (5, 960, 160, True, True, 1),
)  # fmt: skip
MOBILENET_V3_SMALL_TEST = (0, 3, 6, 11)  # ReLU, SE + ReLU, hard-swish, SE + hard-swish


def _mobilenet_v3_large(size: str):
    """MobileNetV3-Large as the paper defines it (transformers has no MobileNetV3): depthwise
    inverted residuals, squeeze-excite with hard-sigmoid, hard-swish."""
    from torch import nn

    def conv_bn(cin, cout, k=1, stride=1, groups=1, act=None):
        layers = [nn.Conv2d(cin, cout, k, stride, k // 2, groups=groups, bias=False),
                  nn.BatchNorm2d(cout)]  # fmt: skip
        return nn.Sequential(*layers, *([act()] if act else []))

    class SqueezeExcite(nn.Module):
        def __init__(self, ch):
            super().__init__()
            mid = max(8, (ch // 4 + 4) // 8 * 8)
            self.fc = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(ch, mid, 1), nn.ReLU(),
                                    nn.Conv2d(mid, ch, 1), nn.Hardsigmoid())  # fmt: skip

        def forward(self, x):
            return x * self.fc(x)

    class Block(nn.Module):
        def __init__(self, cin, k, exp, cout, se, hs, stride):
            super().__init__()
            act = nn.Hardswish if hs else nn.ReLU
            layers = [conv_bn(cin, exp, act=act)] if exp != cin else []
            layers += [conv_bn(exp, exp, k, stride, groups=exp, act=act)]
            layers += [SqueezeExcite(exp)] if se else []
            self.body = nn.Sequential(*layers, conv_bn(exp, cout))
            self.residual = stride == 1 and cin == cout

        def forward(self, x):
            return x + self.body(x) if self.residual else self.body(x)

    picked = MOBILENET_V3_LARGE
    if size != "standard":
        picked = tuple(MOBILENET_V3_LARGE[i] for i in MOBILENET_V3_SMALL_TEST)
    blocks, cin = [], 16
    for k, exp, cout, se, hs, stride in picked:
        blocks.append(Block(cin, k, exp, cout, se, hs, stride))
        cin = cout
    model = nn.Sequential(
        conv_bn(3, 16, 3, 2, act=nn.Hardswish),
        *blocks,
        conv_bn(cin, 960, act=nn.Hardswish),
        nn.AdaptiveAvgPool2d(1),
        nn.Flatten(),
        nn.Linear(960, 1280),
        nn.Hardswish(),
        nn.Dropout(0.2),
        nn.Linear(1280, 1000),
    )
    return model, _image(size)


def _efficientnet_b0(size: str):
    import transformers as t

    small = size != "standard"
    cfg = t.EfficientNetConfig(
        image_size=224,
        width_coefficient=1.0,
        depth_coefficient=1.0 if not small else 0.1,
        hidden_dim=1280,
        dropout_rate=0.2,
    )
    return t.EfficientNetForImageClassification(cfg), _image(size)


def _vit_b16(size: str):
    import transformers as t

    small = size != "standard"
    cfg = t.ViTConfig(image_size=64 if small else 224, num_hidden_layers=1 if small else 12)
    return t.ViTForImageClassification(cfg), _image(size)


def _detr(size: str):
    import transformers as t

    small = size != "standard"
    backbone = t.ResNetConfig(depths=[1, 1, 1, 1] if small else [3, 4, 6, 3],
                              out_features=["stage4"])  # fmt: skip
    cfg = t.DetrConfig(
        use_timm_backbone=False,
        use_pretrained_backbone=False,
        backbone_config=backbone,
        encoder_layers=1 if small else 6,
        decoder_layers=1 if small else 6,
        num_queries=10 if small else 100,
    )
    return t.DetrForObjectDetection(cfg), _image(size, standard=800)


def _bert(size: str):
    import transformers as t

    small = size != "standard"
    cfg = (
        t.BertConfig(
            num_hidden_layers=1,
            hidden_size=64,
            num_attention_heads=4,
            intermediate_size=128,
            vocab_size=1000,
        )  # fmt: skip
        if small
        else t.BertConfig()
    )
    return t.BertModel(cfg), _tokens(size)


def _whisper_encoder(size: str):
    import torch
    import transformers as t

    small = size != "standard"
    d, heads, ffn, layers = (64, 4, 128, 1) if small else (512, 8, 2048, 6)  # whisper-base
    cfg = t.WhisperConfig(
        d_model=d,
        encoder_layers=layers,
        decoder_layers=layers,
        encoder_attention_heads=heads,
        decoder_attention_heads=heads,
        encoder_ffn_dim=ffn,
        decoder_ffn_dim=ffn,
        **({"max_source_positions": 50} if small else {}),
    )
    frames = 2 * cfg.max_source_positions  # 3000 10-ms mel frames (30 s) at the standard size
    model = t.WhisperForConditionalGeneration(cfg).model.encoder
    return model, (torch.randn(1, cfg.num_mel_bins, frames),)


def _gpt2(size: str):
    import transformers as t

    small = size != "standard"
    shape = {"n_layer": 1, "n_embd": 64, "n_head": 4, "vocab_size": 1000} if small else {}
    cfg = t.GPT2Config(use_cache=False, bos_token_id=0, eos_token_id=0, **shape)
    return t.GPT2LMHeadModel(cfg), _tokens(size)


REAL_GRAPHS = (
    RealGraph("resnet-18", _resnet("basic", [2, 2, 2, 2]), "224x224"),
    RealGraph("resnet-50", _resnet("bottleneck", [3, 4, 6, 3]), "224x224"),
    RealGraph("mobilenet-v2", _mobilenet_v2, "224x224"),
    RealGraph("mobilenet-v3-large", _mobilenet_v3_large, "224x224"),
    RealGraph("efficientnet-b0", _efficientnet_b0, "224x224"),
    RealGraph("vit-b-16", _vit_b16, "224x224"),
    RealGraph("detr-resnet-50", _detr, "800x800"),
    RealGraph("bert-base", _bert, "128 tokens", dynamo=True),
    RealGraph("whisper-base-encoder", _whisper_encoder, "30 s (3000 mel frames)"),
    RealGraph("gpt2", _gpt2, "128 tokens", dynamo=True),
)


def export(graph: RealGraph, size: str, path: Path) -> Path:
    """Export ``graph`` at ``size`` to ``path`` (dynamo: without its weights, which stay
    graph inputs named after the parameters; TorchScript: weights inline, as it folds
    BatchNorm into conv weights whose names no longer say they are parameters)."""
    import torch

    torch.manual_seed(0)
    module, args = graph.build(size)
    with torch.no_grad():
        if not graph.dynamo:
            torch.onnx.export(module.eval(), args, str(path), dynamo=False, opset_version=18)
            return path
        program = torch.onnx.export(module.eval(), args, dynamo=True, optimize=False,
                                    verbose=False)  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "g.onnx"
        program.save(str(out), include_initializers=False, keep_initializers_as_inputs=True)
        path.write_bytes(out.read_bytes())
    return path
