"""Shared fakes of the orin_emu tests: a small synthetic model (no ONNX, exact, cheap).

``FakeModel`` implements ``orin_emu.manifest.SimModel`` as ``SegmentedModel`` does (a manifest,
kernels per pass, weight bytes) with hand-built kernels whose costs follow the usual transformer
formulas, so the tests can reason about expected orderings. ``fake_model`` is its factory.
"""

from __future__ import annotations

import pytest

from orin_emu.formats import WeightFormat
from orin_emu.ir import Kernel, TensorUse
from orin_emu.manifest import Manifest, SegmentSpec
from orin_emu.runtime import Runtime, get_runtime

WEIGHT_BYTES = {"fp16": 2.0, "w8a8": 1.0, "w8a16": 1.0, "w4a16": 0.5625, "nf4": 0.5625}


def _t(name: str, shape: tuple[int, ...], weight: bool = False, nbytes: float = 2.0) -> TensorUse:
    n = 1
    for s in shape:
        n *= s
    return TensorUse(name, shape, "float16", int(n * nbytes), weight)


class FakeModel:
    """Vision + embed + ``layers`` decoder layers (width ``d``) + exit heads + heads."""

    WEIGHT_BYTES = WEIGHT_BYTES  # stored bytes per parameter, by precision

    def __init__(
        self,
        layers: int = 8,
        d: int = 512,
        exits: tuple[int, ...] = (2, 4, 6),
        vision_tokens: int = 64,
        prompt: int = 8,
    ):
        self.d = d
        segments = [
            SegmentSpec("vision", "vision", "vision.onnx"),
            SegmentSpec("embed", "embed", "embed.onnx"),
            SegmentSpec("decoder", "decoder", "decoder.onnx", layers=tuple(range(1, layers + 1))),
            *(SegmentSpec(f"exit_{e}", "exit_head", "exit.onnx", after_layer=e) for e in exits),
            SegmentSpec("final", "final_head", "final.onnx"),
            SegmentSpec("lm_head", "lm_head", "lm_head.onnx"),
        ]
        self.manifest = Manifest(
            model="fake",
            num_layers=layers,
            segments=tuple(segments),
            exit_layers=tuple(exits),
            tokens={"vision": vision_tokens, "prompt": prompt},
        )
        self.calls: list[tuple] = []

    def _gemm(self, name, seq, n, k, wb, x, seg):
        w = _t(f"{name}.w", (n, k), True, wb)
        y = _t(f"{name}.y", (1, seq, n))
        return Kernel(
            name,
            "gemm",
            2.0 * seq * n * k,
            w.nbytes + x.nbytes,
            y.nbytes,
            w.nbytes,
            gemm_mnk=(seq, n, k),
            launch_class="gemm",
            segment=seg,
            inputs=(x, w),
            outputs=(y,),
        ), y

    def _norm(self, name, x, seg):
        y = _t(f"{name}.y", x.shape)
        return Kernel(
            name,
            "norm",
            5.0 * x.nbytes / 2,
            x.nbytes,
            y.nbytes,
            0.0,
            segment=seg,
            inputs=(x,),
            outputs=(y,),
        ), y

    def kernels(
        self,
        segment: str,
        *,
        seq: int,
        past: int = 0,
        runtime: Runtime,
        precision: WeightFormat | None = None,
        nf4_kernel: str = "bnb",
    ) -> list[Kernel]:
        self.calls.append((segment, seq, past, runtime.name, precision and precision.name))
        # like SegmentedModel: the runtime's FP16 roles (lm_head, except under MLC) stay FP16
        kept = segment in runtime.fp16_roles  # name == role here
        wb = WEIGHT_BYTES["fp16" if kept or precision is None else precision.name]
        d = self.d
        x = _t(f"{segment}.in", (1, seq, d))
        if segment == "decoder":
            ks, (k1, h) = [], self._norm("ln1", x, segment)
            ks.append(k1)
            k2, qkv = self._gemm("qkv", seq, 3 * d, d, wb, h, segment)
            ks.append(k2)
            heads, hd = 8, d // 8
            kv = (
                _t("present_key", (1, heads, past + seq, hd)),
                _t("present_value", (1, heads, past + seq, hd)),
            )
            att = _t("attn.y", (1, seq, d))
            past_kv = _t("past_kv", (1, heads, past, 2 * hd))
            ks.append(
                Kernel(
                    "attention",
                    "attention",
                    4.0 * seq * (past + seq) * d,
                    qkv.nbytes + past_kv.nbytes,
                    att.nbytes + kv[0].nbytes + kv[1].nbytes,
                    0.0,
                    gemm_mnk=(seq, past + seq, d),
                    launch_class="attention",
                    segment=segment,
                    inputs=(qkv, past_kv),
                    outputs=(att, *kv),
                )
            )
            k4, o = self._gemm("o_proj", seq, d, d, wb, att, segment)
            k5, up = self._gemm("mlp_up", seq, 4 * d, d, wb, o, segment)
            k6, out = self._gemm("mlp_down", seq, d, 4 * d, wb, up, segment)
            view = Kernel(
                "reshape",
                "view",
                0.0,
                0.0,
                0.0,
                0.0,
                segment=segment,
                inputs=(out,),
                outputs=(_t("hidden", out.shape),),
            )
            return [*ks, k4, k5, k6, view]
        if segment == "vision":
            ks, h = [], _t("pixels", (1, seq, 3 * 14 * 14))
            k, h = self._gemm("patch", seq, d, 3 * 14 * 14, wb, h, segment)
            ks.append(k)
            for i in range(4):
                k, h = self._gemm(f"vit{i}", seq, d, d, wb, h, segment)
                ks.append(k)
            return ks
        if segment == "embed":
            return [
                Kernel(
                    "gather",
                    "gather",
                    0.0,
                    seq * d * 2.0,
                    seq * d * 2.0,
                    seq * d * 2.0,
                    segment=segment,
                    inputs=(_t("ids", (1, seq), nbytes=8),),
                    outputs=(x,),
                )
            ]
        out_dim = {"lm_head": 32000, "final": 4}.get(segment, 4)
        k1, h = self._norm("head_norm", _t("last", (1, 1, d)), segment)
        k2, _ = self._gemm("head", 1, out_dim, d, wb, h, segment)
        return [k1, k2]

    def weight_bytes(
        self, precision: WeightFormat | None = None, runtime: Runtime | None = None
    ) -> dict[str, int]:
        out = {}
        # no runtime: the default FP16 roles, as SegmentedModel
        rt = runtime or get_runtime("tensorrt")
        for seg in self.manifest.segments:
            ks = self.kernels(seg.name, seq=1, runtime=rt, precision=precision)
            out[seg.name] = int(sum(k.weight_bytes for k in ks))
        return out


@pytest.fixture
def fake_model():
    """``fake_model(**kwargs)`` -> a FakeModel (see the class for the knobs)."""
    return FakeModel
