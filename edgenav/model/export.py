"""``edgenav export``: a variant's LAM as segment graphs + manifest.json for orin_emu.

Built on ARCH's ``export_segments`` (vision+projector, embed, decoder layers) with this module's
hooks: the exit heads and the final action head as extra segments, and a post-process that puts
QUANT's quantized operators into the decoder graphs (NF4 -> MatMulBnb4 quant_type 1 with the
bitsandbytes bytes, GPTQ -> MatMulNBits, INT8 -> QDQ). LoRA stays as its own low-rank MatMuls
(lora_A, lora_B) unless ``merge_lora``.

Weighted (nano): every graph holds the variant's real weights and runs in onnxruntime; each
decoder layer is its own graph (``decoder_<i>``, traced once and re-filled per layer), because
weights differ per layer and quantized weights are initializers, not inputs. Each exit head is
its own graph for the same reason. Weightless (openvla-7b, meta device): one decoder template
stands for layers 1..32 and one exit-head template for every exit (LoRA/quantized layers are
identical in structure, so template + layer list is exact for the emulator).

ARCH's 32k-vocabulary lm_head is not exported (``lm_head=False``): the navigation LAM has
none (see ``edgenav.model.lam``). manifest.json adds, beyond the orin_emu
format: a ``precision`` per segment (only decoder layers are quantized; vision, embed and heads
are FP16), ``order`` (segment names of one full-depth step, exit heads where they sit) and
``lam`` (weights, adapters, exit policy, LoRA settings, inputs, total parameter count).
Nano graphs compute in float32 (onnxruntime's CPU kernels) on FP16-rounded float weights.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import onnx
import torch
from torch import nn

from edgenav.errors import EdgeNavError
from edgenav.export import ExportContext, Segment, export_segments
from edgenav.model.exit_mix import measured_exit_mix
from edgenav.model.lam import PROMPT_TOKENS, NavLAM, build_lam
from edgenav.model.variants import (
    DECODER_LINEARS,
    LORA,
    WEIGHTS,
    Batches,
    build_variant,
    get_variant,
)
from edgenav.quant import add_lora, dequantized_copy, lora_layers, merge_lora, quantized_weights
from edgenav.quant.onnx_ops import quantize_onnx_linears
from orin_emu.manifest import Manifest, SegmentSpec

SCALES = ("nano", "openvla-7b")
WEIGHTED_SCALES = ("nano",)  # small enough to hold real weights; the rest are weightless
ONNX_SCHEME = {"fp16": None, "nf4": "nf4", "gptq4": "gptq4", "w8a8": "w8a8"}  # weights -> scheme


class FinalHead(nn.Module):
    """Backbone final norm + the final action MLP: last-token hidden [B, d] -> logits [B, 4]."""

    def __init__(self, lam: NavLAM):
        super().__init__()
        self.norm, self.head = lam.backbone.norm, lam.final_head

    def forward(self, last_hidden: torch.Tensor) -> torch.Tensor:
        return self.head(self.norm(last_hidden))


def _head_segments(lam: NavLAM):
    """extra_segments hook: exit heads (one shared template when weightless) and final head."""

    def segments(ctx: ExportContext) -> list[Segment]:
        example = {"last_hidden": ctx.tensor(1, ctx.text.hidden_size)}
        shared = ctx.weightless
        exits = [
            Segment(
                f"exit_{layer}",
                "exit_head",
                head if not shared or k == 0 else None,
                dict(example),
                ("logits",),
                fields={"after_layer": layer, "precision": "fp16"},
                onnx="exit_head.onnx" if shared else None,
            )
            for k, (layer, head) in enumerate(zip(lam.exit_layers, lam.exits, strict=True))
        ]
        final = Segment("final", "final_head", FinalHead(lam), dict(example), ("logits",),
                        fields={"precision": "fp16"})  # fmt: skip
        return [*exits, final]

    return segments


def _decoder_rewrite(weights_kind: str, qweights: dict | None):
    """post_process hook: decoder graphs get the variant's quantized operators."""
    scheme = ONNX_SCHEME[weights_kind]

    def post(model: onnx.ModelProto, seg: Segment) -> onnx.ModelProto:
        if seg.role != "decoder" or scheme is None:
            return model
        if qweights is None:  # weightless: declared quantized tensors, no data
            return quantize_onnx_linears(
                model, scheme=scheme, targets=DECODER_LINEARS, weightless=True
            )
        prefix = f"backbone.layers.{seg.fields['layers'][0] - 1}."
        layer = {k[len(prefix) :]: w for k, w in qweights.items() if k.startswith(prefix)}
        return quantize_onnx_linears(model, layer) if layer else model

    return post


def _weightless_lam(scale: str, variant_name: str, lora_r: int = LORA["r"]) -> NavLAM:
    """Meta-device FP16 LAM with the variant's adapters (weights are declared, not held)."""
    variant = get_variant(variant_name)
    lam = build_lam(scale, device="meta").to(torch.float16)
    if variant.adapters == "lora":
        add_lora(lam, r=lora_r, alpha=LORA["alpha"], targets=LORA["targets"])
    lam.variant = variant
    return lam


