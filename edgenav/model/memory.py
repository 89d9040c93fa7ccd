"""Expected stored weight bytes of an export from parameter counts x stored bits.

The emulator measures weight memory from the graphs (orin_emu ``SegmentedModel.weight_bytes``);
this module predicts it independently from the torch model: FP16 2 B/param; NF4 0.5 B/param +
one absmax per 64 (MatMulBnb4 takes a plain absmax: double quantization is undone for ONNX);
GPTQ 0.5 B/param + a scale and a 4-bit zero point per group of 128; INT8 1 B/param + a scale and
zero point per output channel and one activation scale. Everything else (norms, LoRA, heads,
vision, embeddings) at its float width: FP16 where the emulator re-prices plain weights,
the graph's own float dtype inside graphs that already hold quantized operators.
"""

from __future__ import annotations

from torch import nn

from edgenav.model.lam import NavLAM
from edgenav.model.variants import DECODER_LINEARS
from orin_emu.formats import get_format  # each format's bytes as its ONNX operators store it


def _params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def _decoder_linears(layer: nn.Module) -> list[nn.Linear]:
    """The seven projections (under LoRA, the wrapped ``base_layer``), not the adapters."""
    found = []
    for name, mod in layer.named_modules():
        parts = name.split(".")
        leaf = parts[-2] if parts[-1] == "base_layer" and len(parts) > 1 else parts[-1]
        if type(mod) is nn.Linear and leaf in DECODER_LINEARS:
            found.append(mod)
    return found


def decoder_layer_bytes(layer: nn.Module, weights: str, float_bytes: int) -> int:
    """One decoder layer: its seven linears in ``weights``, the rest (norms, LoRA) as floats."""
    shapes = [tuple(m.weight.shape) for m in _decoder_linears(layer)]
    linear_params = sum(n * k for n, k in shapes)
    other_fb = 2 if weights == "fp16" else float_bytes
    body = sum(get_format(weights).onnx_linear_bytes(n, k, float_bytes) for n, k in shapes)
    return body + other_fb * (_params(layer) - linear_params)


def _vision_modules(flat: NavLAM) -> list[nn.Module]:
    """The frame towers and projector, and the map tower and its projector where there is one."""
    parts = [flat.vision, flat.projector]
    return parts + [getattr(flat, n) for n in ("map_vision", "map_projector") if hasattr(flat, n)]


def expected_weight_bytes(flat: NavLAM, weights: str, float_bytes: int) -> dict[str, int]:
    """Stored bytes per role for the float (dequantized-view) model of a variant."""
    return {
        "vision": 2 * sum(map(_params, _vision_modules(flat))),
        "embed": 2 * _params(flat.backbone.embed_tokens),
        "decoder": sum(
            decoder_layer_bytes(lay, weights, float_bytes) for lay in flat.backbone.layers
        ),
        "exit_head": 2 * _params(flat.exits),
        "final_head": 2 * (_params(flat.final_head) + _params(flat.backbone.norm)),
    }


def emulated_weight_bytes(export_dir) -> dict[str, int]:
    """What orin_emu measures, per role, each segment priced at its manifest precision."""
    from orin_emu.segments import SegmentedModel

    model = SegmentedModel.load(export_dir)
    precisions = {s.precision for s in model.manifest.segments}
    measured = {p: model.weight_bytes(get_format(p)) for p in precisions}
    out: dict[str, int] = {}
    for seg in model.manifest.segments:
        count = len(seg.layers) or 1
        out[seg.role] = out.get(seg.role, 0) + count * measured[seg.precision][seg.name]
    return out
