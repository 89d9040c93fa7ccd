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
EfficientNet, ViT, DETR); MobileNetV3-Large and RetinaNet (on the transformers ResNet-50) are
defined here from their papers: torchvision's only wheels for torch 2.13 here are CUDA builds
that do not load beside the CPU torch the project installs. Without torchvision there is no
exportable ``nms`` either, so RetinaNet's is an autograd.Function whose ``symbolic`` emits
onnx::NonMaxSuppression.
"""

from __future__ import annotations

import math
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


# RetinaNet (Lin et al. 2017, "Focal Loss for Dense Object Detection"; torchvision's
# retinanet_resnet50_fpn defaults): 3 scales x 3 aspect ratios per location on P3-P7, anchor
# sizes 32-512, 4-conv towers, top 1000 per level, NMS IoU 0.5, 300 detections
RETINA_LEVELS = (3, 4, 5, 6, 7)
RETINA_SCALES = (1.0, 2 ** (1 / 3), 2 ** (2 / 3))
RETINA_RATIOS = (0.5, 1.0, 2.0)
RETINA_TOP_K, RETINA_IOU, RETINA_SCORE, RETINA_DETECTIONS = 1000, 0.5, 0.05, 300
RETINA_SMALL_TOP_K = 20  # per level at the small size (its P3 has 16 x 16 x 9 x 8 candidates)
RETINA_MAX_DWH = math.log(1000.0 / 16)  # torchvision's BoxCoder clamp on exp() of dw, dh


def _retina_anchors(side: int):
    """[sum H*W*A, 4] (x1, y1, x2, y2) anchors per level, location-major as the heads reshape."""
    import torch

    out = []
    for level in RETINA_LEVELS:
        stride = 2**level
        n = -(-side // stride)
        base = 4 * stride  # 32 at P3 ... 512 at P7
        wh = torch.tensor([[base * s / r**0.5, base * s * r**0.5]
                           for r in RETINA_RATIOS for s in RETINA_SCALES])  # fmt: skip
        c = torch.arange(n, dtype=torch.float32) * stride
        cy, cx = torch.meshgrid(c, c, indexing="ij")
        ctr = torch.stack([cx, cy], -1).reshape(-1, 1, 2)
        out.append(torch.cat([ctr - wh / 2, ctr + wh / 2], -1).reshape(-1, 4))
    return out


def _nms_function():
    """onnx::NonMaxSuppression for the TorchScript exporter; its forward is the same greedy
    NMS in torch (so the traced run yields what onnxruntime yields)."""
    import torch

    class NonMaxSuppression(torch.autograd.Function):
        @staticmethod
        def forward(ctx, boxes, scores, max_out: int, iou: float, score: float):
            b, s = boxes[0], scores[0, 0]
            order = torch.argsort(s, descending=True, stable=True)
            order = order[s[order] > score]
            keep = []
            while order.numel() and len(keep) < max_out:
                i, order = order[0], order[1:]
                keep.append(i)
                lt = torch.maximum(b[i, :2], b[order, :2])
                rb = torch.minimum(b[i, 2:], b[order, 2:])
                inter = (rb - lt).clamp(min=0).prod(-1)
                area = (b[:, 2:] - b[:, :2]).prod(-1)
                order = order[inter / (area[i] + area[order] - inter) <= iou]
            kept = torch.stack(keep) if keep else torch.zeros(0, dtype=torch.long)
            zeros = torch.zeros_like(kept)
            return torch.stack([zeros, zeros, kept], -1)

        @staticmethod
        def symbolic(g, boxes, scores, max_out: int, iou: float, score: float):
            def const(v, dtype):
                return g.op("Constant", value_t=torch.tensor([v], dtype=dtype))

            return g.op("NonMaxSuppression", boxes, scores, const(max_out, torch.long),
                        const(iou, torch.float32), const(score, torch.float32))  # fmt: skip

    return NonMaxSuppression


def _retinanet(size: str):
    """RetinaNet-ResNet-50-FPN with its inference post-processing in the graph: per level the
    top-k (anchor, class) sigmoid scores, their boxes decoded against the anchors, then one
    class-aware NMS over all levels (boxes offset by class, as torchvision's batched_nms)."""
    import torch
    import transformers as t
    from torch import nn

    small = size != "standard"
    side, ch, classes = (128, 32, 8) if small else (800, 256, 80)
    top_k = RETINA_SMALL_TOP_K if small else RETINA_TOP_K
    anchors_per = len(RETINA_SCALES) * len(RETINA_RATIOS)
    backbone = t.ResNetBackbone(t.ResNetConfig(
        depths=[1, 1, 1, 1] if small else [3, 4, 6, 3],
        out_features=["stage2", "stage3", "stage4"],  # C3, C4, C5
    ))  # fmt: skip
    nms = _nms_function()

    def tower(out):
        layers = [m for _ in range(4) for m in (nn.Conv2d(ch, ch, 3, padding=1), nn.ReLU())]
        return nn.Sequential(*layers, nn.Conv2d(ch, anchors_per * out, 3, padding=1))

    class RetinaNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.backbone = backbone
            c3, c4, c5 = backbone.channels
            self.lateral = nn.ModuleList(nn.Conv2d(c, ch, 1) for c in (c3, c4, c5))
            self.smooth = nn.ModuleList(nn.Conv2d(ch, ch, 3, padding=1) for _ in range(3))
            self.p6, self.p7 = nn.Conv2d(c5, ch, 3, 2, 1), nn.Conv2d(ch, ch, 3, 2, 1)
            self.cls, self.box = tower(classes), tower(4)
            for i, a in enumerate(_retina_anchors(side)):
                self.register_buffer(f"anchors{i}", a)

        def pyramid(self, x):
            c3, c4, c5 = self.backbone(x).feature_maps
            p5 = self.lateral[2](c5)
            p4 = self.lateral[1](c4) + nn.functional.interpolate(p5, scale_factor=2.0)
            p3 = self.lateral[0](c3) + nn.functional.interpolate(p4, scale_factor=2.0)
            p6 = self.p6(c5)
            feats = [s(p) for s, p in zip(self.smooth, (p3, p4, p5), strict=True)]
            return [*feats, p6, self.p7(torch.relu(p6))]

        def level(self, feat, anchors):
            """Top-k (anchor, class) scores of one level and their decoded, clipped boxes."""
            scores = self.cls(feat).permute(0, 2, 3, 1).reshape(-1).sigmoid()
            deltas = self.box(feat).permute(0, 2, 3, 1).reshape(-1, 4)
            scores, idx = scores.topk(min(top_k, scores.numel()))
            anchor = torch.div(idx, classes, rounding_mode="floor")
            a, d = anchors[anchor], deltas[anchor]
            wh, ctr = a[:, 2:] - a[:, :2], (a[:, :2] + a[:, 2:]) / 2
            ctr = ctr + d[:, :2] * wh
            wh = wh * d[:, 2:].clamp(max=RETINA_MAX_DWH).exp()
            boxes = torch.cat([ctr - wh / 2, ctr + wh / 2], -1).clamp(0, side)  # in the image
            return boxes, scores, idx % classes

        def forward(self, x):
            feats = self.pyramid(x)
            anchors = [getattr(self, f"anchors{i}") for i in range(len(feats))]
            levels = [self.level(f, a) for f, a in zip(feats, anchors, strict=True)]
            boxes, scores, labels = (torch.cat(parts) for parts in zip(*levels, strict=True))
            shifted = boxes + (labels.to(boxes.dtype) * (boxes.max() + 1))[:, None]
            picked = nms.apply(shifted[None], scores[None, None], RETINA_DETECTIONS,
                               RETINA_IOU, RETINA_SCORE)[:, 2]  # fmt: skip
            return boxes[picked], scores[picked], labels[picked]

    return RetinaNet(), _image(size, standard=side, small=side)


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
    RealGraph("retinanet", _retinanet, "800x800"),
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