def build_export_model(
    variant: str,
    scale: str,
    checkpoint: str | None = None,
    merge: bool = False,
    calib: Batches | None = None,
    lora_r: int = LORA["r"],
) -> tuple[NavLAM, NavLAM, dict | None]:
    """(torch model as it runs, float view to trace, quantized weights or None when weightless);
    ``lora_r``: the adapters' rank (LoRA variants)."""
    if scale not in SCALES:
        raise EdgeNavError(f"unknown scale {scale!r}; valid: {', '.join(SCALES)}")
    if scale not in WEIGHTED_SCALES:
        if checkpoint is not None:
            raise EdgeNavError(
                f"--checkpoint needs a weighted scale ({', '.join(WEIGHTED_SCALES)})"
            )
        lam = _weightless_lam(scale, variant, lora_r)
        if merge:
            merge_lora(lam)
        return lam, lam, None
    lam = build_variant(variant, scale, checkpoint, calib=calib, lora_r=lora_r)
    if merge:
        merge_lora(lam)
    return lam, dequantized_copy(lam), quantized_weights(lam)


def export_variant(
    variant: str,
    scale: str,
    out_dir: str | Path,
    *,
    merge: bool = False,
    checkpoint: str | None = None,
    lam: NavLAM | None = None,
    calib: Batches | None = None,
    lora_r: int = LORA["r"],
) -> Path:
    """Write DIR/<segment>.onnx + DIR/manifest.json; returns the manifest path.

    ``lam`` exports an already-built (e.g. trained) weighted model of that variant instead;
    ``calib`` feeds GPTQ/INT8 calibration (default: random env-shaped observations);
    ``lora_r`` the adapters' rank when the model is built here.
    """
    spec = get_variant(variant)
    if lam is None:
        lam, flat, qweights = build_export_model(variant, scale, checkpoint, merge, calib, lora_r)
    else:
        flat, qweights = dequantized_copy(lam), quantized_weights(lam)
    weightless = qweights is None
    out = Path(out_dir)
    manifest_path = export_segments(
        lam.config,  # the LAM's architecture: the scale's config + its map tower
        out,
        precision=spec.precision,
        weightless=weightless,
        tokens={"prompt": PROMPT_TOKENS},
        model=flat,
        dtype=torch.float16 if weightless else torch.float32,
        variant=variant,
        exit_layers=lam.exit_layers,
        lm_head=False,
        extra_segments=_head_segments(flat),
        post_process=_decoder_rewrite(spec.weights, qweights),
        finish_manifest=_lam_manifest(lam, spec, merge),
    )
    return manifest_path


def _lam_manifest(lam: NavLAM, spec, merge: bool):
    """finish_manifest hook: per-segment precision, run order and the variant's details, in
    the manifest's one write (a second write was a window where a kill left a folder that
    priced FP16 heads as NF4)."""
    return lambda manifest: _with_lam_details(manifest, lam, spec, merge)


def _with_lam_details(manifest: Manifest, lam: NavLAM, spec, merge: bool) -> Manifest:
    manifest = spec.precision_map.apply(manifest)  # the variant table's one map
    segments = manifest.segments
    lora = spec.adapters == "lora"
    lam_info = {
        "weights": spec.weights,
        "adapters": spec.adapters,
        "exit_policy": spec.exits,
        "lora": {**LORA, "r": _lora_rank(lam), "targets": list(LORA["targets"]), "merged": merge}
        if lora
        else None,
        "inputs": {
            "frame": "RGB-D/RGB resized to the ViT input",
            "egomap": "egocentric map (explored/obstacle/visited/colour/height, two scales)",
            "prompt": "BOS, goal",
        },  # fmt: skip
        "actions": ["STOP", "FORWARD", "LEFT", "RIGHT"],
        "total_params": sum(s.params * s.copies for s in segments),
    }
    extra = {**manifest.extra, "order": _run_order(segments), "lam": lam_info}
    mix = measured_exit_mix(spec.name, manifest.exit_layers)
    return replace(manifest, segments=segments, extra=extra, exit_mix=mix)


def _lora_rank(lam: NavLAM) -> int:
    """The rank of the model's adapters (the paper's r unless they were built otherwise)."""
    layers = lora_layers(lam)
    return int(layers[0][1].r["default"]) if layers else LORA["r"]


def _run_order(segments: tuple[SegmentSpec, ...]) -> list[str]:
    """Segment names in execution order for one full-depth step (exits where they sit)."""
    by_role = {}
    for s in segments:
        by_role.setdefault(s.role, []).append(s)
    order = [s.name for s in by_role.get("vision", []) + by_role.get("embed", [])]
    exits = {s.after_layer: s.name for s in by_role.get("exit_head", [])}
    layer_seg = {i: s.name for s in by_role.get("decoder", []) for i in s.layers}
    for i in sorted(layer_seg):
        order.append(layer_seg[i])
        if i in exits:
            order.append(exits[i])
    return order + [s.name for s in by_role.get("final_head", [])]


__all__ = ["SCALES", "WEIGHTS", "export_variant", "build_export_model", "FinalHead"]
